//! The arithmetic every part of the renderer shares: 3-vectors as `[f64; 3]`, smoothstep,
//! floor and fract without a libm call, a fast atan2 and smooth value noise.
//!
//! Kept in one place because every one of them feeds the pixels: a change here changes
//! the bytes of every frame (the golden test in `tests/golden.rs` would say so).

use crate::rng::unit;

/// A 3-vector (a point, a direction or a linear RGB colour).
pub(super) type V3 = [f64; 3];

#[inline]
pub(super) fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
pub(super) fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
pub(super) fn scale(a: V3, k: f64) -> V3 {
    [a[0] * k, a[1] * k, a[2] * k]
}
#[inline]
pub(super) fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
pub(super) fn norm(a: V3) -> V3 {
    scale(a, 1.0 / dot(a, a).sqrt())
}
#[inline]
pub(super) fn mul3(a: V3, b: V3) -> V3 {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}
#[inline]
pub(super) fn lerp3(a: V3, b: V3, f: f64) -> V3 {
    add(a, scale(sub(b, a), f))
}
#[inline]
pub(super) fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}
/// floor for |x| < 2^52, without a libm call (baseline x86-64 has no rounding instruction).
#[inline]
pub(super) fn ffloor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}
#[inline]
pub(super) fn fract(x: f64) -> f64 {
    x - ffloor(x)
}

/// atan2 to within 2e-6 rad (an odd degree-11 polynomial on [0, 1] after octant
/// reduction; the bound is checked against libm in the tests): at the radii of our roads
/// (250–700 m) that is under 1.5 mm along the road, far below a pixel, and it is several
/// times faster than libm's.
#[inline]
pub(super) fn fast_atan2(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    if ax == 0.0 && ay == 0.0 {
        return 0.0;
    }
    let (a, swap) = if ay > ax { (ax / ay, true) } else { (ay / ax, false) };
    let a2 = a * a;
    // Odd polynomial fitted to atan on [0, 1] (iteratively reweighted least squares);
    // its largest error there is 1.7e-6 rad.
    let c = [0.999_977_22, -0.332_622_83, 0.193_540_35, -0.116_426_38, 0.052_647_21, -0.011_719_07];
    let mut r = a * (c[0] + a2 * (c[1] + a2 * (c[2] + a2 * (c[3] + a2 * (c[4] + a2 * c[5])))));
    if swap {
        r = FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 {
        -r
    } else {
        r
    }
}

/// Smooth value noise in [0, 1) on a unit lattice, keyed by `key`.
pub(super) fn vnoise(x: f64, y: f64, key: u64) -> f64 {
    let (xf, yf) = (ffloor(x), ffloor(y));
    let (fx, fy) = (x - xf, y - yf);
    let (ix, iy) = (xf as i64 as u64, yf as i64 as u64);
    // One finaliser per lattice point: the coordinates are spread by odd constants first.
    let v = |a: u64, b: u64| {
        let h = key
            ^ ix.wrapping_add(a).wrapping_mul(0x9e37_79b9_7f4a_7c15)
            ^ iy.wrapping_add(b).wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
        unit(crate::rng::mix64(h))
    };
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let top = v(0, 0) + (v(1, 0) - v(0, 0)) * sx;
    let bot = v(0, 1) + (v(1, 1) - v(0, 1)) * sx;
    top + (bot - top) * sy
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_atan2_is_within_2e_6_rad_everywhere() {
        for k in 0..10_000 {
            let a = k as f64 * 0.000_628_3;
            for r in [0.5, 1.0, 700.0] {
                let (y, x) = (r * a.sin(), r * a.cos());
                let e = (fast_atan2(y, x) - y.atan2(x)).abs();
                assert!(e < 2e-6, "atan2({y}, {x}): error {e}");
            }
        }
    }
}
