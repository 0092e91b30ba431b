//! ReLU, and the residual `relu(a + b)` of a ResNet block, as single passes with a one-pass
//! backward; and the activations of the transformer baselines, ReLU6, h_sigmoid and GELU, as
//! compositions of candle ops (they act on small token maps, so no kernel of their own).
//!
//! Why: candle's `relu` backward is five full passes over the activations (a zeros tensor,
//! a comparison into a `u8` mask, its conversion to the float type, a product, and the
//! accumulation), and the residual sum adds one more op and its backward. A DeepLabv3+
//! ResNet-18 training step applies ReLU to about 17 M activations at batch 8 and 128×256,
//! which made these passes a tenth of the step. Here the backward of both ops is
//! `g ⊙ [y > 0]` from the saved output, PyTorch's convention (a zero input gets gradient 0;
//! candle's own `relu` passes the gradient at 0, which no continuous input reaches). A NaN
//! input stays NaN, as in PyTorch, so that a diverging run still shows in its loss.
//!
//! The kernels run for CPU tensors in f32 or f64; every other device or dtype takes
//! candle's `relu` and addition ([`relu_portable`], [`add_relu_portable`]), the same values.
//!
//! [`gelu`] is written with candle's `erf`, whose backward is exact, rather than candle's
//! `gelu_erf`, whose backward rounds 1/√(2π) to 0.398942 (a relative error of 7e-7 in every
//! gradient).

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{fast, slice, CpuOut};

/// Elements per rayon task: large enough that hand-offs cost nothing next to the pass.
const CHUNK: usize = 1 << 15;

/// `max(x, 0)`, with PyTorch's gradient `g ⊙ [y > 0]`.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if !fast(x) {
        return relu_portable(x);
    }
    x.contiguous()?.apply_op1(Relu)
}

/// [`relu`] as candle's op (what non-CPU devices run).
pub fn relu_portable(x: &Tensor) -> Result<Tensor> {
    x.relu()
}

/// `max(a + b, 0)` for two tensors of one shape (the end of a ResNet block), with gradient
/// `g ⊙ [y > 0]` for both.
pub fn add_relu(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.dims() != b.dims() {
        bail!("add_relu: shapes {:?} and {:?} differ", a.dims(), b.dims())
    }
    if a.dtype() != b.dtype() {
        bail!("add_relu: dtypes {:?} and {:?} differ", a.dtype(), b.dtype())
    }
    if !(fast(a) && b.device().is_cpu()) {
        return add_relu_portable(a, b);
    }
    a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)
}

/// [`add_relu`] as candle ops (what non-CPU devices run).
pub fn add_relu_portable(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    (a + b)?.relu()
}

/// `g ⊙ [y > 0]`: the gradient through a ReLU whose output is `y` (same shape). Used by the
/// backward of [`relu`], [`add_relu`] and the BatchNorm fused with a ReLU.
pub(crate) fn relu_grad(grad: &Tensor, y: &Tensor) -> Result<Tensor> {
    if !(fast(y) && grad.device().is_cpu() && grad.dtype() == y.dtype()) {
        let on = y.gt(0.0)?.to_dtype(grad.dtype())?;
        return grad * on;
    }
    grad.contiguous()?.apply_op2_no_bwd(&y.contiguous()?, &ReluGrad)
}

struct Relu;

impl Relu {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice::<T>(s, l)?;
        // An indexed collect writes straight into the new vector, with no zeroing pass first.
        let out: Vec<T> =
            x.par_iter().with_min_len(CHUNK).map(|&v| if v <= T::zero() { T::zero() } else { v }).collect();
        Ok((T::to_cpu_storage_owned(out), l.shape().clone()))
    }
}

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "advent-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "relu", |T| self.run::<T>(s, l))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(relu_grad(grad, res)?))
    }
}

/// `f(a_i, b_i)` over two CPU operands of one length, in parallel, shaped as the first;
/// `mismatch(len_a, len_b)` is the error when the lengths differ.
fn zip_map<T: WithDType>(
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    mismatch: impl FnOnce(usize, usize) -> String,
    f: impl Fn(T, T) -> T + Sync + Send,
) -> Result<(CpuStorage, Shape)> {
    let (a, b) = (slice::<T>(s1, l1)?, slice::<T>(s2, l2)?);
    if a.len() != b.len() {
        bail!("{}", mismatch(a.len(), b.len()))
    }
    let out: Vec<T> = a.par_iter().zip(b).with_min_len(CHUNK).map(|(&u, &v)| f(u, v)).collect();
    Ok((T::to_cpu_storage_owned(out), l1.shape().clone()))
}

struct AddRelu;

impl AddRelu {
    fn run<T: WithDType>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let mismatch = |a, b| format!("add_relu: {a} and {b} elements");
        zip_map::<T>((s1, l1), (s2, l2), mismatch, |u, v| {
            let s = u + v;
            if s <= T::zero() {
                T::zero()
            } else {
                s
            }
        })
    }
}

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "advent-add-relu"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        if s1.dtype() != s2.dtype() {
            bail!("add_relu: dtypes {:?} and {:?} differ", s1.dtype(), s2.dtype())
        }
        float_dispatch!(s1.dtype(), "add_relu", |T| self.run::<T>(s1, l1, s2, l2))
    }

    fn bwd(&self, a: &Tensor, b: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // One masked gradient for both operands (candle adds it into each one's sum).
        let g = relu_grad(grad, res)?;
        let ga = if a.track_op() { Some(g.clone()) } else { None };
        let gb = if b.track_op() { Some(g) } else { None };
        Ok((ga, gb))
    }
}

struct ReluGrad;

impl ReluGrad {
    fn run<T: WithDType>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let mismatch = |g, y| format!("relu backward: gradient of {g} elements for an output of {y}");
        zip_map::<T>((s1, l1), (s2, l2), mismatch, |gv, yv| if yv > T::zero() { gv } else { T::zero() })
    }
}

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "advent-relu-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        if s1.dtype() != s2.dtype() {
            bail!("relu backward: dtypes {:?} and {:?} differ", s1.dtype(), s2.dtype())
        }
        float_dispatch!(s1.dtype(), "relu backward", |T| self.run::<T>(s1, l1, s2, l2))
    }
}

/// `min(max(x, 0), 6)` (PyTorch's `ReLU6`), with PyTorch's gradient: `g` where `0 < x < 6`,
/// 0 elsewhere (also at 0 and 6). NaN stays NaN; ±∞ give 6 and 0. Any device.
pub fn relu6(x: &Tensor) -> Result<Tensor> {
    let zero = x.zeros_like()?;
    let six = (&zero + 6.0)?;
    // Two selections rather than candle's `clamp`, whose maximum turns NaN into the bound
    // and whose backward splits the gradient at ties.
    let low = x.le(0.0)?.where_cond(&zero, x)?;
    x.ge(6.0)?.where_cond(&six, &low)
}

/// `relu6(x + 3) / 6`: the `h_sigmoid` of TopFormer and SeaFormer (PyTorch's `Hardsigmoid`),
/// with gradient `g / 6` where `−3 < x < 3`. Any device.
pub fn hard_sigmoid(x: &Tensor) -> Result<Tensor> {
    relu6(&(x + 3.0)?)? / 6.0
}

/// `x · Φ(x) = x/2 · (1 + erf(x/√2))`: PyTorch's `GELU()` (the erf form, not the tanh
/// approximation). Any device.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    let phi = ((x * std::f64::consts::FRAC_1_SQRT_2)?.erf()? + 1.0)?;
    (x * 0.5)? * phi
}
