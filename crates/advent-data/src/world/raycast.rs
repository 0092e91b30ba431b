//! Ray casting against the static scene: the lateral surfaces and the ground.
//!
//! The camera's image plane is vertical, so every pixel of a column shares one horizontal
//! direction: the lateral surfaces a column crosses are found once per column
//! (`column_hits`), and each pixel then only compares heights and the distance to the
//! ground (`cast_static`). Objects are tested on top of this in `render`. Also the
//! material of what was hit: window grids, mottled walls, road markings, sidewalk tiles,
//! the ground beyond, snow cover.

use super::layout::{Far, Pattern, Seg};
use super::math::{fract, lerp3, scale, vnoise, V3};
use super::render::FrameCtx;
use super::{Scene, LANE};
use crate::classes::carla as tag;
use crate::rng::{hash, unit};

/// What a pixel's ray hit: distance along the unit ray (infinite for sky), class and
/// material.
#[derive(Debug, Clone, Copy)]
pub(super) struct Hit {
    pub(super) t: f64,
    pub(super) class: u8,
    pub(super) albedo: V3,
    pub(super) normal: V3,
    pub(super) emit: V3,
    /// Wet-able ground (road, lines, sidewalk): darker and reflective when wet.
    pub(super) wet: bool,
    /// Shininess of the surface (water, glass, car paint).
    pub(super) gloss: f64,
}

impl Hit {
    /// The sky: nothing hit.
    pub(super) fn sky() -> Hit {
        Hit {
            t: f64::INFINITY,
            class: tag::SKY,
            albedo: [0.0; 3],
            normal: [0.0; 3],
            emit: [0.0; 3],
            wet: false,
            gloss: 0.0,
        }
    }
}

/// A lateral surface crossed by a column's horizontal ray: at horizontal distance `l`
/// (along the unnormalised ray's horizontal part), at road position `s`.
#[derive(Debug, Clone, Copy)]
pub(super) struct ColumnHit {
    l: f64,
    s: f64,
    surface: u16,
    seg: u16,
}

impl Scene {
    /// The lateral surfaces a column's horizontal ray crosses, nearest first. `raw` is the
    /// column's unnormalised ray (its horizontal part is the same for every row); slat gaps
    /// depend on `s` alone and are left out here.
    pub(super) fn column_hits(&self, ctx: &FrameCtx, raw: V3) -> Vec<ColumnHit> {
        let o = ctx.cam.pos;
        let mut out = Vec::new();
        for &si in &ctx.surfaces {
            let surf = &self.surfaces[si];
            for l in self.road.lateral_hits((o[0], o[2]), (raw[0], raw[2]), surf.u) {
                if !(l > 0.05 && l < 600.0) {
                    continue;
                }
                let (_, s) = self.road.to_road(o[0] + l * raw[0], o[2] + l * raw[2]);
                let Some(k) = self.cell(s) else { continue };
                let id = surf.cells[k];
                if id == 0 {
                    continue;
                }
                let seg = &surf.segs[id as usize - 1];
                if seg.pattern == Pattern::Slats && fract(s * 2.5) > 0.7 {
                    continue; // a gap between slats: the ray goes on
                }
                out.push(ColumnHit { l, s, surface: si as u16, seg: id - 1 });
            }
        }
        out.sort_by(|a, b| a.l.total_cmp(&b.l));
        out
    }

    /// The nearest hit among the ground and the lateral surfaces, for the pixel whose
    /// unnormalised ray is `raw` (`inv` = 1/|raw|) in a column whose surface crossings are
    /// `column`.
    pub(super) fn cast_static(&self, ctx: &FrameCtx, column: &[ColumnHit], raw: V3, inv: f64) -> Hit {
        let o = ctx.cam.pos;
        // The ground, at horizontal parameter l_g = −height / raw.y.
        let l_ground = if raw[1] < -1e-9 { -o[1] / raw[1] } else { f64::INFINITY };
        for c in column {
            if c.l >= l_ground {
                break;
            }
            let y = o[1] + c.l * raw[1];
            let surf = &self.surfaces[c.surface as usize];
            let seg = &surf.segs[c.seg as usize];
            if y < seg.y0 || y > seg.y1 {
                continue;
            }
            let s = c.s;
            let (albedo, emit, gloss) = surface_look(seg, s, y, ctx.light.night);
            let sg = if surf.u > 0.0 { -1.0 } else { 1.0 };
            let (hx, hz) = self.road.heading(s);
            let normal = [sg * hz, 0.0, -sg * hx];
            return Hit { t: c.l / inv, class: seg.class, albedo, normal, emit, wet: false, gloss };
        }
        if l_ground.is_finite() {
            let (u, s) = self.road.to_road(o[0] + l_ground * raw[0], o[2] + l_ground * raw[2]);
            return self.ground(u, s, l_ground / inv, ctx);
        }
        Hit::sky()
    }

    /// What the ground is at road position (u, s), `t` metres along the ray: road with its
    /// lines, sidewalk tiles, shoulder, then water, rail track, bare ground or terrain as
    /// the layout says, all but water under snow cover when it snows.
    fn ground(&self, u: f64, s: f64, t: f64, ctx: &FrameCtx) -> Hit {
        let k = self.cell(s);
        let sw = k.map_or(0.0, |k| self.sidewalk[k]);
        let au = u.abs();
        let rh = self.road_half;
        let n = [0.0, 1.0, 0.0];
        let key = self.key;
        let mut hit = Hit { t, class: tag::ROAD, albedo: [0.2; 3], normal: n, emit: [0.0; 3], wet: true, gloss: 0.05 };
        if au < rh {
            let asphalt = 0.17 + 0.08 * vnoise(u * 2.0, s * 2.0, key ^ 11);
            hit.albedo = [asphalt, asphalt, asphalt * 1.04];
            let dash = fract(s / 9.0) < 0.4;
            let center = au < 0.08 && dash;
            let edge = au > rh - 0.3 && au < rh - 0.15;
            let divider = self.lanes == 2 && (au - LANE).abs() < 0.07 && dash;
            if center || edge || divider {
                hit.class = tag::ROAD_LINE;
                hit.albedo = [0.78, 0.78, 0.72];
            }
        } else if au < rh + sw {
            hit.class = tag::SIDEWALK;
            let tile = if fract(s / 1.2) < 0.04 || fract((au - rh) / 1.2) < 0.04 { 0.8 } else { 1.0 };
            let v = (0.42 + 0.08 * vnoise(u * 3.0, s * 3.0, key ^ 13)) * tile;
            hit.albedo = [v * 1.02, v, v * 0.96];
        } else {
            let far = k.map_or(Far::Terrain, |k| self.far[usize::from(u > 0.0)][k]);
            let shoulder = sw == 0.0 && au < rh + 1.6;
            let band = au - rh;
            let (class, albedo, wet) = if shoulder {
                (tag::GROUND, [0.36, 0.32, 0.27], true)
            } else {
                match far {
                    Far::Water if band > 8.0 => (tag::WATER, [0.04, 0.09, 0.13], false),
                    Far::Rail if band > 10.0 && band < 14.0 => {
                        let rail = ((band - 11.2).abs() < 0.05) || ((band - 12.7).abs() < 0.05);
                        let sleeper = fract(s / 0.65) < 0.3 && band > 10.8 && band < 13.1;
                        let v = if rail {
                            0.55
                        } else if sleeper {
                            0.3
                        } else {
                            0.34
                        };
                        (tag::RAIL_TRACK, [v, v * 0.95, v * 0.9], false)
                    }
                    Far::Ground => (tag::GROUND, [0.38, 0.33, 0.27], false),
                    _ => {
                        let g = 0.8 + 0.4 * vnoise(u * 0.8, s * 0.8, key ^ 14);
                        (tag::TERRAIN, [0.2 * g, 0.32 * g, 0.11 * g], false)
                    }
                }
            };
            hit.class = class;
            hit.albedo = albedo;
            hit.wet = wet;
            hit.gloss = if class == tag::WATER { 0.7 } else { 0.0 };
        }
        if ctx.light.snow > 0.0 {
            let cover =
                ctx.light.snow * if hit.class == tag::ROAD || hit.class == tag::ROAD_LINE { 0.35 } else { 0.85 };
            let patch = cover * (0.6 + 0.4 * vnoise(u * 1.5, s * 1.5, key ^ 15));
            if hit.class != tag::WATER {
                hit.albedo = lerp3(hit.albedo, [0.85, 0.87, 0.9], patch);
            }
        }
        hit
    }
}

/// Albedo, emitted light and gloss of the piece of surface `seg` at road position `s` and
/// height `y`, at night factor `night`: plain surfaces mottled, windows of dark glass above
/// the ground floor (a share `lit` of them lit at night, fixed per window), the wall
/// between windows mottled more faintly, slats plain.
fn surface_look(seg: &Seg, s: f64, y: f64, night: f64) -> (V3, V3, f64) {
    let mut albedo = seg.albedo;
    let mut emit = [0.0; 3];
    let mut gloss = 0.0;
    match seg.pattern {
        Pattern::Plain => {
            albedo = scale(albedo, 0.85 + 0.3 * vnoise(s * 0.7, y * 0.7, seg.key));
        }
        Pattern::Slats => {}
        Pattern::Windows { lit } => {
            let (cs, cy) = (s / 3.0, (y - 0.5) / 3.2);
            if y > 2.8 && fract(cs) > 0.25 && fract(cs) < 0.75 && fract(cy) > 0.3 && fract(cy) < 0.75 {
                albedo = [0.08, 0.1, 0.13];
                gloss = 0.4;
                let wh = hash(&[seg.key, cs.floor() as i64 as u64, cy.floor() as i64 as u64]);
                if unit(wh) < lit {
                    emit = scale([1.0, 0.8, 0.5], 0.7 * night);
                }
            } else {
                albedo = scale(albedo, 0.9 + 0.2 * vnoise(s * 0.3, y * 0.3, seg.key));
            }
        }
    }
    (albedo, emit, gloss)
}
