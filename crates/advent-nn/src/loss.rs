//! Pixel-wise cross-entropy for segmentation: logits `(B, C, H, W)`, u32 targets `(B, H, W)`,
//! an ignore index and optional class weights, with PyTorch's `F.cross_entropy` reduction
//! `"mean"`; its online hard-example-mining form (OHEM, the loss of BiSeNet and AttaNet); and
//! BASeg's two losses, cross-entropy with per-image class weights and a class-balanced binary
//! cross-entropy on edge logits. It does not do label smoothing or probabilistic targets.
//!
//! Why not candle's: `candle_nn::loss::cross_entropy` (candle-nn 0.11.1, `src/loss.rs`) takes
//! rank-2 logits only, has no ignore index and no class weights.

use candle_core::{bail, DType, Result, Tensor};

/// PyTorch's and Cityscapes' ignore label.
pub const IGNORE_INDEX: u32 = 255;

/// Mean pixel cross-entropy `Σ w_y · (−log softmax(x)_y) / Σ w_y` over the pixels whose target
/// is not `ignore_index`, where `w_y` is `class_weights[y]` (a `(C,)` tensor) or 1. This is
/// PyTorch's `F.cross_entropy(logits, targets, weight, ignore_index=.., reduction="mean")`.
///
/// `logits` `(B, C, H, W)` float; `targets` `(B, H, W)` u32 with values in `0..C` or
/// `ignore_index` (another value is an error from the gather). The log-softmax subtracts the
/// per-pixel maximum first, so large logits do not overflow.
///
/// A batch with no valid pixel (or whose valid pixels all have weight 0) returns 0, with a zero
/// gradient, where PyTorch returns NaN: one fully ignored crop must not poison a run.
///
/// On CPU (f32/f64) one fused kernel computes the loss and, in backward, the gradient
/// `w_y/Σw · (softmax − onehot)`; [`cross_entropy2d_portable`] is what other devices run.
pub fn cross_entropy2d(
    logits: &Tensor,
    targets: &Tensor,
    ignore_index: u32,
    class_weights: Option<&Tensor>,
) -> Result<Tensor> {
    check(logits, targets, class_weights)?;
    if !crate::cpu::fast(logits) {
        return cross_entropy2d_portable(logits, targets, ignore_index, class_weights);
    }
    let weights = class_weights.map(|w| w.to_dtype(DType::F64)?.to_vec1::<f64>()).transpose()?;
    let op = crate::cpu::CrossEntropy { ignore: ignore_index, weights };
    logits.contiguous()?.apply_op2(&targets.contiguous()?, op)
}

fn check(logits: &Tensor, targets: &Tensor, class_weights: Option<&Tensor>) -> Result<()> {
    let (b, c, h, w) = logits.dims4()?;
    if targets.dims() != [b, h, w] {
        bail!("cross_entropy2d: targets {:?} do not match logits {:?} (want (B, H, W))", targets.dims(), logits.dims())
    }
    if targets.dtype() != DType::U32 {
        bail!("cross_entropy2d: targets must be u32, are {:?}", targets.dtype())
    }
    if let Some(cw) = class_weights {
        if cw.dims() != [c] {
            bail!("cross_entropy2d: class weights {:?} do not match {c} classes", cw.dims())
        }
    }
    Ok(())
}

/// [`cross_entropy2d`] from candle ops only (what non-CPU devices run): log_softmax over C,
/// a gather at the targets (ignored pixels read class 0 and weigh 0), a masked weighted mean.
pub fn cross_entropy2d_portable(
    logits: &Tensor,
    targets: &Tensor,
    ignore_index: u32,
    class_weights: Option<&Tensor>,
) -> Result<Tensor> {
    check(logits, targets, class_weights)?;
    let (b, _, h, w) = logits.dims4()?;
    let dtype = logits.dtype();
    let (picked, valid, safe) = log_p_at_targets(logits, targets, ignore_index)?;
    let weight = match class_weights {
        None => valid,
        Some(cw) => {
            let per_pixel = cw.to_dtype(dtype)?.index_select(&safe.flatten_all()?, 0)?.reshape((b, h, w))?;
            (per_pixel * valid)?
        }
    };
    let num = (picked * &weight)?.sum_all()?.neg()?;
    let den = weight.sum_all()?;
    // den + [den == 0]: the division is by 1 (and num is 0) when nothing counts.
    let den = (&den + den.eq(0.0)?.to_dtype(dtype)?)?;
    num / den
}

/// `log softmax(x)_y` at every pixel `(B, H, W)` (class 0's at ignored pixels), the mask of
/// the pixels that count (1, in the logits' dtype), and the targets with ignored pixels
/// read as class 0.
fn log_p_at_targets(logits: &Tensor, targets: &Tensor, ignore_index: u32) -> Result<(Tensor, Tensor, Tensor)> {
    let log_p = candle_nn::ops::log_softmax(logits, 1)?; // (B, C, H, W)
    let valid = targets.ne(ignore_index)?; // (B, H, W) u8
    let safe = valid.where_cond(targets, &targets.zeros_like()?)?; // ignored → class 0
    let picked = log_p.gather(&safe.unsqueeze(1)?.contiguous()?, 1)?.squeeze(1)?; // (B, H, W)
    Ok((picked, valid.to_dtype(logits.dtype())?, safe))
}

/// The per-pixel cross-entropy `−log softmax(x)_y`, `(B, H, W)`, 0 at ignored pixels.
pub fn pixel_cross_entropy(logits: &Tensor, targets: &Tensor, ignore_index: u32) -> Result<Tensor> {
    check(logits, targets, None)?;
    let (picked, valid, _) = log_p_at_targets(logits, targets, ignore_index)?;
    (picked * valid)?.neg()
}

/// OHEM cross-entropy as AttaNet's and BiSeNet's `OhemCELoss(thresh, n_min)` computes it:
/// the per-pixel losses ([`pixel_cross_entropy`], ignored pixels 0) sorted from the largest;
/// if the one at position `n_min` (0-based) is above `−ln thresh` (a predicted probability
/// of the true class below `thresh`), the mean of every loss above `−ln thresh`; otherwise
/// the mean of the `n_min` largest (at least one: where the reference divides by zero for
/// `n_min = 0`). `n_min` is clamped to the pixel count. The selection is made on the host
/// and carries no gradient; the mean does.
pub fn ohem_cross_entropy2d(
    logits: &Tensor,
    targets: &Tensor,
    ignore_index: u32,
    thresh: f64,
    n_min: usize,
) -> Result<Tensor> {
    if !(thresh > 0.0 && thresh <= 1.0) {
        bail!("ohem_cross_entropy2d: thresh {thresh} must be in (0, 1]")
    }
    let loss = pixel_cross_entropy(logits, targets, ignore_index)?.flatten_all()?; // (N,)
    let values = loss.to_dtype(DType::F64)?.to_vec1::<f64>()?;
    let n = values.len();
    if n == 0 {
        return loss.sum_all();
    }
    let cut = -thresh.ln();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let n_min = n_min.min(n - 1);
    let keep: Vec<usize> = if values[order[n_min]] > cut {
        order.into_iter().take_while(|&i| values[i] > cut).collect()
    } else {
        order[..n_min.max(1)].to_vec()
    };
    let mask: Vec<f64> = {
        let mut m = vec![0.0; n];
        for &i in &keep {
            m[i] = 1.0;
        }
        m
    };
    let mask = Tensor::from_vec(mask, n, loss.device())?.to_dtype(loss.dtype())?;
    (loss * mask)?.sum_all()? / keep.len() as f64
}

/// BASeg's per-image class weights (its `ImageBasedCrossEntropyLoss2d.calculateWeights` with
/// `norm = False`): `1 + upper_bound · (1 − p_c)` for each class `c` present in `targets` (one
/// image's labels), where `p_c` is its share of the pixels labelled `0..num_classes`, and 1 for
/// an absent class. Pixels of other values (the ignore index) are not counted; an image
/// without a labelled pixel gets weight 1 everywhere (the reference divides by zero there).
pub fn image_class_weights(targets: &[u32], num_classes: usize, upper_bound: f64) -> Vec<f64> {
    let mut count = vec![0usize; num_classes];
    for &t in targets {
        if let Some(c) = count.get_mut(t as usize) {
            *c += 1;
        }
    }
    let total: usize = count.iter().sum();
    count.iter().map(|&n| if n == 0 { 1.0 } else { 1.0 + upper_bound * (1.0 - n as f64 / total as f64) }).collect()
}

/// BASeg's segmentation loss (`ImageBasedCrossEntropyLoss2d`, upper bound 1): for each image the
/// weighted mean cross-entropy ([`cross_entropy2d`]) with that image's [`image_class_weights`],
/// **summed** over the batch's images, as the reference sums them (so the loss grows with the
/// batch). The weights are computed on the host and carry no gradient.
pub fn image_weighted_cross_entropy2d(logits: &Tensor, targets: &Tensor, ignore_index: u32) -> Result<Tensor> {
    check(logits, targets, None)?;
    let (b, c, _, _) = logits.dims4()?;
    let mut total: Option<Tensor> = None;
    for i in 0..b {
        let t = targets.narrow(0, i, 1)?;
        let host: Vec<u32> = t.flatten_all()?.to_vec1()?;
        let w = image_class_weights(&host, c, 1.0);
        let w = Tensor::from_vec(w, c, logits.device())?.to_dtype(logits.dtype())?;
        let loss = cross_entropy2d(&logits.narrow(0, i, 1)?, &t, ignore_index, Some(&w))?;
        total = Some(match total {
            None => loss,
            Some(s) => (s + loss)?,
        });
    }
    match total {
        Some(t) => Ok(t),
        None => bail!("image_weighted_cross_entropy2d: an empty batch"),
    }
}

/// BASeg's edge loss (`bce2d`): binary cross-entropy with logits, each element weighted by the
/// share of the *other* kind in the whole batch (a target of 1 by `n₀ / (n₀ + n₁)`, of 0 by
/// `n₁ / (n₀ + n₁)`; any other target value weighs 0), averaged over **all** elements, ignored
/// ones included, as `F.binary_cross_entropy_with_logits(.., weight, reduction="mean")` does.
/// `logits` and `targets` have the same shape, `targets` float (0, 1, or above 1 to ignore).
/// Stable for large logits: `max(x, 0) − x·t + ln(1 + e^{−|x|})`. A batch with no 0 and no 1
/// returns 0.
pub fn balanced_bce_with_logits(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    if logits.dims() != targets.dims() {
        bail!("balanced_bce_with_logits: logits {:?} and targets {:?} differ in shape", logits.dims(), targets.dims())
    }
    let n = logits.elem_count();
    if n == 0 {
        bail!("balanced_bce_with_logits: empty input")
    }
    let t: Vec<f64> = targets.to_dtype(DType::F64)?.flatten_all()?.to_vec1()?;
    let pos = t.iter().filter(|&&v| v == 1.0).count() as f64;
    let neg = t.iter().filter(|&&v| v == 0.0).count() as f64;
    let sum = pos + neg;
    let weights: Vec<f64> = t
        .iter()
        .map(|&v| {
            if sum == 0.0 {
                0.0
            } else if v == 1.0 {
                neg / sum
            } else if v == 0.0 {
                pos / sum
            } else {
                0.0
            }
        })
        .collect();
    let dtype = logits.dtype();
    let w = Tensor::from_vec(weights, logits.dims(), logits.device())?.to_dtype(dtype)?;
    let t = targets.to_dtype(dtype)?;
    let softplus = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    let loss = ((logits.relu()? - logits.mul(&t)?)? + softplus)?;
    loss.mul(&w)?.sum_all()? / n as f64
}
