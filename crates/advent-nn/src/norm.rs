//! `nn.BatchNorm2d` with PyTorch's semantics (eps 1e-5, momentum 0.1, affine; batch
//! statistics in training with the biased variance, running statistics updated with the
//! unbiased one; running statistics in evaluation), as one fused pass forward and two
//! backward on CPU.
//!
//! Why: candle's `BatchNorm::forward_train` transposes and copies the input, then takes a
//! mean, a subtraction, a square, a second mean, a division, a multiplication and an addition,
//! each a full pass over the activations with its own broadcast and its own backward; in a
//! DeepLabv3+ training step that is a large share of the time spent outside gemm. Here the
//! per-channel statistics are one reduction ([`ChannelStats`]), the normalisation one
//! custom op whose backward is the closed form
//! `dx = w·σ⁻¹·(g − mean(g) − x̂·mean(g·x̂))` (training) or `w·σ⁻¹·g` (evaluation), with
//! `dw = Σ g·x̂` and `db = Σ g`. Other devices and dtypes run [`BatchNorm2d::forward_portable`],
//! the same formula in candle ops. Reductions run per channel in a fixed order, so results
//! do not depend on the thread count.
//!
//! [`LayerNorm`] (`nn.LayerNorm` over the last dimension, for the transformer baselines) is a
//! composition of candle ops: candle-nn 0.11's `ops::layer_norm` and `LayerNorm` module run a
//! custom op without a backward (`apply_op3_no_bwd`), so no gradient would reach the input,
//! the weight or the bias.

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, Var, WithDType,
};
use candle_nn::{Init, ModuleT, VarBuilder};
use rayon::prelude::*;

use crate::cpu::{dims4, fast, slice, CpuOut};
use crate::simd::{vectorized, Simd, WithSimd};

/// PyTorch's default `eps`.
pub const EPS: f64 = 1e-5;
/// PyTorch's default `momentum`.
pub const MOMENTUM: f64 = 0.1;

/// A BatchNorm over the channels of `(B, C, H, W)` maps, with variables `weight`, `bias`,
/// `running_mean` and `running_var` (PyTorch's state_dict names).
#[derive(Clone, Debug)]
pub struct BatchNorm2d {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    eps: f64,
    momentum: f64,
}

/// `nn.BatchNorm2d(c)`: weight 1, bias 0, running mean 0 and variance 1 unless `vb` holds
/// them.
pub fn batch_norm2d(c: usize, vb: VarBuilder) -> Result<BatchNorm2d> {
    let weight = vb.get_with_hints(c, "weight", Init::Const(1.0))?;
    let bias = vb.get_with_hints(c, "bias", Init::Const(0.0))?;
    // Variables of a VarMap come back as variable tensors, so these share their storage:
    // the updates below are seen by the VarMap (and so saved in checkpoints).
    let running_mean = Var::from_tensor(&vb.get_with_hints(c, "running_mean", Init::Const(0.0))?)?;
    let running_var = Var::from_tensor(&vb.get_with_hints(c, "running_var", Init::Const(1.0))?)?;
    Ok(BatchNorm2d { weight, bias, running_mean, running_var, eps: EPS, momentum: MOMENTUM })
}

impl BatchNorm2d {
    /// A BatchNorm from its tensors (each `(C,)`, one dtype and device), PyTorch's eps and
    /// momentum. The running statistics are updated in place when they are variables.
    pub fn new(weight: Tensor, bias: Tensor, running_mean: Tensor, running_var: Tensor) -> Result<Self> {
        let c = weight.dim(0)?;
        for (name, t) in [("bias", &bias), ("running_mean", &running_mean), ("running_var", &running_var)] {
            if t.dims() != [c] || t.dtype() != weight.dtype() {
                bail!(
                    "BatchNorm2d: {name} is {:?} {:?}, the weight {:?} {:?}",
                    t.dims(),
                    t.dtype(),
                    weight.dims(),
                    weight.dtype()
                )
            }
        }
        let (running_mean, running_var) = (Var::from_tensor(&running_mean)?, Var::from_tensor(&running_var)?);
        Ok(BatchNorm2d { weight, bias, running_mean, running_var, eps: EPS, momentum: MOMENTUM })
    }

    /// The running mean.
    pub fn running_mean(&self) -> &Tensor {
        self.running_mean.as_tensor()
    }

    /// The running variance.
    pub fn running_var(&self) -> &Tensor {
        self.running_var.as_tensor()
    }

    fn check(&self, x: &Tensor) -> Result<(usize, usize, usize, usize)> {
        let (b, c, h, w) = x.dims4()?;
        if c != self.weight.dim(0)? {
            bail!("BatchNorm2d over {} channels got an input {:?}", self.weight.dim(0)?, x.dims())
        }
        if x.dtype() != self.weight.dtype() {
            bail!("BatchNorm2d: input {:?} but parameters {:?}", x.dtype(), self.weight.dtype())
        }
        Ok((b, c, h, w))
    }

    /// `(B, C, H, W)` → the same shape. `train` normalises with the batch statistics and
    /// updates the running ones (at least two values per channel are needed then).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_impl(x, train, false)
    }

    /// `relu(self.forward_t(x, train))` as one op on CPU: the ReLU is applied in the same pass
    /// and its backward (`g ⊙ [y > 0]`) is one more, instead of candle's five
    /// ([`crate::act`]). Elsewhere [`BatchNorm2d::forward_portable`] and candle's `relu`.
    pub fn forward_relu_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_impl(x, train, true)
    }

    fn forward_impl(&self, x: &Tensor, train: bool, relu: bool) -> Result<Tensor> {
        let (b, _, h, w) = self.check(x)?;
        if train && b * h * w < 2 {
            bail!("BatchNorm2d in training needs more than one value per channel, got {:?}", x.dims())
        }
        if !fast(x) {
            let y = self.forward_portable(x, train)?;
            return if relu { y.relu() } else { Ok(y) };
        }
        let x = x.contiguous()?;
        let (mean, var) = if train {
            let stats = x.detach().apply_op1_no_bwd(&ChannelStats)?.to_dtype(DType::F64)?.to_vec2::<f64>()?;
            self.update_running(&stats[0], &stats[1], b * h * w)?;
            (stats[0].clone(), stats[1].clone())
        } else {
            let m = self.running_mean.as_tensor().to_dtype(DType::F64)?.to_vec1::<f64>()?;
            let v = self.running_var.as_tensor().to_dtype(DType::F64)?.to_vec1::<f64>()?;
            (m, v)
        };
        let invstd = var.iter().map(|v| 1.0 / (v + self.eps).sqrt()).collect();
        x.apply_op3(&self.weight.contiguous()?, &self.bias.contiguous()?, BnApply { mean, invstd, train, relu })
    }

    /// The same computation in candle ops only (what non-CPU devices run).
    pub fn forward_portable(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (b, c, h, w) = self.check(x)?;
        let per_channel = |t: &Tensor| -> Result<Tensor> { t.sum_keepdim(0)?.sum_keepdim(2)?.sum_keepdim(3) };
        let n = (b * h * w) as f64;
        let (mean, var) = if train {
            let mean = (per_channel(x)? / n)?;
            let centred = x.broadcast_sub(&mean)?;
            let var = (per_channel(&centred.sqr()?)? / n)?;
            let (m, v) = (mean.detach().flatten_all()?, var.detach().flatten_all()?);
            let m = m.to_dtype(DType::F64)?.to_vec1::<f64>()?;
            let v = v.to_dtype(DType::F64)?.to_vec1::<f64>()?;
            self.update_running(&m, &v, b * h * w)?;
            (mean, var)
        } else {
            (self.running_mean.as_tensor().reshape((1, c, 1, 1))?, self.running_var.as_tensor().reshape((1, c, 1, 1))?)
        };
        let xhat = x.broadcast_sub(&mean)?.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        xhat.broadcast_mul(&self.weight.reshape((1, c, 1, 1))?)?.broadcast_add(&self.bias.reshape((1, c, 1, 1))?)
    }

    /// `running ← (1 − m)·running + m·batch`, the variance unbiased (× n/(n−1)), as PyTorch.
    fn update_running(&self, mean: &[f64], var: &[f64], n: usize) -> Result<()> {
        let m = self.momentum;
        let unbias = n as f64 / (n as f64 - 1.0);
        let rm = self.running_mean.as_tensor().to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let rv = self.running_var.as_tensor().to_dtype(DType::F64)?.to_vec1::<f64>()?;
        let new_m: Vec<f64> = rm.iter().zip(mean).map(|(r, b)| (1.0 - m) * r + m * b).collect();
        let new_v: Vec<f64> = rv.iter().zip(var).map(|(r, b)| (1.0 - m) * r + m * b * unbias).collect();
        let dev = self.running_mean.device();
        let dt = self.running_mean.dtype();
        self.running_mean.set(&Tensor::from_vec(new_m, mean.len(), dev)?.to_dtype(dt)?)?;
        self.running_var.set(&Tensor::from_vec(new_v, var.len(), dev)?.to_dtype(dt)?)
    }
}

/// `nn.LayerNorm(c, eps)`: the last dimension of `x` normalised by its mean and biased
/// variance, then scaled by `weight` and shifted by `bias` (each `(c,)`; PyTorch's state_dict
/// names, initialised to 1 and 0). Differentiable on every device.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// `nn.LayerNorm(c, eps=eps)` with its variables under `vb` (PyTorch's default eps is
    /// 1e-5; SegFormer's encoder uses 1e-6).
    pub fn new(c: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(c, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(c, "bias", Init::Const(0.0))?;
        Ok(LayerNorm { weight, bias, eps })
    }

    /// `x` (…, C) → (…, C).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

/// `F.layer_norm(x, (C,), weight, bias, eps)` over the last dimension of `x`, from candle ops;
/// half-precision inputs are normalised in f32 (as PyTorch accumulates them) and returned in
/// their dtype.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let c = x.dim(candle_core::D::Minus1)?;
    if weight.dims() != [c] || bias.dims() != [c] {
        bail!(
            "layer_norm: input {:?} wants weight and bias of ({c},), got {:?} and {:?}",
            x.dims(),
            weight.dims(),
            bias.dims()
        )
    }
    let dtype = x.dtype();
    let inner = if matches!(dtype, DType::F16 | DType::BF16) { DType::F32 } else { dtype };
    let x = x.to_dtype(inner)?;
    let centred = x.broadcast_sub(&x.mean_keepdim(candle_core::D::Minus1)?)?;
    let var = centred.sqr()?.mean_keepdim(candle_core::D::Minus1)?;
    let normed = centred.broadcast_div(&(var + eps)?.sqrt()?)?.to_dtype(dtype)?;
    normed.broadcast_mul(weight)?.broadcast_add(bias)
}

impl ModuleT for BatchNorm2d {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        BatchNorm2d::forward_t(self, x, train)
    }
}

/// Per-channel mean and biased variance of `(B, C, H, W)`: a `(2, C)` tensor (f64
/// accumulation, two passes per channel). No gradient.
struct ChannelStats;

impl ChannelStats {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = dims4(l, "batch_norm")?;
        let x = slice::<T>(s, l)?;
        let plane = h * w;
        let n = (b * plane) as f64;
        let stats: Vec<(f64, f64)> = (0..c)
            .into_par_iter()
            .map(|ch| {
                let planes = (0..b).map(|bi| &x[(bi * c + ch) * plane..(bi * c + ch + 1) * plane]);
                let mean = planes.clone().map(|p| vectorized(Moment { x: p, centre: None })).sum::<f64>() / n;
                let var = planes.map(|p| vectorized(Moment { x: p, centre: Some(mean) })).sum::<f64>() / n;
                (mean, var)
            })
            .collect();
        let mut out: Vec<T> = stats.iter().map(|s| T::from_f64(s.0)).collect();
        out.extend(stats.iter().map(|s| T::from_f64(s.1)));
        Ok((T::to_cpu_storage_owned(out), Shape::from((2, c))))
    }
}

impl CustomOp1 for ChannelStats {
    fn name(&self) -> &'static str {
        "advent-bn-stats"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "batch_norm", |T| self.run::<T>(s, l))
    }
}

/// `y = (x − mean)·invstd·w + b` per channel (then `max(y, 0)` with `relu`), with the
/// closed-form backward.
struct BnApply {
    mean: Vec<f64>,
    invstd: Vec<f64>,
    train: bool,
    relu: bool,
}

impl BnApply {
    fn run<T: WithDType>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c, h, w) = dims4(l1, "batch_norm")?;
        let (x, wt, bs) = (slice::<T>(s1, l1)?, slice::<T>(s2, l2)?, slice::<T>(s3, l3)?);
        let plane = h * w;
        let mut out = vec![T::zero(); x.len()];
        let affine = affine(&self.mean, &self.invstd, wt, bs);
        out.par_chunks_mut(plane)
            .zip(x.par_chunks(plane))
            .enumerate()
            .for_each(|(i, (o, x))| vectorized(ApplyPlane { o, x, affine: affine[i % c], relu: self.relu }));
        Ok((T::to_cpu_storage_owned(out), l1.shape().clone()))
    }
}

impl CustomOp3 for BnApply {
    fn name(&self) -> &'static str {
        "advent-bn"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "batch_norm", |T| self.run::<T>(s1, l1, s2, l2, s3, l3))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let c = self.mean.len();
        let host = |t: &Tensor| t.to_dtype(DType::F64)?.to_vec1::<f64>();
        let wv = host(w)?;
        // With the ReLU, its mask [y > 0] is recomputed from x by the forward's own affine map,
        // bit for bit, inside both passes below: no pass of its own, and y is not read.
        let relu = if self.relu { Some(affine(&self.mean, &self.invstd, &wv, &host(bias)?)) } else { None };
        // (2, C): Σ g and Σ g·x̂ per channel.
        let sums = x.apply_op2_no_bwd(
            &grad,
            &BnSums { mean: self.mean.clone(), invstd: self.invstd.clone(), relu: relu.clone() },
        )?;
        let sums_host = sums.to_dtype(DType::F64)?.to_vec2::<f64>()?;
        let db = sums.get(0)?;
        let dw = sums.get(1)?;
        let (b, _, h, wd) = x.dims4()?;
        let n = (b * h * wd) as f64;
        // dx = k_c · (g − a_c − x̂·s_c), with k = w·σ⁻¹ and, in training, a = Σg/n, s = Σg·x̂/n.
        let coef: Vec<[f64; 3]> = (0..c)
            .map(|ch| {
                let k = wv[ch] * self.invstd[ch];
                if self.train {
                    [k, sums_host[0][ch] / n, sums_host[1][ch] / n]
                } else {
                    [k, 0.0, 0.0]
                }
            })
            .collect();
        let dx = x.apply_op2_no_bwd(
            &grad,
            &BnGradInput { mean: self.mean.clone(), invstd: self.invstd.clone(), coef, relu },
        )?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// Per channel, the forward's `y = x·scale + shift` (f64), shared by the forward and the
/// backward's recomputed ReLU mask so that the two agree bit for bit.
fn affine<T: WithDType>(mean: &[f64], invstd: &[f64], w: &[T], b: &[T]) -> Vec<(f64, f64)> {
    (0..mean.len())
        .map(|ch| {
            let scale = invstd[ch] * w[ch].to_f64();
            (scale, b[ch].to_f64() - mean[ch] * scale)
        })
        .collect()
}

/// The gradient reaching the normalised value: `g`, or with the ReLU `g·[y > 0]`, `y`
/// recomputed from `x` by the forward's map (`(scale, shift)`).
#[inline(always)]
fn through_relu(g: f64, x: f64, relu: Option<(f64, f64)>) -> f64 {
    match relu {
        Some((scale, shift)) if x * scale + shift <= 0.0 => 0.0,
        _ => g,
    }
}

/// `(Σ g, Σ g·x̂)` per channel of `x` and `g` (`g` through the ReLU's mask if the forward had
/// one): `(2, C)`. Eight interleaved f64 partial sums per channel, so the loop vectorises.
struct BnSums {
    mean: Vec<f64>,
    invstd: Vec<f64>,
    relu: Option<Vec<(f64, f64)>>,
}

impl BnSums {
    fn run<T: WithDType>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let (b, c, h, w) = dims4(l1, "batch_norm backward")?;
        let (x, g) = (slice::<T>(s1, l1)?, slice::<T>(s2, l2)?);
        let plane = h * w;
        let sums: Vec<(f64, f64)> = (0..c)
            .into_par_iter()
            .map(|ch| {
                let (m, relu) = (self.mean[ch], self.relu.as_ref().map(|r| r[ch]));
                let (mut sg, mut sgx) = (0.0, 0.0);
                for bi in 0..b {
                    let r = (bi * c + ch) * plane..(bi * c + ch + 1) * plane;
                    let (a, b) = vectorized(GradSums { x: &x[r.clone()], g: &g[r], mean: m, relu });
                    sg += a;
                    sgx += b;
                }
                (sg, sgx * self.invstd[ch])
            })
            .collect();
        let mut out: Vec<T> = sums.iter().map(|s| T::from_f64(s.0)).collect();
        out.extend(sums.iter().map(|s| T::from_f64(s.1)));
        Ok((T::to_cpu_storage_owned(out), Shape::from((2, c))))
    }
}

impl CustomOp2 for BnSums {
    fn name(&self) -> &'static str {
        "advent-bn-sums"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "batch_norm", |T| self.run::<T>(s1, l1, s2, l2))
    }
}

/// `dx = k·(g − a − x̂·s)` per channel, `coef[c] = [k, a, s]`, `g` through the ReLU's mask
/// as in [`BnSums`].
struct BnGradInput {
    mean: Vec<f64>,
    invstd: Vec<f64>,
    coef: Vec<[f64; 3]>,
    relu: Option<Vec<(f64, f64)>>,
}

impl BnGradInput {
    fn run<T: WithDType>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let (_, c, h, w) = dims4(l1, "batch_norm backward")?;
        let (x, g) = (slice::<T>(s1, l1)?, slice::<T>(s2, l2)?);
        let plane = h * w;
        let mut out = vec![T::zero(); x.len()];
        out.par_chunks_mut(plane).zip(x.par_chunks(plane).zip(g.par_chunks(plane))).enumerate().for_each(
            |(i, (o, (x, g)))| {
                let ch = i % c;
                let [k, a, s] = self.coef[ch];
                let (mean, relu) = (self.mean[ch], self.relu.as_ref().map(|r| r[ch]));
                // k·(g − a − (x − m)·σ⁻¹·s)
                let (ka, kss) = (k * a, k * self.invstd[ch] * s);
                vectorized(GradPlane { o, x, g, k, ka, kss, mean, relu })
            },
        );
        Ok((T::to_cpu_storage_owned(out), l1.shape().clone()))
    }
}

impl CustomOp2 for BnGradInput {
    fn name(&self) -> &'static str {
        "advent-bn-grad-input"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "batch_norm", |T| self.run::<T>(s1, l1, s2, l2))
    }
}

/// `Σ x` (no centre) or `Σ (x − centre)²` over a plane in f64, eight interleaved partial
/// sums so that the loop vectorises.
struct Moment<'a, T> {
    x: &'a [T],
    centre: Option<f64>,
}

impl<T: WithDType> WithSimd for Moment<'_, T> {
    type Output = f64;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> f64 {
        let mut part = [0.0f64; 8];
        for xs in self.x.chunks(8) {
            for (p, v) in part.iter_mut().zip(xs) {
                *p += match self.centre {
                    None => v.to_f64(),
                    Some(m) => (v.to_f64() - m) * (v.to_f64() - m),
                };
            }
        }
        part.iter().sum()
    }
}

/// One plane of [`BnApply`]'s forward: `y = x·scale + shift`, then `max(y, 0)` with `relu`.
struct ApplyPlane<'a, T> {
    o: &'a mut [T],
    x: &'a [T],
    affine: (f64, f64),
    relu: bool,
}

impl<T: WithDType> WithSimd for ApplyPlane<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let (scale, shift) = self.affine;
        if self.relu {
            // `<=` keeps a NaN as NaN, as PyTorch's ReLU does.
            for (o, v) in self.o.iter_mut().zip(self.x) {
                let y = v.to_f64() * scale + shift;
                *o = T::from_f64(if y <= 0.0 { 0.0 } else { y });
            }
        } else {
            for (o, v) in self.o.iter_mut().zip(self.x) {
                *o = T::from_f64(v.to_f64() * scale + shift);
            }
        }
    }
}

/// Over a plane, `(Σ g, Σ g·(x − mean))` in f64 with `g` through the ReLU's mask
/// ([`through_relu`]), eight interleaved partial sums.
struct GradSums<'a, T> {
    x: &'a [T],
    g: &'a [T],
    mean: f64,
    relu: Option<(f64, f64)>,
}

impl<T: WithDType> WithSimd for GradSums<'_, T> {
    type Output = (f64, f64);

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> (f64, f64) {
        let (mut sg, mut sgx) = ([0.0f64; 8], [0.0f64; 8]);
        for (xs, gs) in self.x.chunks(8).zip(self.g.chunks(8)) {
            for (l, (xv, gv)) in xs.iter().zip(gs).enumerate() {
                let xv = xv.to_f64();
                let gv = through_relu(gv.to_f64(), xv, self.relu);
                sg[l] += gv;
                sgx[l] += gv * (xv - self.mean);
            }
        }
        (sg.iter().sum(), sgx.iter().sum())
    }
}

/// One plane of [`BnGradInput`]: `dx = k·g − ka − (x − mean)·kss`, `g` through the mask.
struct GradPlane<'a, T> {
    o: &'a mut [T],
    x: &'a [T],
    g: &'a [T],
    k: f64,
    ka: f64,
    kss: f64,
    mean: f64,
    relu: Option<(f64, f64)>,
}

impl<T: WithDType> WithSimd for GradPlane<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        for ((o, xv), gv) in self.o.iter_mut().zip(self.x).zip(self.g) {
            let xv = xv.to_f64();
            *o = T::from_f64(self.k * through_relu(gv.to_f64(), xv, self.relu) - self.ka - (xv - self.mean) * self.kss);
        }
    }
}
