//! The CPU side of the portability rule: the kernels that CPU tensors in f32 or f64 take
//! ([`fast`]) instead of the compositions of candle ops in [`crate::bd`] and
//! [`crate::unfold`], which every other device runs; the tests hold the two paths to each
//! other and to finite differences.
//!
//! - [`bd`]: the fused kernels of `G_BD` (§3.1) and of its vector-Jacobian product, behind
//!   [`crate::bd_grad`] and inside every layer of the unfolding;
//! - [`nce`]: the InfoNCE attention over a layer's anchors (§3.2) in blocks, with its backward;
//! - [`op`]: the whole K-layer unfolding (§3.3) as one custom op, built on the two above;
//! - [`simd`]: [`simd::Real`], the f32 `exp`, the f32 reductions and pulp's run-time
//!   dispatch, with the vectorisation rules every kernel here follows;
//! - [`mm`]: the small matrix product of the attention blocks.
//!
//! Imports run one way: `op` uses `bd` and `nce`; `bd` and `nce` use `simd` (and `nce` the
//! product of `mm`); `simd` uses `mm`; `mm` uses nothing of this crate. This module holds the
//! helpers they share.
//!
//! Every kernel is written the same way (as in advent-nn): an op struct with an inherent
//! `fn run<T: Real>(&self, ..)` over its storages, and a `CustomOp` impl whose `cpu_fwd` (and
//! a backward that reads host data) is one [`float_dispatch!`] line.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, DType, Layout, Result, Tensor, WithDType};

/// The dtype dispatch of every CPU kernel: `$body` with `$t` standing for f32 or f64, as
/// `$dtype` says; any other dtype is an error naming the kernel, e.g.
/// `float_dispatch!(s.dtype(), "bd_grad_fused", |T| self.run::<T>(s, l))`. (A macro because a
/// closure cannot be generic; candle's `CustomOp` traits are foreign, so a blanket impl over a
/// kernel trait is not allowed. advent-nn has the same macro: this crate does not depend on it.)
macro_rules! float_dispatch {
    ($dtype:expr, $name:expr, |$t:ident| $body:expr) => {
        match $dtype {
            candle_core::DType::F32 => {
                type $t = f32;
                $body
            }
            candle_core::DType::F64 => {
                type $t = f64;
                $body
            }
            d => candle_core::bail!("{} CPU kernel: unsupported dtype {d:?}", $name),
        }
    };
}

pub(crate) mod bd;
mod mm;
pub(crate) mod nce;
pub(crate) mod op;
mod simd;

/// Whether `t` takes the CPU kernels (a CPU tensor in f32 or f64).
pub(crate) fn fast(t: &Tensor) -> bool {
    t.device().is_cpu() && matches!(t.dtype(), DType::F32 | DType::F64)
}

/// The contiguous data of a storage as a slice (the ops make their inputs contiguous first).
pub(crate) fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => bail!("{what}: input is not contiguous"),
    }
}

/// `argmax_C` of CPU logits (B, C, H, W) in f32 or f64 ([`fast`]), image-major (B·H·W), in
/// one vectorised pass over them (`advent_simd::argmax_channels`): the label-free `ŷ`, equal
/// to candle's `argmax(1)` (ties to the lower class), which reads the logits value by value
/// through strides.
pub(crate) fn predicted_labels(logits: &Tensor) -> Result<Vec<u32>> {
    let (b, c, h, w) = logits.dims4()?;
    let x = logits.detach().contiguous()?;
    let (storage, layout) = x.storage_and_layout();
    let candle_core::Storage::Cpu(cpu) = &*storage else { bail!("predicted labels: not a CPU tensor") };
    let mut out = vec![0u32; b * h * w];
    float_dispatch!(cpu.dtype(), "predicted labels", |T| {
        advent_simd::argmax_channels(slice::<T>(cpu, layout, "predicted labels")?, b, c, &mut out)
    });
    Ok(out)
}

/// Fails unless the second operand of a two-input op has the logits' dtype.
pub(crate) fn same_dtype(a: &CpuStorage, b: &CpuStorage, what: &str) -> Result<()> {
    if a.dtype() != b.dtype() {
        bail!("{what}: dtype {:?} differs from the logits' {:?}", b.dtype(), a.dtype());
    }
    Ok(())
}
