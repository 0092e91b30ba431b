//! Canny edge maps of RGB frames, bit for bit what OpenCV's `cv2.Canny(img, low, high)`
//! returns for a 3-channel `uint8` image (aperture 3, L1 gradient): the BASeg baseline feeds
//! `cv2.Canny(img, 10, 100)` of its input frame to the network as an extra input, so the
//! edge map must not depend on which implementation drew it.
//!
//! [`canny`] works on one interleaved `u8` frame; [`canny_normalised`] undoes
//! [`crate::batch::normalise`] on a `(B, 3, H, W)` batch, runs [`canny`] per image and hands
//! back a `(B, 1, H, W)` 0/255 tensor. This module computes edges and nothing else: it does
//! not decide where in a model they go.
//!
//! The steps, as OpenCV's `imgproc/src/canny.cpp` takes them (written here from that
//! description; equal to `cv2` 5.1.0 on the fixtures in `data-fixtures/edges/`):
//! 1. per channel a 3×3 Sobel `dx`, `dy` (replicated border), magnitude `|dx| + |dy|`;
//!    each pixel keeps the channel of largest magnitude (the first one on ties) and its
//!    `dx`, `dy`;
//! 2. non-maximum suppression along the gradient direction quantised to four sectors
//!    (horizontal, vertical, two diagonals) in fixed point, with a zero magnitude outside
//!    the image and OpenCV's asymmetric `>` / `>=` comparisons;
//! 3. hysteresis: a surviving pixel above `high` is an edge, one above `low` becomes an edge
//!    when it is 8-connected, through such pixels, to an edge.

use candle_core::{DType, Device, Tensor};
use rayon::prelude::*;

/// The fixed-point shift of [`TG22`].
const SHIFT: u32 = 15;
/// `tan(22.5°) = √2 − 1` in OpenCV's 15-bit fixed point, rounded as OpenCV rounds it.
const TG22: i64 = ((std::f64::consts::SQRT_2 - 1.0) * (1 << SHIFT) as f64 + 0.5) as i64;
const _: () = assert!(TG22 == 13573);

/// The Canny edge map of an interleaved RGB frame (`rgb[3 * (y * width + x) + c]`, as in
/// [`crate::RgbFrame::data`]): `height * width` bytes, row-major, 255 on an edge and 0
/// elsewhere, exactly what `cv2.Canny(img, low, high)` (apertureSize 3, `L2gradient=False`)
/// returns for the same `uint8` `H×W×3` image.
///
/// As in OpenCV the thresholds are swapped when `low > high` and then floored to integers
/// (a magnitude is an integer `|dx| + |dy|`, at most 2040); a pixel is a candidate when its
/// magnitude is strictly above `low` and an edge seed when strictly above `high`. An empty
/// frame gives an empty map.
///
/// # Panics
/// If `rgb.len() != 3 * width * height`.
pub fn canny(rgb: &[u8], width: usize, height: usize, low: f64, high: f64) -> Vec<u8> {
    assert_eq!(rgb.len(), 3 * width * height, "canny: {width}x{height} RGB frame needs {} bytes", 3 * width * height);
    if width == 0 || height == 0 {
        return Vec::new();
    }
    let (low, high) = if low > high { (high, low) } else { (low, high) };
    // `as` saturates (and maps NaN to 0), where OpenCV's cvFloor would overflow.
    let (low, high) = (low.floor() as i64, high.floor() as i64);
    let (w, h) = (width, height);

    // Magnitudes with a ring of zeros around the image (OpenCV's zero rows above and below
    // and zero columns left and right), so that suppression needs no bounds checks.
    let pw = w + 2;
    let mut mag = vec![0i32; pw * (h + 2)];
    let mut gx = vec![0i32; w * h];
    let mut gy = vec![0i32; w * h];
    for y in 0..h {
        let (ym, yp) = (y.saturating_sub(1), (y + 1).min(h - 1));
        for x in 0..w {
            let (xm, xp) = (x.saturating_sub(1), (x + 1).min(w - 1));
            let px = |yy: usize, xx: usize, c: usize| i32::from(rgb[3 * (yy * w + xx) + c]);
            let mut best = (-1i32, 0i32, 0i32);
            for c in 0..3 {
                // Sobel 3×3: dx = [-1 0 1; -2 0 2; -1 0 1], dy its transpose.
                let dx = (px(ym, xp, c) - px(ym, xm, c))
                    + 2 * (px(y, xp, c) - px(y, xm, c))
                    + (px(yp, xp, c) - px(yp, xm, c));
                let dy = (px(yp, xm, c) - px(ym, xm, c))
                    + 2 * (px(yp, x, c) - px(ym, x, c))
                    + (px(yp, xp, c) - px(ym, xp, c));
                let m = dx.abs() + dy.abs();
                // Strictly greater replaces: the first channel wins a tie.
                if m > best.0 {
                    best = (m, dx, dy);
                }
            }
            mag[(y + 1) * pw + x + 1] = best.0;
            gx[y * w + x] = best.1;
            gy[y * w + x] = best.2;
        }
    }

    // Non-maximum suppression. 0: not an edge, 1: candidate, 2: edge.
    let mut state = vec![0u8; w * h];
    let mut stack = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let i = (y + 1) * pw + x + 1;
            let m = mag[i];
            if i64::from(m) <= low {
                continue;
            }
            let (xs, ys) = (gx[y * w + x], gy[y * w + x]);
            let ax = i64::from(xs.abs());
            let ay = i64::from(ys.abs()) << SHIFT;
            let tg22x = ax * TG22;
            let (up, down) = (i - pw, i + pw);
            let keep = if ay < tg22x {
                // Gradient within 22.5° of horizontal: compare left and right.
                m > mag[i - 1] && m >= mag[i + 1]
            } else if ay > tg22x + (ax << (SHIFT + 1)) {
                // Within 22.5° of vertical: compare up and down.
                m > mag[up] && m >= mag[down]
            } else if (xs ^ ys) < 0 {
                // dx and dy of opposite signs: the anti-diagonal, up-right to down-left.
                m > mag[up + 1] && m > mag[down - 1]
            } else {
                m > mag[up - 1] && m > mag[down + 1]
            };
            if keep {
                if i64::from(m) > high {
                    state[y * w + x] = 2;
                    stack.push((y, x));
                } else {
                    state[y * w + x] = 1;
                }
            }
        }
    }

    // Hysteresis: grow the edges through 8-connected candidates.
    while let Some((y, x)) = stack.pop() {
        for ny in y.saturating_sub(1)..=(y + 1).min(h - 1) {
            for nx in x.saturating_sub(1)..=(x + 1).min(w - 1) {
                if state[ny * w + nx] == 1 {
                    state[ny * w + nx] = 2;
                    stack.push((ny, nx));
                }
            }
        }
    }
    state.into_iter().map(|s| if s == 2 { 255 } else { 0 }).collect()
}

/// [`canny`] of every image of a normalised batch: `x` is `(B, 3, H, W)`, normalised as
/// [`crate::batch::normalise`] does (`(v / 255 - mean) / std` per channel). Each value is
/// mapped back to the 0..=255 scale, rounded to the nearest integer and clamped into `u8`,
/// which recovers the original bytes exactly when `x` came from `u8` frames; the result is
/// a `(B, 1, H, W)` tensor of 0.0 and 255.0 in `x`'s dtype on `x`'s device (BASeg feeds the 0/255 map
/// to its network as it is). Any device works: the batch is copied to the host, computed
/// there and copied back.
///
/// BASeg's own code (`BASeg.canny`, commit c7734f2) casts the *normalised* input straight
/// to `uint8` without undoing the normalisation, so its Canny sees values truncated to
/// 0..=2 with negatives wrapped to 254/255; this function gives Canny the frame itself.
pub fn canny_normalised(x: &Tensor, mean: [f32; 3], std: [f32; 3], low: f64, high: f64) -> candle_core::Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    if c != 3 {
        candle_core::bail!("canny_normalised: expected a (B, 3, H, W) batch, got {:?}", x.dims());
    }
    let host = x.to_device(&Device::Cpu)?.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let plane = h * w;
    let mut out = vec![0f32; b * plane];
    if plane > 0 {
        out.par_chunks_mut(plane).zip(host.par_chunks(3 * plane)).for_each(|(dst, img)| {
            let mut rgb = vec![0u8; 3 * plane];
            for ch in 0..3 {
                let (m, s) = (f64::from(mean[ch]), f64::from(std[ch]));
                for (p, &v) in img[ch * plane..(ch + 1) * plane].iter().enumerate() {
                    rgb[3 * p + ch] = ((f64::from(v) * s + m) * 255.0).round().clamp(0.0, 255.0) as u8;
                }
            }
            for (d, e) in dst.iter_mut().zip(canny(&rgb, w, h, low, high)) {
                *d = f32::from(e);
            }
        });
    }
    Tensor::from_vec(out, (b, 1, h, w), x.device())?.to_dtype(x.dtype())
}
