//! Winograd's minimal filtering F(2×2, 3×3) for the dense stride-1 3×3 convs on CPU (Lavin
//! and Gray, "Fast Algorithms for Convolutional Neural Networks", CVPR 2016): each 2×2 block
//! of outputs of one channel pair comes from a 4×4 block of input through 16 products
//! instead of 36, so the gemms carry 4/9 of im2col's multiply-adds.
//!
//! With `d` a 4×4 input tile, `g` a 3×3 kernel and `Bᵀ`, `G`, `Aᵀ` the transforms below, the
//! 2×2 outputs are `Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A`; summed over the input channels, the
//! element-wise product becomes 16 matrix products, one per transformed position ξ:
//! `M_ξ = U_ξ · V_ξ` with `U_ξ` (Cout, C) the transformed weights and `V_ξ` (C, tiles) the
//! transformed input. Per block of images: the input transform of every tile of every
//! channel, the 16 gemms, then the output transform into NCHW. A dilated conv is the same on
//! each of its d × d sub-lattices (taps d apart read cells d apart), so the tiles of one
//! axis are laid out per residue of the output position modulo d ([`Run`]).
//!
//! The input gradient of a stride-1 conv is itself a stride-1 conv of the output gradient
//! with the kernel flipped and its channels swapped, at padding `2d − p`, so
//! [`input_grad`] is the same routine; the weight gradient ([`weight_grad`]) runs the
//! forward's products backwards, `Ū_ξ = Σ M̄_ξ V_ξᵀ` with `M̄ = A Ȳ Aᵀ`, then `Gᵀ Ū G`.
//! Values differ from im2col + gemm by rounding only (the tests hold them to the definition
//! in f64 and to candle's conv, and measure the f32 error); blocks of images are cut by a
//! rule that does not depend on the thread count, so neither do the results.

use std::any::Any;
use std::sync::Arc;

use candle_core::{bail, Result, Tensor};
use rayon::prelude::*;

use super::{read_cells, write_cells, Geom};
use crate::cpu::{with_scratch, Real};
use crate::matmul::{gemm, gemm_ld, Mat};
use crate::simd::{vectorized, Simd, WithSimd};

/// The fewest input and output channels for which the transforms pay for themselves
/// (`examples/bench_resnet_convs`, docs/BENCHMARKS.md).
const MIN_CHANNELS: usize = 16;

/// Images are taken together until a block has at least this many tiles, so that each of the
/// 16 products is wide enough to use the weights it packs (layer3 and layer4 of ResNet at
/// 128×256 have 32 tiles an image).
const MIN_TILES: usize = 128;

/// Whether `ADVENT_CONV=gemm` turns the Winograd path off (for measuring it against
/// im2col + gemm in one binary); read once.
fn disabled() -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OFF.get_or_init(|| match std::env::var("ADVENT_CONV").as_deref() {
        Ok("gemm") => true,
        Ok("winograd") | Err(_) => false,
        Ok(other) => {
            eprintln!("ADVENT_CONV={other}: not one of winograd, gemm; using winograd");
            false
        }
    })
}

/// Whether the conv `g` with `cout` output channels has a Winograd path: a 3×3 kernel,
/// stride 1, at least [`MIN_CHANNELS`] channels each side.
pub(super) fn shape_applies(g: &Geom, cout: usize) -> bool {
    g.kh == 3 && g.kw == 3 && g.p.stride == 1 && g.c >= MIN_CHANNELS && cout >= MIN_CHANNELS && !disabled()
}

/// Tiles of an output map (ho, wo) at dilation `d`.
fn tiles(ho: usize, wo: usize, d: usize) -> usize {
    runs(ho, d).1 * runs(wo, d).1
}

/// Whether the forward of `g` over `b` images runs here with its weights transformed in the
/// call: [`shape_applies`], and at least [`MIN_TILES`] tiles in the batch, below which the
/// weight transform costs more than the products save (one image at layer3 and layer4 of
/// ResNet at 128×256); [`super::with_frozen_weights`] lifts that limit for inference.
pub(super) fn applies(g: &Geom, cout: usize, b: usize) -> bool {
    shape_applies(g, cout) && b * tiles(g.ho, g.wo, g.p.dilation) >= MIN_TILES
}

/// Whether the input gradient of `g` over `b` images runs here: as [`applies`] for the
/// transposed conv (its output is the input map), with padding at most `2d` (its padding
/// `2d − p` is then not negative).
pub(super) fn applies_input_grad(g: &Geom, cout: usize, b: usize) -> bool {
    shape_applies(g, cout) && g.p.padding <= 2 * g.p.dilation && b * tiles(g.h, g.w, g.p.dilation) >= MIN_TILES
}

/// The forward's transformed weights of `w` (Cout, C, 3, 3), a CPU tensor in f32 or f64, as
/// the `Vec<T>` [`forward_transformed`] takes, for [`super::with_frozen_weights`]' cache.
pub(super) fn transform(w: &Tensor) -> Result<Arc<dyn Any + Send + Sync>> {
    let (cout, c, _, _) = w.dims4()?;
    fn go<T: Real>(w: &Tensor, cout: usize, c: usize) -> Result<Arc<dyn Any + Send + Sync>> {
        Ok(Arc::new(weights(&w.flatten_all()?.to_vec1::<T>()?, cout, c, false)))
    }
    float_dispatch!(w.dtype(), "conv2d Winograd weights", |T| go::<T>(w, cout, c))
}

/// The tiles of one residue of an axis: output positions `r, r + 2d, r + 4d, …` start its
/// `n` tiles (each covering `r + 2d·t` and `r + 2d·t + d`), numbered from `off` along the axis.
#[derive(Clone, Copy, Debug)]
struct Run {
    r: usize,
    n: usize,
    off: usize,
}

/// The runs of an axis with `out` output positions at dilation `d`, and their tile count.
fn runs(out: usize, d: usize) -> (Vec<Run>, usize) {
    let mut runs = Vec::new();
    let mut off = 0;
    for r in 0..d.min(out) {
        let n = (out - r).div_ceil(2 * d);
        runs.push(Run { r, n, off });
        off += n;
    }
    (runs, off)
}

/// One Winograd conv: input (C, H, W) planes, output (Cout, Ho, Wo), padding and dilation.
#[derive(Clone, Debug)]
struct Plan {
    c: usize,
    h: usize,
    w: usize,
    cout: usize,
    pad: usize,
    d: usize,
    ho: usize,
    wo: usize,
    ys: Vec<Run>,
    xs: Vec<Run>,
    /// Tiles along x, and in an image.
    tx: usize,
    tiles: usize,
}

impl Plan {
    #[allow(clippy::too_many_arguments)]
    fn new(c: usize, h: usize, w: usize, cout: usize, pad: usize, d: usize, ho: usize, wo: usize) -> Self {
        let ((ys, ty), (xs, tx)) = (runs(ho, d), runs(wo, d));
        Self { c, h, w, cout, pad, d, ho, wo, ys, xs, tx, tiles: ty * tx }
    }
}

/// The forward of the conv `g`: `x` (B, C, H, W), `w` (Cout, C, 3, 3) → (B, Cout, Ho, Wo).
pub(super) fn forward<T: Real>(x: &[T], w: &[T], b: usize, g: Geom, cout: usize) -> Result<Vec<T>> {
    let plan = Plan::new(g.c, g.h, g.w, cout, g.p.padding, g.p.dilation, g.ho, g.wo);
    conv(x, &weights(w, cout, g.c, false), false, b, &plan)
}

/// [`forward`] with the weights already transformed by [`transform`].
pub(super) fn forward_transformed<T: Real>(x: &[T], u: &[T], b: usize, g: Geom, cout: usize) -> Result<Vec<T>> {
    if u.len() != 16 * cout * g.c {
        bail!("conv2d: {} transformed weights for {cout}×{} kernels", u.len(), g.c)
    }
    let plan = Plan::new(g.c, g.h, g.w, cout, g.p.padding, g.p.dilation, g.ho, g.wo);
    conv(x, u, false, b, &plan)
}

/// The input gradient of the conv `g`: `dy` (B, Cout, Ho, Wo), `w` (Cout, C, 3, 3) →
/// (B, C, H, W), the conv of `dy` with the flipped kernel, channels swapped, at padding
/// `2d − p`.
pub(super) fn input_grad<T: Real>(dy: &[T], w: &[T], b: usize, g: Geom, cout: usize) -> Result<Vec<T>> {
    let d = g.p.dilation;
    let Some(pad) = (2 * d).checked_sub(g.p.padding) else {
        bail!("conv2d backward: Winograd input gradient with padding {} > 2·dilation", g.p.padding)
    };
    let plan = Plan::new(cout, g.ho, g.wo, g.c, pad, d, g.h, g.w);
    conv(dy, &weights(w, cout, g.c, true), true, b, &plan)
}

/// The weight gradient of the conv `g`: `x` (B, C, H, W), `dy` (B, Cout, Ho, Wo) →
/// (Cout, C, 3, 3). Through the forward's `M_ξ = U_ξ V_ξ`: per block of images, the input
/// transform `V` (as the forward's) and the output gradient's `M̄ = A Ȳ Aᵀ` per tile
/// ([`GradTiles`]), then `Ū_ξ += M̄_ξ V_ξᵀ` (16 gemms, Cout × C), and at the end
/// `∂g = Gᵀ Ū G`. The blocks are summed in `runs` fixed runs of consecutive blocks, in
/// parallel, and the runs added in order, so the result does not depend on the threads.
pub(super) fn weight_grad<T: Real>(x: &[T], dy: &[T], b: usize, g: Geom, cout: usize, runs: usize) -> Result<Vec<T>> {
    let plan = Plan::new(g.c, g.h, g.w, cout, g.p.padding, g.p.dilation, g.ho, g.wo);
    let (c, tiles) = (plan.c, plan.tiles);
    let (chw, per_out) = (c * g.h * g.w, cout * g.ho * g.wo);
    let nb = MIN_TILES.div_ceil(tiles.max(1)).clamp(1, b.max(1));
    let blocks: Vec<(usize, usize)> = (0..b).step_by(nb).map(|n0| (n0, (n0 + nb).min(b))).collect();
    let runs = runs.clamp(1, blocks.len().max(1));
    let per_run = blocks.len().div_ceil(runs);
    let threads = (rayon::current_num_threads() / runs).max(1);
    let plan = &plan;
    let partial = |r: usize| -> Result<Vec<T>> {
        // Ū, (Cout, 16, C): each kernel's 16 values per input channel together for the end.
        let mut du = vec![T::zero(); 16 * cout * c];
        let mine = &blocks[(r * per_run).min(blocks.len())..((r + 1) * per_run).min(blocks.len())];
        for (i, &(n0, n1)) in mine.iter().enumerate() {
            let (n, tb) = (n1 - n0, (n1 - n0) * tiles);
            let (xb, dyb) = (&x[n0 * chw..n1 * chw], &dy[n0 * per_out..n1 * per_out]);
            with_scratch(16 * tb * (c + cout), |buf: &mut [T]| {
                let (v, mb) = buf.split_at_mut(16 * tb * c);
                each_chunk(v, 16 * tb, threads, |q, vq| {
                    vectorized(InputTiles { x: xb, plan, n, q, v: vq });
                    Ok(())
                })?;
                each_chunk(mb, 16 * tb, threads, |o, mo| {
                    vectorized(GradTiles { dy: dyb, plan, n, o, m: mo });
                    Ok(())
                })?;
                for xi in 0..16 {
                    let lhs = Mat { data: &mb[xi * tb..], rows: cout, cols: tb, rs: 16 * tb, cs: 1 };
                    let rhs = Mat { data: &v[xi * tb..], rows: c, cols: tb, rs: 16 * tb, cs: 1 }.t();
                    gemm_ld(&mut du[xi * c..], 16 * c, i > 0, lhs, rhs, threads)?;
                }
                Ok::<(), candle_core::Error>(())
            })?;
        }
        Ok(du)
    };
    let parts = (0..runs).into_par_iter().map(partial).collect::<Result<Vec<_>>>()?;
    let mut parts = parts.into_iter();
    let mut du = parts.next().unwrap_or_else(|| vec![T::zero(); 16 * cout * c]);
    for p in parts {
        du.iter_mut().zip(&p).for_each(|(d, &v)| *d += v);
    }
    let mut dw = vec![T::zero(); cout * c * 9];
    dw.par_chunks_mut(c * 9).zip(du.par_chunks(16 * c)).for_each(|(dwo, duo)| {
        vectorized(KernelGrads { du: duo, dw: dwo, c });
    });
    Ok(dw)
}

/// The transformed weights `U_ξ = (G g Gᵀ)_ξ` of the kernels of `w` (Cout, C, 3, 3), laid out
/// (Cout, 16, C), with every kernel flipped in both axes when `flip` (the input gradient's
/// kernels, whose channels [`lhs`] swaps by reading the same memory transposed). Output
/// channels in parallel, each as vector operations over its input channels.
fn weights<T: Real>(w: &[T], cout: usize, c: usize, flip: bool) -> Vec<T> {
    let mut u = vec![T::zero(); 16 * cout * c];
    u.par_chunks_mut(16 * c).zip(w.par_chunks(9 * c)).for_each(|(ur, wr)| {
        // The row's 9 taps as strips over its input channels, g[3k + l][q].
        let mut g = vec![T::zero(); 9 * c];
        for (q, kernel) in wr.chunks_exact(9).enumerate() {
            for (tap, &v) in kernel.iter().enumerate() {
                g[if flip { 8 - tap } else { tap } * c + q] = v;
            }
        }
        vectorized(WeightRow { g: &g, u: ur, cols: c });
    });
    u
}

/// The left operand of product ξ from [`weights`]' `u` (Cout, 16, C): `U_ξ` (Cout, C), or
/// for the input gradient its transpose (C, Cout).
fn lhs<T>(u: &[T], xi: usize, cout: usize, c: usize, transposed: bool) -> Mat<'_, T> {
    let m = Mat { data: &u[xi * c..], rows: cout, cols: c, rs: 16 * c, cs: 1 };
    if transposed {
        m.t()
    } else {
        m
    }
}

/// One row of [`weights`]: `G g Gᵀ` from the taps `g` (9, cols) into `u` (16, cols), with
/// `G = [[1, 0, 0], [½, ½, ½], [½, −½, ½], [0, 0, 1]]`.
struct WeightRow<'a, T> {
    g: &'a [T],
    u: &'a mut [T],
    cols: usize,
}

impl<T: Real> WithSimd for WeightRow<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let Self { g, u, cols } = self;
        let half = T::from_f64(0.5);
        // G g: (4, 3) strips.
        let mut gg = vec![T::zero(); 12 * cols];
        for l in 0..3 {
            let (a, b, e) =
                (&g[l * cols..(l + 1) * cols], &g[(3 + l) * cols..(4 + l) * cols], &g[(6 + l) * cols..(7 + l) * cols]);
            for q in 0..cols {
                gg[l * cols + q] = a[q];
                gg[(3 + l) * cols + q] = (a[q] + b[q] + e[q]) * half;
                gg[(6 + l) * cols + q] = (a[q] - b[q] + e[q]) * half;
                gg[(9 + l) * cols + q] = e[q];
            }
        }
        // (G g) Gᵀ: row i of G g times Gᵀ gives ξ = 4i + j.
        for i in 0..4 {
            let (a, b, e) = (
                &gg[3 * i * cols..(3 * i + 1) * cols],
                &gg[(3 * i + 1) * cols..(3 * i + 2) * cols],
                &gg[(3 * i + 2) * cols..(3 * i + 3) * cols],
            );
            let row = &mut u[4 * i * cols..4 * (i + 1) * cols];
            let [u0, u1, u2, u3] = four(row, cols, cols);
            for q in 0..cols {
                u0[q] = a[q];
                u1[q] = (a[q] + b[q] + e[q]) * half;
                u2[q] = (a[q] - b[q] + e[q]) * half;
                u3[q] = e[q];
            }
        }
    }
}

/// The conv of `plan` over a batch of `b` images `x`, with transformed weights `u`: blocks of
/// images (at least [`MIN_TILES`] tiles each where the batch allows) in parallel, each with
/// the threads left over for its transforms and products.
fn conv<T: Real>(x: &[T], u: &[T], transposed: bool, b: usize, plan: &Plan) -> Result<Vec<T>> {
    let (chw, per_out) = (plan.c * plan.h * plan.w, plan.cout * plan.ho * plan.wo);
    let nb = MIN_TILES.div_ceil(plan.tiles.max(1)).clamp(1, b.max(1));
    let blocks = b.div_ceil(nb).max(1);
    let threads = (rayon::current_num_threads() / blocks).max(1);
    let mut y = vec![T::zero(); b * per_out];
    y.par_chunks_mut(nb * per_out).enumerate().try_for_each(|(k, yb)| {
        let n = yb.len() / per_out;
        block(&x[k * nb * chw..(k * nb + n) * chw], (u, transposed), n, plan, yb, threads)
    })?;
    Ok(y)
}

/// One block of `n` images: input transform into `V` (C, 16, n·tiles), 16 gemms into `M`
/// (16, Cout, n·tiles), output transform into `y` (n, Cout, Ho, Wo); each phase split among
/// `threads` (by channel, by ξ, by output plane).
fn block<T: Real>(
    x: &[T],
    (u, transposed): (&[T], bool),
    n: usize,
    plan: &Plan,
    y: &mut [T],
    threads: usize,
) -> Result<()> {
    let (c, cout, tb) = (plan.c, plan.cout, n * plan.tiles);
    with_scratch(16 * tb * (c + cout), |buf: &mut [T]| {
        let (v, m) = buf.split_at_mut(16 * tb * c);
        each_chunk(v, 16 * tb, threads, |q, vq| {
            vectorized(InputTiles { x, plan, n, q, v: vq });
            Ok(())
        })?;
        let v = &*v;
        each_chunk(m, cout * tb, threads, |xi, mx| {
            let lhs = if transposed { lhs(u, xi, c, cout, true) } else { lhs(u, xi, cout, c, false) };
            let rhs = Mat { data: &v[xi * tb..], rows: c, cols: tb, rs: 16 * tb, cs: 1 };
            gemm(mx, false, lhs, rhs, 1)
        })?;
        let m = &*m;
        each_chunk(y, plan.ho * plan.wo, threads, |pl, yp| {
            vectorized(OutputTiles { m, plan, n, img: pl / cout, r: pl % cout, y: yp });
            Ok(())
        })
    })
}

/// `f(i, chunk i)` for the chunks of `len` of `data`, in parallel when `threads` > 1.
fn each_chunk<T: Send>(
    data: &mut [T],
    len: usize,
    threads: usize,
    f: impl Fn(usize, &mut [T]) -> Result<()> + Sync,
) -> Result<()> {
    if threads > 1 {
        data.par_chunks_mut(len).enumerate().try_for_each(|(i, c)| f(i, c))
    } else {
        data.chunks_mut(len).enumerate().try_for_each(|(i, c)| f(i, c))
    }
}

/// `Bᵀ` along one axis, element by element over strips: `[r0 − r2, r1 + r2, r2 − r1,
/// r1 − r3]` into the four outputs (as long as the shortest strip).
#[inline(always)]
fn bt_rows<T: Real>([o0, o1, o2, o3]: [&mut [T]; 4], [r0, r1, r2, r3]: [&[T]; 4]) {
    let ins = r0.iter().zip(r1).zip(r2.iter().zip(r3));
    let outs = o0.iter_mut().zip(o1.iter_mut()).zip(o2.iter_mut().zip(o3.iter_mut()));
    for (((a, b), (c, d)), ((&x0, &x1), (&x2, &x3))) in outs.zip(ins) {
        *a = x0 - x2;
        *b = x1 + x2;
        *c = x2 - x1;
        *d = x1 - x3;
    }
}

/// `Aᵀ` along one axis over strips: `[m0 + m1 + m2, m1 − m2 − m3]` into the two outputs.
#[inline(always)]
fn at_rows<T: Real>(o0: &mut [T], o1: &mut [T], [m0, m1, m2, m3]: [&[T]; 4]) {
    let ins = m0.iter().zip(m1).zip(m2.iter().zip(m3));
    for ((a, b), ((&x0, &x1), (&x2, &x3))) in o0.iter_mut().zip(o1.iter_mut()).zip(ins) {
        *a = x0 + x1 + x2;
        *b = x1 - x2 - x3;
    }
}

/// `A` along one axis over strips: `[u, u + v, u − v, −v]` into the four outputs.
#[inline(always)]
fn a_rows<T: Real>([o0, o1, o2, o3]: [&mut [T]; 4], u: &[T], v: &[T]) {
    let outs = o0.iter_mut().zip(o1.iter_mut()).zip(o2.iter_mut().zip(o3.iter_mut()));
    for (((p, q), (r, t)), (&x, &y)) in outs.zip(u.iter().zip(v)) {
        *p = x;
        *q = x + y;
        *r = x - y;
        *t = T::zero() - y;
    }
}

/// Four strips of `len` cells of `s`, `stride` apart from its start (`stride` ≥ `len`).
#[inline(always)]
fn four<T>(s: &mut [T], stride: usize, len: usize) -> [&mut [T]; 4] {
    let (a, rest) = s.split_at_mut(stride);
    let (b, rest) = rest.split_at_mut(stride);
    let (c, d) = rest.split_at_mut(stride);
    [&mut a[..len], &mut b[..len], &mut c[..len], &mut d[..len]]
}

/// `e[k] = line[x0 + 2k]` and `o[k] = line[x0 + 2k + 1]`, 0 outside the line: [`gather`] of
/// both phases at dilation 1, the interior in one pass over pairs of cells (which
/// vectorises, where two strided reads do not).
#[inline(always)]
fn deinterleave<T: Real>(line: &[T], x0: isize, e: &mut [T], o: &mut [T]) {
    // The k whose both cells are inside: lo..hi; the edges through `gather`.
    let len = line.len() as isize;
    let lo = if x0 >= 0 { 0 } else { ((-x0) + 1) / 2 };
    let hi = ((len - x0) / 2).clamp(lo, e.len() as isize);
    let (lo, hi) = (lo.min(hi) as usize, hi as usize);
    if lo >= hi {
        gather(Some(line), x0, 2, e);
        gather(Some(line), x0 + 1, 2, o);
        return;
    }
    gather(Some(line), x0, 2, &mut e[..lo]);
    gather(Some(line), x0 + 1, 2, &mut o[..lo]);
    let start = (x0 + 2 * lo as isize) as usize;
    let pairs = line[start..start + 2 * (hi - lo)].chunks_exact(2);
    for ((ev, ov), p) in e[lo..hi].iter_mut().zip(o[lo..hi].iter_mut()).zip(pairs) {
        *ev = p[0];
        *ov = p[1];
    }
    gather(Some(line), x0 + 2 * hi as isize, 2, &mut e[hi..]);
    gather(Some(line), x0 + 2 * hi as isize + 1, 2, &mut o[hi..]);
}

/// `line[2t] = y0[t]` and `line[2t + 1] = y1[t]` for the cells the line has.
#[inline(always)]
fn interleave<T: Real>(line: &mut [T], y0: &[T], y1: &[T]) {
    let full = line.len() / 2;
    for (p, (&a, &b)) in line.chunks_exact_mut(2).zip(y0.iter().zip(y1)).take(full) {
        p[0] = a;
        p[1] = b;
    }
    if line.len() % 2 == 1 {
        line[2 * full] = y0[full];
    }
}

/// `out[k] = line[start + step·k]`, 0 where that is outside the line (or there is no line).
#[inline(always)]
fn gather<T: Real>(line: Option<&[T]>, start: isize, step: usize, out: &mut [T]) {
    let Some(line) = line else {
        out.fill(T::zero());
        return;
    };
    let (len, s) = (line.len() as isize, step as isize);
    // The k whose cell is inside: lo..hi.
    let lo = if start >= 0 { 0 } else { ((-start) + s - 1) / s };
    let hi = if start >= len { 0 } else { (len - start + s - 1) / s };
    let (lo, hi) = (lo.clamp(0, out.len() as isize) as usize, hi.clamp(0, out.len() as isize) as usize);
    if lo >= hi {
        out.fill(T::zero());
        return;
    }
    out[..lo].fill(T::zero());
    out[hi..].fill(T::zero());
    read_cells(&mut out[lo..hi], line, (start + s * lo as isize) as usize, step, |d, v| *d = v);
}

/// The input transform of channel `q` of a block's `n` images: `V[ξ][img·tiles + t]` for its
/// 16 rows `v` (16, n·tiles). Each input row is read once per run of tiles as its even and
/// odd cells of the run's sub-lattice and transformed along x (`d B`); then each tile row
/// combines four such rows along y (`Bᵀ (d B)`); every step is a loop over tiles.
struct InputTiles<'a, T> {
    x: &'a [T],
    plan: &'a Plan,
    n: usize,
    q: usize,
    v: &'a mut [T],
}

impl<T: Real> WithSimd for InputTiles<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let Self { x, plan, n, q, v } = self;
        let (h, w, d, pad, tx) = (plan.h, plan.w, plan.d, plan.pad as isize, plan.tx);
        let tb = n * plan.tiles;
        let most = plan.xs.iter().map(|r| r.n).max().unwrap_or(0);
        // Each input row's `d B` along x, 4 strips of `tx` (every run's tiles in order), and
        // after the last row 4 strips of zeros for the padding rows; a row's even and odd cells.
        let mut hrow = vec![T::zero(); 4 * (h + 1) * tx];
        let mut eo = vec![T::zero(); 2 * (most + 1)];
        for img in 0..n {
            let plane = &x[(img * plan.c + q) * h * w..(img * plan.c + q + 1) * h * w];
            for (iy, line) in plane.chunks_exact(w).enumerate() {
                for rx in &plan.xs {
                    let nx = rx.n;
                    let x0 = rx.r as isize - pad;
                    let (e, o) = eo.split_at_mut(most + 1);
                    let (e, o) = (&mut e[..nx + 1], &mut o[..nx + 1]);
                    if d == 1 {
                        deinterleave(line, x0, e, o);
                    } else {
                        gather(Some(line), x0, 2 * d, e);
                        gather(Some(line), x0 + d as isize, 2 * d, o);
                    }
                    // Cells r0..r3 of tile t are e_t, o_t, e_t+1, o_t+1.
                    let cells = [&e[..nx], &o[..nx], &e[1..], &o[1..]];
                    bt_rows(four(&mut hrow[4 * iy * tx + rx.off..], tx, nx), cells);
                }
            }
            let hrow = &hrow[..];
            for ry in &plan.ys {
                for ty in 0..ry.n {
                    let iy0 = (ry.r + 2 * d * ty) as isize - pad;
                    let at = img * plan.tiles + (ry.off + ty) * tx;
                    // Strip j of input row u of the tile row (zeros for a padding row).
                    let strip = |u: usize, j: usize| {
                        let iy = iy0 + (d * u) as isize;
                        let r = if iy >= 0 && (iy as usize) < h { iy as usize } else { h };
                        &hrow[(4 * r + j) * tx..(4 * r + j + 1) * tx]
                    };
                    // Bᵀ along y, for each of the 4 x-transformed positions j: rows ξ = j,
                    // 4 + j, 8 + j, 12 + j of v, at the tile row's tiles.
                    for j in 0..4 {
                        let rows = [strip(0, j), strip(1, j), strip(2, j), strip(3, j)];
                        bt_rows(four(&mut v[j * tb + at..], 4 * tb, tx), rows);
                    }
                }
            }
        }
    }
}

/// The output transform of output channel `r` of image `img` of a block: `Aᵀ M A` for every
/// tile, from `m` (16, Cout, n·tiles) into the (Ho, Wo) plane `y`, each tile's outputs that
/// lie inside the map.
struct OutputTiles<'a, T> {
    m: &'a [T],
    plan: &'a Plan,
    n: usize,
    img: usize,
    r: usize,
    y: &'a mut [T],
}

impl<T: Real> WithSimd for OutputTiles<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let Self { m, plan, n, img, r, y } = self;
        let (d, ho, wo, tx, tb) = (plan.d, plan.ho, plan.wo, plan.tx, n * plan.tiles);
        // s[u][b] (8 strips), then Y[a][b] at strip 2b + a (4 strips), each a tile row long.
        let mut s = vec![T::zero(); 8 * tx];
        let mut out = vec![T::zero(); 4 * tx];
        for ry in &plan.ys {
            for ty in 0..ry.n {
                let at = img * plan.tiles + (ry.off + ty) * tx;
                let mrow = |xi: usize| &m[(xi * plan.cout + r) * tb + at..(xi * plan.cout + r) * tb + at + tx];
                // M A along x: [m0 + m1 + m2, m1 − m2 − m3] for each row u.
                for (u, su) in s.chunks_exact_mut(2 * tx).enumerate() {
                    let (s0, s1) = su.split_at_mut(tx);
                    at_rows(s0, s1, [mrow(4 * u), mrow(4 * u + 1), mrow(4 * u + 2), mrow(4 * u + 3)]);
                }
                // Aᵀ along y.
                for (b, yb) in out.chunks_exact_mut(2 * tx).enumerate() {
                    let (y0, y1) = yb.split_at_mut(tx);
                    let sr = |u: usize| &s[(2 * u + b) * tx..(2 * u + b + 1) * tx];
                    at_rows(y0, y1, [sr(0), sr(1), sr(2), sr(3)]);
                }
                // Tile t of run rx has its output (a, b) at (ry + 2d·ty + d·a, rx + 2d·t + d·b).
                for a in 0..2 {
                    let oy = ry.r + 2 * d * ty + d * a;
                    if oy >= ho {
                        continue;
                    }
                    let line = &mut y[oy * wo..(oy + 1) * wo];
                    if d == 1 {
                        // One run of tiles: its outputs (a, 0) and (a, 1) alternate along the row.
                        let (y0, y1) = (&out[a * tx..(a + 1) * tx], &out[(2 + a) * tx..(3 + a) * tx]);
                        interleave(line, y0, y1);
                        continue;
                    }
                    for rx in &plan.xs {
                        for b in 0..2 {
                            let first = rx.r + d * b;
                            if first >= wo {
                                continue;
                            }
                            let count = (wo - first).div_ceil(2 * d).min(rx.n);
                            let src = &out[(2 * b + a) * tx + rx.off..(2 * b + a) * tx + rx.off + count];
                            write_cells(line, first, 2 * d, src, |c, v| *c = v);
                        }
                    }
                }
            }
        }
    }
}

/// `∂g = Gᵀ Ū G` for the kernels of one output channel: `du` (16, C) into `dw` (C, 3, 3),
/// with `Gᵀ = [[1, ½, ½, 0], [0, ½, −½, 0], [0, ½, ½, 1]]`, as vector operations over the
/// input channels.
struct KernelGrads<'a, T> {
    du: &'a [T],
    dw: &'a mut [T],
    c: usize,
}

impl<T: Real> WithSimd for KernelGrads<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let Self { du, dw, c } = self;
        let half = T::from_f64(0.5);
        let strip = |xi: usize| &du[xi * c..(xi + 1) * c];
        // Gᵀ Ū: rows k of (3, 4) strips, t[4k + j].
        let mut t = vec![T::zero(); 12 * c];
        for j in 0..4 {
            let (u0, u1, u2, u3) = (strip(j), strip(4 + j), strip(8 + j), strip(12 + j));
            let (t0, rest) = t[j * c..].split_at_mut(4 * c);
            let (t1, t2) = rest.split_at_mut(4 * c);
            let (t0, t1, t2) = (&mut t0[..c], &mut t1[..c], &mut t2[..c]);
            let ins = u0.iter().zip(u1).zip(u2.iter().zip(u3));
            for (((a, b), e), ((&x0, &x1), (&x2, &x3))) in t0.iter_mut().zip(t1.iter_mut()).zip(t2.iter_mut()).zip(ins)
            {
                *a = x0 + (x1 + x2) * half;
                *b = (x1 - x2) * half;
                *e = (x1 + x2) * half + x3;
            }
        }
        // (Gᵀ Ū) G: each row k's 3 taps l.
        for k in 0..3 {
            let (r0, r1, r2, r3) = (
                &t[(4 * k) * c..(4 * k + 1) * c],
                &t[(4 * k + 1) * c..(4 * k + 2) * c],
                &t[(4 * k + 2) * c..(4 * k + 3) * c],
                &t[(4 * k + 3) * c..(4 * k + 4) * c],
            );
            for (q, kernel) in dw.chunks_exact_mut(9).enumerate() {
                let (x0, x1, x2, x3) = (r0[q], r1[q], r2[q], r3[q]);
                kernel[3 * k] = x0 + (x1 + x2) * half;
                kernel[3 * k + 1] = (x1 - x2) * half;
                kernel[3 * k + 2] = (x1 + x2) * half + x3;
            }
        }
    }
}

/// The output gradient's transform of output channel `o` of a block's `n` images:
/// `M̄ = A Ȳ Aᵀ` for every tile, `Ȳ` its 2×2 outputs' gradients (0 outside the map), into
/// the 16 rows `m` (16, n·tiles), with `A = [[1, 0], [1, 1], [1, −1], [0, −1]]`.
struct GradTiles<'a, T> {
    dy: &'a [T],
    plan: &'a Plan,
    n: usize,
    o: usize,
    m: &'a mut [T],
}

impl<T: Real> WithSimd for GradTiles<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let Self { dy, plan, n, o, m } = self;
        let (d, ho, wo, tx, tb) = (plan.d, plan.ho, plan.wo, plan.tx, n * plan.tiles);
        // Ȳ[a][b] (4 strips), then s[a][j] = (Ȳ Aᵀ)[a][j] (8 strips), each a tile row long.
        let mut yab = vec![T::zero(); 4 * tx];
        let mut s = vec![T::zero(); 8 * tx];
        for img in 0..n {
            let plane = &dy[(img * plan.cout + o) * ho * wo..(img * plan.cout + o + 1) * ho * wo];
            for ry in &plan.ys {
                for ty in 0..ry.n {
                    let at = img * plan.tiles + (ry.off + ty) * tx;
                    for a in 0..2 {
                        let oy = ry.r + 2 * d * ty + d * a;
                        let line = (oy < ho).then(|| &plane[oy * wo..(oy + 1) * wo]);
                        if let (1, Some(line)) = (d, line) {
                            // One run of tiles: outputs (a, 0) and (a, 1) alternate along the row.
                            let (y0, y1) = yab[2 * a * tx..(2 * a + 2) * tx].split_at_mut(tx);
                            deinterleave(line, 0, y0, y1);
                            continue;
                        }
                        for rx in &plan.xs {
                            for b in 0..2 {
                                let dst = &mut yab[(2 * a + b) * tx + rx.off..(2 * a + b) * tx + rx.off + rx.n];
                                gather(line, (rx.r + d * b) as isize, 2 * d, dst);
                            }
                        }
                    }
                    // Along x: s[a] = [y_a0, y_a0 + y_a1, y_a0 − y_a1, −y_a1].
                    for (a, sa) in s.chunks_exact_mut(4 * tx).enumerate() {
                        let (y0, y1) = (&yab[2 * a * tx..(2 * a + 1) * tx], &yab[(2 * a + 1) * tx..(2 * a + 2) * tx]);
                        a_rows(four(sa, tx, tx), y0, y1);
                    }
                    // Along y: rows ξ = 4i + j of m from s[0][j] and s[1][j].
                    for j in 0..4 {
                        let (s0, s1) = (&s[j * tx..(j + 1) * tx], &s[(4 + j) * tx..(5 + j) * tx]);
                        a_rows(four(&mut m[j * tb + at..], 4 * tb, tx), s0, s1);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{forward, input_grad, weight_grad, MIN_CHANNELS};
    use crate::conv::{ConvParams, Geom};

    /// Deterministic values in [−1, 1).
    fn values(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
            })
            .collect()
    }

    fn geom(c: usize, h: usize, w: usize, pad: usize, d: usize) -> Geom {
        let p = ConvParams { stride: 1, padding: pad, dilation: d };
        let out = |n: usize| n + 2 * pad - 2 * d;
        Geom { c, h, w, kh: 3, kw: 3, p, ho: out(h), wo: out(w) }
    }

    /// The definition, term by term: `y[b][o][oy][ox] = Σ x[b][c][oy − p + d·k][ox − p + d·l] w[o][c][k][l]`.
    fn direct(x: &[f64], w: &[f64], b: usize, g: Geom, cout: usize) -> Vec<f64> {
        let mut y = vec![0.0; b * cout * g.ho * g.wo];
        for n in 0..b {
            for o in 0..cout {
                for oy in 0..g.ho {
                    for ox in 0..g.wo {
                        let mut acc = 0.0;
                        for c in 0..g.c {
                            for k in 0..3 {
                                for l in 0..3 {
                                    let iy = (oy + g.p.dilation * k) as isize - g.p.padding as isize;
                                    let ix = (ox + g.p.dilation * l) as isize - g.p.padding as isize;
                                    if iy >= 0 && ix >= 0 && (iy as usize) < g.h && (ix as usize) < g.w {
                                        acc += x[((n * g.c + c) * g.h + iy as usize) * g.w + ix as usize]
                                            * w[((o * g.c + c) * 3 + k) * 3 + l];
                                    }
                                }
                            }
                        }
                        y[((n * cout + o) * g.ho + oy) * g.wo + ox] = acc;
                    }
                }
            }
        }
        y
    }

    /// The adjoint of [`direct`] in `x`: every output's gradient sent back to the cells it read.
    fn direct_input_grad(dy: &[f64], w: &[f64], b: usize, g: Geom, cout: usize) -> Vec<f64> {
        let mut dx = vec![0.0; b * g.c * g.h * g.w];
        for n in 0..b {
            for o in 0..cout {
                for oy in 0..g.ho {
                    for ox in 0..g.wo {
                        let v = dy[((n * cout + o) * g.ho + oy) * g.wo + ox];
                        for c in 0..g.c {
                            for k in 0..3 {
                                for l in 0..3 {
                                    let iy = (oy + g.p.dilation * k) as isize - g.p.padding as isize;
                                    let ix = (ox + g.p.dilation * l) as isize - g.p.padding as isize;
                                    if iy >= 0 && ix >= 0 && (iy as usize) < g.h && (ix as usize) < g.w {
                                        dx[((n * g.c + c) * g.h + iy as usize) * g.w + ix as usize] +=
                                            v * w[((o * g.c + c) * 3 + k) * 3 + l];
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        dx
    }

    /// The weight gradient of [`direct`]: every output's gradient times each cell it read.
    fn direct_weight_grad(x: &[f64], dy: &[f64], b: usize, g: Geom, cout: usize) -> Vec<f64> {
        let mut dw = vec![0.0; cout * g.c * 9];
        for n in 0..b {
            for o in 0..cout {
                for oy in 0..g.ho {
                    for ox in 0..g.wo {
                        let v = dy[((n * cout + o) * g.ho + oy) * g.wo + ox];
                        for c in 0..g.c {
                            for k in 0..3 {
                                for l in 0..3 {
                                    let iy = (oy + g.p.dilation * k) as isize - g.p.padding as isize;
                                    let ix = (ox + g.p.dilation * l) as isize - g.p.padding as isize;
                                    if iy >= 0 && ix >= 0 && (iy as usize) < g.h && (ix as usize) < g.w {
                                        dw[((o * g.c + c) * 3 + k) * 3 + l] +=
                                            v * x[((n * g.c + c) * g.h + iy as usize) * g.w + ix as usize];
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        dw
    }

    /// The largest difference relative to the largest magnitude of `want`.
    fn rel_err(got: &[f64], want: &[f64]) -> f64 {
        assert_eq!(got.len(), want.len());
        let scale = want.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-300);
        got.iter().zip(want).fold(0f64, |m, (a, b)| m.max((a - b).abs())) / scale
    }

    /// (batch, C, H, W, Cout, padding, dilation): odd and even maps, maps smaller than a
    /// tile's span, padding 0 to 2d, dilations 1 to 3, blocks of several images.
    const CASES: [(usize, usize, usize, usize, usize, usize, usize); 8] = [
        (1, 16, 5, 7, 16, 1, 1),
        (3, 16, 8, 9, 17, 1, 1),
        (2, 17, 6, 6, 16, 0, 1),
        (2, 16, 9, 11, 16, 2, 2),
        (1, 16, 10, 7, 16, 3, 3),
        (1, 16, 7, 8, 16, 4, 2),
        (9, 16, 3, 4, 16, 1, 1),
        (2, 16, 4, 13, 18, 6, 3),
    ];

    #[test]
    fn forward_and_gradients_match_the_definition() -> candle_core::Result<()> {
        for (i, &(b, c, h, w, cout, pad, d)) in CASES.iter().enumerate() {
            assert!(c >= MIN_CHANNELS && cout >= MIN_CHANNELS);
            let g = geom(c, h, w, pad, d);
            let x = values(b * c * h * w, 1 + i as u64);
            let wt = values(cout * c * 9, 100 + i as u64);
            let want = direct(&x, &wt, b, g, cout);
            let e64 = rel_err(&forward(&x, &wt, b, g, cout)?, &want);
            assert!(e64 < 1e-13, "case {i}: f64 forward error {e64:e}");
            // f32 against the f64 definition: rounding only (1.4e-7 to 2.0e-7 of the largest
            // output in these cases, about 1.5 ulp).
            let (x32, w32): (Vec<f32>, Vec<f32>) =
                (x.iter().map(|&v| v as f32).collect(), wt.iter().map(|&v| v as f32).collect());
            let y32: Vec<f64> = forward(&x32, &w32, b, g, cout)?.into_iter().map(f64::from).collect();
            let e32 = rel_err(&y32, &want);
            assert!(e32 < 2e-6, "case {i}: f32 forward error {e32:e}");
            let dy = values(b * cout * g.ho * g.wo, 200 + i as u64);
            for runs in [1, 2] {
                let e = rel_err(&weight_grad(&x, &dy, b, g, cout, runs)?, &direct_weight_grad(&x, &dy, b, g, cout));
                assert!(e < 1e-13, "case {i}: f64 weight gradient error {e:e} in {runs} runs");
            }
            if pad <= 2 * d {
                let want = direct_input_grad(&dy, &wt, b, g, cout);
                let e = rel_err(&input_grad(&dy, &wt, b, g, cout)?, &want);
                assert!(e < 1e-13, "case {i}: f64 input gradient error {e:e}");
            }
        }
        Ok(())
    }
}
