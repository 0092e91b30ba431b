//! Differentiable resizing of `(B, C, H, W)` maps: bilinear to any size with PyTorch's
//! `F.interpolate(mode="bilinear", antialias=False)` semantics (both `align_corners`
//! conventions), 1-D linear resizing of `(B, C, L)` ([`resize_linear`]), and nearest upsampling
//! by integer factors whose gradient accumulates. It does not do antialiasing, bicubic or area
//! modes.
//!
//! Why not candle's (re-checked in candle-core 0.11.1, `src/backprop.rs`,
//! `Tensor::backward`):
//! - `Op::UpsampleBilinear2D` bails "backward not supported for upsample_bilinear2d".
//! - `Op::UpsampleNearest2D` assigns `*sum_grad = conv_sum` instead of adding, so a gradient
//!   that already reached the input from another use is lost, silently (open PR #3507); it
//!   also bails on unequal height and width factors.
//!
//! How: bilinear interpolation is separable and linear, `Y = Mh · X · Mwᵀ` with fixed
//! interpolation matrices `Mh (Ho, H)` and `Mw (Wo, W)` built on the host; two matmuls give
//! the forward and candle's matmul backward gives the gradient, on every device; on CPU a
//! kernel applies the same two taps per axis directly, with its own backward. Nearest
//! upsampling is a CPU kernel with its own backward, or elsewhere a broadcast of
//! `(B, C, H, 1, W, 1)` to `(B, C, H, fh, W, fw)`, whose backward is a sum.

use candle_core::{bail, Result, Tensor};

/// The two taps of 1-D linear interpolation from `in_len` to `out_len` samples, one
/// `(i0, i1, 1 − λ, λ)` per output sample, as PyTorch computes source coordinates
/// (`area_pixel_compute_source_index` in ATen's `UpSample.h`): with `align_corners = false`,
/// `src = (dst + 0.5) · in/out − 0.5` clamped below at 0; with `align_corners = true`,
/// `src = dst · (in − 1)/(out − 1)` (0 when `out = 1`); `i0 = floor(src)`, `i1 = i0 + 1`
/// except at the last sample, `λ = src − i0`.
pub fn linear_taps(in_len: usize, out_len: usize, align_corners: bool) -> Vec<(usize, usize, f64, f64)> {
    (0..out_len)
        .map(|dst| {
            let src = if align_corners {
                if out_len > 1 {
                    dst as f64 * (in_len - 1) as f64 / (out_len - 1) as f64
                } else {
                    0.0
                }
            } else {
                ((dst as f64 + 0.5) * in_len as f64 / out_len as f64 - 0.5).max(0.0)
            };
            let i0 = (src.floor() as usize).min(in_len - 1);
            let i1 = (i0 + 1).min(in_len - 1);
            let lambda = src - i0 as f64;
            (i0, i1, 1.0 - lambda, lambda)
        })
        .collect()
}

/// The `(out, in)` matrix of 1-D linear interpolation (row-major, f64): row `dst` holds the
/// weights of [`linear_taps`].
pub fn linear_weights(in_len: usize, out_len: usize, align_corners: bool) -> Vec<f64> {
    let mut m = vec![0.0; out_len * in_len];
    for (dst, (i0, i1, w0, w1)) in linear_taps(in_len, out_len, align_corners).into_iter().enumerate() {
        m[dst * in_len + i0] += w0;
        m[dst * in_len + i1] += w1;
    }
    m
}

/// Bilinear resize of `x` `(B, C, H, W)` to `(B, C, out_h, out_w)`, PyTorch's
/// `F.interpolate(x, size=(out_h, out_w), mode="bilinear", align_corners=..)`.
/// Use `align_corners = false` for `F.interpolate`'s default (DeepLabv3+'s ASPP pooling),
/// `true` for `nn.UpsamplingBilinear2d` (smp's DeepLabv3+ decoder and head upsampling).
/// Differentiable. On CPU (f32/f64) a two-tap kernel with its own backward; elsewhere
/// [`resize_bilinear_portable`].
pub fn resize_bilinear(x: &Tensor, out: (usize, usize), align_corners: bool) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    check_sizes((h, w), out)?;
    if !crate::cpu::fast(x) {
        return resize_bilinear_portable(x, out, align_corners);
    }
    let op = crate::cpu::Bilinear {
        rows: linear_taps(h, out.0, align_corners),
        cols: linear_taps(w, out.1, align_corners),
        h,
        w,
    };
    x.contiguous()?.apply_op1(op)
}

fn check_sizes((h, w): (usize, usize), (out_h, out_w): (usize, usize)) -> Result<()> {
    if out_h == 0 || out_w == 0 || h == 0 || w == 0 {
        bail!("resize_bilinear: cannot resize {h}×{w} to {out_h}×{out_w}")
    }
    Ok(())
}

/// [`resize_bilinear`] from candle ops only (what non-CPU devices run): `Mh · X · Mwᵀ` by two
/// matmuls; an axis whose size does not change is left as is.
pub fn resize_bilinear_portable(x: &Tensor, (out_h, out_w): (usize, usize), align_corners: bool) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    check_sizes((h, w), (out_h, out_w))?;
    let rows = (out_h != h).then(|| linear_weights(h, out_h, align_corners));
    let cols = (out_w != w).then(|| linear_weights(w, out_w, align_corners));
    separable(x, (out_h, rows), (out_w, cols))
}

/// `Mh · X · Mwᵀ` for every plane of `x` (B, C, H, W), the matrices given row-major (f64) as
/// `(Ho, Some(Mh (Ho, H)))` and `(Wo, Some(Mw (Wo, W)))`; `None` leaves that axis as it is
/// (then its size must not change). Two matmuls, differentiable on every device: the linear
/// resampling behind bilinear resizing and adaptive average pooling.
pub(crate) fn separable(
    x: &Tensor,
    (out_h, rows): (usize, Option<Vec<f64>>),
    (out_w, cols): (usize, Option<Vec<f64>>),
) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let matrix = |m: Vec<f64>, n_out: usize, n_in: usize| -> Result<Tensor> {
        Tensor::from_vec(m, (n_out, n_in), x.device())?.to_dtype(x.dtype())
    };
    let n = b * c;
    // (N, H, W)
    let x = x.reshape((n, h, w))?;
    // Along H: Mh (Ho, H) copied per image (small) times X (N, H, W) → (N, Ho, W), a batched
    // gemm with no transposed copy of the data.
    let x = match rows {
        Some(m) => {
            let mh = matrix(m, out_h, h)?.unsqueeze(0)?.broadcast_as((n, out_h, h))?.contiguous()?;
            mh.matmul(&x.contiguous()?)?
        }
        None => x,
    };
    // Along W: (N·Ho, W) · Mwᵀ (W, Wo) → (N·Ho, Wo), one gemm.
    let x = match cols {
        Some(m) => x.contiguous()?.reshape((n * out_h, w))?.matmul(&matrix(m, out_w, w)?.t()?)?,
        None => x,
    };
    x.reshape((b, c, out_h, out_w))
}

/// Linear resize of `x` `(B, C, L)` to `(B, C, out)`, PyTorch's
/// `F.interpolate(x, size=out, mode="linear", align_corners=..)` (SeaFormer's positional
/// embeddings): `X · Mᵀ` with the matrix of [`linear_weights`]. Differentiable on every device.
pub fn resize_linear(x: &Tensor, out: usize, align_corners: bool) -> Result<Tensor> {
    let (b, c, l) = x.dims3()?;
    if out == 0 || l == 0 {
        bail!("resize_linear: cannot resize {l} samples to {out}")
    }
    if out == l {
        return Ok(x.clone());
    }
    let m = Tensor::from_vec(linear_weights(l, out, align_corners), (out, l), x.device())?.to_dtype(x.dtype())?;
    x.contiguous()?.reshape((b * c, l))?.matmul(&m.t()?)?.reshape((b, c, out))
}

/// Nearest upsampling of `x` `(B, C, H, W)` by integer factors to `(B, C, fh·H, fw·W)`,
/// PyTorch's `F.interpolate(x, scale_factor=(fh, fw), mode="nearest")`. Its gradient is the
/// sum over each `fh × fw` block and adds to gradients from other uses of `x`. A kernel with
/// its own backward on CPU (f32/f64), [`upsample_nearest_portable`] elsewhere.
pub fn upsample_nearest(x: &Tensor, fh: usize, fw: usize) -> Result<Tensor> {
    x.dims4()?;
    if fh == 0 || fw == 0 {
        bail!("upsample_nearest: factors must be positive, are {fh}×{fw}")
    }
    if !crate::cpu::fast(x) {
        return upsample_nearest_portable(x, fh, fw);
    }
    x.contiguous()?.apply_op1(crate::cpu::UpsampleNearest { fh, fw })
}

/// [`upsample_nearest`] from candle ops only (what non-CPU devices run): a broadcast of
/// `(B, C, H, 1, W, 1)` to `(B, C, H, fh, W, fw)`, whose backward is a sum.
pub fn upsample_nearest_portable(x: &Tensor, fh: usize, fw: usize) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if fh == 0 || fw == 0 {
        bail!("upsample_nearest: factors must be positive, are {fh}×{fw}")
    }
    x.reshape((b, c, h, 1, w, 1))?.broadcast_as((b, c, h, fh, w, fw))?.contiguous()?.reshape((b, c, h * fh, w * fw))
}
