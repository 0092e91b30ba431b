//! The InfoNCE attention of the unfolding (SPEC §3.2) on the CPU, with its own backward:
//! for the anchor embeddings `e` (N, C) of a layer, `Σ_k w^B_ak e_k − Σ_u w^A_au e_u` per
//! anchor (τ times `h_a`), keys not detached, where `w^B` is the softmax of `e_a·e_k/τ` over
//! the other anchors of the image and `w^A` over the other anchors of its class.
//!
//! The work runs in blocks of [`ROWS`] anchors of one image, all blocks of all images in
//! parallel, the way flash attention tiles its rows: per block the similarities
//! `S = E_blk Eᵀ/τ` and the products with `E` are gemms (candle's matmul), and both masked
//! softmaxes are one host pass over the block's rows, which writes `w^B − w^A` into one
//! (rows, n) matrix (anchors are grouped by class, so `U_a` is a contiguous run of columns).
//! Nothing of size (n, n) is built or kept: the backward recomputes its block's
//! similarities, which costs one small gemm where keeping them would cost 70 MB a layer.
//! Anchors without a loss (empty `U_a` or `V_a`) get zero rows: their output is multiplied
//! by 0 downstream anyway.
//!
//! Backward, with `Ȳ` the upstream gradient, `M = Ȳ Eᵀ`, `ρ^X_a = Σ_k w^X_ak M_ak`,
//! `S̄_ak = w^B_ak (M_ak − ρ^B_a) − w^A_ak (M_ak − ρ^A_a)`:
//! `Ē = (w^B − w^A)ᵀ Ȳ + (S̄ + S̄ᵀ) E / τ` (keys directly, then through the similarities of
//! both the anchor and the key). Per block that is one gemm for `[S; M]`, one for the
//! block's own rows `S̄ E / τ`, and one for its contribution to every key,
//! `[w^B − w^A; S̄]ᵀ [Ȳ_blk; E_blk / τ]`; the contributions are added in block order, so the
//! result does not depend on the thread count. Used only for CPU tensors in f32 or f64.

use candle_core::{bail, Result, Storage, StorageRef, Tensor, WithDType};
use rayon::prelude::*;

use crate::fused::Real;

/// The host data of a contiguous CPU tensor, held under its storage's read lock.
struct Host<'a> {
    guard: StorageRef<'a>,
    lo: usize,
    hi: usize,
}

impl<'a> Host<'a> {
    fn new(t: &'a Tensor) -> Result<Self> {
        let (guard, l) = t.storage_and_layout();
        let Some((lo, hi)) = l.contiguous_offsets() else { bail!("InfoNCE kernel: tensor is not contiguous") };
        Ok(Self { guard, lo, hi })
    }

    fn slice<T: WithDType>(&self) -> Result<&[T]> {
        match &*self.guard {
            Storage::Cpu(cpu) => Ok(&cpu.as_slice::<T>()?[self.lo..self.hi]),
            _ => bail!("InfoNCE kernel: needs a CPU tensor"),
        }
    }
}

/// One image's anchors: global rows `start..start + n`, class groups `(first, len)` local to
/// the image, and which anchors have a loss.
#[derive(Debug, Clone)]
pub(crate) struct ImageRuns {
    pub start: usize,
    pub n: usize,
    pub groups: Vec<(usize, usize)>,
    pub valid: Vec<bool>,
}

impl ImageRuns {
    /// The group index of every local anchor.
    fn group_of(&self) -> Vec<usize> {
        let mut out = vec![0; self.n];
        for (gi, &(g0, len)) in self.groups.iter().enumerate() {
            out[g0..g0 + len].fill(gi);
        }
        out
    }
}

/// The maximum of `v` (−∞ when empty), with eight running maxima so that it vectorises.
#[inline(always)]
fn max8<T: Real>(v: &[T]) -> T {
    let mut acc = [T::NEG_INFINITY; 8];
    let mut chunks = v.chunks_exact(8);
    for ch in &mut chunks {
        for (a, &x) in acc.iter_mut().zip(ch) {
            *a = if x > *a { x } else { *a };
        }
    }
    acc.iter().chain(chunks.remainder()).fold(T::NEG_INFINITY, |m, &x| if x > m { x } else { m })
}

/// The softmax of `row` over `lo..hi` without `skip`, written to `out[0..hi − lo]` (0 at
/// `skip`); log-sum-exp with the max subtracted.
#[inline(always)]
fn softmax_skip<T: Real>(row: &[T], lo: usize, hi: usize, skip: usize, out: &mut [T]) {
    let part = &row[lo..hi];
    let me = skip - lo;
    let m = max8(&part[..me]);
    let m2 = max8(&part[me + 1..]);
    let m = if m2 > m { m2 } else { m };
    for (o, &v) in out.iter_mut().zip(part) {
        *o = (v - m).exp_();
    }
    out[me] = T::zero();
    // Eight running sums, so that the reduction vectorises.
    let mut acc = [T::zero(); 8];
    let mut chunks = out.chunks_exact(8);
    for ch in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(ch) {
            *a += v;
        }
    }
    let z = acc.iter().chain(chunks.remainder()).fold(T::zero(), |z, &v| z + v);
    let iz = T::one() / z;
    for o in out.iter_mut() {
        *o *= iz;
    }
}

/// Anchor rows per block of the kernels. A block's similarities and weights are (2·ROWS, n)
/// matrices, 1.5 MB in f32 for the n ≈ 1500 anchors of a training image (23 classes × 64),
/// which mostly stay in L2 between the products and the host passes; no (n, n) matrix is
/// ever built or kept. 128 measured a little faster than 64 and 32 (fewer, larger gemms).
const ROWS: usize = 128;

/// A block of anchors: local rows `lo..hi` of image `img` (an index into the images).
#[derive(Debug, Clone, Copy)]
struct Block {
    img: usize,
    lo: usize,
    hi: usize,
}

/// The blocks of every image, image-major, rows in order.
fn blocks_of(ims: &[Image<'_>]) -> Vec<Block> {
    let mut out = Vec::new();
    for (img, im) in ims.iter().enumerate() {
        let n = im.runs.n;
        out.extend((0..n).step_by(ROWS).map(|lo| Block { img, lo, hi: (lo + ROWS).min(n) }));
    }
    out
}

/// One image's anchors with what the kernels look up per anchor.
struct Image<'a> {
    runs: &'a ImageRuns,
    /// The class group of every local anchor.
    group_of: Vec<usize>,
    /// The image's embeddings (n, C), contiguous.
    e: Tensor,
}

impl Image<'_> {
    /// The two softmaxes of anchor `a`'s similarity row `s` (n): `w^B` over the other anchors
    /// of the image into `pb` (n, 0 at `a`), `w^A` over the other anchors of its class into
    /// `pa` (the group's length, 0 at `a`); returns the group `(first anchor, length)`.
    #[inline(always)]
    fn weights<T: Real>(&self, s: &[T], a: usize, pb: &mut [T], pa: &mut [T]) -> (usize, usize) {
        softmax_skip(s, 0, s.len(), a, pb);
        let (g0, len) = self.runs.groups[self.group_of[a]];
        softmax_skip(s, g0, g0 + len, a, &mut pa[..len]);
        (g0, len)
    }
}

/// `Σ_i a_i b_i` over slices of one length, with eight running sums, so that it vectorises.
#[inline(always)]
fn dot8<T: Real>(a: &[T], b: &[T]) -> T {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [T::zero(); 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for ((s, &x), &y) in acc.iter_mut().zip(x).zip(y) {
            *s += x * y;
        }
    }
    let tail = ra.iter().zip(rb).fold(T::zero(), |s, (&x, &y)| s + x * y);
    acc.iter().fold(tail, |s, &v| s + v)
}

/// The host pass of [`forward_block`]: `w^B − w^A` per row of similarities `s` (rows, n)
/// into `p`, for the anchors from local row `lo`. A [`pulp::WithSimd`] so that it is compiled
/// for, and run with, the best vector extension of the machine (its body and everything it
/// calls is inlined into pulp's dispatch).
struct ForwardRows<'a, T> {
    im: &'a Image<'a>,
    s: &'a [T],
    p: &'a mut [T],
    lo: usize,
}

impl<T: Real> pulp::WithSimd for ForwardRows<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let (im, n) = (self.im, self.im.runs.n);
        let mut pa = vec![T::zero(); n];
        for (i, row) in self.p.chunks_mut(n).enumerate() {
            let a = self.lo + i;
            if !im.runs.valid[a] {
                continue;
            }
            let (g0, len) = im.weights(&self.s[i * n..(i + 1) * n], a, row, &mut pa);
            for (o, &w) in row[g0..].iter_mut().zip(&pa[..len]) {
                *o -= w;
            }
        }
    }
}

/// The host pass of [`backward_block`]: from `sm` (2·rows, n), the similarities `S` then
/// `M = Ȳ Eᵀ`, writes `w^B − w^A` into rows `0..rows` of `ps` and `S̄` into rows
/// `rows..2·rows`. Dispatched like [`ForwardRows`].
struct BackwardRows<'a, T> {
    im: &'a Image<'a>,
    sm: &'a [T],
    ps: &'a mut [T],
    lo: usize,
}

impl<T: Real> pulp::WithSimd for BackwardRows<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let (im, n) = (self.im, self.im.runs.n);
        let r = self.sm.len() / (2 * n);
        let (pw, sbar) = self.ps.split_at_mut(r * n);
        let mut pa = vec![T::zero(); n];
        for (i, (prow, srow)) in pw.chunks_mut(n).zip(sbar.chunks_mut(n)).enumerate() {
            let a = self.lo + i;
            if !im.runs.valid[a] {
                continue;
            }
            let (s, m) = (&self.sm[i * n..(i + 1) * n], &self.sm[(r + i) * n..(r + i + 1) * n]);
            let (g0, len) = im.weights(s, a, prow, &mut pa);
            let pa = &pa[..len];
            let (rho_b, rho_a) = (dot8(prow, m), dot8(pa, &m[g0..g0 + pa.len()]));
            for ((o, &w), &m) in srow.iter_mut().zip(prow.iter()).zip(m) {
                *o = w * (m - rho_b);
            }
            for (((o, p), &w), &m) in srow[g0..].iter_mut().zip(prow[g0..].iter_mut()).zip(pa).zip(&m[g0..]) {
                *o -= w * (m - rho_a);
                *p -= w;
            }
        }
    }
}

/// The forward of one block: its rows of `Y = (w^B − w^A) E`, (rows, C). The similarities
/// `S = E_blk Eᵀ / τ` and the product with `E` are gemms; both softmaxes are one host pass
/// that writes `w^B − w^A` into one (rows, n) matrix.
fn forward_block<T: Real>(im: &Image<'_>, blk: Block, tau: f64) -> Result<Tensor> {
    let (n, r) = (im.runs.n, blk.hi - blk.lo);
    let s = (im.e.narrow(0, blk.lo, r)? / tau)?.matmul(&im.e.t()?)?; // (r, n)
    let sh = Host::new(&s)?;
    let sv = sh.slice::<T>()?;
    let mut p = vec![T::zero(); r * n];
    crate::fused::vectorized(ForwardRows { im, s: sv, p: &mut p, lo: blk.lo });
    drop(sh);
    Tensor::from_vec(p, (r, n), s.device())?.matmul(&im.e)
}

/// The backward of one block for the image's upstream gradient `ybar` (n, C): the block's
/// rows of the gradient through its own similarities, (rows, C), and its contribution to
/// every key's gradient, (n, C) (see the module documentation). The similarities are
/// recomputed with `M = Ȳ_blk Eᵀ` in one gemm; one host pass writes `w^B − w^A` and `S̄`.
fn backward_block<T: Real>(im: &Image<'_>, ybar: &Tensor, blk: Block, tau: f64) -> Result<(Tensor, Tensor)> {
    let (n, r) = (im.runs.n, blk.hi - blk.lo);
    let q = (im.e.narrow(0, blk.lo, r)? / tau)?; // (r, C)
    let yb = ybar.narrow(0, blk.lo, r)?;
    let sm = Tensor::cat(&[&q, &yb], 0)?.matmul(&im.e.t()?)?; // (2r, n): S, then M
    let sh = Host::new(&sm)?;
    let smv = sh.slice::<T>()?;
    // Rows 0..r: w^B − w^A; rows r..2r: S̄.
    let mut ps = vec![T::zero(); 2 * r * n];
    crate::fused::vectorized(BackwardRows { im, sm: smv, ps: &mut ps, lo: blk.lo });
    drop(sh);
    let ps = Tensor::from_vec(ps, (2 * r, n), sm.device())?;
    let own = (ps.narrow(0, r, r)?.matmul(&im.e)? / tau)?; // S̄ E / τ, (r, C)
    let keys = ps.t()?.matmul(&Tensor::cat(&[&yb, &q], 0)?)?; // (w^B − w^A)ᵀ Ȳ + S̄ᵀ E / τ, (n, C)
    Ok((own, keys))
}

/// Every image's anchors, ready for the block kernels; images without anchors are left out.
fn images_of<'a>(e: &Tensor, images: &'a [ImageRuns]) -> Result<Vec<Image<'a>>> {
    images
        .iter()
        .filter(|r| r.n > 0)
        .map(|runs| Ok(Image { runs, group_of: runs.group_of(), e: e.narrow(0, runs.start, runs.n)?.contiguous()? }))
        .collect()
}

/// Adds the rows of `t` (rows, C), a contiguous CPU tensor, into `out` from row `row`.
fn add_rows<T: Real>(out: &mut [T], t: &Tensor, row: usize) -> Result<()> {
    let c = t.dim(1)?;
    let h = Host::new(t)?;
    let v = h.slice::<T>()?;
    for (o, &x) in out[row * c..row * c + v.len()].iter_mut().zip(v) {
        *o += x;
    }
    Ok(())
}

/// The forward over all images, `e` (N, C) detached and contiguous: `Y` (N, C), blocks in
/// parallel; rows outside every image are 0.
pub(crate) fn forward_all<T: Real>(e: &Tensor, images: &[ImageRuns], tau: f64) -> Result<Tensor> {
    let (n_all, c) = e.dims2()?;
    let ims = images_of(e, images)?;
    let blks = blocks_of(&ims);
    let ys: Vec<Tensor> = blks.par_iter().map(|&b| forward_block::<T>(&ims[b.img], b, tau)).collect::<Result<_>>()?;
    let mut out = vec![T::zero(); n_all * c];
    for (b, y) in blks.iter().zip(&ys) {
        add_rows(&mut out, y, ims[b.img].runs.start + b.lo)?;
    }
    Tensor::from_vec(out, (n_all, c), e.device())
}

/// The backward over all images: `Ē` (N, C) for the upstream gradient `grad` (N, C), blocks
/// in parallel, their contributions added in a fixed order (so the result does not depend on
/// the thread count).
pub(crate) fn backward_all<T: Real>(e: &Tensor, grad: &Tensor, images: &[ImageRuns], tau: f64) -> Result<Tensor> {
    let (n_all, c) = e.dims2()?;
    let ims = images_of(e, images)?;
    let ybars: Vec<Tensor> =
        ims.iter().map(|im| grad.narrow(0, im.runs.start, im.runs.n)?.contiguous()).collect::<Result<_>>()?;
    let blks = blocks_of(&ims);
    let parts: Vec<(Tensor, Tensor)> =
        blks.par_iter().map(|&b| backward_block::<T>(&ims[b.img], &ybars[b.img], b, tau)).collect::<Result<_>>()?;
    let mut out = vec![T::zero(); n_all * c];
    for (b, (own, keys)) in blks.iter().zip(&parts) {
        let start = ims[b.img].runs.start;
        add_rows(&mut out, own, start + b.lo)?;
        add_rows(&mut out, keys, start)?;
    }
    Tensor::from_vec(out, (n_all, c), e.device())
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::{backward_all, forward_all, ImageRuns};
    use candle_core::{bail, CpuStorage, CustomOp1, Layout, Shape, WithDType};
    /// The kernels as one differentiable op, for the tests: hands the precomputed forward
    /// result to the graph of `e`, with [`backward_all`] as its backward.
    struct NceAttach {
        out: Mutex<Option<Tensor>>,
        images: Arc<Vec<ImageRuns>>,
        tau: f64,
    }

    fn take_out<T: WithDType>(y: &Tensor) -> Result<(CpuStorage, Shape)> {
        Ok((T::to_cpu_storage_owned(y.flatten_all()?.to_vec1::<T>()?), y.shape().clone()))
    }

    impl CustomOp1 for NceAttach {
        fn name(&self) -> &'static str {
            "advent-info-nce-attend"
        }

        fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
            let y =
                self.out.lock().map_err(|_| candle_core::Error::Msg("InfoNCE attend: poisoned lock".into()))?.take();
            let Some(y) = y else { bail!("InfoNCE attend: the forward result was already taken") };
            match y.dtype() {
                DType::F32 => take_out::<f32>(&y),
                DType::F64 => take_out::<f64>(&y),
                d => bail!("InfoNCE attend CPU kernel: unsupported dtype {d:?}"),
            }
        }

        fn bwd(&self, e: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
            let e = e.detach().contiguous()?;
            Ok(Some(match e.dtype() {
                DType::F32 => backward_all::<f32>(&e, grad, &self.images, self.tau)?,
                DType::F64 => backward_all::<f64>(&e, grad, &self.images, self.tau)?,
                d => bail!("InfoNCE attend backward: unsupported dtype {d:?}"),
            }))
        }
    }

    /// `Σ_k w^B_ak e_k − Σ_u w^A_au e_u` for every anchor of `e` (N, C), a CPU tensor in f32 or
    /// f64, images and class groups given by `images` (covering the rows of `e` in order);
    /// rows of anchors without a loss are 0. Differentiable with respect to `e` (keys included).
    fn attend_diff(e: &Tensor, images: &[ImageRuns], tau: f64) -> Result<Tensor> {
        let ed = e.detach().contiguous()?;
        let y = match e.dtype() {
            DType::F32 => forward_all::<f32>(&ed, images, tau)?,
            DType::F64 => forward_all::<f64>(&ed, images, tau)?,
            d => bail!("InfoNCE attend: unsupported dtype {d:?}"),
        };
        e.apply_op1(NceAttach { out: Mutex::new(Some(y)), images: Arc::new(images.to_vec()), tau })
    }

    use advent_testkit::{assert_close, check_grad, rand_tensor, to_vec};
    use candle_core::{DType, Device, Result, Tensor, Var};

    /// Rows of [`embeddings`].
    const N: usize = 93;

    /// Four images: 7 anchors in groups (3, 1, 3) (the single one has no loss), then 5 of one
    /// class (no loss: empty V); then 6 in groups (2, 4); then 75 in groups (30, 45), two
    /// blocks of the kernel whose group runs are longer than a vector and end at different
    /// offsets from the row's end.
    fn runs() -> Vec<ImageRuns> {
        let img = |start: usize, groups: &[(usize, usize)], one_class: bool| {
            let n: usize = groups.iter().map(|g| g.1).sum();
            let valid = groups.iter().flat_map(|&(_, len)| std::iter::repeat_n(len > 1 && !one_class, len)).collect();
            ImageRuns { start, n, groups: groups.to_vec(), valid }
        };
        vec![
            img(0, &[(0, 3), (3, 1), (4, 3)], false),
            img(7, &[(0, 5)], true),
            img(12, &[(0, 2), (2, 4)], false),
            img(18, &[(0, 30), (30, 45)], false),
        ]
    }

    /// Embeddings: rows of a softmax of random logits, (N, 4).
    fn embeddings(seed: u64) -> Result<Tensor> {
        let x = (rand_tensor(&[N, 4], seed, &Device::Cpu)? * 2.0)?;
        let e = x.exp()?;
        e.broadcast_div(&e.sum_keepdim(1)?)
    }

    /// A plain host loop over the definition with raw `exp`.
    fn reference(e: &[f64], c: usize, runs: &[ImageRuns], tau: f64) -> Vec<f64> {
        let mut out = vec![0.0; e.len()];
        let dot = |a: usize, k: usize| (0..c).map(|j| e[a * c + j] * e[k * c + j]).sum::<f64>() / tau;
        for r in runs {
            for &(g0, len) in &r.groups {
                for i in 0..len {
                    let a = r.start + g0 + i;
                    if !r.valid[g0 + i] {
                        continue;
                    }
                    let keys_b: Vec<usize> = (r.start..r.start + r.n).filter(|&k| k != a).collect();
                    let keys_a: Vec<usize> = (r.start + g0..r.start + g0 + len).filter(|&k| k != a).collect();
                    for (keys, sign) in [(keys_b, 1.0), (keys_a, -1.0)] {
                        let w: Vec<f64> = keys.iter().map(|&k| dot(a, k).exp()).collect();
                        let z: f64 = w.iter().sum();
                        for (&k, wk) in keys.iter().zip(&w) {
                            for j in 0..c {
                                out[a * c + j] += sign * wk / z * e[k * c + j];
                            }
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn forward_matches_reference() -> Result<()> {
        let e = embeddings(1)?;
        let got = to_vec(&attend_diff(&e, &runs(), 0.1)?)?;
        assert_close(&got, &reference(&to_vec(&e)?, 4, &runs(), 0.1), 1e-12, "attend_diff f64");
        let got = to_vec(&attend_diff(&e.to_dtype(DType::F32)?, &runs(), 0.1)?)?;
        assert_close(&got, &reference(&to_vec(&e)?, 4, &runs(), 0.1), 1e-5, "attend_diff f32");
        Ok(())
    }

    #[test]
    fn backward_finite_differences() -> Result<()> {
        for (seed, tau) in [(2, 0.1), (3, 0.5)] {
            check_grad(|e| attend_diff(e, &runs(), tau), &embeddings(seed)?, 1e-6)?;
        }
        Ok(())
    }

    /// A second backward through the same graph gives the same gradient (nothing consumed).
    #[test]
    fn backward_twice() -> Result<()> {
        let e = Var::from_tensor(&embeddings(4)?)?;
        let r = rand_tensor(&[N, 4], 5, &Device::Cpu)?;
        let loss = (attend_diff(e.as_tensor(), &runs(), 0.1)? * &r)?.sum_all()?;
        let g1 = to_vec(loss.backward()?.get(e.as_tensor()).expect("gradient"))?;
        let g2 = to_vec(loss.backward()?.get(e.as_tensor()).expect("gradient"))?;
        assert_eq!(g1, g2);
        Ok(())
    }
}
