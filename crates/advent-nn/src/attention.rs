//! Multi-head dot-product attention, `softmax(s · q·kᵀ) · v`, for the transformer baselines,
//! from candle ops (batched matmuls and a softmax), so it is differentiable on every device.
//!
//! The softmax is written here rather than taken from candle-nn 0.11: its
//! `ops::softmax_last_dim` is a custom op without a backward (`apply_op1_no_bwd`), so no
//! gradient would pass it; its generic `ops::softmax` differentiates through the subtracted
//! maximum, a term that is zero in exact arithmetic, which [`softmax`] detaches.
//!
//! Layout: the heads are a batch dimension. A model reshapes its projections to
//! `(B, heads, N, d)` (queries), `(B, heads, M, d)` (keys) and `(B, heads, M, dv)` (values);
//! [`attention`] accepts any leading dimensions shared by the three.

use candle_core::{bail, Result, Tensor, D};

/// `exp(x − max) / Σ exp(x − max)` along the last dimension, the maximum detached.
pub fn softmax(x: &Tensor) -> Result<Tensor> {
    let e = x.broadcast_sub(&x.max_keepdim(D::Minus1)?.detach())?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// `softmax(scale · q · kᵀ) · v` with the softmax over the keys: `q` (…, N, d), `k` (…, M, d),
/// `v` (…, M, dv) → (…, N, dv). `scale` is `1/√d` in the usual form; TopFormer's reference
/// uses 1 (no scaling) and SeaFormer's `d^-0.5`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64) -> Result<Tensor> {
    let (qd, kd, vd) = (q.dims(), k.dims(), v.dims());
    let n = qd.len();
    let lead_ok = n >= 2 && kd.len() == n && vd.len() == n && qd[..n - 2] == kd[..n - 2] && kd[..n - 2] == vd[..n - 2];
    if !lead_ok || qd[n - 1] != kd[n - 1] || kd[n - 2] != vd[n - 2] {
        bail!("attention: queries {qd:?}, keys {kd:?} and values {vd:?} do not fit (…, N, d), (…, M, d), (…, M, dv)")
    }
    let scores = q.contiguous()?.matmul(&k.t()?.contiguous()?)?;
    let scores = if scale == 1.0 { scores } else { (scores * scale)? };
    softmax(&scores)?.matmul(&v.contiguous()?)
}
