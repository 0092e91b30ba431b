//! The InfoNCE attention of the unfolding (SPEC §3.2) on the CPU, with its own backward:
//! for the anchor embeddings `e` (N, C) of a layer, `Σ_k w^B_ak e_k − Σ_u w^A_au e_u` per
//! anchor (τ times `h_a`), keys not detached, where `w^B` is the softmax of `e_a·e_k/τ` over
//! the other anchors of the image and `w^A` over the other anchors of its class.
//!
//! The work runs in blocks of [`ROWS`] anchors of one image, all blocks of all images in
//! parallel, the way flash attention tiles its rows: per block the similarities
//! `S = E_blk Eᵀ/τ` and the products with `E` are small matrix products ([`super::mm`],
//! on host slices: candle's matmul cost more in set-up and zero-filling than in arithmetic
//! on these shapes), and both masked softmaxes are one host pass over the block's rows,
//! which writes `w^B − w^A` into one (rows, n) matrix (anchors are grouped by class, so `U_a`
//! is a contiguous run of columns). Where an anchor's similarities have a small enough spread
//! (always for softmax embeddings at the default τ; see [`MAX_SPREAD`]), both softmaxes
//! subtract the same bound instead of their max, so one `exp` per similarity serves both and
//! no pass for the max is needed; other anchors take each softmax's own max. Each block is
//! one [`pulp::WithSimd`] kernel, compiled for the machine's best vector extension. Nothing
//! of size (n, n) is built or kept: the backward recomputes its block's similarities, which
//! costs one small product where keeping them would cost 70 MB a layer. Anchors without a
//! loss (empty `U_a` or `V_a`) get zero rows: their output is multiplied by 0 downstream
//! anyway.
//!
//! Backward, with `Ȳ` the upstream gradient, `M = Ȳ Eᵀ`, `ρ^X_a = Σ_k w^X_ak M_ak`,
//! `S̄_ak = w^B_ak (M_ak − ρ^B_a) − w^A_ak (M_ak − ρ^A_a)`:
//! `Ē = (w^B − w^A)ᵀ Ȳ + (S̄ + S̄ᵀ) E / τ` (keys directly, then through the similarities of
//! both the anchor and the key). Per block that is one product for `[S; M]`, one for the
//! block's own rows `S̄ E / τ`, and one for its contribution to every key,
//! `[Ȳ_blk; E_blk / τ]ᵀ [w^B − w^A; S̄]` (computed transposed, (C, n)); the contributions are
//! added in block order, so the result does not depend on the thread count. Used only for
//! CPU data in f32 or f64.

use rayon::prelude::*;

use super::mm::Strided;
use super::simd::{vectorized, Real};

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

/// The softmax of `row` over `lo..hi` without `skip`, written to `out[0..hi − lo]` (0 at
/// `skip`); log-sum-exp with the max subtracted. The reductions use the vector registers of
/// `simd` ([`Real::vmax`], [`Real::vsum`]).
#[inline(always)]
fn softmax_skip<T: Real, S: pulp::Simd>(simd: S, row: &[T], lo: usize, hi: usize, skip: usize, out: &mut [T]) {
    let part = &row[lo..hi];
    let me = skip - lo;
    let m = T::vmax(simd, &part[..me]);
    let m2 = T::vmax(simd, &part[me + 1..]);
    let m = if m2 > m { m2 } else { m };
    for (o, &v) in out.iter_mut().zip(part) {
        *o = (v - m).exp_();
    }
    out[me] = T::zero();
    let iz = T::one() / T::vsum(simd, &out[..part.len()]);
    for o in out[..part.len()].iter_mut() {
        *o *= iz;
    }
}

/// The largest spread `2 |e_a| max_k |e_k| / τ` of an anchor's similarities for which its
/// softmaxes subtract the bound `|e_a| max_k |e_k| / τ` instead of the row's max. By
/// Cauchy–Schwarz every similarity `e_a·e_k / τ` then lies within the spread below the
/// shift, so each `exp` argument is in [−60, 0] (up to rounding): a normal float with full
/// relative precision, no overflow, and no pass for the max. Softmax embeddings have
/// `|e| ≤ 1`, so τ ≥ 1/30 always qualifies (the default τ = 0.1 gives at most 20).
const MAX_SPREAD: f64 = 60.0;

/// Per anchor of an image's embeddings `e` (n, C), its bounded shift `|e_a| max_k |e_k| / τ`
/// where the spread allows ([`MAX_SPREAD`]), else `None` (also for every anchor when an
/// embedding is not finite).
fn bounded_shifts<T: Real>(e: &[T], c: usize, tau: f64) -> Vec<Option<T>> {
    let norms: Vec<f64> =
        e.chunks_exact(c).map(|r| r.iter().map(|v| v.to_f64() * v.to_f64()).sum::<f64>().sqrt()).collect();
    let max = norms.iter().fold(0f64, |m, &v| if v > m { v } else { m });
    let finite = norms.iter().all(|v| v.is_finite());
    norms
        .iter()
        .map(|&na| {
            let shift = na * max / tau;
            (finite && 2.0 * shift <= MAX_SPREAD).then(|| T::from_f64(shift))
        })
        .collect()
}

/// `exp(s_k − shift)` for a similarity row `s` with a bounded shift, 0 at `a`, into `x`;
/// returns `(Z_V, Z_A)`, the sums outside and inside the group `(g0, len)`.
#[inline(always)]
fn shifted_exp<T: Real, S: pulp::Simd>(
    simd: S,
    s: &[T],
    shift: T,
    a: usize,
    (g0, len): (usize, usize),
    x: &mut [T],
) -> (T, T) {
    for (o, &v) in x.iter_mut().zip(s) {
        *o = (v - shift).exp_in_range();
    }
    x[a] = T::zero();
    let zv = T::vsum(simd, &x[..g0]) + T::vsum(simd, &x[g0 + len..]);
    (zv, T::vsum(simd, &x[g0..g0 + len]))
}

/// Anchor rows per block of the kernels. A block's similarities and weights are (2·ROWS, n)
/// matrices, 1.5 MB in f32 for the n ≈ 1500 anchors of a training image (23 classes × 64),
/// which mostly stay in L2 between the products and the host passes; no (n, n) matrix is
/// ever built or kept. 128 measured a little faster than 64 and 32 (fewer, larger products).
const ROWS: usize = 128;

/// A block of anchors: local rows `lo..hi` of image `img` (an index into the images).
#[derive(Debug, Clone, Copy)]
struct Block {
    img: usize,
    lo: usize,
    hi: usize,
}

/// The blocks of every image, image-major, rows in order.
fn blocks_of<T>(ims: &[Image<'_, T>]) -> Vec<Block> {
    let mut out = Vec::new();
    for (img, im) in ims.iter().enumerate() {
        let n = im.runs.n;
        out.extend((0..n).step_by(ROWS).map(|lo| Block { img, lo, hi: (lo + ROWS).min(n) }));
    }
    out
}

/// One image's anchors with what the kernels look up per anchor.
struct Image<'a, T> {
    runs: &'a ImageRuns,
    /// The class group of every local anchor.
    group_of: Vec<usize>,
    /// The image's embeddings (n, C), and the same transposed, (C, n).
    e: &'a [T],
    et: Vec<T>,
    /// Per anchor, the bounded shift of its softmaxes ([`bounded_shifts`]), or `None` where
    /// they subtract the row's max.
    shift: Vec<Option<T>>,
}

impl<T: Real> Image<'_, T> {
    /// The class group `(first anchor, length)` of local anchor `a`.
    #[inline(always)]
    fn group(&self, a: usize) -> (usize, usize) {
        self.runs.groups[self.group_of[a]]
    }

    /// The two softmaxes of anchor `a`'s similarity row `s` (n): `w^B` over the other anchors
    /// of the image into `pb` (n, 0 at `a`), `w^A` over the other anchors of its class into
    /// `pa` (the group's length, 0 at `a`); returns the group `(first anchor, length)`.
    #[inline(always)]
    fn weights<S: pulp::Simd>(&self, simd: S, s: &[T], a: usize, pb: &mut [T], pa: &mut [T]) -> (usize, usize) {
        softmax_skip(simd, s, 0, s.len(), a, pb);
        let (g0, len) = self.group(a);
        softmax_skip(simd, s, g0, g0 + len, a, &mut pa[..len]);
        (g0, len)
    }
}

/// The host pass of [`ForwardBlock`]: `w^B − w^A` per row of similarities `s` (rows, n) into
/// `p` (every row written; 0 for anchors without a loss), for the anchors from local row `lo`,
/// up to the factor per row left in `scale` (rows), which the caller applies to the row's
/// output. With a bounded shift that is `x / Z_B` outside the group and
/// `−x Z_V / (Z_A Z_B)` inside (no cancellation), `x` the shifted exps, with the
/// `1 / Z_B` left in `scale`; otherwise both softmaxes with their own max, and 1.
#[inline(always)]
fn forward_rows<T: Real, S: pulp::Simd>(simd: S, im: &Image<'_, T>, s: &[T], p: &mut [T], scale: &mut [T], lo: usize) {
    let n = im.runs.n;
    let mut pa = Vec::new();
    for (i, (row, sc)) in p.chunks_mut(n).zip(scale.iter_mut()).enumerate() {
        let a = lo + i;
        let s = &s[i * n..(i + 1) * n];
        if !im.runs.valid[a] {
            row.fill(T::zero());
            *sc = T::zero();
        } else if let Some(shift) = im.shift[a] {
            let (g0, len) = im.group(a);
            let (zv, za) = shifted_exp(simd, s, shift, a, (g0, len), row);
            let f = T::zero() - zv / za;
            for o in row[g0..g0 + len].iter_mut() {
                *o *= f;
            }
            *sc = T::one() / (zv + za);
        } else {
            pa.resize(n, T::zero());
            let (g0, len) = im.weights(simd, s, a, row, &mut pa);
            for (o, &w) in row[g0..].iter_mut().zip(&pa[..len]) {
                *o -= w;
            }
            *sc = T::one();
        }
    }
}

/// The host pass of [`BackwardBlock`]: from `sm` (2·rows, n), the similarities `S` then
/// `M = Ȳ Eᵀ`, writes `w^B − w^A` into rows `0..rows` of `ps` and `S̄` into rows
/// `rows..2·rows` (every row; 0 for anchors without a loss). With a bounded shift the exps
/// are taken once for both softmaxes, as in [`forward_rows`].
#[inline(always)]
fn backward_rows<T: Real, S: pulp::Simd>(simd: S, im: &Image<'_, T>, sm: &[T], ps: &mut [T], lo: usize) {
    let n = im.runs.n;
    let r = sm.len() / (2 * n);
    let (pw, sbar) = ps.split_at_mut(r * n);
    let mut pa = Vec::new();
    for (i, (prow, srow)) in pw.chunks_mut(n).zip(sbar.chunks_mut(n)).enumerate() {
        let a = lo + i;
        if !im.runs.valid[a] {
            prow.fill(T::zero());
            srow.fill(T::zero());
            continue;
        }
        let (s, m) = (&sm[i * n..(i + 1) * n], &sm[(r + i) * n..(r + i + 1) * n]);
        if let Some(shift) = im.shift[a] {
            let (g0, len) = im.group(a);
            let (zv, za) = shifted_exp(simd, s, shift, a, (g0, len), prow);
            let grp = g0..g0 + len;
            let dot_a = T::vdot(simd, &prow[grp.clone()], &m[grp.clone()]);
            let (izb, iza) = (T::one() / (zv + za), T::one() / za);
            let (rho_b, rho_a) = (T::vdot(simd, prow, m) * izb, dot_a * iza);
            // Outside the group only w^B: w = x / Z_B, S̄ = w (M − ρ^B).
            for span in [0..g0, g0 + len..n] {
                for ((p, o), &mk) in prow[span.clone()].iter_mut().zip(&mut srow[span.clone()]).zip(&m[span]) {
                    *p *= izb;
                    *o = *p * (mk - rho_b);
                }
            }
            let f = T::zero() - zv * izb * iza;
            for ((p, o), &mk) in prow[grp.clone()].iter_mut().zip(&mut srow[grp.clone()]).zip(&m[grp]) {
                let (wb, wa) = (*p * izb, *p * iza);
                *o = wb * (mk - rho_b) - wa * (mk - rho_a);
                *p *= f;
            }
        } else {
            pa.resize(n, T::zero());
            let (g0, len) = im.weights(simd, s, a, prow, &mut pa);
            let pa = &pa[..len];
            let (rho_b, rho_a) = (T::vdot(simd, prow, m), T::vdot(simd, pa, &m[g0..g0 + pa.len()]));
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
/// `S = E_blk Eᵀ / τ` and the product with `E` are [`Real::lin_comb`]s; both softmaxes are one
/// host pass that writes `w^B − w^A` into one (rows, n) matrix. A [`pulp::WithSimd`], so
/// that all of it is compiled for, and run with, the best vector extension of the machine.
struct ForwardBlock<'a, T> {
    im: &'a Image<'a, T>,
    blk: Block,
    c: usize,
    tau: f64,
    sc: &'a mut BlockScratch<T>,
}

/// A worker's buffers for the block kernels, reused from block to block (every product
/// overwrites its output and the host passes write every row, so nothing is zero-filled).
struct BlockScratch<T> {
    a: Vec<T>,
    b: Vec<T>,
}

thread_local! {
    /// Each thread's [`BlockScratch`]es, one per dtype, kept from call to call: at most two
    /// (2·ROWS, n) matrices, 3 MB for a training image's n ≈ 1500 anchors in f32. Why: a
    /// scratch made per rayon split was zero-filled on first use, once or more per layer
    /// (5% of a single-image unfolding's time in memset).
    static SCRATCH: std::cell::RefCell<Vec<Box<dyn std::any::Any>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `f` with this thread's [`BlockScratch`] of dtype `T`, taken out of [`SCRATCH`] while `f`
/// runs (so a nested call gets a fresh one instead of a borrow error) and put back after.
fn with_scratch<T: Real, R>(f: impl FnOnce(&mut BlockScratch<T>) -> R) -> R {
    let kept = SCRATCH.with(|v| {
        let mut v = v.borrow_mut();
        let i = v.iter().position(|b| b.is::<BlockScratch<T>>())?;
        v.swap_remove(i).downcast::<BlockScratch<T>>().ok()
    });
    let mut sc = kept.unwrap_or_else(|| Box::new(BlockScratch::new()));
    let out = f(&mut sc);
    SCRATCH.with(|v| v.borrow_mut().push(sc));
    out
}

impl<T: Real> BlockScratch<T> {
    fn new() -> Self {
        Self { a: Vec::new(), b: Vec::new() }
    }

    /// The two buffers, each at least `len` long.
    fn get(&mut self, len: usize) -> (&mut [T], &mut [T]) {
        for v in [&mut self.a, &mut self.b] {
            if v.len() < len {
                v.resize(len, T::zero());
            }
        }
        (&mut self.a[..len], &mut self.b[..len])
    }
}

impl<T: Real> pulp::WithSimd for ForwardBlock<'_, T> {
    type Output = Vec<T>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) -> Vec<T> {
        let Self { im, blk, c, tau, sc } = self;
        let (n, r, lo) = (im.runs.n, blk.hi - blk.lo, blk.lo);
        let (e, inv_tau) = (im.e, T::from_f64(1.0 / tau));
        let (s, p) = sc.get(r * n);
        T::lin_comb(simd, (r, c, n), Strided::rows(&e[lo * c..], c), &im.et, s, inv_tau, false);
        let mut scale = vec![T::zero(); r];
        forward_rows(simd, im, s, p, &mut scale, lo);
        let mut y = vec![T::zero(); r * c];
        T::lin_comb(simd, (r, n, c), Strided::rows(p, n), e, &mut y, T::one(), false);
        for (row, &f) in y.chunks_exact_mut(c).zip(&scale) {
            for v in row.iter_mut() {
                *v *= f;
            }
        }
        y
    }
}

/// The backward of one block for the image's upstream gradient `ybar` (n, C): the block's
/// rows of the gradient through its own similarities, (rows, C), and its contribution to
/// every key's gradient, transposed, (C, n) (see the module documentation). The
/// similarities are recomputed with `M = Ȳ_blk Eᵀ` in one product; one host pass writes
/// `w^B − w^A` and `S̄`. Dispatched like [`ForwardBlock`].
struct BackwardBlock<'a, T> {
    im: &'a Image<'a, T>,
    ybar: &'a [T],
    blk: Block,
    c: usize,
    tau: f64,
    sc: &'a mut BlockScratch<T>,
}

impl<T: Real> pulp::WithSimd for BackwardBlock<'_, T> {
    type Output = (Vec<T>, Vec<T>);

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) -> (Vec<T>, Vec<T>) {
        let Self { im, ybar, blk, c, tau, sc } = self;
        let (n, r, lo) = (im.runs.n, blk.hi - blk.lo, blk.lo);
        let (e, inv_tau) = (im.e, T::from_f64(1.0 / tau));
        // Rows 0..r: S = E_blk Eᵀ / τ; rows r..2r: M = Ȳ_blk Eᵀ.
        let (sm, ps) = sc.get(2 * r * n);
        let (s_part, m_part) = sm.split_at_mut(r * n);
        T::lin_comb(simd, (r, c, n), Strided::rows(&e[lo * c..], c), &im.et, s_part, inv_tau, false);
        T::lin_comb(simd, (r, c, n), Strided::rows(&ybar[lo * c..], c), &im.et, m_part, T::one(), false);
        // Rows 0..r: w^B − w^A; rows r..2r: S̄.
        backward_rows(simd, im, sm, ps, lo);
        let (pw, sbar) = ps.split_at(r * n);
        let mut own = vec![T::zero(); r * c];
        // S̄ E / τ.
        T::lin_comb(simd, (r, n, c), Strided::rows(sbar, n), e, &mut own, inv_tau, false);
        // (w^B − w^A)ᵀ Ȳ_blk + S̄ᵀ E_blk / τ, transposed: (C, n).
        let mut keys = vec![T::zero(); c * n];
        T::lin_comb(simd, (c, r, n), Strided::cols(&ybar[lo * c..], c), pw, &mut keys, T::one(), false);
        T::lin_comb(simd, (c, r, n), Strided::cols(&e[lo * c..], c), sbar, &mut keys, inv_tau, true);
        (own, keys)
    }
}

/// Every image's anchors of `e` (N·C, anchor-major), ready for the block kernels, images in
/// parallel; images without anchors are left out.
fn images_of<'a, T: Real>(e: &'a [T], c: usize, images: &'a [ImageRuns], tau: f64) -> Vec<Image<'a, T>> {
    images
        .par_iter()
        .filter(|r| r.n > 0)
        .map(|runs| {
            let e = &e[runs.start * c..(runs.start + runs.n) * c];
            let mut et = vec![T::zero(); c * runs.n];
            for (k, row) in e.chunks_exact(c).enumerate() {
                for (ch, &v) in row.iter().enumerate() {
                    et[ch * runs.n + k] = v;
                }
            }
            Image { runs, group_of: runs.group_of(), e, et, shift: bounded_shifts(e, c, tau) }
        })
        .collect()
}

/// The forward over all images, `e` (N·C, anchor-major, C classes): `Y` (N·C), blocks in
/// parallel; rows outside every image are 0.
pub(crate) fn forward_all<T: Real>(e: &[T], c: usize, images: &[ImageRuns], tau: f64) -> Vec<T> {
    let ims = images_of(e, c, images, tau);
    let blks = blocks_of(&ims);
    let ys: Vec<Vec<T>> = blks
        .par_iter()
        .map(|&blk| with_scratch(|sc| vectorized(ForwardBlock { im: &ims[blk.img], blk, c, tau, sc })))
        .collect();
    let mut out = vec![T::zero(); e.len()];
    for (b, y) in blks.iter().zip(&ys) {
        let row = ims[b.img].runs.start + b.lo;
        out[row * c..row * c + y.len()].copy_from_slice(y);
    }
    out
}

/// The backward over all images: `Ē` (N·C) for the upstream gradient `grad` (N·C), blocks in
/// parallel, their contributions added in a fixed order (so the result does not depend on the
/// thread count).
pub(crate) fn backward_all<T: Real>(e: &[T], grad: &[T], c: usize, images: &[ImageRuns], tau: f64) -> Vec<T> {
    let ims = images_of(e, c, images, tau);
    let blks = blocks_of(&ims);
    let parts: Vec<(Vec<T>, Vec<T>)> = blks
        .par_iter()
        .map(|&blk| {
            let runs = ims[blk.img].runs;
            let ybar = &grad[runs.start * c..(runs.start + runs.n) * c];
            with_scratch(|sc| vectorized(BackwardBlock { im: &ims[blk.img], ybar, blk, c, tau, sc }))
        })
        .collect();
    // Per image, in parallel: its blocks' own rows and key contributions added in block
    // order, the keys' (C, n) sum transposed once.
    let per_image: Vec<Vec<T>> = ims
        .par_iter()
        .enumerate()
        .map(|(img, im)| {
            let n = im.runs.n;
            let (mut g, mut kt) = (vec![T::zero(); n * c], vec![T::zero(); c * n]);
            for (b, (own, keys)) in blks.iter().zip(&parts).filter(|(b, _)| b.img == img) {
                for (o, &v) in g[b.lo * c..b.lo * c + own.len()].iter_mut().zip(own) {
                    *o += v;
                }
                for (o, &v) in kt.iter_mut().zip(keys) {
                    *o += v;
                }
            }
            for (ch, krow) in kt.chunks_exact(n).enumerate() {
                for (k, &v) in krow.iter().enumerate() {
                    g[k * c + ch] += v;
                }
            }
            g
        })
        .collect();
    let mut out = vec![T::zero(); e.len()];
    for (im, g) in ims.iter().zip(per_image) {
        out[im.runs.start * c..(im.runs.start + im.runs.n) * c].copy_from_slice(&g);
    }
    out
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use super::{backward_all, bounded_shifts, forward_all, ImageRuns};
    use crate::cpu::simd::Real;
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
            float_dispatch!(y.dtype(), "InfoNCE attend", |T| take_out::<T>(&y))
        }

        fn bwd(&self, e: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
            fn go<T: Real>(e: &Tensor, grad: &Tensor, images: &[ImageRuns], tau: f64) -> Result<Tensor> {
                let c = e.dim(1)?;
                let (ev, gv) = (e.flatten_all()?.to_vec1::<T>()?, grad.flatten_all()?.to_vec1::<T>()?);
                Tensor::from_vec(backward_all(&ev, &gv, c, images, tau), e.shape(), e.device())
            }
            let g =
                float_dispatch!(e.dtype(), "InfoNCE attend backward", |T| go::<T>(e, grad, &self.images, self.tau))?;
            Ok(Some(g))
        }
    }

    /// `Σ_k w^B_ak e_k − Σ_u w^A_au e_u` for every anchor of `e` (N, C), a CPU tensor in f32 or
    /// f64, images and class groups given by `images` (covering the rows of `e` in order);
    /// rows of anchors without a loss are 0. Differentiable with respect to `e` (keys included).
    fn attend_diff(e: &Tensor, images: &[ImageRuns], tau: f64) -> Result<Tensor> {
        fn go<T: Real>(e: &Tensor, images: &[ImageRuns], tau: f64) -> Result<Tensor> {
            let ev = e.flatten_all()?.to_vec1::<T>()?;
            Tensor::from_vec(forward_all(&ev, e.dim(1)?, images, tau), e.shape(), e.device())
        }
        let y = float_dispatch!(e.dtype(), "InfoNCE attend", |T| go::<T>(e, images, tau))?;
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

    /// Embeddings whose softmaxes take both paths: every third row of [`embeddings`] times
    /// 3, so at τ = 0.1 those rows' spread exceeds [`super::MAX_SPREAD`] (their softmaxes
    /// subtract the row max) and the others' does not (bounded shift); checked here.
    fn mixed(seed: u64) -> Result<Tensor> {
        let f: Vec<f64> = (0..N).map(|k| if k % 3 == 0 { 3.0 } else { 1.0 }).collect();
        let e = embeddings(seed)?.broadcast_mul(&Tensor::from_vec(f, (N, 1), &Device::Cpu)?)?;
        let shifts = bounded_shifts(&to_vec(&e)?, 4, 0.1);
        let bounded = shifts.iter().filter(|s| s.is_some()).count();
        assert!(bounded > 0 && bounded < N, "{bounded} of {N} rows with a bounded shift");
        for (k, s) in shifts.iter().enumerate() {
            assert_eq!(s.is_some(), k % 3 != 0, "row {k}");
        }
        Ok(e)
    }

    #[test]
    fn bounded_shift_choice() -> Result<()> {
        // Softmax rows at the default τ: every row bounded; at a tiny τ, none.
        let e = to_vec(&embeddings(1)?)?;
        assert!(bounded_shifts(&e, 4, 0.1).iter().all(Option::is_some));
        assert!(bounded_shifts(&e, 4, 0.001).iter().all(Option::is_none));
        // The bound is never below a row's similarities.
        for (a, s) in bounded_shifts(&e, 4, 0.1).iter().enumerate() {
            let s = s.expect("bounded");
            for k in 0..N {
                let sim = (0..4).map(|j| e[a * 4 + j] * e[k * 4 + j]).sum::<f64>() / 0.1;
                assert!(sim <= s * (1.0 + 1e-12) && sim >= s - super::MAX_SPREAD, "row {a} key {k}");
            }
        }
        // A non-finite embedding turns the bound off for every row.
        let mut bad = e.clone();
        bad[5] = f64::NAN;
        assert!(bounded_shifts(&bad, 4, 0.1).iter().all(Option::is_none));
        Ok(())
    }

    #[test]
    fn forward_matches_reference() -> Result<()> {
        let e = embeddings(1)?;
        let got = to_vec(&attend_diff(&e, &runs(), 0.1)?)?;
        assert_close(&got, &reference(&to_vec(&e)?, 4, &runs(), 0.1), 1e-12, "attend_diff f64");
        let got = to_vec(&attend_diff(&e.to_dtype(DType::F32)?, &runs(), 0.1)?)?;
        assert_close(&got, &reference(&to_vec(&e)?, 4, &runs(), 0.1), 1e-5, "attend_diff f32");
        let e = mixed(2)?;
        let got = to_vec(&attend_diff(&e, &runs(), 0.1)?)?;
        assert_close(&got, &reference(&to_vec(&e)?, 4, &runs(), 0.1), 1e-12, "attend_diff f64, both paths");
        let got = to_vec(&attend_diff(&e.to_dtype(DType::F32)?, &runs(), 0.1)?)?;
        assert_close(&got, &reference(&to_vec(&e)?, 4, &runs(), 0.1), 2e-5, "attend_diff f32, both paths");
        Ok(())
    }

    #[test]
    fn backward_finite_differences() -> Result<()> {
        for (seed, tau) in [(2, 0.1), (3, 0.5)] {
            check_grad(|e| attend_diff(e, &runs(), tau), &embeddings(seed)?, 1e-6)?;
        }
        check_grad(|e| attend_diff(e, &runs(), 0.1), &mixed(4)?, 1e-6)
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
