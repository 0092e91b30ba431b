//! The two unfolded regularizers of SPEC §3 written on the logits — the image-level
//! Bhattacharyya distance (§3.1) and the inter-class InfoNCE (§3.2) — with their closed-form
//! per-pixel gradients `G_BD` and `G_con`. Every formula is differentiable, so training can
//! back-propagate *through* the gradients: a composition of candle's tensor ops on every
//! device (the portable reference), and on CPU tensors in f32 or f64 fused kernels with
//! analytic backwards for the hot parts (`G_BD`; the whole unfolding, one op built on the
//! `G_BD` kernels and on a block kernel of the InfoNCE attention) — the "portability rule",
//! both paths tested against each other and finite differences.
//!
//! On top of them, [`Unfolding`] is the K-layer unfolding of §3.3 (paper Algorithm 1, eq. 4)
//! with its learnable `(α_k, γ_k, η_k)`, and [`vrs_penalty`] the vanilla-regularizer
//! ablation. This crate knows nothing of data, models or training (of the workspace it
//! depends only on the dependency-free `advent-rng`, so it can be used on its own): it takes
//! logits `(B, C, H, W)` (f32 or f64) and labels `(B, H, W)` (u32) and returns tensors.
//!
//! Where each equation lives: the portable reference is in `src/bd.rs` (§3.1, the BD loss
//! and `G_BD`), `src/contrast.rs` (§3.2, the anchor sampling, the InfoNCE loss and `G_con`)
//! and `src/unfold.rs` (§3.3, the unfolding module, its layers in candle ops, and the VRs),
//! and the CPU kernels in `src/cpu/`: `bd.rs` (the fused `G_BD` and its backward), `nce.rs`
//! (the InfoNCE attention over a layer's anchors) and `op.rs` (all K layers as one op), on
//! top of `simd.rs` and `mm.rs`. The public modules are [`bd`], [`contrast`] and
//! [`unfold`]; everything public is re-exported here.

pub mod bd;
pub mod contrast;
mod cpu;
pub mod unfold;

pub use bd::{bd_grad, bd_grad_portable, bd_loss};
pub use contrast::{info_nce_grad, info_nce_loss, sample_anchors, ContrastConfig, ImageAnchors};
pub use cpu::bd::bd_grad_fused;
pub use unfold::{layer_seed, vrs_penalty, RegLabels, UnfoldConfig, Unfolding, VrsConfig};

use candle_core::{DType, Result, Tensor};

/// Floor under `BC` before the logarithm and the division of §3.1.
pub(crate) const BC_FLOOR: f64 = 1e-12;
/// Floor under `P_X(c)` before its square root. With a softmax `P_X(c) > 0` mathematically,
/// but `exp` underflows to exactly 0 for logits far apart (×1000), and `1/sqrt(0)` would
/// turn `0 · ∞` into NaN. Representable in f32 (normal minimum ≈ 1.2e-38).
pub(crate) const PX_FLOOR: f64 = 1e-30;
/// The "minus infinity" that masked-out similarities are replaced by before a log-sum-exp.
pub(crate) const NEG_BIG: f64 = -1e30;
/// Floor under a masked softmax denominator (0 only for an empty mask, whose row is zero).
pub(crate) const DEN_FLOOR: f64 = 1e-30;

/// Softmax over dim 1 of `x` (B, C, P), `exp(x − max) / Σ exp(x − max)`. The max is
/// detached: the softmax does not depend on it, and leaving it out of the graph avoids
/// candle's tie-splitting gradient of `max`. The sum over C and its broadcast back are
/// matmuls with ones ([`sum_c`], [`spread_c`]), so that neither the forward nor the backward
/// pass reduces over a middle dimension, which candle does several times slower on the CPU.
pub(crate) fn softmax_dim1(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    let c = x.dim(1)?;
    &e / spread_c(&sum_c(&e)?, c)?
}

/// Softmax over the last dim of `t` (N, C), `exp(t − max) / Σ exp(t − max)` with the max
/// detached: the embeddings of InfoNCE's anchors, gathered from the raw logits first so that
/// no full-size softmax is needed.
pub(crate) fn softmax_rows(t: &Tensor) -> Result<Tensor> {
    let m = t.max_keepdim(1)?.detach();
    let e = t.broadcast_sub(&m)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(1)?)
}

/// `Σ_c t[b, c, p]` of `t` (B, C, P) as a `(1, C) × (C, P)` matmul: (B, 1, P).
pub(crate) fn sum_c(t: &Tensor) -> Result<Tensor> {
    let (b, c, _) = t.dims3()?;
    Tensor::ones((b, 1, c), t.dtype(), t.device())?.matmul(t)
}

/// `t` (B, 1, P) repeated over `c` channels as a `(C, 1) × (1, P)` matmul: (B, C, P). Its
/// backward is a matmul too (a sum over C), where a `broadcast_*` would reduce over dim 1.
pub(crate) fn spread_c(t: &Tensor, c: usize) -> Result<Tensor> {
    let (b, _, _) = t.dims3()?;
    Tensor::ones((b, c, 1), t.dtype(), t.device())?.matmul(t)
}

/// Checks that `logits` is (B, C, H, W) of dtype f32 or f64.
pub(crate) fn check_logits(logits: &Tensor, what: &str) -> Result<(usize, usize, usize, usize)> {
    if logits.rank() != 4 {
        candle_core::bail!("{what}: logits must be (B, C, H, W), got shape {:?}", logits.dims());
    }
    if !matches!(logits.dtype(), DType::F32 | DType::F64) {
        candle_core::bail!("{what}: logits must be f32 or f64, got {:?}", logits.dtype());
    }
    logits.dims4()
}

/// Checks the shapes and dtypes of `logits` (B, C, H, W) and `target` (B, H, W).
pub(crate) fn check_inputs(logits: &Tensor, target: &Tensor, what: &str) -> Result<(usize, usize, usize, usize)> {
    let (b, c, h, w) = check_logits(logits, what)?;
    if target.dtype() != DType::U32 {
        candle_core::bail!("{what}: target must be u32, got {:?}", target.dtype());
    }
    if target.dims() != [b, h, w] {
        candle_core::bail!(
            "{what}: target shape {:?}, want {:?} for logits {:?}",
            target.dims(),
            [b, h, w],
            logits.dims()
        );
    }
    Ok((b, c, h, w))
}
