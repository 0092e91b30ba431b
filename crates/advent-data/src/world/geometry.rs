//! Geometry of objects and the camera: the primitives objects are made of (oriented
//! boxes, vertical cylinders, spheres), their exact ray intersection, the pinhole camera
//! and the screen-space box of a primitive, which lets a pixel test only the objects
//! whose box covers it.

use super::math::{add, dot, norm, scale, sub, V3};

/// A primitive of an object, in world coordinates.
#[derive(Debug, Clone, Copy)]
pub(super) enum Prim {
    /// Oriented box: centre, half extents (right, up, forward), heading (x, z).
    Box { c: V3, h: V3, hd: (f64, f64) },
    /// Vertical cylinder: base centre, radius, height.
    Cyl { c: V3, r: f64, hgt: f64 },
    /// Sphere: centre, radius.
    Sphere { c: V3, r: f64 },
}

/// A pinhole camera with a vertical image plane: `fwd` and `right` are horizontal, `up` is
/// +y, and the pitch is a shift of the principal point (row `cy`). The look is that of a
/// slightly tilted camera (tilt-shift: verticals stay vertical), and every column of the
/// image shares one horizontal direction, so lateral surfaces are intersected once per
/// column rather than once per pixel.
#[derive(Debug, Clone, Copy)]
pub(super) struct Camera {
    pub(super) pos: V3,
    pub(super) right: V3,
    pub(super) up: V3,
    pub(super) fwd: V3,
    pub(super) focal: f64,
    pub(super) w: f64,
    pub(super) h: f64,
    pub(super) cy: f64,
}

impl Camera {
    /// Unnormalised ray of pixel (i, j): horizontal part `fwd + x·right`, height `y`.
    pub(super) fn ray(&self, i: usize, j: usize) -> V3 {
        let x = (j as f64 + 0.5 - self.w * 0.5) / self.focal;
        let y = (self.cy - (i as f64 + 0.5)) / self.focal;
        add(add(self.fwd, scale(self.right, x)), [0.0, y, 0.0])
    }
}

/// Nearest hit of the ray from `o` along the unit direction `d` with `prim`, beyond 1 mm:
/// distance and outward unit normal.
pub(super) fn intersect(prim: &Prim, o: V3, d: V3) -> Option<(f64, V3)> {
    match *prim {
        Prim::Sphere { c, r } => hit_sphere(c, r, o, d),
        Prim::Cyl { c, r, hgt } => hit_cylinder(c, r, hgt, o, d),
        Prim::Box { c, h, hd } => hit_box(c, h, hd, o, d),
    }
}

/// The sphere of centre `c` and radius `r`, from outside.
fn hit_sphere(c: V3, r: f64, o: V3, d: V3) -> Option<(f64, V3)> {
    let oc = sub(o, c);
    let b = dot(oc, d);
    let disc = b * b - (dot(oc, oc) - r * r);
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    (t > 1e-3).then(|| (t, norm(sub(add(o, scale(d, t)), c))))
}

/// The vertical cylinder of base centre `c`, radius `r` and height `hgt`: its side or its
/// top, whichever is nearer (the base stands on the ground and is never tested).
fn hit_cylinder(c: V3, r: f64, hgt: f64, o: V3, d: V3) -> Option<(f64, V3)> {
    let (ox, oz) = (o[0] - c[0], o[2] - c[2]);
    let a = d[0] * d[0] + d[2] * d[2];
    let mut best: Option<(f64, V3)> = None;
    if a > 1e-12 {
        let b = ox * d[0] + oz * d[2];
        let disc = b * b - a * (ox * ox + oz * oz - r * r);
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / a;
            let y = o[1] + t * d[1];
            if t > 1e-3 && y >= c[1] && y <= c[1] + hgt {
                best = Some((t, [(ox + t * d[0]) / r, 0.0, (oz + t * d[2]) / r]));
            }
        }
    }
    if d[1].abs() > 1e-12 {
        let t = (c[1] + hgt - o[1]) / d[1];
        let (x, z) = (ox + t * d[0], oz + t * d[2]);
        if t > 1e-3 && x * x + z * z <= r * r && best.is_none_or(|b| t < b.0) {
            best = Some((t, [0.0, 1.0, 0.0]));
        }
    }
    best
}

/// The oriented box of centre `c`, half extents `h` and heading `hd`, by slabs in its own
/// axes.
fn hit_box(c: V3, h: V3, hd: (f64, f64), o: V3, d: V3) -> Option<(f64, V3)> {
    // Local axes: right = (hz, 0, −hx), up = y, forward = (hx, 0, hz).
    let (right, fwd) = ([hd.1, 0.0, -hd.0], [hd.0, 0.0, hd.1]);
    let oc = sub(o, c);
    let lo = [dot(oc, right), oc[1], dot(oc, fwd)];
    let ld = [dot(d, right), d[1], dot(d, fwd)];
    let (mut t0, mut t1, mut axis, mut sgn) = (f64::NEG_INFINITY, f64::INFINITY, 0, 1.0);
    for k in 0..3 {
        if ld[k].abs() < 1e-12 {
            if lo[k].abs() > h[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / ld[k];
        let (mut a, mut b) = ((-h[k] - lo[k]) * inv, (h[k] - lo[k]) * inv);
        let mut s = -1.0;
        if a > b {
            std::mem::swap(&mut a, &mut b);
            s = 1.0;
        }
        if a > t0 {
            t0 = a;
            axis = k;
            sgn = s;
        }
        t1 = t1.min(b);
        if t0 > t1 {
            return None;
        }
    }
    if t0 <= 1e-3 {
        return None;
    }
    let n = match axis {
        0 => scale(right, sgn),
        1 => [0.0, sgn, 0.0],
        _ => scale(fwd, sgn),
    };
    Some((t0, n))
}

/// Screen-space bounding box (first row, last row, first column, last column).
pub(super) type ScreenBox = (usize, usize, usize, usize);

/// Screen-space bounding box (rows, columns, inclusive) of a primitive, or None when it is
/// behind the camera or off screen.
pub(super) fn screen_box(prim: &Prim, cam: &Camera) -> Option<ScreenBox> {
    let corners: Vec<V3> = match *prim {
        Prim::Sphere { c, r } => corners_of(c, [r, r, r], (0.0, 1.0)),
        Prim::Cyl { c, r, hgt } => corners_of(add(c, [0.0, hgt * 0.5, 0.0]), [r, hgt * 0.5, r], (0.0, 1.0)),
        Prim::Box { c, h, hd } => corners_of(c, h, hd),
    };
    let (mut i0, mut i1, mut j0, mut j1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    let mut behind = false;
    for p in corners {
        let q = sub(p, cam.pos);
        let z = dot(q, cam.fwd);
        if z < 0.05 {
            behind = true;
            continue;
        }
        let (x, y) = (dot(q, cam.right) / z * cam.focal, dot(q, cam.up) / z * cam.focal);
        let (j, i) = (x + cam.w * 0.5, cam.cy - y);
        i0 = i0.min(i);
        i1 = i1.max(i);
        j0 = j0.min(j);
        j1 = j1.max(j);
    }
    if behind {
        if i0.is_infinite() {
            return None; // wholly behind
        }
        (i0, i1, j0, j1) = (0.0, cam.h, 0.0, cam.w); // straddles the camera plane
    }
    let clamp = |v: f64, hi: f64| v.clamp(0.0, hi - 1.0) as usize;
    if i1 < 0.0 || j1 < 0.0 || i0 >= cam.h || j0 >= cam.w {
        return None;
    }
    Some((clamp(i0 - 1.0, cam.h), clamp(i1 + 1.0, cam.h), clamp(j0 - 1.0, cam.w), clamp(j1 + 1.0, cam.w)))
}

/// The eight corners of the box of centre `c`, half extents `h` and heading `hd`.
fn corners_of(c: V3, h: V3, hd: (f64, f64)) -> Vec<V3> {
    let (right, fwd) = ([hd.1, 0.0, -hd.0], [hd.0, 0.0, hd.1]);
    let mut out = Vec::with_capacity(8);
    for a in [-1.0, 1.0] {
        for b in [-1.0, 1.0] {
            for e in [-1.0, 1.0] {
                out.push(add(add(add(c, scale(right, a * h[0])), [0.0, b * h[1], 0.0]), scale(fwd, e * h[2])));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxes_cylinders_and_spheres_are_hit_where_expected() {
        // A unit box 10 m ahead, a cylinder of radius 1 at 5 m, a sphere of radius 2 at 20 m:
        // distances worked out by hand from the geometry.
        let o = [0.0, 1.0, 0.0];
        let d = [0.0, 0.0, 1.0];
        let b = Prim::Box { c: [0.0, 1.0, 10.0], h: [1.0, 1.0, 1.0], hd: (0.0, 1.0) };
        let (t, n) = intersect(&b, o, d).unwrap();
        assert!((t - 9.0).abs() < 1e-12 && n == [0.0, 0.0, -1.0], "{t} {n:?}");
        let c = Prim::Cyl { c: [0.0, 0.0, 5.0], r: 1.0, hgt: 2.0 };
        let (t, n) = intersect(&c, o, d).unwrap();
        assert!((t - 4.0).abs() < 1e-12 && (n[2] + 1.0).abs() < 1e-12);
        let s = Prim::Sphere { c: [0.0, 1.0, 20.0], r: 2.0 };
        assert!((intersect(&s, o, d).unwrap().0 - 18.0).abs() < 1e-12);
        // Above the cylinder's top, it is missed.
        assert!(intersect(&c, [0.0, 3.0, 0.0], d).is_none());
    }
}
