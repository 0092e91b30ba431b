//! CPU kernels behind this crate's custom ops: max-pool arg-max indices, average pooling,
//! nearest and bilinear resizing and the fused pixel cross-entropy, each with its backward. They run
//! only for CPU tensors in f32 or f64 ([`fast`]); every other device or dtype takes the
//! composition of candle ops in the op's own module (CANDLE.md, "Portability rule"), and the
//! tests check both paths against finite differences. Kernels parallelise over planes or
//! images with rayon and reduce in a fixed order, so results do not depend on the thread
//! count. This module holds no public API.
//!
//! It also holds what every CPU kernel of the crate (here and in `act`, `conv`, `norm`,
//! `optim`) is written with: [`fast`], [`slice`] and [`slice_mut`] for a storage's data,
//! [`dims4`] and the float trait [`Real`]. A kernel is an op struct with an inherent generic
//! `run`, and its candle op's `cpu_fwd` is one `float_dispatch!` line (the crate root).

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType};
use std::cell::RefCell;

use rayon::prelude::*;

use crate::simd::{vectorized, Simd, WithSimd};

/// Whether `t` takes the CPU kernels (a CPU tensor in f32 or f64).
pub(crate) fn fast(t: &Tensor) -> bool {
    t.device().is_cpu() && matches!(t.dtype(), DType::F32 | DType::F64)
}

/// What a CPU kernel's `run` returns: its output storage and shape.
pub(crate) type CpuOut = Result<(CpuStorage, Shape)>;

/// The contiguous data of a storage as a slice (the ops make their inputs contiguous first).
pub(crate) fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => bail!("advent-nn CPU kernel: input is not contiguous"),
    }
}

/// [`slice`] of a storage updated in place.
pub(crate) fn slice_mut<'a, T: Real>(s: &'a mut CpuStorage, l: &Layout) -> Result<&'a mut [T]> {
    let dtype = s.dtype();
    let (Some((a, b)), Some(v)) = (l.contiguous_offsets(), T::storage_mut(s)) else {
        bail!("advent-nn CPU kernel: a {dtype:?} storage updated in place as {:?}, or not contiguous", T::DTYPE)
    };
    Ok(&mut v[a..b])
}

/// The float element types of the kernels, with what they need beyond `WithDType`.
pub(crate) trait Real: WithDType {
    const NEG_INFINITY: Self;
    /// `exp`: [`crate::simd::exp_f32`] in f32, so call it from a [`crate::simd::vectorized`]
    /// kernel only (outside one its fused multiply-adds are libm calls).
    fn exp_(self) -> Self;
    fn sqrt_(self) -> Self;
    /// The larger of two, the other where one is NaN (`f32::max`). In the kernels' running
    /// maxima this compiles to a vector max, where `if v > m { m = v }` became AVX2 masked
    /// stores, which AMD cores run slowly.
    fn max_(self, other: Self) -> Self;
    /// The data of `s` if it holds this type.
    fn storage_mut(s: &mut CpuStorage) -> Option<&mut [Self]>;
    /// This thread's reusable scratch buffer of this type ([`with_scratch`]).
    fn scratch() -> &'static std::thread::LocalKey<RefCell<Vec<Self>>>;
}

thread_local! {
    static SCRATCH_F32: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    static SCRATCH_F64: RefCell<Vec<f64>> = const { RefCell::new(Vec::new()) };
}

/// `f` on a buffer of `len` cells whose contents are left from earlier calls (a kernel that
/// writes every cell before reading it): this thread's scratch buffer, grown when too short
/// and kept, so that kernels called for every layer neither allocate nor zero their working
/// memory each time. Where the buffer is already in use on this thread (a kernel waiting
/// inside a parallel product may run another task here), a fresh one.
pub(crate) fn with_scratch<T: Real, R>(len: usize, f: impl FnOnce(&mut [T]) -> R) -> R {
    T::scratch().with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, T::zero());
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![T::zero(); len]),
    })
}

impl Real for f32 {
    const NEG_INFINITY: Self = f32::NEG_INFINITY;
    #[inline(always)]
    fn max_(self, other: Self) -> Self {
        f32::max(self, other)
    }
    #[inline(always)]
    fn exp_(self) -> Self {
        crate::simd::exp_f32(self)
    }
    #[inline(always)]
    fn sqrt_(self) -> Self {
        self.sqrt()
    }
    fn storage_mut(s: &mut CpuStorage) -> Option<&mut [Self]> {
        match s {
            CpuStorage::F32(v) => Some(v),
            _ => None,
        }
    }
    fn scratch() -> &'static std::thread::LocalKey<RefCell<Vec<Self>>> {
        &SCRATCH_F32
    }
}

impl Real for f64 {
    const NEG_INFINITY: Self = f64::NEG_INFINITY;
    #[inline(always)]
    fn max_(self, other: Self) -> Self {
        f64::max(self, other)
    }
    #[inline(always)]
    fn exp_(self) -> Self {
        self.exp()
    }
    #[inline(always)]
    fn sqrt_(self) -> Self {
        self.sqrt()
    }
    fn storage_mut(s: &mut CpuStorage) -> Option<&mut [Self]> {
        match s {
            CpuStorage::F64(v) => Some(v),
            _ => None,
        }
    }
    fn scratch() -> &'static std::thread::LocalKey<RefCell<Vec<Self>>> {
        &SCRATCH_F64
    }
}

/// The dimensions of a (B, C, H, W) layout; `op` names the kernel in the error.
pub(crate) fn dims4(l: &Layout, op: &str) -> Result<(usize, usize, usize, usize)> {
    match *l.dims() {
        [b, c, h, w] => Ok((b, c, h, w)),
        ref d => bail!("{op}: expected (B, C, H, W), got {d:?}"),
    }
}

/// The real cells `lo..hi` a window starting at `o·s − p` covers on an axis of length `len`.
fn window(o: usize, k: usize, s: usize, p: usize, len: usize) -> (usize, usize) {
    let start = (o * s) as isize - p as isize;
    let lo = start.max(0) as usize;
    let hi = ((start + k as isize) as usize).min(len);
    (lo, hi)
}

/// Pooling geometry: kernel, stride, padding, input and output sizes.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PoolGeom {
    pub k: usize,
    pub s: usize,
    pub p: usize,
    pub h: usize,
    pub w: usize,
    pub ho: usize,
    pub wo: usize,
}

/// Flat `h·W + w` index of the first strict maximum of each window: (B, C, H, W) → u32
/// (B, C, Ho, Wo). Padded cells are never candidates. No gradient (indices).
pub(crate) struct MaxPoolIndices(pub PoolGeom);

impl MaxPoolIndices {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = dims4(l, "max_pool2d")?;
        let g = self.0;
        let x = slice::<T>(s, l)?;
        let mut out = vec![0u32; b * c * g.ho * g.wo];
        out.par_chunks_mut(g.ho * g.wo).zip(x.par_chunks(h * w)).for_each(|(out, plane)| {
            for oh in 0..g.ho {
                let (h0, h1) = window(oh, g.k, g.s, g.p, h);
                for ow in 0..g.wo {
                    let (w0, w1) = window(ow, g.k, g.s, g.p, w);
                    let mut best = h0 * w + w0;
                    let mut best_v = plane[best];
                    for hh in h0..h1 {
                        for ww in w0..w1 {
                            let v = plane[hh * w + ww];
                            if v > best_v {
                                best_v = v;
                                best = hh * w + ww;
                            }
                        }
                    }
                    out[oh * g.wo + ow] = best as u32;
                }
            }
        });
        Ok((CpuStorage::U32(out), Shape::from((b, c, g.ho, g.wo))))
    }
}

impl CustomOp1 for MaxPoolIndices {
    fn name(&self) -> &'static str {
        "advent-max-pool-indices"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "max_pool2d", |T| self.run::<T>(s, l))
    }
}

/// Average pooling with zero padding counted (`count_include_pad = true`):
/// (B, C, H, W) → (B, C, Ho, Wo); backward through [`AvgPoolBackward`].
pub(crate) struct AvgPool(pub PoolGeom);

impl AvgPool {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = dims4(l, "avg_pool2d")?;
        let g = self.0;
        let x = slice::<T>(s, l)?;
        let scale = 1.0 / (g.k * g.k) as f64;
        let mut out = vec![T::zero(); b * c * g.ho * g.wo];
        out.par_chunks_mut(g.ho * g.wo).zip(x.par_chunks(h * w)).for_each(|(out, plane)| {
            for oh in 0..g.ho {
                let (h0, h1) = window(oh, g.k, g.s, g.p, h);
                for ow in 0..g.wo {
                    let (w0, w1) = window(ow, g.k, g.s, g.p, w);
                    let mut sum = 0.0;
                    for hh in h0..h1 {
                        for ww in w0..w1 {
                            sum += plane[hh * w + ww].to_f64();
                        }
                    }
                    out[oh * g.wo + ow] = T::from_f64(sum * scale);
                }
            }
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((b, c, g.ho, g.wo))))
    }
}

impl CustomOp1 for AvgPool {
    fn name(&self) -> &'static str {
        "advent-avg-pool"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "avg_pool2d", |T| self.run::<T>(s, l))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&AvgPoolBackward(self.0))?))
    }
}

/// The gradient of [`AvgPool`]: (B, C, Ho, Wo) → (B, C, H, W), each output gradient / k²
/// added to every real cell of its window.
pub(crate) struct AvgPoolBackward(pub PoolGeom);

impl AvgPoolBackward {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, _, _) = dims4(l, "avg_pool2d backward")?;
        let g = self.0;
        let dy = slice::<T>(s, l)?;
        let scale = 1.0 / (g.k * g.k) as f64;
        let mut out = vec![T::zero(); b * c * g.h * g.w];
        out.par_chunks_mut(g.h * g.w).zip(dy.par_chunks(g.ho * g.wo)).for_each(|(dx, dy)| {
            let mut acc = vec![0.0f64; g.h * g.w];
            for oh in 0..g.ho {
                let (h0, h1) = window(oh, g.k, g.s, g.p, g.h);
                for ow in 0..g.wo {
                    let (w0, w1) = window(ow, g.k, g.s, g.p, g.w);
                    let v = dy[oh * g.wo + ow].to_f64() * scale;
                    for hh in h0..h1 {
                        for a in &mut acc[hh * g.w + w0..hh * g.w + w1] {
                            *a += v;
                        }
                    }
                }
            }
            for (d, a) in dx.iter_mut().zip(acc) {
                *d = T::from_f64(a);
            }
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((b, c, g.h, g.w))))
    }
}

impl CustomOp1 for AvgPoolBackward {
    fn name(&self) -> &'static str {
        "advent-avg-pool-backward"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "avg_pool2d backward", |T| self.run::<T>(s, l))
    }
}

/// Nearest upsampling by integer factors `(fh, fw)`: (B, C, H, W) → (B, C, fh·H, fw·W);
/// backward through [`NearestBackward`] (block sums, added to other uses by candle).
pub(crate) struct UpsampleNearest {
    pub fh: usize,
    pub fw: usize,
}

impl UpsampleNearest {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = dims4(l, "upsample_nearest")?;
        let (fh, fw) = (self.fh, self.fw);
        let x = slice::<T>(s, l)?;
        let (oh, ow) = (h * fh, w * fw);
        let mut out = vec![T::zero(); b * c * oh * ow];
        out.par_chunks_mut(oh * ow).zip(x.par_chunks(h * w)).for_each(|(out, plane)| {
            for (hh, src) in plane.chunks(w).enumerate() {
                let row = &mut out[hh * fh * ow..(hh * fh + 1) * ow];
                for (ww, &v) in src.iter().enumerate() {
                    row[ww * fw..(ww + 1) * fw].fill(v);
                }
                let (first, rest) = out[hh * fh * ow..(hh + 1) * fh * ow].split_at_mut(ow);
                for r in rest.chunks_mut(ow) {
                    r.copy_from_slice(first);
                }
            }
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((b, c, oh, ow))))
    }
}

impl CustomOp1 for UpsampleNearest {
    fn name(&self) -> &'static str {
        "advent-upsample-nearest"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "upsample_nearest", |T| self.run::<T>(s, l))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&NearestBackward { fh: self.fh, fw: self.fw })?))
    }
}

/// The gradient of [`UpsampleNearest`]: (B, C, fh·H, fw·W) → (B, C, H, W), block sums.
pub(crate) struct NearestBackward {
    pub fh: usize,
    pub fw: usize,
}

impl NearestBackward {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, oh, ow) = dims4(l, "upsample_nearest backward")?;
        let (fh, fw) = (self.fh, self.fw);
        let (h, w) = (oh / fh, ow / fw);
        let dy = slice::<T>(s, l)?;
        let mut out = vec![T::zero(); b * c * h * w];
        out.par_chunks_mut(h * w).zip(dy.par_chunks(oh * ow)).for_each(|(dx, dy)| {
            let mut acc = vec![0.0f64; w];
            for hh in 0..h {
                acc.fill(0.0);
                for row in dy[hh * fh * ow..(hh + 1) * fh * ow].chunks(ow) {
                    for (ww, a) in acc.iter_mut().enumerate() {
                        *a += row[ww * fw..(ww + 1) * fw].iter().map(|v| v.to_f64()).sum::<f64>();
                    }
                }
                for (d, a) in dx[hh * w..(hh + 1) * w].iter_mut().zip(&acc) {
                    *d = T::from_f64(*a);
                }
            }
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((b, c, h, w))))
    }
}

impl CustomOp1 for NearestBackward {
    fn name(&self) -> &'static str {
        "advent-upsample-nearest-backward"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "upsample_nearest backward", |T| self.run::<T>(s, l))
    }
}

/// Fused pixel cross-entropy over logits (B, C, H, W) and u32 targets (B, H, W): the weighted
/// mean `Σ w_y·(lse − x_y) / Σ w_y` over pixels whose target is not `ignore`, a scalar; 0 when
/// the weights sum to 0. Backward through [`CrossEntropyGrad`].
#[derive(Clone)]
pub(crate) struct CrossEntropy {
    pub ignore: u32,
    pub weights: Option<Vec<f64>>,
}

impl CrossEntropy {
    fn weight(&self, y: u32, c: usize) -> Result<f64> {
        if y as usize >= c {
            bail!("cross_entropy2d: target {y} is neither a class of 0..{c} nor the ignore index {}", self.ignore)
        }
        Ok(self.weights.as_ref().map_or(1.0, |w| w[y as usize]))
    }

    /// Σ w_y over valid pixels.
    fn denominator(&self, t: &[u32], c: usize) -> Result<f64> {
        let mut den = 0.0;
        for &y in t {
            if y != self.ignore {
                den += self.weight(y, c)?;
            }
        }
        Ok(den)
    }

    fn run<T: Real>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (_, c, h, w) = dims4(l1, "cross_entropy2d")?;
        let x = slice::<T>(s1, l1)?;
        let t = slice::<u32>(s2, l2)?;
        let hw = h * w;
        let den = self.denominator(t, c)?;
        let parts = x
            .par_chunks(c * hw)
            .zip(t.par_chunks(hw))
            .map(|(x, t)| {
                let (max, sum) = vectorized(MaxAndSum { x, hw });
                let mut num = 0.0;
                for (i, &y) in t.iter().enumerate() {
                    if y != self.ignore {
                        let lse = max[i].to_f64() + sum[i].to_f64().ln();
                        num += self.weight(y, c)? * (lse - x[y as usize * hw + i].to_f64());
                    }
                }
                Ok(num)
            })
            .collect::<Result<Vec<f64>>>()?;
        let num: f64 = parts.iter().sum();
        let loss = if den == 0.0 { 0.0 } else { num / den };
        Ok((T::to_cpu_storage_owned(vec![T::from_f64(loss)]), Shape::from(())))
    }
}

impl CustomOp2 for CrossEntropy {
    fn name(&self) -> &'static str {
        "advent-cross-entropy2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "cross_entropy2d", |T| self.run::<T>(s1, l1, s2, l2))
    }

    fn bwd(
        &self,
        logits: &Tensor,
        targets: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = logits.apply_op2_no_bwd(targets, &CrossEntropyGrad(self.clone()))?;
        Ok((Some(g.broadcast_mul(grad)?), None))
    }
}

/// The gradient of [`CrossEntropy`] for a unit output gradient: (B, C, H, W),
/// `w_y / Σw · (softmax − onehot(y))` at valid pixels, 0 at ignored ones.
pub(crate) struct CrossEntropyGrad(pub CrossEntropy);

impl CrossEntropyGrad {
    fn run<T: Real>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let ce = &self.0;
        let (b, c, h, w) = dims4(l1, "cross_entropy2d backward")?;
        let x = slice::<T>(s1, l1)?;
        let t = slice::<u32>(s2, l2)?;
        let hw = h * w;
        let den = ce.denominator(t, c)?;
        let mut out = vec![T::zero(); b * c * hw];
        out.par_chunks_mut(c * hw).zip(x.par_chunks(c * hw)).zip(t.par_chunks(hw)).try_for_each(
            |((g, x), t)| -> Result<()> {
                if den == 0.0 {
                    return Ok(());
                }
                vectorized(SoftmaxGrad { ce, g, x, t, hw, den })
            },
        )?;
        Ok((T::to_cpu_storage_owned(out), Shape::from((b, c, h, w))))
    }
}

/// Per pixel of one image `x` (C, HW), the maximum over classes; inlined into the vectorised
/// kernels that call it.
#[inline(always)]
fn class_max<T: Real>(x: &[T], hw: usize) -> Vec<T> {
    let mut max = vec![T::NEG_INFINITY; hw];
    for row in x.chunks(hw) {
        for (m, &v) in max.iter_mut().zip(row) {
            *m = m.max_(v);
        }
    }
    max
}

/// Per pixel of one image `x` (C, HW): the maximum over classes and the sum of
/// `exp(x − max)`, computed in `T` (one exp per element), vectorised.
struct MaxAndSum<'a, T> {
    x: &'a [T],
    hw: usize,
}

impl<T: Real> WithSimd for MaxAndSum<'_, T> {
    type Output = (Vec<T>, Vec<T>);

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> Self::Output {
        let (x, hw) = (self.x, self.hw);
        let max = class_max(x, hw);
        let mut sum = vec![T::zero(); hw];
        for row in x.chunks(hw) {
            for ((s, &m), &v) in sum.iter_mut().zip(&max).zip(row) {
                *s += (v - m).exp_();
            }
        }
        (max, sum)
    }
}

/// One image's gradient of [`CrossEntropy`] into `g` (C, HW), vectorised.
struct SoftmaxGrad<'a, T> {
    ce: &'a CrossEntropy,
    g: &'a mut [T],
    x: &'a [T],
    t: &'a [u32],
    hw: usize,
    den: f64,
}

impl<T: Real> WithSimd for SoftmaxGrad<'_, T> {
    type Output = Result<()>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> Result<()> {
        let (ce, g, x, t, hw, den) = (self.ce, self.g, self.x, self.t, self.hw, self.den);
        let c = x.len() / hw.max(1);
        let max = class_max(x, hw);
        // g ← exp(x − max), summed per pixel; then g ← scale·(g/sum − onehot).
        let mut sum = vec![T::zero(); hw];
        for (g, x) in g.chunks_mut(hw).zip(x.chunks(hw)) {
            for (((g, &v), &m), s) in g.iter_mut().zip(x).zip(&max).zip(sum.iter_mut()) {
                *g = (v - m).exp_();
                *s += *g;
            }
        }
        // scale / sum per pixel (0 where ignored), so the loop below only multiplies.
        let mut scale = vec![T::zero(); hw];
        let mut hot_scale = vec![T::zero(); hw];
        for (i, &y) in t.iter().enumerate() {
            if y != ce.ignore {
                let sc = ce.weight(y, c)? / den;
                scale[i] = T::from_f64(sc / sum[i].to_f64());
                hot_scale[i] = T::from_f64(sc);
            }
        }
        for (k, g) in g.chunks_mut(hw).enumerate() {
            // A select, not a conditional update: the latter became AVX2 masked stores.
            for (i, g) in g.iter_mut().enumerate() {
                let hot = if t[i] as usize == k { hot_scale[i] } else { T::zero() };
                *g = *g * scale[i] - hot;
            }
        }
        Ok(())
    }
}

impl CustomOp2 for CrossEntropyGrad {
    fn name(&self) -> &'static str {
        "advent-cross-entropy2d-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "cross_entropy2d backward", |T| self.run::<T>(s1, l1, s2, l2))
    }
}

/// One output sample of 1-D linear interpolation: `(i0, i1, w0, w1)`.
pub(crate) type Tap = (usize, usize, f64, f64);

/// Separable bilinear interpolation with precomputed taps: (B, C, H, W) → (B, C, Ho, Wo),
/// first along W into (H, Wo), then along H. Backward through [`BilinearBackward`].
pub(crate) struct Bilinear {
    pub rows: Vec<Tap>,
    pub cols: Vec<Tap>,
    pub h: usize,
    pub w: usize,
}

impl Bilinear {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = dims4(l, "resize_bilinear")?;
        let x = slice::<T>(s, l)?;
        let (ho, wo) = (self.rows.len(), self.cols.len());
        let cols: Vec<(usize, usize, T, T)> =
            self.cols.iter().map(|&(a, b, u, v)| (a, b, T::from_f64(u), T::from_f64(v))).collect();
        let mut out = vec![T::zero(); b * c * ho * wo];
        out.par_chunks_mut(ho * wo).zip(x.par_chunks(h * w)).for_each(|(out, plane)| {
            let mut tmp = vec![T::zero(); h * wo]; // (H, Wo)
            for (src, dst) in plane.chunks(w).zip(tmp.chunks_mut(wo)) {
                for (d, &(i0, i1, u, v)) in dst.iter_mut().zip(&cols) {
                    *d = u * src[i0] + v * src[i1];
                }
            }
            for (dst, &(i0, i1, u, v)) in out.chunks_mut(wo).zip(&self.rows) {
                let (u, v) = (T::from_f64(u), T::from_f64(v));
                let (r0, r1) = (&tmp[i0 * wo..(i0 + 1) * wo], &tmp[i1 * wo..(i1 + 1) * wo]);
                for ((d, &a), &b) in dst.iter_mut().zip(r0).zip(r1) {
                    *d = u * a + v * b;
                }
            }
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((b, c, ho, wo))))
    }
}

impl CustomOp1 for Bilinear {
    fn name(&self) -> &'static str {
        "advent-resize-bilinear"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "resize_bilinear", |T| self.run::<T>(s, l))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let back = BilinearBackward { rows: self.rows.clone(), cols: self.cols.clone(), h: self.h, w: self.w };
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&back)?))
    }
}

/// The adjoint of [`Bilinear`]: (B, C, Ho, Wo) → (B, C, H, W), each output gradient spread
/// back over the taps it was made from.
pub(crate) struct BilinearBackward {
    rows: Vec<Tap>,
    cols: Vec<Tap>,
    h: usize,
    w: usize,
}

impl BilinearBackward {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, ho, wo) = dims4(l, "resize_bilinear backward")?;
        let (h, w) = (self.h, self.w);
        let dy = slice::<T>(s, l)?;
        let cols: Vec<(usize, usize, T, T)> =
            self.cols.iter().map(|&(a, b, u, v)| (a, b, T::from_f64(u), T::from_f64(v))).collect();
        let mut out = vec![T::zero(); b * c * h * w];
        out.par_chunks_mut(h * w).zip(dy.par_chunks(ho * wo)).for_each(|(dx, dy)| {
            let mut tmp = vec![T::zero(); h * wo]; // (H, Wo)
            for (src, &(i0, i1, u, v)) in dy.chunks(wo).zip(&self.rows) {
                let (u, v) = (T::from_f64(u), T::from_f64(v));
                for (t, &g) in tmp[i0 * wo..(i0 + 1) * wo].iter_mut().zip(src) {
                    *t += u * g;
                }
                for (t, &g) in tmp[i1 * wo..(i1 + 1) * wo].iter_mut().zip(src) {
                    *t += v * g;
                }
            }
            for (src, dst) in tmp.chunks(wo).zip(dx.chunks_mut(w)) {
                for (&g, &(i0, i1, u, v)) in src.iter().zip(&cols) {
                    dst[i0] += u * g;
                    dst[i1] += v * g;
                }
            }
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((b, c, h, w))))
    }
}

impl CustomOp1 for BilinearBackward {
    fn name(&self) -> &'static str {
        "advent-resize-bilinear-backward"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "resize_bilinear backward", |T| self.run::<T>(s, l))
    }
}
