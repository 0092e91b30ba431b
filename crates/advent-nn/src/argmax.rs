//! The class map of logits: the argmax over the channels of (B, C, …) logits, as u32, for
//! evaluation, prediction and the bench (the unfolding's label-free `ŷ` takes the same kernel
//! from advent-simd, which it depends on instead of this crate). CPU tensors in f32 or f64 take
//! one vectorised pass over the logits ([`crate::simd::argmax_channels`]), where candle's
//! reduction over a middle dimension reads value by value through strides (timings in
//! docs/BENCHMARKS.md); every other device and dtype
//! takes candle's `argmax(1)`. Both give the first channel with the largest value (ties to
//! the lower channel; a NaN never replaces the running maximum). No gradient flows through
//! it.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, Layout, Shape, Tensor};

use crate::cpu::{fast, slice, CpuOut, Real};

/// The CPU kernel of [`argmax_channels`].
struct ArgmaxChannels;

impl ArgmaxChannels {
    fn run<T: Real>(&self, s: &CpuStorage, l: &Layout) -> CpuOut {
        let dims = l.dims();
        let (b, c) = (dims[0], dims[1]);
        let mut out = vec![0u32; l.shape().elem_count() / c];
        crate::simd::argmax_channels(slice::<T>(s, l)?, b, c, &mut out);
        let mut shape = dims.to_vec();
        shape.remove(1);
        Ok((CpuStorage::U32(out), Shape::from(shape)))
    }
}

impl CustomOp1 for ArgmaxChannels {
    fn name(&self) -> &'static str {
        "argmax-channels"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> CpuOut {
        float_dispatch!(s.dtype(), "argmax_channels", |T| self.run::<T>(s, l))
    }
}

/// The channel of the largest logit at every position of `x` (B, C, …): (B, …) u32, equal to
/// candle's `x.argmax(1)`. An error for a tensor of rank below 2.
pub fn argmax_channels(x: &Tensor) -> candle_core::Result<Tensor> {
    if x.rank() < 2 {
        bail!("argmax_channels: logits (B, C, …) of rank 2 or more, got {:?}", x.dims())
    }
    if !fast(x) || x.elem_count() == 0 {
        return x.argmax(1);
    }
    x.detach().contiguous()?.apply_op1_no_bwd(&ArgmaxChannels)
}
