//! The road: a line or a circular arc of constant curvature, and the exact conversions
//! between world coordinates (x, z) and road coordinates (u, s) that the layout, the agents
//! and the ray caster all work in.
//!
//! Lateral surfaces (buildings, walls, fences) lie at constant `u`: on a straight road a
//! vertical plane, on an arc a vertical cylinder, so a ray meets them in closed form
//! (`Road::lateral_hits`) rather than by marching.

use super::math::fast_atan2;

/// A road of constant signed curvature `kappa` (1/m; positive turns left, 0 is straight),
/// starting at the world origin heading +z.
#[derive(Debug, Clone, Copy)]
pub(super) struct Road {
    pub(super) kappa: f64,
}

impl Road {
    /// Sign of the curvature and radius of the arc (only for `kappa != 0`).
    fn sigma_r(&self) -> (f64, f64) {
        (self.kappa.signum(), 1.0 / self.kappa.abs())
    }

    /// World (x, z) → road (u, s).
    pub(super) fn to_road(self, x: f64, z: f64) -> (f64, f64) {
        if self.kappa == 0.0 {
            return (x, z);
        }
        let (sg, r) = self.sigma_r();
        let dx = x + sg * r;
        let rho = (dx * dx + z * z).sqrt();
        (sg * (rho - r), r * fast_atan2(z, sg * dx))
    }

    /// Road (u, s) → world (x, z).
    pub(super) fn to_world(self, u: f64, s: f64) -> (f64, f64) {
        if self.kappa == 0.0 {
            return (u, s);
        }
        let (sg, r) = self.sigma_r();
        let th = s / r;
        let rho = r + sg * u;
        (-sg * r + sg * rho * libm::cos(th), rho * libm::sin(th))
    }

    /// Unit tangent (x, z) at arclength `s`.
    pub(super) fn heading(&self, s: f64) -> (f64, f64) {
        if self.kappa == 0.0 {
            return (0.0, 1.0);
        }
        let (sg, r) = self.sigma_r();
        let th = s / r;
        (-sg * libm::sin(th), libm::cos(th))
    }

    /// Ray parameters `t` where the ray (origin `o`, direction `d`, both (x, z)) meets the
    /// vertical surface of constant lateral offset `u`; up to two, NaN where none.
    pub(super) fn lateral_hits(&self, o: (f64, f64), d: (f64, f64), u: f64) -> [f64; 2] {
        if self.kappa == 0.0 {
            return [if d.0.abs() > 1e-12 { (u - o.0) / d.0 } else { f64::NAN }, f64::NAN];
        }
        let (sg, r) = self.sigma_r();
        let rho = r + sg * u;
        let (px, pz) = (o.0 + sg * r, o.1);
        let a = d.0 * d.0 + d.1 * d.1;
        let b = 2.0 * (d.0 * px + d.1 * pz);
        let c = px * px + pz * pz - rho * rho;
        let disc = b * b - 4.0 * a * c;
        if disc < 0.0 || a < 1e-18 {
            return [f64::NAN; 2];
        }
        let q = disc.sqrt();
        [(-b - q) / (2.0 * a), (-b + q) / (2.0 * a)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn road_coordinates_round_trip_on_arcs_and_lines() {
        for kappa in [0.0, 1.0 / 300.0, -1.0 / 450.0] {
            let road = Road { kappa };
            for (u, s) in [(0.0, 0.0), (3.5, 40.0), (-12.0, 180.0), (25.0, 260.0)] {
                let (x, z) = road.to_world(u, s);
                let (u2, s2) = road.to_road(x, z);
                // s goes through fast_atan2 (≤ 2e-6 rad): at most that times the radius.
                let ds = if kappa == 0.0 { 1e-9 } else { 2e-6 / f64::abs(kappa) };
                assert!((u - u2).abs() < 1e-9 && (s - s2).abs() <= ds, "kappa {kappa}: ({u},{s}) -> ({u2},{s2})");
            }
        }
    }

    #[test]
    fn lateral_hits_lie_on_the_surface() {
        for kappa in [0.0, 1.0 / 300.0, -1.0 / 300.0] {
            let road = Road { kappa };
            let o = (1.75, 30.0);
            for d in [(0.6f64, 0.8f64), (-0.3, 0.95), (0.05, 1.0)] {
                let n = (d.0 * d.0 + d.1 * d.1).sqrt();
                let d = (d.0 / n, d.1 / n);
                for u in [-9.0, 6.5, 20.0] {
                    for t in road.lateral_hits(o, d, u) {
                        if t.is_finite() && t > 0.0 {
                            let (uu, _) = road.to_road(o.0 + t * d.0, o.1 + t * d.1);
                            assert!((uu - u).abs() < 1e-6, "kappa {kappa} u {u}: hit at u {uu}");
                        }
                    }
                }
            }
        }
    }
}
