//! Post-processing in screen space, after shading: rain streaks and snow flakes in front
//! of the scene, clouds' flatter contrast and saturation, night's darker gamma, the tone
//! curve, Poisson–Gaussian sensor noise and quantisation to 8 bits.
//!
//! Random effects are keyed by the frame's noise key, so they are new every frame yet
//! reproducible: streaks, then flakes, from one stream drawn in order; the sensor noise
//! from one stream per row.

use super::math::{lerp3, scale, V3};
use super::shade::Light;
use crate::rng::SplitMix64;

/// The frame's 8-bit RGB from its linear radiance `color` and ray lengths `depth`
/// (row-major, `w`×`h`) under `l`, with random effects keyed by `key`.
pub(super) fn post(l: &Light, color: &[V3], depth: &[f32], w: usize, h: usize, key: u64) -> Vec<u8> {
    let mut img = color.to_vec();
    let mut g = SplitMix64::new(&[key, 0x9a1]);
    rain(&mut img, depth, w, h, l, &mut g);
    snow(&mut img, depth, w, h, l, &mut g);
    develop(&img, w, h, l, key)
}

/// Rain: short bright slanted streaks, in front of the scene (nearer than 15 m), one per
/// 55 pixels at full precipitation, slanted by the wind.
fn rain(img: &mut [V3], depth: &[f32], w: usize, h: usize, l: &Light, g: &mut SplitMix64) {
    let px = (w * h) as f64;
    let sc = h as f64 / 128.0;
    let streaks = (l.rain * px / 55.0) as usize;
    let slant = libm::tan((l.wind * 25.0f64).to_radians());
    let rain_col = scale([0.72, 0.74, 0.78], 0.25 + 0.75 * l.day);
    for _ in 0..streaks {
        let (x0, y0) = (g.range(-10.0, w as f64), g.range(-10.0, h as f64));
        let len = g.range(4.0, 14.0) * sc;
        let a = g.range(0.12, 0.35);
        let dist = g.range(0.5, 15.0) as f32;
        let steps = len.ceil() as usize;
        for k in 0..steps {
            let y = y0 + k as f64;
            let x = x0 + slant * k as f64;
            if y < 0.0 || x < 0.0 || y >= h as f64 || x >= w as f64 {
                continue;
            }
            let idx = y as usize * w + x as usize;
            if depth[idx] > dist {
                img[idx] = lerp3(img[idx], rain_col, a);
            }
        }
    }
}

/// Snow: soft flakes of 0.6–2.2 px radius (at 128 rows), one per 60 pixels at full snow,
/// each in front of what lies farther than four times its radius (in metres).
fn snow(img: &mut [V3], depth: &[f32], w: usize, h: usize, l: &Light, g: &mut SplitMix64) {
    let px = (w * h) as f64;
    let sc = h as f64 / 128.0;
    let flakes = (l.snow * px / 60.0) as usize;
    let flake_col = scale([0.95, 0.95, 1.0], 0.3 + 0.7 * l.day);
    for _ in 0..flakes {
        let (cx, cy) = (g.range(0.0, w as f64), g.range(0.0, h as f64));
        let r = g.range(0.6, 2.2) * sc;
        let dist = (r * 4.0) as f32;
        let (x0, x1) = ((cx - r).floor().max(0.0) as usize, ((cx + r).ceil() as usize).min(w - 1));
        let (y0, y1) = ((cy - r).floor().max(0.0) as usize, ((cy + r).ceil() as usize).min(h - 1));
        for y in y0..=y1 {
            for x in x0..=x1 {
                let d2 = (x as f64 + 0.5 - cx).powi(2) + (y as f64 + 0.5 - cy).powi(2);
                let a = (1.0 - d2 / (r * r)).max(0.0) * 0.9;
                let idx = y * w + x;
                if a > 0.0 && depth[idx] > dist {
                    img[idx] = lerp3(img[idx], flake_col, a);
                }
            }
        }
    }
}

/// Develops linear radiance into 8-bit RGB: lower saturation and contrast under clouds and
/// rain, the tone curve with a gamma that darkens at night, sensor noise, rounding.
fn develop(img: &[V3], w: usize, h: usize, l: &Light, key: u64) -> Vec<u8> {
    // Clouds flatten contrast and saturation; night darkens through the gamma.
    let desat = 0.45 * l.cloud + 0.2 * l.rain;
    let flat = 0.25 * l.cloud + 0.15 * l.rain;
    let gamma = (1.0 / 2.2) * (1.0 + 0.6 * l.night);
    // Tone curve and gamma through a table: x ↦ min(1, 1.25·x/(1 + x/4))^gamma on 0..=1.5.
    const LUT: usize = 4096;
    let curve: Vec<f64> = (0..=LUT)
        .map(|k| {
            let v = 1.5 * k as f64 / LUT as f64;
            libm::pow((v / (1.0 + 0.25 * v) * 1.25).min(1.0), gamma)
        })
        .collect();
    // Poisson–Gaussian sensor noise: variance a·x + b at output level x, stronger at night
    // (higher gain); its standard deviation per table entry.
    let (na, nb) = (0.0015 + 0.012 * l.night, 0.00003 + 0.0012 * l.night);
    let sigma: Vec<f64> = curve.iter().map(|&v| (na * v + nb).sqrt()).collect();
    let mut out = vec![0u8; w * h * 3];
    for (row, (colors, pixels)) in img.chunks_exact(w).zip(out.chunks_exact_mut(w * 3)).enumerate() {
        let mut g = SplitMix64::new(&[key, 0x5e45, row as u64]); // one noise stream per row
        for (c, px) in colors.iter().zip(pixels.chunks_exact_mut(3)) {
            // Three unit normal deviates, to within the Irwin–Hall approximation: each the
            // sum of three uniform 7-bit draws, centred and scaled to variance 1 (one draw of
            // 64 bits per pixel).
            let bits = g.next_u64();
            let luma = 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
            for ch in 0..3 {
                let mut v = luma + (c[ch] - luma) * (1.0 - desat);
                v = 0.35 + (v - 0.35) * (1.0 - flat);
                let idx = (v.clamp(0.0, 1.5) * (LUT as f64 / 1.5)) as usize;
                let part = bits >> (21 * ch);
                let sum = (part & 127) + ((part >> 7) & 127) + ((part >> 14) & 127);
                // Each 7-bit draw is uniform on {0..127}: mean 63.5, variance (128² − 1)/12.
                let z = (sum as f64 - 190.5) * (1.0 / (3.0 * (128.0 * 128.0 - 1.0) / 12.0f64).sqrt());
                let v = curve[idx] + sigma[idx] * z;
                px[ch] = (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            }
        }
    }
    out
}
