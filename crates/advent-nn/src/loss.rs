//! Pixel-wise cross-entropy for segmentation: logits `(B, C, H, W)`, u32 targets `(B, H, W)`,
//! an ignore index and optional class weights, with PyTorch's `F.cross_entropy` reduction
//! `"mean"`; and its online hard-example-mining form (OHEM, the loss of BiSeNet and AttaNet).
//! It does not do label smoothing or probabilistic targets.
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
