//! 2-D pooling with PyTorch's semantics and correct gradients, built only from candle's own
//! differentiable ops (so it runs wherever candle runs): max pooling with any kernel, stride
//! and padding (with indices), max unpooling, average pooling with `count_include_pad = true`,
//! global average pooling, and adaptive average pooling to any output size up to the input's
//! (PyTorch's window rule). Max pooling also has PyTorch's `ceil_mode` ([`max_pool2d_ceil`]);
//! nothing here has dilation.
//!
//! Why not candle's pools (re-checked in candle-core 0.11.1, `src/backprop.rs`,
//! `Tensor::backward`):
//! - `Op::MaxPool2D` / `Op::AvgPool2D` bail with "backward not supported ... if ksize != stride"
//!   (upstream issue #1593), so ResNet's 3×3/s2/p1 stem pool cannot be trained; candle's pools
//!   also take no padding.
//! - `Op::MaxPool2D` with kernel = stride multiplies the upsampled gradient by
//!   `mask.avg_pool2d(k)`, i.e. by (number of maxima)/(k·k) where it means to divide by the
//!   number of maxima: a single maximum gets 1/(k·k) of its gradient, silently.
//!
//! How: the (zero- or −∞-padded) input is laid out as `(…, nh, s, nw, s)` so that each of the
//! k·k window slots is a strided view `(…, Ho, Wo)` without a copy. Max pooling scans the
//! slots (detached) for the first strict maximum in row-major window order, as PyTorch's
//! kernels do, and records its flat index into the unpadded `H·W` plane; the values are then a
//! `gather` of the input at those indices, whose backward (`scatter_add`) sends each output's
//! gradient to exactly its arg-max, like PyTorch. Padded cells can never win: they are −∞ and
//! padding is at most half the kernel (PyTorch's own precondition).
//!
//! On CPU (f32/f64) the arg-max scan and the average pool run as kernels in the crate's
//! `cpu` module (3–10× faster than the strided candle ops); the `*_portable` functions are
//! the compositions every other device runs, and the tests check both.

use candle_core::{bail, DType, Result, Tensor, D};

use crate::cpu;

/// Output length along one axis: PyTorch's `floor((len + 2p − k) / s) + 1` (no ceil mode).
fn out_len(len: usize, kernel: usize, stride: usize, padding: usize) -> Result<usize> {
    if kernel == 0 || stride == 0 {
        bail!("pooling: kernel ({kernel}) and stride ({stride}) must be positive")
    }
    if 2 * padding > kernel {
        bail!("pooling: padding {padding} must be at most half the kernel {kernel} (as in PyTorch)")
    }
    if len + 2 * padding < kernel {
        bail!("pooling: input length {len} + 2·{padding} is smaller than the kernel {kernel}")
    }
    Ok((len + 2 * padding - kernel) / stride + 1)
}

/// Pads (or crops at the end) dimension `dim` of `x` so that it has `padding` cells of `value`
/// before the data and exactly `target` cells in all.
fn pad_to(x: &Tensor, dim: usize, padding: usize, target: usize, value: f64) -> Result<Tensor> {
    let len = x.dim(dim)?;
    let (x, right) = if padding + len >= target {
        (x.narrow(dim, 0, target - padding)?, 0)
    } else {
        (x.clone(), target - padding - len)
    };
    if value == 0.0 {
        return x.pad_with_zeros(dim, padding, right);
    }
    let mut parts = Vec::with_capacity(3);
    let block = |n: usize| -> Result<Tensor> {
        let mut dims = x.dims().to_vec();
        dims[dim] = n;
        Tensor::zeros(dims, x.dtype(), x.device())?.affine(0.0, value)
    };
    if padding > 0 {
        parts.push(block(padding)?);
    }
    parts.push(x.clone());
    if right > 0 {
        parts.push(block(right)?);
    }
    Tensor::cat(&parts, dim)
}

/// The kh·kw taps of a sliding window (pooling, or a depthwise conv) over the last two
/// dimensions of a tensor `(…, H, W)`: tap `(i, j)` of every window, as a strided view.
pub(crate) struct Taps {
    /// `(…, nh, s, nw, s)`: the padded input, so that every tap is a strided view.
    grid: Tensor,
    kh: usize,
    kw: usize,
    stride: usize,
    dilation: usize,
    /// Output height.
    pub out_h: usize,
    /// Output width.
    pub out_w: usize,
}

impl Taps {
    /// Taps over `x` padded with zeros.
    pub(crate) fn new(
        x: &Tensor,
        kernel: (usize, usize),
        stride: usize,
        padding: usize,
        dilation: usize,
    ) -> Result<Self> {
        Self::with_value(x, kernel, stride, padding, dilation, 0.0)
    }

    /// Taps over `x` padded with `value`.
    fn with_value(
        x: &Tensor,
        (kh, kw): (usize, usize),
        stride: usize,
        padding: usize,
        dilation: usize,
        value: f64,
    ) -> Result<Self> {
        let rank = x.rank();
        if rank < 2 {
            bail!("sliding window: input of rank {rank} has no spatial dimensions")
        }
        if kh == 0 || kw == 0 || stride == 0 || dilation == 0 {
            bail!("sliding window: kernel {kh}×{kw}, stride {stride} and dilation {dilation} must be positive")
        }
        let (h, w) = (x.dim(rank - 2)?, x.dim(rank - 1)?);
        let out = |len: usize, k: usize| -> Result<usize> {
            let span = dilation * (k - 1) + 1;
            if len + 2 * padding < span {
                bail!("sliding window: input length {len} + 2·{padding} is smaller than the kernel span {span}")
            }
            Ok((len + 2 * padding - span) / stride + 1)
        };
        let (out_h, out_w) = (out(h, kh)?, out(w, kw)?);
        // Tap i reads rows i·d, i·d + s, …: blocks (i·d)/s .. (i·d)/s + Ho of the grid.
        let (nh, nw) = (out_h + dilation * (kh - 1) / stride, out_w + dilation * (kw - 1) / stride);
        let x = pad_to(x, rank - 2, padding, nh * stride, value)?;
        let x = pad_to(&x, rank - 1, padding, nw * stride, value)?;
        let mut dims = x.dims()[..rank - 2].to_vec();
        dims.extend_from_slice(&[nh, stride, nw, stride]);
        let grid = x.contiguous()?.reshape(dims)?;
        Ok(Self { grid, kh, kw, stride, dilation, out_h, out_w })
    }

    /// Tap `(i, j)` of every window, `(…, Ho, Wo)`, a view of the grid.
    pub(crate) fn tap(&self, i: usize, j: usize) -> Result<Tensor> {
        let r = self.grid.rank();
        let (s, di, dj) = (self.stride, i * self.dilation, j * self.dilation);
        self.grid
            .narrow(r - 4, di / s, self.out_h)?
            .narrow(r - 3, di % s, 1)?
            .narrow(r - 2, dj / s, self.out_w)?
            .narrow(r - 1, dj % s, 1)?
            .squeeze(r - 1)?
            .squeeze(r - 3)
    }

    /// All taps in row-major order.
    fn taps(&self) -> impl Iterator<Item = (usize, usize)> {
        let (kh, kw) = (self.kh, self.kw);
        (0..kh * kw).map(move |q| (q / kw, q % kw))
    }
}

/// The taps of a square pooling window, with PyTorch's checks on its geometry.
fn windows(x: &Tensor, kernel: usize, stride: usize, padding: usize, value: f64) -> Result<Taps> {
    let rank = x.rank();
    if rank < 2 {
        bail!("pooling: input of rank {rank} has no spatial dimensions")
    }
    out_len(x.dim(rank - 2)?, kernel, stride, padding)?;
    out_len(x.dim(rank - 1)?, kernel, stride, padding)?;
    Taps::with_value(x, (kernel, kernel), stride, padding, 1, value)
}

/// Max pooling over `(B, C, H, W)` with a square `kernel`, `stride` and `padding`, PyTorch's
/// `F.max_pool2d` (padded cells never win). Differentiable: each output's gradient goes to its
/// arg-max (the first one in row-major window order on ties).
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    Ok(max_pool2d_with_indices(x, kernel, stride, padding)?.0)
}

/// PyTorch's output length in `ceil_mode`: `ceil((len + 2p − k) / s) + 1`, one less when the
/// last window would start past the input and its left padding (ATen's `pooling_output_shape`).
pub fn ceil_out_len(len: usize, kernel: usize, stride: usize, padding: usize) -> Result<usize> {
    out_len(len, kernel, stride, padding)?;
    let mut n = (len + 2 * padding - kernel).div_ceil(stride) + 1;
    if (n - 1) * stride >= len + padding {
        n -= 1;
    }
    Ok(n)
}

/// [`max_pool2d`] in PyTorch's `ceil_mode = True` (BASeg's stem pool): the last window of an
/// axis may run past the right padding, over cells that never win. Done as [`max_pool2d`] on the
/// input extended by −∞ rows and columns at the bottom and right, so gradients reach only real
/// cells.
pub fn max_pool2d_ceil(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    // The cells past the input (beyond `padding`) that the last window of an axis reads.
    let extra = |len: usize| -> Result<usize> {
        let n = ceil_out_len(len, kernel, stride, padding)?;
        Ok(((n - 1) * stride + kernel).saturating_sub(len + 2 * padding))
    };
    let (eh, ew) = (extra(h)?, extra(w)?);
    let mut y = x.clone();
    if eh > 0 {
        let fill = Tensor::full(f32::NEG_INFINITY, (b, c, eh, w), x.device())?.to_dtype(x.dtype())?;
        y = Tensor::cat(&[&y, &fill], 2)?;
    }
    if ew > 0 {
        let fill = Tensor::full(f32::NEG_INFINITY, (b, c, h + eh, ew), x.device())?.to_dtype(x.dtype())?;
        y = Tensor::cat(&[&y, &fill], 3)?;
    }
    max_pool2d(&y, kernel, stride, padding)
}

/// Max pooling that also returns, like `F.max_pool2d(.., return_indices=True)`, the flat index
/// `h·W + w` of each maximum in its `H·W` input plane: `(values, indices)`, both
/// `(B, C, Ho, Wo)`, the indices u32. Feed them to [`max_unpool2d`]. On CPU (f32/f64) the
/// indices come from a kernel, elsewhere from [`max_pool2d_with_indices_portable`]'s scan.
pub fn max_pool2d_with_indices(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<(Tensor, Tensor)> {
    if !cpu::fast(x) {
        return max_pool2d_with_indices_portable(x, kernel, stride, padding);
    }
    let geom = geometry(x, kernel, stride, padding)?;
    let indices = x.detach().contiguous()?.apply_op1_no_bwd(&cpu::MaxPoolIndices(geom))?;
    Ok((gather_plane(x, &indices)?, indices))
}

/// [`max_pool2d_with_indices`] from candle ops only (what non-CPU devices run): a detached
/// scan over the k·k window slots, then the same gather.
pub fn max_pool2d_with_indices_portable(
    x: &Tensor,
    kernel: usize,
    stride: usize,
    padding: usize,
) -> Result<(Tensor, Tensor)> {
    let (b, c, h, w) = x.dims4()?;
    let dev = x.device();
    let values = windows(&x.detach(), kernel, stride, padding, f64::NEG_INFINITY)?;
    let (ho, wo) = (values.out_h, values.out_w);
    // (H, W): the flat index of every input cell; the padding around it is never selected.
    let plane = Tensor::arange(0u32, (h * w) as u32, dev)?.reshape((h, w))?;
    let places = windows(&plane, kernel, stride, padding, 0.0)?;
    let mut best: Option<(Tensor, Tensor)> = None;
    for (di, dj) in values.taps() {
        let v = values.tap(di, dj)?; // (B, C, Ho, Wo)
        let i = places.tap(di, dj)?.broadcast_as((b, c, ho, wo))?;
        best = Some(match best {
            None => (v.contiguous()?, i.contiguous()?),
            Some((bv, bi)) => {
                // Strictly greater: the first maximum keeps its place, as in PyTorch.
                let wins = v.gt(&bv)?;
                (wins.where_cond(&v, &bv)?, wins.where_cond(&i, &bi)?)
            }
        });
    }
    let Some((_, indices)) = best else { bail!("max_pool2d: empty kernel") };
    Ok((gather_plane(x, &indices)?, indices))
}

/// The values of `x` (B, C, H, W) at flat plane indices (B, C, Ho, Wo), differentiable: the
/// backward of `gather` is a `scatter_add`, one gradient to each arg-max.
fn gather_plane(x: &Tensor, indices: &Tensor) -> Result<Tensor> {
    let (b, c, ho, wo) = indices.dims4()?;
    let flat = x.flatten_from(2)?.contiguous()?; // (B, C, H·W)
    flat.gather(&indices.flatten_from(2)?.contiguous()?, 2)?.reshape((b, c, ho, wo))
}

/// The checked geometry of a pooling of `x` (B, C, H, W).
fn geometry(x: &Tensor, k: usize, s: usize, p: usize) -> Result<cpu::PoolGeom> {
    let (_, _, h, w) = x.dims4()?;
    Ok(cpu::PoolGeom { k, s, p, h, w, ho: out_len(h, k, s, p)?, wo: out_len(w, k, s, p)? })
}

/// Max unpooling, PyTorch's `F.max_unpool2d(x, indices, output_size=(h, w))`: a zero
/// `(B, C, h, w)` tensor with each value of `x` `(B, C, Ho, Wo)` written at its flat index
/// `indices` (u32, as [`max_pool2d_with_indices`] returns them). Differentiable in `x`: the
/// gradient of each value is the output gradient at its index (a gather). Where two windows
/// share a maximum (overlapping windows) one write wins, as in PyTorch.
pub fn max_unpool2d(x: &Tensor, indices: &Tensor, out_hw: (usize, usize)) -> Result<Tensor> {
    let (b, c, _, _) = x.dims4()?;
    if indices.dims() != x.dims() {
        bail!("max_unpool2d: indices {:?} and values {:?} differ in shape", indices.dims(), x.dims())
    }
    if indices.dtype() != DType::U32 {
        bail!("max_unpool2d: indices must be u32, are {:?}", indices.dtype())
    }
    let (h, w) = out_hw;
    let zeros = Tensor::zeros((b, c, h * w), x.dtype(), x.device())?;
    let src = x.flatten_from(2)?.contiguous()?; // (B, C, Ho·Wo)
    let idx = indices.flatten_from(2)?.contiguous()?;
    zeros.scatter(&idx, &src, 2)?.reshape((b, c, h, w))
}

/// Average pooling over `(B, C, H, W)` with a square `kernel`, `stride` and zero `padding`,
/// PyTorch's `F.avg_pool2d` default `count_include_pad = True`: every window is divided by
/// k·k, padded zeros included. Differentiable (kernel ≠ stride too). A kernel with its own
/// backward on CPU (f32/f64), [`avg_pool2d_portable`] elsewhere.
pub fn avg_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    if !cpu::fast(x) {
        return avg_pool2d_portable(x, kernel, stride, padding);
    }
    let geom = geometry(x, kernel, stride, padding)?;
    x.contiguous()?.apply_op1(cpu::AvgPool(geom))
}

/// [`avg_pool2d`] from candle ops only (what non-CPU devices run): the sum of the k·k window
/// slots of the zero-padded input, / k².
pub fn avg_pool2d_portable(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    x.dims4()?;
    let windows = windows(x, kernel, stride, padding, 0.0)?;
    let mut sum: Option<Tensor> = None;
    for (di, dj) in windows.taps() {
        let v = windows.tap(di, dj)?; // (B, C, Ho, Wo)
        sum = Some(match sum {
            None => v,
            Some(s) => (s + v)?,
        });
    }
    let Some(sum) = sum else { bail!("avg_pool2d: empty kernel") };
    sum.affine(1.0 / (kernel * kernel) as f64, 0.0)
}

/// Global average pooling: `(B, C, H, W)` → `(B, C, 1, 1)`, the mean over each plane
/// (DeepLabv3+'s image-pooling branch).
pub fn global_avg_pool2d(x: &Tensor) -> Result<Tensor> {
    x.dims4()?;
    x.mean_keepdim(D::Minus1)?.mean_keepdim(D::Minus2)
}

/// The `(out, in)` averaging matrix of PyTorch's adaptive average pooling along one axis
/// (row-major, f64): output cell `i` averages input cells `floor(i·in/out)` up to
/// `ceil((i + 1)·in/out)` (exclusive), so windows may overlap when `out` does not divide `in`
/// (ATen's `start_index` and `end_index` in `AdaptiveAveragePooling.cpp`).
pub fn adaptive_avg_weights(in_len: usize, out_len: usize) -> Vec<f64> {
    let mut m = vec![0.0; out_len * in_len];
    for i in 0..out_len {
        let start = i * in_len / out_len;
        let end = ((i + 1) * in_len).div_ceil(out_len);
        for j in start..end {
            m[i * in_len + j] = 1.0 / (end - start) as f64;
        }
    }
    m
}

/// Adaptive average pooling of `x` `(B, C, H, W)` to `(B, C, out_h, out_w)`, PyTorch's
/// `F.adaptive_avg_pool2d(x, (out_h, out_w))` (TopFormer's pyramid pooling): each output cell
/// the mean of its window ([`adaptive_avg_weights`] per axis; a window is a rectangle, so the
/// mean is separable). Two matmuls, differentiable on every device; an axis whose size does
/// not change is left as is. Because the matmuls multiply every cell by every weight, one
/// infinite input gives NaN over its whole row and column of the output (PyTorch keeps it to
/// the windows that hold it); finite inputs are exact.
pub fn adaptive_avg_pool2d(x: &Tensor, (out_h, out_w): (usize, usize)) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    if out_h == 0 || out_w == 0 || out_h > h || out_w > w {
        bail!("adaptive_avg_pool2d: cannot pool {h}×{w} to {out_h}×{out_w} (an output larger than the input is not supported)")
    }
    let rows = (out_h != h).then(|| adaptive_avg_weights(h, out_h));
    let cols = (out_w != w).then(|| adaptive_avg_weights(w, out_w));
    crate::resize::separable(x, (out_h, rows), (out_w, cols))
}
