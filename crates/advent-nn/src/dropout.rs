//! Seeded inverted dropout: the same `(x, p, seed)` gives the same output on every run, every
//! machine and every device, which candle's `Dropout` (unseedable on CPU) cannot promise, and
//! which training needs to be bit-reproducible and resumable (`shared/design/SPEC.md` §7: the
//! dropout generator is part of a checkpoint; here its whole state is the seed).
//!
//! The keep-mask is drawn on the host from a SplitMix64 stream keyed by the seed, in the
//! row-major (logical) order of `x`'s elements, then sent to `x`'s device as one tensor of its
//! dtype, so the op is `x · mask` with a constant mask and its gradient is the mask. The rule,
//! with `mix` the SplitMix64 finaliser (Steele, Lea and Flood 2014; the constants of
//! `java.util.SplittableRandom`) and `γ = 0x9E3779B97F4A7C15`:
//!
//! ```text
//! key   = mix(seed + γ)                       (the seed hashed once, so seeds that differ by
//!                                              a multiple of γ do not give shifted masks)
//! u_i   = (mix(key + (i + 1)·γ) >> 11) · 2⁻⁵³   in [0, 1), i = 0 .. numel − 1 (wrapping adds)
//! keep_i = u_i ≥ p
//! out_i = x_i · keep_i / (1 − p)
//! ```
//!
//! so `u_i` is the i-th output of a SplitMix64 generator started at state `key`. The mask
//! depends on the element count and the seed only, not on the shape. This module does not
//! choose seeds: a caller derives one per step (and per layer) itself.

use advent_rng::{mix64, unit, SplitMix64, GOLDEN};
use candle_core::{bail, DType, Result, Tensor};

/// The keep decisions of `n` elements for drop probability `p` and `seed` (the rule of the
/// module docs): `true` where the element is kept.
pub fn keep_mask(n: usize, p: f32, seed: u64) -> Vec<bool> {
    let mut stream = SplitMix64::from_state(mix64(seed.wrapping_add(GOLDEN)));
    let p = p as f64;
    (0..n).map(|_| unit(stream.next_u64()) >= p).collect()
}

/// Inverted dropout of `x` (any shape, float dtype, any device) with drop probability `p` and
/// a mask drawn from `seed`: each element is kept with probability `1 − p` and scaled by
/// `1/(1 − p)`, or set to 0. `p = 0` returns `x` itself; `p` outside `[0, 1)` (or NaN) is an
/// error. The mask is one constant tensor on `x`'s device and dtype, so the gradient with
/// respect to `x` is `mask / (1 − p)`.
pub fn dropout(x: &Tensor, p: f32, seed: u64) -> Result<Tensor> {
    if check_p("dropout", p)? {
        return Ok(x.clone());
    }
    x.mul(&mask(x, x.dims(), p, seed)?)
}

/// Channel dropout, PyTorch's `nn.Dropout2d` in training: `x` (B, C, H, W) with each whole
/// plane `(b, c)` kept with probability `1 − p` (scaled by `1/(1 − p)`) or zeroed. The keep
/// decisions are those of [`keep_mask`] for `B·C` elements in `(b, c)` row-major order, so
/// the mask is [`dropout`]'s on a `(B, C)` tensor, broadcast over each plane.
pub fn dropout2d(x: &Tensor, p: f32, seed: u64) -> Result<Tensor> {
    let (b, c, _, _) = x.dims4()?;
    if check_p("dropout2d", p)? {
        return Ok(x.clone());
    }
    x.broadcast_mul(&mask(x, &[b, c, 1, 1], p, seed)?)
}

/// Drop path (stochastic depth) in training, as timm's and the transformer baselines'
/// `drop_path`: each whole sample `x[b]` (any shape with the batch first) kept with
/// probability `1 − p` and scaled by `1/(1 − p)`, or zeroed. The keep decisions are those of
/// [`keep_mask`] for `B` elements, so the mask is [`dropout`]'s on a `(B,)` tensor broadcast
/// over each sample. (The references draw `floor(1 − p + u)`, kept when `u ≥ p`: the same rule.)
pub fn drop_path(x: &Tensor, p: f32, seed: u64) -> Result<Tensor> {
    let dims = x.dims();
    if dims.is_empty() {
        bail!("drop_path: wants a batch dimension, got a scalar")
    }
    if check_p("drop_path", p)? {
        return Ok(x.clone());
    }
    let mut shape = vec![1; dims.len()];
    shape[0] = dims[0];
    x.broadcast_mul(&mask(x, &shape, p, seed)?)
}

/// An error naming the op unless `p` is in `[0, 1)`; `true` when it is 0 (nothing is dropped).
fn check_p(op: &str, p: f32) -> Result<bool> {
    if !(0.0..1.0).contains(&p) {
        bail!("{op}: drop probability must be in [0, 1), is {p}")
    }
    Ok(p == 0.0)
}

/// The scaled keep-mask of `shape` (its element count drawn from `seed`) in `x`'s dtype, on
/// `x`'s device.
fn mask(x: &Tensor, shape: &[usize], p: f32, seed: u64) -> Result<Tensor> {
    let keep = keep_mask(shape.iter().product(), p, seed);
    let scale = 1.0 / (1.0 - p as f64);
    match x.dtype() {
        DType::F64 => {
            let v: Vec<f64> = keep.iter().map(|&k| if k { scale } else { 0.0 }).collect();
            Tensor::from_vec(v, shape, x.device())
        }
        DType::F32 | DType::F16 | DType::BF16 => {
            let v: Vec<f32> = keep.iter().map(|&k| if k { scale as f32 } else { 0.0 }).collect();
            Tensor::from_vec(v, shape, x.device())?.to_dtype(x.dtype())
        }
        dt => bail!("dropout: wants a float tensor, got {dt:?}"),
    }
}
