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
//! How: the forward is our parallel im2col and one batched gemm (candle's matmul) straight
//! into NCHW, on detached tensors, attached to the graph by a custom op whose backward lays
//! the batch side by side, `cols` (C·kh·kw, B·Ho·Wo) and `G` (Cout, B·Ho·Wo), and does
//! `dWᵀ = cols · Gᵀ` and `dX = col2im(Wᵀ · G)`: two gemms for the whole batch, each in the
//! orientation gemm runs fastest (`examples/bench_conv`). On other devices [`conv2d`] is
//! candle's conv2d ([`conv2d_taps`] for shapes where candle's backward fails) and
//! [`depthwise_conv2d`] a composition of shifted strided views (module `pool`'s windows),
//! both differentiable there.

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::cpu::{slice, CpuOut};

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
/// (f32/f64) its backward runs through gemm and leaves out the input gradient when `x`
/// depends on no variable (`Tensor::track_op`); elsewhere it is [`conv2d_portable`].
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
    let y = forward_gemm(&x.detach().contiguous()?, &weight.detach().contiguous()?, geom)?;
    x.apply_op2(weight, Conv2dGemm { geom, y: std::sync::Mutex::new(Some(y)) })
}

/// The forward on CPU: the whole batch's columns (B, C·kh·kw, Ho·Wo) by [`Im2Col`] in
/// parallel (a 1×1 stride-1 unpadded conv reads the input as it is), then one batched gemm
/// with the weight (Cout, C·kh·kw) broadcast over the batch, straight into NCHW. candle's own
/// conv2d does the same product but builds its columns on one thread and then copies its
/// (B, Ho·Wo, Cout) result into NCHW.
fn forward_gemm(x: &Tensor, weight: &Tensor, g: Geom) -> Result<Tensor> {
    let b = x.dim(0)?;
    let cout = weight.dim(0)?;
    let k = g.c * g.kh * g.kw;
    let pointwise = g.kh == 1 && g.kw == 1 && g.p.stride == 1 && g.p.padding == 0;
    let cols = if pointwise {
        x.reshape((b, g.c, g.h * g.w))?
    } else {
        x.apply_op1_no_bwd(&Im2Col { g, batch_cols: false })?.reshape((b, k, g.ho * g.wo))?
    };
    let w = weight.reshape((1, cout, k))?.broadcast_as((b, cout, k))?;
    // (B, Cout, Ho·Wo)
    w.matmul(&cols)?.reshape((b, cout, g.ho, g.wo))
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

/// Attaches candle's forward result to `x` and `weight` with a gemm backward. The result is
/// handed over once, in the forward, and not kept by the graph (only `x` and `weight` are).
struct Conv2dGemm {
    geom: Geom,
    y: std::sync::Mutex<Option<Tensor>>,
}

fn take_out<T: WithDType>(y: &Tensor) -> Result<(CpuStorage, Shape)> {
    Ok((T::to_cpu_storage_owned(y.flatten_all()?.to_vec1::<T>()?), y.shape().clone()))
}

impl CustomOp2 for Conv2dGemm {
    fn name(&self) -> &'static str {
        "advent-conv2d"
    }

    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        let y = self.y.lock().map_err(|_| candle_core::Error::Msg("conv2d: poisoned lock".into()))?.take();
        let Some(y) = y else { bail!("conv2d: the forward result was already taken") };
        float_dispatch!(y.dtype(), "conv2d", |T| take_out::<T>(&y))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = self.geom;
        let (b, cout, ho, wo) = grad.dims4()?;
        let ckk = g.c * g.kh * g.kw;
        let w2 = weight.reshape((cout, ckk))?; // (Cout, C·kh·kw)
        let w2t = w2.t()?; // (C·kh·kw, Cout)
                           // Leave out what nothing needs: the image's gradient, a frozen weight's.
        let (want_dx, want_dw) = (x.track_op(), weight.track_op());
        let x = x.detach().contiguous()?;
        let grad = grad.contiguous()?;
        // dWᵀ = cols · Gᵀ with the whole batch side by side, (C·kh·kw, B·Ho·Wo) · (B·Ho·Wo, Cout),
        // transposed once at the end. gemm runs this tall product with its one long reduction
        // 4× faster than the short, wide G · colsᵀ (`examples/bench_conv`), and one product
        // over the batch writes the (C·kh·kw, Cout) result once instead of once per image
        // (3× faster for ResNet's layer4 at 128×256, where each image has 32 positions).
        let gt = grad.transpose(0, 1)?.contiguous()?.reshape((cout, b * ho * wo))?; // (Cout, B·Ho·Wo)
        let dw = if want_dw {
            let cols = x.apply_op1_no_bwd(&Im2Col { g, batch_cols: true })?; // (C·kh·kw, B·Ho·Wo)
            Some(cols.matmul(&gt.t()?)?.t()?.contiguous()?.reshape(weight.dims())?)
        } else {
            None
        };
        // dX = col2im(Wᵀ · G), one product for the batch, scattered image by image.
        let dx = if want_dx { Some(w2t.matmul(&gt)?.apply_op1_no_bwd(&Col2Im(g))?) } else { None };
        Ok((dx, dw))
    }
}

/// Images (B, C, H, W) → their columns (B·C·kh·kw, Ho·Wo): row (b, c, i, j), column
/// (oh, ow) holds the input cell tap (i, j) of output (oh, ow) of image b reads, 0 on padding.
/// With `batch_cols` the images sit side by side instead, (C·kh·kw, B·Ho·Wo): row (c, i, j),
/// column (b, oh, ow), the left operand of the weight gradient's one gemm over the batch.
struct Im2Col {
    g: Geom,
    batch_cols: bool,
}

impl Im2Col {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.g;
        let x = slice::<T>(s, l)?;
        let (kk, hw, howo) = (g.kh * g.kw, g.h * g.w, g.ho * g.wo);
        let planes = x.len() / hw;
        let rows = planes * kk;
        let images = planes / g.c.max(1);
        let mut out = vec![T::zero(); rows * howo];
        out.par_chunks_mut(howo).enumerate().for_each(|(seg, out)| {
            // Segment (b, c, i, j), or (c, i, j, b) with `batch_cols`: plane b·C + c.
            let (row, b) =
                if self.batch_cols { (seg / images, seg % images) } else { (seg % (g.c * kk), seg / (g.c * kk)) };
            let (plane, i, j) = (b * g.c + row / kk, row % kk / g.kw, row % g.kw);
            let plane = &x[plane * hw..(plane + 1) * hw];
            for oh in 0..g.ho {
                let Some(sh) = Geom::src(oh, i, g.p, g.h) else { continue };
                let line = &plane[sh * g.w..(sh + 1) * g.w];
                let (lo, hi, first) = valid(g.wo, j, g.p, g.w);
                read_cells(&mut out[oh * g.wo + lo..oh * g.wo + hi], line, first, g.p.stride, |d, v| *d = v);
            }
        });
        let shape = if self.batch_cols { Shape::from((g.c * kk, images * howo)) } else { Shape::from((rows, howo)) };
        Ok((T::to_cpu_storage_owned(out), shape))
    }
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "advent-im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "im2col", |T| self.run::<T>(s, l))
    }
}

/// Columns with the images side by side (C·kh·kw, B·Ho·Wo) → the input gradient
/// (B, C, H, W): each entry added to the input cell it was read from (the adjoint of
/// [`Im2Col`] with `batch_cols`).
struct Col2Im(Geom);

impl Col2Im {
    fn run<T: WithDType>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let cols = slice::<T>(s, l)?;
        let (kk, hw, howo) = (g.kh * g.kw, g.h * g.w, g.ho * g.wo);
        let images = cols.len() / (g.c * kk * howo).max(1);
        let mut out = vec![T::zero(); images * g.c * hw];
        out.par_chunks_mut(hw).enumerate().for_each(|(plane_idx, plane)| {
            let (b, c) = (plane_idx / g.c, plane_idx % g.c);
            for q in 0..kk {
                let (i, j) = (q / g.kw, q % g.kw);
                // Row (c, i, j), the segment of image b.
                let at = ((c * kk + q) * images + b) * howo;
                let col = &cols[at..at + howo];
                for oh in 0..g.ho {
                    let Some(sh) = Geom::src(oh, i, g.p, g.h) else { continue };
                    let line = &mut plane[sh * g.w..(sh + 1) * g.w];
                    let (lo, hi, first) = valid(g.wo, j, g.p, g.w);
                    write_cells(line, first, g.p.stride, &col[oh * g.wo + lo..oh * g.wo + hi], |d, v| *d += v);
                }
            }
        });
        Ok((T::to_cpu_storage_owned(out), Shape::from((images, g.c, g.h, g.w))))
    }
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "advent-col2im"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "col2im", |T| self.run::<T>(s, l))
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
        for oh in 0..g.ho {
            for i in 0..g.kh {
                let Some(sh) = Geom::src(oh, i, g.p, g.h) else { continue };
                for j in 0..g.kw {
                    f(out, plane, oh, sh, wc[i * g.kw + j], valid(g.wo, j, g.p, g.w));
                }
            }
        }
    });
    out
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
