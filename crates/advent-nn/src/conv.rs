//! 2-D convolutions whose backward candle does slowly or wrongly: a dense conv (groups = 1)
//! whose input and weight gradients run through gemm on CPU and whose input gradient is
//! skipped when the input needs none (the image), and a depthwise conv (groups = C, any
//! kernel, stride, padding, dilation) that is one kernel rather than C convs. No bias: add it
//! with a broadcast.
//!
//! Why (re-checked in candle-core 0.11.1):
//! - `Op::Conv2D` backward (`src/backprop.rs`) computes the input gradient with
//!   `conv_transpose2d`, a direct loop on CPU (`cpu_backend/mod.rs`, `ConvTranspose2D`), about
//!   3× slower than the forward's im2col + gemm; it always computes it, and it takes the
//!   transposed conv's output padding from the height only, so a stride-2 conv on a 9×10 map
//!   fails in backward with a shape error.
//! - `Tensor::conv2d_with_algo` (`src/conv.rs`) runs groups > 1 as `chunk` + one conv per
//!   group + `cat`: a depthwise conv over C channels is C tiny convs.
//!
//! How: image by image, our im2col and one gemm (the gemm crate, called through `matmul`
//! with the operands read in place) straight into NCHW; the backward is `Wᵀ · G` and col2im
//! for the input gradient and `G · colsᵀ` accumulated over the images for the weight's
//! (small images side by side, and built transposed for few output channels: the
//! orientations gemm runs fastest, `examples/bench_gemm`). The images run in parallel, a run
//! of them on each thread with its columns in a reused per-thread buffer, so the batch's
//! columns never exist at once and each product stays in cache; with fewer images than
//! threads, each image's output positions are cut into one tile a thread instead. The loops
//! run through advent-simd's dispatch (AVX2 or AVX-512 where the machine has them). On other
//! devices [`conv2d`] is candle's conv2d ([`conv2d_taps`] for shapes where candle's backward
//! fails) and [`depthwise_conv2d`] a composition of shifted strided views (module `pool`'s
//! windows), both differentiable there.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, Layout, Result, Shape, Tensor, TensorId, WithDType};
use std::any::Any;
use std::cell::RefCell;
use std::collections::HashMap;
use std::ops::Range;
use std::sync::Arc;

use rayon::prelude::*;

use crate::cpu::{slice, with_scratch, CpuOut, Real};
use crate::matmul::{gemm, gemm_ld, Mat};
use crate::simd::{vectorized, Simd, WithSimd};

mod winograd;

/// Stride, padding and dilation of a convolution (the same along both axes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvParams {
    /// Step between output positions.
    pub stride: usize,
    /// Zero padding on each side.
    pub padding: usize,
    /// Spacing between kernel taps.
    pub dilation: usize,
}

impl Default for ConvParams {
    fn default() -> Self {
        Self { stride: 1, padding: 0, dilation: 1 }
    }
}

/// The full geometry of one conv: input channels and size, kernel, output size.
#[derive(Clone, Copy, Debug)]
struct Geom {
    c: usize,
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    p: ConvParams,
    ho: usize,
    wo: usize,
}

fn out_len(len: usize, k: usize, p: ConvParams) -> Result<usize> {
    let span = p.dilation * (k - 1) + 1;
    if p.stride == 0 || p.dilation == 0 {
        bail!("conv2d: stride and dilation must be positive ({p:?})")
    }
    if len + 2 * p.padding < span {
        bail!("conv2d: input length {len} with padding {} is smaller than the kernel span {span}", p.padding)
    }
    Ok((len + 2 * p.padding - span) / p.stride + 1)
}

impl Geom {
    fn new(x: &Tensor, kh: usize, kw: usize, p: ConvParams) -> Result<Self> {
        let (_, c, h, w) = x.dims4()?;
        Ok(Self { c, h, w, kh, kw, p, ho: out_len(h, kh, p)?, wo: out_len(w, kw, p)? })
    }

    /// The input cell a tap reads for an output position, if it is not padding.
    #[inline]
    fn src(o: usize, tap: usize, p: ConvParams, len: usize) -> Option<usize> {
        let i = (o * p.stride + tap * p.dilation) as isize - p.padding as isize;
        (i >= 0 && (i as usize) < len).then_some(i as usize)
    }
}

/// Along one axis, for one kernel tap: the output positions `lo..hi` whose input cell is not
/// padding, and the input cell `lo` reads (consecutive outputs read every `stride`-th cell);
/// an empty range, starting at cell 0, where every output's cell is padding.
fn valid(outs: usize, tap: usize, p: ConvParams, len: usize) -> (usize, usize, usize) {
    let (off, s) = (tap * p.dilation, p.stride);
    // Input index of output o: o·s + off − padding.
    let lo = if p.padding > off { (p.padding - off).div_ceil(s) } else { 0 };
    let hi = if len + p.padding > off { (len + p.padding - off).div_ceil(s).min(outs) } else { 0 };
    if lo >= hi {
        // The tap lies wholly in the padding for every output (dilation ≥ the map's size):
        // no output reads it. Say so with an empty range that starts at cell 0, so that no
        // caller slices past the end of the line.
        return (hi, hi, 0);
    }
    (lo, hi, (lo * s + off).saturating_sub(p.padding))
}

/// `Σ a_i b_i` over two slices of one length, in eight interleaved partial sums (added in a
/// fixed order) so that the loop vectorises; a single running sum is one long dependency
/// chain.
fn dot<T: WithDType>(a: &[T], b: &[T]) -> T {
    let mut part = [T::zero(); 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            part[l] += x[l] * y[l];
        }
    }
    let mut acc = T::zero();
    for (&x, &y) in ra.iter().zip(rb) {
        acc += x * y;
    }
    part.iter().fold(acc, |s, &p| s + p)
}

/// `f(d, v)` for each `d` of `dst` and the `dst.len()` cells `v` of `line` from `first` on,
/// every `s`-th. Stride 1 takes a contiguous slice, whose loop vectorises (a `step_by` does
/// not).
#[inline(always)]
fn read_cells<T: Copy, D>(dst: &mut [D], line: &[T], first: usize, s: usize, mut f: impl FnMut(&mut D, T)) {
    if s == 1 {
        let n = dst.len();
        dst.iter_mut().zip(&line[first..first + n]).for_each(|(d, &v)| f(d, v));
    } else {
        dst.iter_mut().zip(line[first..].iter().step_by(s)).for_each(|(d, &v)| f(d, v));
    }
}

/// `f(c, v)` for the `src.len()` cells `c` of `line` from `first` on, every `s`-th, and each
/// `v` of `src` (the adjoint access of [`read_cells`]).
#[inline(always)]
fn write_cells<T, S: Copy>(line: &mut [T], first: usize, s: usize, src: &[S], mut f: impl FnMut(&mut T, S)) {
    if s == 1 {
        line[first..first + src.len()].iter_mut().zip(src).for_each(|(c, &v)| f(c, v));
    } else {
        line[first..].iter_mut().step_by(s).zip(src).for_each(|(c, &v)| f(c, v));
    }
}

fn fast(x: &Tensor, w: &Tensor) -> bool {
    crate::cpu::fast(x) && x.dtype() == w.dtype()
}

/// Dense 2-D convolution, `x` (B, C, H, W) with `weight` (Cout, C, kh, kw) → (B, Cout, Ho, Wo),
/// PyTorch's `F.conv2d(x, weight, None, stride, padding, dilation, groups=1)`. On CPU
/// (f32/f64) its forward and backward are our im2col and gemm kernels ([`Conv2dGemm`]), and
/// the input gradient is left out when `x` depends on no variable (`Tensor::track_op`);
/// elsewhere it is [`conv2d_portable`].
pub fn conv2d(x: &Tensor, weight: &Tensor, p: ConvParams) -> Result<Tensor> {
    let (_, c, _, _) = x.dims4()?;
    let (_, wc, kh, kw) = weight.dims4()?;
    if wc != c {
        bail!("conv2d: weight {:?} expects {wc} input channels, input {:?} has {c}", weight.dims(), x.dims())
    }
    let geom = Geom::new(x, kh, kw, p)?;
    if !fast(x, weight) {
        return conv2d_portable(x, weight, p);
    }
    let cout = weight.dim(0)?;
    let frozen = if weight.is_variable() && winograd::shape_applies(&geom, cout) { frozen(weight)? } else { None };
    x.contiguous()?.apply_op2(&weight.contiguous()?, Conv2dGemm(geom, frozen))
}

/// Transformed weights kept by [`with_frozen_weights`], by the variable they came from.
type FrozenCache = HashMap<TensorId, Arc<dyn Any + Send + Sync>>;

thread_local! {
    static FROZEN: RefCell<Option<FrozenCache>> = const { RefCell::new(None) };
}

/// Runs `f` with this thread's CPU convs keeping what they derive from each weight variable
/// they see (its Winograd transform) until `f` returns, instead of deriving it at every
/// call: for inference over many frames, where it then costs once and not once a frame
/// (one image at a time the transform of ResNet's layer4 weights costs more than the
/// products it saves; docs/BENCHMARKS.md). Nothing else changes: the values are the same as
/// outside. Inside `f` no weight variable may change (no optimiser step, no `Var::set`), or
/// the convs would go on using its old transform. What is kept, 16/9 of each such weight's
/// size (about 75 MB for DeepLabv3+ ResNet-18 in f32), is freed when the outermost scope
/// ends (nested calls share it), also when `f` panics.
pub fn with_frozen_weights<R>(f: impl FnOnce() -> R) -> R {
    /// Ends the scope it opened.
    struct Scope(bool);
    impl Drop for Scope {
        fn drop(&mut self) {
            if self.0 {
                FROZEN.with(|c| *c.borrow_mut() = None);
            }
        }
    }
    let opened = FROZEN.with(|c| {
        let mut c = c.borrow_mut();
        let open = c.is_none();
        if open {
            *c = Some(HashMap::new());
        }
        open
    });
    let _scope = Scope(opened);
    f()
}

/// The kept transform of the weight variable `w` inside a [`with_frozen_weights`] scope
/// (made now if it is the first call with `w`); `None` outside one.
fn frozen(w: &Tensor) -> Result<Option<Arc<dyn Any + Send + Sync>>> {
    FROZEN.with(|c| {
        let mut c = c.borrow_mut();
        let Some(cache) = c.as_mut() else { return Ok(None) };
        if let Some(u) = cache.get(&w.id()) {
            return Ok(Some(u.clone()));
        }
        let u = winograd::transform(w)?;
        cache.insert(w.id(), u.clone());
        Ok(Some(u))
    })
}

/// [`conv2d`] without the CPU backward (what non-CPU devices run): candle's conv2d where its
/// backward works, [`conv2d_taps`] where it would fail (its transposed conv takes the output
/// padding from the height only, `Op::Conv2D` in `backprop.rs`, so the width's must agree).
pub fn conv2d_portable(x: &Tensor, weight: &Tensor, p: ConvParams) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let (_, _, kh, kw) = weight.dims4()?;
    let g = Geom::new(x, kh, kw, p)?;
    // The output padding candle's backward needs along each axis.
    let out_pad =
        |len: usize, o: usize, k: usize| len + 2 * p.padding - ((o - 1) * p.stride + p.dilation * (k - 1) + 1);
    if out_pad(h, g.ho, kh) == out_pad(w, g.wo, kw) {
        x.conv2d(weight, p.padding, p.stride, p.dilation, 1)
    } else {
        conv2d_taps(x, weight, p)
    }
}

/// Dense conv as a sum over the kh·kw kernel taps of `tap(x) · W[:, :, i, j]ᵀ`, each tap a
/// strided view of the zero-padded input: candle ops only, differentiable for any shape.
/// Slow; [`conv2d_portable`] uses it only where candle's own backward would fail.
pub fn conv2d_taps(x: &Tensor, weight: &Tensor, p: ConvParams) -> Result<Tensor> {
    let (b, c, _, _) = x.dims4()?;
    let (cout, wc, kh, kw) = weight.dims4()?;
    if wc != c {
        bail!("conv2d: weight {:?} expects {wc} input channels, input {:?} has {c}", weight.dims(), x.dims())
    }
    let taps = crate::pool::Taps::new(x, (kh, kw), p.stride, p.padding, p.dilation)?;
    let (ho, wo) = (taps.out_h, taps.out_w);
    let mut sum: Option<Tensor> = None;
    for i in 0..kh {
        for j in 0..kw {
            // (B·Ho·Wo, C) · (C, Cout)
            let t = taps.tap(i, j)?.permute((0, 2, 3, 1))?.contiguous()?.reshape((b * ho * wo, c))?;
            let wij = weight.narrow(2, i, 1)?.narrow(3, j, 1)?.reshape((cout, c))?;
            let term = t.matmul(&wij.t()?)?;
            sum = Some(match sum {
                None => term,
                Some(s) => (s + term)?,
            });
        }
    }
    let Some(sum) = sum else { bail!("conv2d: empty kernel") };
    sum.reshape((b, ho, wo, cout))?.permute((0, 3, 1, 2))?.contiguous()
}

impl Geom {
    /// Rows of the columns matrix: C·kh·kw.
    fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }

    /// A 1×1 stride-1 unpadded conv, whose image is its own columns.
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.p.stride == 1 && self.p.padding == 0
    }
}

/// The batch's images `0..n`, cut into contiguous runs processed in parallel, one run a
/// thread (fewer threads, more each, when the batch is smaller than the pool):
/// `f(first image of the run, the run's part of out, threads for each of its products)`,
/// `out` holding `per_image` cells an image. No image's result depends on the others', so
/// the cut does not change any value.
fn in_runs<T: Send>(
    out: &mut [T],
    per_image: usize,
    n: usize,
    f: impl Fn(usize, &mut [T], usize) -> Result<()> + Sync,
) -> Result<()> {
    let threads = rayon::current_num_threads().max(1);
    let runs = n.clamp(1, threads);
    let (len, inner) = (n.div_ceil(runs), (threads / runs).max(1));
    out.par_chunks_mut((len * per_image).max(1)).enumerate().map(|(r, o)| f(r * len, o, inner)).collect()
}

/// One image (C, H, W) → its columns (C·kh·kw, Ho·Wo), every cell written: row (c, i, j),
/// column (oh, ow) holds the cell that tap (i, j) of output (oh, ow) reads, 0 on padding.
/// Only the output positions `at` (row-major (oh, ow) indices) are built, as columns
/// `0..at.len()`; row r starts at `cols[r·ld]` (`ld` ≥ `at.len()`: several images' columns
/// side by side). Rows are filled in parallel when `threads` > 1.
fn im2col<T: WithDType>(x: &[T], g: Geom, cols: &mut [T], ld: usize, at: Range<usize>, threads: usize) {
    if threads > 1 {
        cols.par_chunks_mut(ld).take(g.k()).enumerate().for_each(|(row, out)| {
            vectorized(Im2colRows { x, g, cols: out, ld, at: at.clone(), first_row: row, rows: 1 })
        });
    } else {
        vectorized(Im2colRows { x, g, cols, ld, at, first_row: 0, rows: g.k() });
    }
}

/// Rows `first_row..first_row + rows` of [`im2col`]'s columns, `cols` starting at the first.
struct Im2colRows<'a, T> {
    x: &'a [T],
    g: Geom,
    cols: &'a mut [T],
    ld: usize,
    at: Range<usize>,
    first_row: usize,
    rows: usize,
}

impl<T: WithDType> WithSimd for Im2colRows<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let (g, at) = (self.g, self.at);
        let (kk, hw) = (g.kh * g.kw, g.h * g.w);
        for (r, out) in self.cols.chunks_mut(self.ld).take(self.rows).enumerate() {
            let row = self.first_row + r;
            let (c, i, j) = (row / kk, row % kk / g.kw, row % g.kw);
            let plane = &self.x[c * hw..(c + 1) * hw];
            let (lo, hi, first) = valid(g.wo, j, g.p, g.w);
            let out = &mut out[..at.len()];
            for oh in at.start / g.wo..at.end.div_ceil(g.wo) {
                // The output columns a..e of row oh that are wanted.
                let (a, e) = (at.start.max(oh * g.wo) - oh * g.wo, at.end.min((oh + 1) * g.wo) - oh * g.wo);
                let seg = &mut out[oh * g.wo + a - at.start..oh * g.wo + e - at.start];
                let Some(sh) = Geom::src(oh, i, g.p, g.h) else {
                    seg.fill(T::zero());
                    continue;
                };
                // Of those, the ones whose cell is not padding: l..h (lo ≤ hi, so l ≤ h).
                let (l, h) = (lo.clamp(a, e), hi.clamp(a, e));
                seg[..l - a].fill(T::zero());
                seg[h - a..].fill(T::zero());
                if l < h {
                    let (line, from) = (&plane[sh * g.w..(sh + 1) * g.w], first + (l - lo) * g.p.stride);
                    read_cells(&mut seg[l - a..h - a], line, from, g.p.stride, |d, v| *d = v);
                }
            }
        }
    }
}

/// The adjoint of [`im2col`]: one image's columns (C·kh·kw, Ho·Wo) added into its input
/// gradient (C, H, W), each entry to the cell it was read from. Planes in parallel when
/// `threads` > 1.
fn col2im<T: WithDType>(cols: &[T], g: Geom, dx: &mut [T], threads: usize) {
    let plane = g.h * g.w;
    if threads > 1 {
        dx.par_chunks_mut(plane).enumerate().for_each(|(c, dx)| vectorized(Col2imPlanes { cols, g, dx, first: c }));
    } else {
        vectorized(Col2imPlanes { cols, g, dx, first: 0 });
    }
}

/// Planes `first..` of [`col2im`]'s input gradient, `dx` starting at the first.
struct Col2imPlanes<'a, T> {
    cols: &'a [T],
    g: Geom,
    dx: &'a mut [T],
    first: usize,
}

impl<T: WithDType> WithSimd for Col2imPlanes<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let g = self.g;
        let (kk, howo) = (g.kh * g.kw, g.ho * g.wo);
        for (n, plane) in self.dx.chunks_mut(g.h * g.w).enumerate() {
            let c = self.first + n;
            for q in 0..kk {
                let (i, j) = (q / g.kw, q % g.kw);
                let col = &self.cols[(c * kk + q) * howo..(c * kk + q + 1) * howo];
                let (lo, hi, first) = valid(g.wo, j, g.p, g.w);
                for oh in 0..g.ho {
                    let Some(sh) = Geom::src(oh, i, g.p, g.h) else { continue };
                    let line = &mut plane[sh * g.w..(sh + 1) * g.w];
                    write_cells(line, first, g.p.stride, &col[oh * g.wo + lo..oh * g.wo + hi], |d, v| *d += v);
                }
            }
        }
    }
}

/// The dense conv on CPU: (x (B, C, H, W), w (Cout, C, kh, kw)) → (B, Cout, Ho, Wo). Image by
/// image, the product of the weight (Cout, C·kh·kw) and the image's [`im2col`] columns
/// (C·kh·kw, Ho·Wo) is written straight into the image's NCHW output; images run in parallel,
/// each run of them reusing one columns buffer, so the batch's columns never exist at once.
/// Backward: [`ConvInputGrad`] and [`ConvWeightGrad`], each left out when nothing needs it.
struct Conv2dGemm(Geom, Option<Arc<dyn Any + Send + Sync>>);

impl Conv2dGemm {
    fn run<T: Real>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let g = self.0;
        let (x, w) = (slice::<T>(s1, l1)?, slice::<T>(s2, l2)?);
        let (b, cout, k, howo, chw) = (l1.dims()[0], l2.dims()[0], g.k(), g.ho * g.wo, g.c * g.h * g.w);
        let kept = self.1.as_ref().and_then(|u| u.downcast_ref::<Vec<T>>());
        if kept.is_some() || winograd::applies(&g, cout, b) {
            let y = match kept {
                Some(u) => winograd::forward_transformed(x, u, b, g, cout)?,
                None => winograd::forward(x, w, b, g, cout)?,
            };
            return Ok((T::to_cpu_storage_owned(y), Shape::from((b, cout, g.ho, g.wo))));
        }
        let weight = Mat::rows(w, cout, k);
        let tiles = rayon::current_num_threads() / b.max(1);
        if tiles > 1 && howo >= 2 * TILE_MIN {
            return self.tiled::<T>(x, weight, b, tiles.min(howo / TILE_MIN));
        }
        let mut y = vec![T::zero(); b * cout * howo];
        let block = column_block::<T>(k, howo, COLS_BLOCK_BYTES);
        in_runs(&mut y, cout * howo, b, |first, ys, threads| {
            with_scratch(if g.pointwise() { 0 } else { k * block }, |cols| {
                for (n, yb) in ys.chunks_mut(cout * howo).enumerate() {
                    let xb = &x[(first + n) * chw..(first + n + 1) * chw];
                    if g.pointwise() {
                        gemm(yb, false, weight, Mat::rows(xb, k, howo), threads)?;
                        continue;
                    }
                    for p0 in (0..howo).step_by(block) {
                        let p1 = (p0 + block).min(howo);
                        im2col(xb, g, cols, p1 - p0, p0..p1, threads);
                        gemm_ld(&mut yb[p0..], howo, false, weight, Mat::rows(cols, k, p1 - p0), threads)?;
                    }
                }
                Ok(())
            })
        })?;
        Ok((T::to_cpu_storage_owned(y), Shape::from((b, cout, g.ho, g.wo))))
    }

    /// The forward for fewer images than threads (inference): each image's output positions
    /// cut into `tiles` ranges, each range's columns built and multiplied on its own thread
    /// (no thread waits inside a product; where the map is too small for a tile a thread,
    /// each tile's product takes the threads left over), then the tiles copied into place.
    fn tiled<T: Real>(&self, x: &[T], weight: Mat<'_, T>, b: usize, tiles: usize) -> CpuOut {
        let g = self.0;
        let inner = (rayon::current_num_threads() / (b * tiles).max(1)).max(1);
        let (cout, k, howo, chw) = (weight.rows, g.k(), g.ho * g.wo, g.c * g.h * g.w);
        let width = howo.div_ceil(tiles);
        let range = |t: usize| (t % tiles) * width..((t % tiles + 1) * width).min(howo);
        let mut y = vec![T::zero(); b * cout * howo];
        // Each tile's part of every output row, handed to the tile's task.
        let mut parts: Vec<Vec<&mut [T]>> = (0..b * tiles).map(|_| Vec::with_capacity(cout)).collect();
        for (plane, mut row) in y.chunks_mut(howo).enumerate() {
            let n = plane / cout;
            for part in &mut parts[n * tiles..(n + 1) * tiles] {
                let (cut, rest) = row.split_at_mut(width.min(row.len()));
                part.push(cut);
                row = rest;
            }
        }
        parts.into_par_iter().enumerate().try_for_each(|(t, rows)| -> Result<()> {
            let (xb, at) = (&x[(t / tiles) * chw..(t / tiles + 1) * chw], range(t));
            let (len, pointwise) = (at.len(), g.pointwise());
            if len == 0 {
                return Ok(());
            }
            let block = column_block::<T>(k, len, COLS_BLOCK_BYTES);
            with_scratch(cout * len + if pointwise { 0 } else { k * block }, |buf: &mut [T]| {
                let (out, cols) = buf.split_at_mut(cout * len);
                if pointwise {
                    let rhs = Mat { data: &xb[at.start..], rows: k, cols: len, rs: howo, cs: 1 };
                    gemm(out, false, weight, rhs, inner)?;
                } else {
                    for p0 in (at.start..at.end).step_by(block) {
                        let p1 = (p0 + block).min(at.end);
                        im2col(xb, g, cols, p1 - p0, p0..p1, inner);
                        let dst = &mut out[p0 - at.start..];
                        gemm_ld(dst, len, false, weight, Mat::rows(cols, k, p1 - p0), inner)?;
                    }
                }
                for (row, o) in rows.into_iter().zip(out.chunks(len)) {
                    row.copy_from_slice(o);
                }
                Ok(())
            })
        })?;
        Ok((T::to_cpu_storage_owned(y), Shape::from((b, cout, g.ho, g.wo))))
    }
}

/// The fewest output positions a thread's tile of [`Conv2dGemm::tiled`] has.
const TILE_MIN: usize = 64;

/// Columns matrices up to this size are built whole; larger ones (the stem's: 4.8 MB an
/// image at 128×256 in f32, 14 MB with CE's 9 channels) block by block of output positions,
/// each block's product taken before the next is built, so that gemm reads the columns from
/// cache rather than memory (`examples/bench_resnet_convs`, docs/BENCHMARKS.md).
const COLS_WHOLE_BYTES: usize = 2 << 20;

/// The size of one such block of columns.
const COLS_BLOCK_BYTES: usize = 256 << 10;

/// The weight gradient's blocks are larger: each block's product adds into the whole
/// (Cout, C·kh·kw) sum, which more blocks would read and write more often.
const WEIGHT_GRAD_BLOCK_BYTES: usize = 1 << 20;

/// Output positions per block of columns for `k` rows and `len` positions: all of them up to
/// [`COLS_WHOLE_BYTES`], else about `block_bytes` worth (at least 128 positions).
fn column_block<T>(k: usize, len: usize, block_bytes: usize) -> usize {
    let bytes = k * std::mem::size_of::<T>();
    if bytes * len <= COLS_WHOLE_BYTES {
        len.max(1)
    } else {
        (block_bytes / bytes.max(1)).max(128).min(len)
    }
}

impl CustomOp2 for Conv2dGemm {
    fn name(&self) -> &'static str {
        "advent-conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "conv2d", |T| self.run::<T>(s1, l1, s2, l2))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // Leave out what nothing needs: the image's gradient, a frozen weight's.
        let grad = grad.contiguous()?;
        let dw = if weight.track_op() { Some(x.apply_op2_no_bwd(&grad, &ConvWeightGrad(self.0))?) } else { None };
        let dx = if x.track_op() { Some(grad.apply_op2_no_bwd(weight, &ConvInputGrad(self.0))?) } else { None };
        Ok((dx, dw))
    }
}

/// The input gradient of [`Conv2dGemm`]: (grad (B, Cout, Ho, Wo), w) → (B, C, H, W). Image by
/// image, `Wᵀ · G` (C·kh·kw, Ho·Wo) with the weight read transposed in place, then
/// [`col2im`] into the image's gradient (a pointwise conv's product is that gradient);
/// images in parallel as in the forward.
struct ConvInputGrad(Geom);

impl ConvInputGrad {
    fn run<T: Real>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let g = self.0;
        let (dy, w) = (slice::<T>(s1, l1)?, slice::<T>(s2, l2)?);
        let (b, cout, k, howo, chw) = (l1.dims()[0], l2.dims()[0], g.k(), g.ho * g.wo, g.c * g.h * g.w);
        if winograd::applies_input_grad(&g, cout, b) {
            let dx = winograd::input_grad(dy, w, b, g, cout)?;
            return Ok((T::to_cpu_storage_owned(dx), Shape::from((b, g.c, g.h, g.w))));
        }
        let wt = Mat::rows(w, cout, k).t(); // (C·kh·kw, Cout)
        let mut dx = vec![T::zero(); b * chw];
        in_runs(&mut dx, chw, b, |first, dxs, threads| {
            with_scratch(if g.pointwise() { 0 } else { k * howo }, |cols| {
                for (n, dxb) in dxs.chunks_mut(chw).enumerate() {
                    let gb = Mat::rows(&dy[(first + n) * cout * howo..(first + n + 1) * cout * howo], cout, howo);
                    if g.pointwise() {
                        gemm(dxb, false, wt, gb, threads)?;
                    } else {
                        gemm(cols, false, wt, gb, threads)?;
                        col2im(cols, g, dxb, threads);
                    }
                }
                Ok(())
            })
        })?;
        Ok((T::to_cpu_storage_owned(dx), Shape::from((b, g.c, g.h, g.w))))
    }
}

impl CustomOp2 for ConvInputGrad {
    fn name(&self) -> &'static str {
        "advent-conv2d-input-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "conv2d backward", |T| self.run::<T>(s1, l1, s2, l2))
    }
}

/// How many partial sums the weight gradient's batch is cut into: a constant, not the thread
/// count, so that the order of the sum over images, and with it every bit of the result,
/// is the same on every machine.
const WEIGHT_GRAD_RUNS: usize = 2;

/// The weight gradient's products reduce over at least this many output positions where the
/// batch allows: images with fewer (ResNet's layer3 and 4 at 128×256 have 128) are taken
/// several at a time, side by side, so that the (Cout, C·kh·kw) sum is written once per
/// block rather than once per image.
const WEIGHT_GRAD_MIN_K: usize = 512;

/// Up to this many output channels, [`ConvWeightGrad`] builds the transposed sum.
const WEIGHT_GRAD_TRANSPOSED_COUT: usize = 64;

/// The weight gradient of [`Conv2dGemm`]: (x (B, C, H, W), grad (B, Cout, Ho, Wo)) →
/// (Cout, C, kh, kw), `Σ_b G_b · cols_bᵀ`. The batch is cut into [`WEIGHT_GRAD_RUNS`] runs of
/// images computed in parallel, each accumulating blocks of its images in order into a
/// partial sum (gemm with β = 1, the columns read transposed in place; a block is one image,
/// or a few small ones side by side, [`WEIGHT_GRAD_MIN_K`]; a large image block by block of
/// positions), and the partial sums are added in order. The convs the forward runs through
/// Winograd (stride-1 3×3) take `winograd::weight_grad`, in the same number of fixed runs.
struct ConvWeightGrad(Geom);

impl ConvWeightGrad {
    fn run<T: Real>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let g = self.0;
        let (x, dy) = (slice::<T>(s1, l1)?, slice::<T>(s2, l2)?);
        let (b, cout, k, howo, chw) = (l1.dims()[0], l2.dims()[1], g.k(), g.ho * g.wo, g.c * g.h * g.w);
        if winograd::applies(&g, cout, b) {
            let dw = winograd::weight_grad(x, dy, b, g, cout, WEIGHT_GRAD_RUNS)?;
            return Ok((T::to_cpu_storage_owned(dw), Shape::from((cout, g.c, g.kh, g.kw))));
        }
        let runs = b.clamp(1, WEIGHT_GRAD_RUNS);
        let (len, threads) = (b.div_ceil(runs), (rayon::current_num_threads() / runs).max(1));
        let block = WEIGHT_GRAD_MIN_K.div_ceil(howo).clamp(1, len);
        // Few output channels: the sum is built as dWᵀ, (C·kh·kw, Cout), the orientation gemm
        // runs faster for them (examples/bench_gemm), and transposed once at the end.
        let transposed = cout <= WEIGHT_GRAD_TRANSPOSED_COUT;
        // A large image's columns are built and multiplied block by block of positions, as
        // in the forward (a fixed cut, so the sum's order does not depend on the threads).
        let positions =
            if block == 1 && !g.pointwise() { column_block::<T>(k, howo, WEIGHT_GRAD_BLOCK_BYTES) } else { howo };
        let product = |acc: &mut [T], accumulate: bool, grads: Mat<'_, T>, cols: Mat<'_, T>| {
            if transposed {
                gemm(acc, accumulate, cols, grads.t(), threads)
            } else {
                gemm(acc, accumulate, grads, cols.t(), threads)
            }
        };
        let partial = |r: usize| -> Result<Vec<T>> {
            let mut acc = vec![T::zero(); cout * k];
            let images = r * len..((r + 1) * len).min(b);
            let most = if positions < howo { positions } else { block.min(images.len()) * howo };
            with_scratch((k + cout) * most, |buf: &mut [T]| {
                let (cols, gs) = buf.split_at_mut(k * most);
                for (i, n0) in images.clone().step_by(block).enumerate() {
                    let n1 = (n0 + block).min(images.end);
                    let kb = (n1 - n0) * howo;
                    let grad = |n: usize| &dy[n * cout * howo..(n + 1) * cout * howo];
                    if positions < howo {
                        for (j, p0) in (0..howo).step_by(positions).enumerate() {
                            let p1 = (p0 + positions).min(howo);
                            im2col(&x[n0 * chw..(n0 + 1) * chw], g, cols, p1 - p0, p0..p1, threads);
                            let grads = Mat { data: &grad(n0)[p0..], rows: cout, cols: p1 - p0, rs: howo, cs: 1 };
                            product(&mut acc, i > 0 || j > 0, grads, Mat::rows(cols, k, p1 - p0))?;
                        }
                        continue;
                    }
                    let (lhs, rhs) = if n1 - n0 == 1 && g.pointwise() {
                        (grad(n0), &x[n0 * chw..(n0 + 1) * chw])
                    } else {
                        for n in n0..n1 {
                            im2col(&x[n * chw..(n + 1) * chw], g, &mut cols[(n - n0) * howo..], kb, 0..howo, threads);
                        }
                        if n1 - n0 == 1 {
                            (grad(n0), &cols[..k * kb])
                        } else {
                            // The block's gradients side by side, (Cout, kb).
                            for n in n0..n1 {
                                for (d, s) in gs.chunks_mut(kb).zip(grad(n).chunks(howo)) {
                                    d[(n - n0) * howo..(n - n0 + 1) * howo].copy_from_slice(s);
                                }
                            }
                            (&gs[..cout * kb], &cols[..k * kb])
                        }
                    };
                    product(&mut acc, i > 0, Mat::rows(lhs, cout, kb), Mat::rows(rhs, k, kb))?;
                }
                Ok(acc)
            })
        };
        let parts = (0..runs).into_par_iter().map(partial).collect::<Result<Vec<_>>>()?;
        let mut parts = parts.into_iter();
        let mut dw = parts.next().unwrap_or_else(|| vec![T::zero(); cout * k]);
        for p in parts {
            dw.iter_mut().zip(&p).for_each(|(d, &v)| *d += v);
        }
        if transposed {
            // (C·kh·kw, Cout) → (Cout, C·kh·kw)
            dw = (0..cout * k).map(|i| dw[(i % k) * cout + i / k]).collect();
        }
        Ok((T::to_cpu_storage_owned(dw), Shape::from((cout, g.c, g.kh, g.kw))))
    }
}

impl CustomOp2 for ConvWeightGrad {
    fn name(&self) -> &'static str {
        "advent-conv2d-weight-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "conv2d backward", |T| self.run::<T>(s1, l1, s2, l2))
    }
}

/// Depthwise 2-D convolution, `x` (B, C, H, W) with `weight` (C, 1, kh, kw) → (B, C, Ho, Wo),
/// PyTorch's `F.conv2d(x, weight, None, stride, padding, dilation, groups=C)` (DeepLabv3+'s
/// separable ASPP branches: 3×3 at dilation 12/24/36). On CPU (f32/f64) a kernel with its
/// own backward (the input gradient skipped when `x` needs none); elsewhere
/// [`depthwise_conv2d_portable`].
pub fn depthwise_conv2d(x: &Tensor, weight: &Tensor, p: ConvParams) -> Result<Tensor> {
    let (kh, kw) = check_depthwise(x, weight)?;
    if !fast(x, weight) {
        return depthwise_conv2d_portable(x, weight, p);
    }
    let geom = Geom::new(x, kh, kw, p)?;
    x.contiguous()?.apply_op2(&weight.contiguous()?, Depthwise(geom))
}

/// Depthwise 2-D convolution with a channel multiplier `m`: `x` (B, C, H, W) with `weight`
/// (C·m, 1, kh, kw) → (B, C·m, Ho, Wo), output channel `o` reading input channel `o / m`:
/// PyTorch's `F.conv2d(x, weight, groups=C)` with `m·C` outputs (BiSeNetV2's
/// gather-and-expansion layers use m = 6). The input channels are repeated `m` times in
/// place (an index_select, differentiable everywhere), then [`depthwise_conv2d`]; `m = 1`
/// is [`depthwise_conv2d`] itself.
pub fn depthwise_conv2d_multiplier(x: &Tensor, weight: &Tensor, p: ConvParams) -> Result<Tensor> {
    let (_, c, _, _) = x.dims4()?;
    let (wc, one, _, _) = weight.dims4()?;
    if one != 1 || wc == 0 || wc % c != 0 {
        bail!(
            "depthwise_conv2d_multiplier: weight {:?} should be (C·m, 1, kh, kw) for input {:?}",
            weight.dims(),
            x.dims()
        )
    }
    let m = wc / c;
    if m == 1 {
        return depthwise_conv2d(x, weight, p);
    }
    let index: Vec<u32> = (0..wc as u32).map(|o| o / m as u32).collect();
    let repeated = x.index_select(&Tensor::from_vec(index, wc, x.device())?, 1)?;
    depthwise_conv2d(&repeated, weight, p)
}

fn check_depthwise(x: &Tensor, weight: &Tensor) -> Result<(usize, usize)> {
    let (_, c, _, _) = x.dims4()?;
    let (wc, one, kh, kw) = weight.dims4()?;
    if wc != c || one != 1 {
        bail!("depthwise_conv2d: weight {:?} should be ({c}, 1, kh, kw) for input {:?}", weight.dims(), x.dims())
    }
    Ok((kh, kw))
}

/// [`depthwise_conv2d`] from candle ops only (what non-CPU devices run): the sum over taps of
/// the zero-padded input's strided view at that tap times the tap's per-channel weight.
pub fn depthwise_conv2d_portable(x: &Tensor, weight: &Tensor, p: ConvParams) -> Result<Tensor> {
    let (kh, kw) = check_depthwise(x, weight)?;
    let (_, c, _, _) = x.dims4()?;
    let taps = crate::pool::Taps::new(x, (kh, kw), p.stride, p.padding, p.dilation)?;
    let mut sum: Option<Tensor> = None;
    for i in 0..kh {
        for j in 0..kw {
            let wij = weight.narrow(2, i, 1)?.narrow(3, j, 1)?.reshape((1, c, 1, 1))?;
            let term = taps.tap(i, j)?.broadcast_mul(&wij)?; // (B, C, Ho, Wo)
            sum = Some(match sum {
                None => term,
                Some(s) => (s + term)?,
            });
        }
    }
    sum.ok_or_else(|| candle_core::Error::Msg("depthwise_conv2d: empty kernel".into()))
}

/// The walk the depthwise forward and its input gradient share: an output of `b·C` planes of
/// `out_len` cells, each plane `bc` read from plane `bc` of `a` (`a.len() / (b·C)` cells)
/// and the kernel of channel `bc mod C`; for every output row `oh` and tap `(i, j)` whose
/// input row `sh` is not padding, `f(out plane, a plane, oh, sh, w[i, j], valid(..))`.
fn depthwise_walk<T: WithDType>(
    g: Geom,
    b: usize,
    a: &[T],
    w: &[T],
    out_len: usize,
    f: impl Fn(&mut [T], &[T], usize, usize, T, (usize, usize, usize)) + Sync,
) -> Vec<T> {
    let (kk, a_len) = (g.kh * g.kw, a.len() / (b * g.c).max(1));
    let mut out = vec![T::zero(); b * g.c * out_len];
    out.par_chunks_mut(out_len).enumerate().for_each(|(bc, out)| {
        let plane = &a[bc * a_len..(bc + 1) * a_len];
        let wc = &w[(bc % g.c) * kk..(bc % g.c + 1) * kk];
        vectorized(DepthwisePlane { g, out, plane, wc, f: &f });
    });
    out
}

/// One plane of [`depthwise_walk`], vectorised.
struct DepthwisePlane<'a, T, F> {
    g: Geom,
    out: &'a mut [T],
    plane: &'a [T],
    wc: &'a [T],
    f: &'a F,
}

impl<T: WithDType, F: Fn(&mut [T], &[T], usize, usize, T, (usize, usize, usize))> WithSimd
    for DepthwisePlane<'_, T, F>
{
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let g = self.g;
        for oh in 0..g.ho {
            for i in 0..g.kh {
                let Some(sh) = Geom::src(oh, i, g.p, g.h) else { continue };
                for j in 0..g.kw {
                    (self.f)(self.out, self.plane, oh, sh, self.wc[i * g.kw + j], valid(g.wo, j, g.p, g.w));
                }
            }
        }
    }
}

/// The depthwise conv on CPU: (x (B, C, H, W), w (C, 1, kh, kw)) → (B, C, Ho, Wo).
struct Depthwise(Geom);

impl Depthwise {
    fn run<T: WithDType>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let (g, b) = (self.0, l1.dims()[0]);
        let (x, w) = (slice::<T>(s1, l1)?, slice::<T>(s2, l2)?);
        let out = depthwise_walk(g, b, x, w, g.ho * g.wo, |out, plane, oh, sh, wv, (lo, hi, first)| {
            let line = &plane[sh * g.w..(sh + 1) * g.w];
            read_cells(&mut out[oh * g.wo + lo..oh * g.wo + hi], line, first, g.p.stride, |d, v| *d += wv * v);
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((b, g.c, g.ho, g.wo))))
    }
}

impl CustomOp2 for Depthwise {
    fn name(&self) -> &'static str {
        "advent-depthwise-conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "depthwise_conv2d", |T| self.run::<T>(s1, l1, s2, l2))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dw = if w.track_op() { Some(x.apply_op2_no_bwd(&grad, &DepthwiseWeightGrad(self.0))?) } else { None };
        let dx = if x.track_op() { Some(grad.apply_op2_no_bwd(w, &DepthwiseInputGrad(self.0))?) } else { None };
        Ok((dx, dw))
    }
}

/// The input gradient of [`Depthwise`]: (grad (B, C, Ho, Wo), w) → (B, C, H, W).
struct DepthwiseInputGrad(Geom);

impl DepthwiseInputGrad {
    fn run<T: WithDType>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let (g, b) = (self.0, l1.dims()[0]);
        let (dy, w) = (slice::<T>(s1, l1)?, slice::<T>(s2, l2)?);
        let out = depthwise_walk(g, b, dy, w, g.h * g.w, |dx, dyp, oh, sh, wv, (lo, hi, first)| {
            let src = &dyp[oh * g.wo + lo..oh * g.wo + hi];
            write_cells(&mut dx[sh * g.w..(sh + 1) * g.w], first, g.p.stride, src, |d, v| *d += wv * v);
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((b, g.c, g.h, g.w))))
    }
}

impl CustomOp2 for DepthwiseInputGrad {
    fn name(&self) -> &'static str {
        "advent-depthwise-conv2d-input-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "depthwise_conv2d backward", |T| self.run::<T>(s1, l1, s2, l2))
    }
}

/// The weight gradient of [`Depthwise`]: (x (B, C, H, W), grad (B, C, Ho, Wo)) → (C, 1, kh, kw),
/// summed over the batch in a fixed order.
struct DepthwiseWeightGrad(Geom);

impl DepthwiseWeightGrad {
    fn run<T: WithDType>(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> CpuOut {
        let g = self.0;
        let b = l1.dims()[0];
        let x = slice::<T>(s1, l1)?;
        let dy = slice::<T>(s2, l2)?;
        let (kk, hw, howo) = (g.kh * g.kw, g.h * g.w, g.ho * g.wo);
        let mut out = vec![T::zero(); g.c * kk];
        out.par_chunks_mut(kk).enumerate().for_each(|(c, dw)| {
            for n in 0..b {
                let bc = n * g.c + c;
                let plane = &x[bc * hw..(bc + 1) * hw];
                let dyp = &dy[bc * howo..(bc + 1) * howo];
                for i in 0..g.kh {
                    for j in 0..g.kw {
                        let mut acc = T::zero();
                        for oh in 0..g.ho {
                            let Some(sh) = Geom::src(oh, i, g.p, g.h) else { continue };
                            let line = &plane[sh * g.w..(sh + 1) * g.w];
                            let (lo, hi, first) = valid(g.wo, j, g.p, g.w);
                            let dyr = &dyp[oh * g.wo + lo..oh * g.wo + hi];
                            if g.p.stride == 1 {
                                acc += dot(dyr, &line[first..first + (hi - lo)]);
                            } else {
                                for (&v, &x) in dyr.iter().zip(line[first..].iter().step_by(g.p.stride)) {
                                    acc += v * x;
                                }
                            }
                        }
                        dw[i * g.kw + j] += acc;
                    }
                }
            }
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((g.c, 1, g.kh, g.kw))))
    }
}

impl CustomOp2 for DepthwiseWeightGrad {
    fn name(&self) -> &'static str {
        "advent-depthwise-conv2d-weight-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s1.dtype(), "depthwise_conv2d backward", |T| self.run::<T>(s1, l1, s2, l2))
    }
}
