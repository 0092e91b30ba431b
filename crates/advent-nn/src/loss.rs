//! Pixel-wise cross-entropy for segmentation: logits `(B, C, H, W)`, u32 targets `(B, H, W)`,
//! an ignore index and optional class weights, with PyTorch's `F.cross_entropy` reduction
//! `"mean"`. It does not do label smoothing or probabilistic targets.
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
    let log_p = candle_nn::ops::log_softmax(logits, 1)?; // (B, C, H, W)
    let valid = targets.ne(ignore_index)?; // (B, H, W) u8
    let safe = valid.where_cond(targets, &targets.zeros_like()?)?; // ignored → class 0
    let picked = log_p.gather(&safe.unsqueeze(1)?.contiguous()?, 1)?.squeeze(1)?; // (B, H, W)
    let valid = valid.to_dtype(dtype)?;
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
