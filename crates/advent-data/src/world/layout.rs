//! The layout along the road, in 1 m cells of `s`: zones of city blocks, suburbs and open
//! road, and what each puts up on either side.
//!
//! A zone side lays pieces of lateral surfaces (buildings, walls, fences, hedges, guard
//! rails: vertical surfaces at constant `u`) and says what the ground beyond the sidewalk
//! is; roadside things (lamp posts, poles, signs, traffic lights, trees, props) are then
//! dotted along it, and bridges cross the road here and there. Every draw comes from the
//! scene's one sequential generator, so the order of the calls is part of the output:
//! left side then right, zones in order, a zone side's surfaces before its things, bridges
//! last. One function per zone keeps that order visible in `Scene::build_layout`.

use super::math::V3;
use super::Scene;
use crate::classes::carla as tag;
use crate::rng::SplitMix64;

/// Kinds of zone a drive passes through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Zone {
    City,
    Suburb,
    Open,
}

impl Zone {
    /// Width of the sidewalk in this zone (m); the open road has none.
    pub(super) fn sidewalk(self) -> f64 {
        match self {
            Zone::City => 3.0,
            Zone::Suburb => 2.0,
            Zone::Open => 0.0,
        }
    }
}

/// How a vertical lateral surface looks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Pattern {
    Plain,
    /// Windows on a grid; `lit` is the share of windows lit at night.
    Windows {
        lit: f64,
    },
    /// Vertical slats with gaps the ray passes through.
    Slats,
}

/// A piece of a lateral surface over a range of cells.
#[derive(Debug, Clone, Copy)]
pub(super) struct Seg {
    pub(super) class: u8,
    pub(super) y0: f64,
    pub(super) y1: f64,
    pub(super) albedo: V3,
    pub(super) pattern: Pattern,
    pub(super) key: u64,
}

/// A vertical surface at constant lateral offset, present in some 1 m cells.
#[derive(Debug, Clone)]
pub(super) struct Surface {
    pub(super) u: f64,
    /// Per cell: index into `segs` plus one, 0 where absent.
    pub(super) cells: Vec<u16>,
    pub(super) segs: Vec<Seg>,
}

/// What the ground is beyond the sidewalk, per side and cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Far {
    Terrain,
    Ground,
    Water,
    Rail,
}

/// Something placed in road coordinates that can be built into primitives at a time.
#[derive(Debug, Clone, Copy)]
pub(super) enum Thing {
    Pole { u: f64, s: f64, hgt: f64, lamp: bool },
    Sign { u: f64, s: f64, color: V3 },
    Light { u: f64, s: f64, phase: f64 },
    Tree { u: f64, s: f64, crown: f64, hgt: f64 },
    Prop { u: f64, s: f64, class: u8, size: V3, color: V3 },
    Bridge { s: f64, width: f64 },
}

/// Zones of 60–160 m over `n` cells: half of them city, three in ten suburb, two in ten
/// open road.
pub(super) fn draw_zones(g: &mut SplitMix64, n: usize) -> Vec<Zone> {
    let mut zones = Vec::with_capacity(n);
    while zones.len() < n {
        let z = match g.below(10) {
            0..=4 => Zone::City,
            5..=7 => Zone::Suburb,
            _ => Zone::Open,
        };
        let len = g.range(60.0, 160.0) as usize;
        zones.extend(std::iter::repeat_n(z, len));
    }
    zones.truncate(n);
    zones
}

/// What the layout collects before it goes into the [`Scene`].
struct Builder {
    /// Number of cells.
    n: usize,
    /// Lateral surfaces, in the order in which they were first asked for.
    surfaces: Vec<Surface>,
    /// Pieces of surface to lay: (surface, first cell, end cell, segment).
    placements: Vec<(usize, usize, usize, Seg)>,
    /// Roadside things and bridges, keyed by `s`.
    things: Vec<(f64, Thing)>,
}

impl Builder {
    /// Index of the surface at lateral offset `u`, made on first use.
    fn surface(&mut self, u: f64) -> usize {
        if let Some(i) = self.surfaces.iter().position(|s: &Surface| (s.u - u).abs() < 1e-9) {
            return i;
        }
        self.surfaces.push(Surface { u, cells: vec![0; self.n], segs: Vec::new() });
        self.surfaces.len() - 1
    }

    /// One side of a city zone (cells `a..b`, sidewalk ending at `|u| = edge`): buildings
    /// at two setbacks, alleys between, a back wall behind. Bare ground beyond.
    fn city(&mut self, g: &mut SplitMix64, side: f64, edge: f64, a: usize, b: usize) -> Far {
        let (front, back, wall) =
            (self.surface(side * edge), self.surface(side * (edge + 3.0)), self.surface(side * (edge + 14.0)));
        let mut k = a;
        while k < b {
            let len = g.range(8.0, 26.0) as usize;
            let end = (k + len).min(b);
            let tone = g.range(0.25, 0.6);
            let tint = [g.range(-0.06, 0.06), g.range(-0.04, 0.04), g.range(-0.06, 0.06)];
            let seg = Seg {
                class: tag::BUILDING,
                y0: 0.0,
                y1: g.range(7.0, 32.0),
                albedo: [tone + tint[0], tone + tint[1], tone + tint[2]],
                pattern: Pattern::Windows { lit: g.range(0.15, 0.5) },
                key: g.next_u64(),
            };
            self.placements.push((if g.chance(0.65) { front } else { back }, k, end, seg));
            k = end;
            // An alley, with a wall or a fence across it now and then.
            let gap = g.range(2.0, 6.0) as usize;
            let gend = (k + gap).min(b);
            if g.chance(0.5) {
                let fence = g.chance(0.5);
                let seg = Seg {
                    class: if fence { tag::FENCE } else { tag::WALL },
                    y0: 0.0,
                    y1: if fence { 1.8 } else { 2.6 },
                    albedo: if fence { [0.42, 0.3, 0.25] } else { [0.55, 0.52, 0.48] },
                    pattern: if fence { Pattern::Slats } else { Pattern::Plain },
                    key: g.next_u64(),
                };
                self.placements.push((front, k, gend, seg));
            }
            k = gend;
        }
        let seg = Seg {
            class: tag::WALL,
            y0: 0.0,
            y1: 5.0,
            albedo: [0.5, 0.47, 0.45],
            pattern: Pattern::Plain,
            key: g.next_u64(),
        };
        self.placements.push((wall, a, b, seg));
        Far::Ground
    }

    /// One side of a suburb zone: a hedge or a fence along the sidewalk, low houses set
    /// back. Terrain (gardens) beyond.
    fn suburb(&mut self, g: &mut SplitMix64, side: f64, edge: f64, a: usize, b: usize) -> Far {
        let line = self.surface(side * (edge + 0.3));
        let houses = self.surface(side * (edge + 9.0));
        let mut k = a;
        while k < b {
            let len = g.range(10.0, 30.0) as usize;
            let end = (k + len).min(b);
            let pick = g.below(3);
            if pick < 2 {
                let hedge = pick == 0;
                let seg = Seg {
                    class: if hedge { tag::VEGETATION } else { tag::FENCE },
                    y0: 0.0,
                    y1: if hedge { g.range(0.9, 1.6) } else { 1.2 },
                    albedo: if hedge { [0.12, 0.28, 0.08] } else { [0.5, 0.42, 0.35] },
                    pattern: if hedge { Pattern::Plain } else { Pattern::Slats },
                    key: g.next_u64(),
                };
                self.placements.push((line, k, end, seg));
            }
            if g.chance(0.7) {
                let tone = g.range(0.45, 0.75);
                let seg = Seg {
                    class: tag::BUILDING,
                    y0: 0.0,
                    y1: g.range(5.0, 9.0),
                    albedo: [tone, tone * 0.92, tone * 0.85],
                    pattern: Pattern::Windows { lit: g.range(0.2, 0.6) },
                    key: g.next_u64(),
                };
                self.placements.push((houses, k + 2.min(end - k), end.saturating_sub(2).max(k), seg));
            }
            k = end;
        }
        Far::Terrain
    }

    /// One side of an open-road zone (road half-width `rh`): a guard rail most of the
    /// time; beyond, water or a rail track now and then, else ground or terrain.
    fn open(&mut self, g: &mut SplitMix64, side: f64, rh: f64, a: usize, b: usize) -> Far {
        let rail = self.surface(side * (rh + 1.2));
        if g.chance(0.7) {
            let seg = Seg {
                class: tag::GUARD_RAIL,
                y0: 0.35,
                y1: 0.8,
                albedo: [0.62, 0.64, 0.66],
                pattern: Pattern::Plain,
                key: g.next_u64(),
            };
            self.placements.push((rail, a, b, seg));
        }
        match g.below(6) {
            0 => Far::Water,
            1 => Far::Rail,
            2 => Far::Ground,
            _ => Far::Terrain,
        }
    }

    /// The surfaces with their pieces laid into the cells, in placement order (a later
    /// piece takes over an earlier one's cells), and the things.
    fn finish(self) -> (Vec<Surface>, Vec<(f64, Thing)>) {
        let mut surfaces = self.surfaces;
        for (si, a, b, seg) in self.placements {
            if b <= a {
                continue;
            }
            let surf = &mut surfaces[si];
            surf.segs.push(seg);
            let id = surf.segs.len() as u16;
            for c in &mut surf.cells[a..b] {
                *c = id;
            }
        }
        (surfaces, self.things)
    }
}

impl Scene {
    /// Runs of equal zones over the first `n` cells: (first cell, end cell, zone).
    pub(super) fn zone_range(&self, n: usize) -> Vec<(usize, usize, Zone)> {
        let mut out = Vec::new();
        let mut a = 0;
        for k in 1..=n {
            if k == n || self.zones[k] != self.zones[a] {
                out.push((a, k, self.zones[a]));
                a = k;
            }
        }
        out
    }

    /// Lays out both sides of every zone, then the bridges, and fills `surfaces`, `far`,
    /// `things` (sorted by `s`) and `lamps`.
    pub(super) fn build_layout(&mut self, g: &mut SplitMix64, n: usize) {
        let rh = self.road_half;
        let mut b = Builder { n, surfaces: Vec::new(), placements: Vec::new(), things: Vec::new() };
        let zones = self.zone_range(n);
        for side in [-1.0f64, 1.0] {
            let si = usize::from(side > 0.0);
            for &(a, z_end, zone) in &zones {
                let edge = rh + self.sidewalk[a];
                let far = match zone {
                    Zone::City => b.city(g, side, edge, a, z_end),
                    Zone::Suburb => b.suburb(g, side, edge, a, z_end),
                    Zone::Open => b.open(g, side, rh, a, z_end),
                };
                self.far[si][a..z_end].fill(far);
                self.roadside_things(g, &mut b.things, side, zone, a, z_end);
            }
        }
        self.bridges(g, &zones, &mut b.things);
        let (surfaces, mut things) = b.finish();
        things.sort_by(|x, y| x.0.total_cmp(&y.0));
        self.surfaces = surfaces;
        self.things = things;
        self.lamps = self.lamp_lights();
    }

    /// Things along one side of the zone of cells `a..b`, 6–14 m apart: a lamp post every
    /// 22–34 m, and at each step one of a pole, a sign, a traffic light (not on the open
    /// road), a tree (seldom in the city) or a prop (on a sidewalk), or nothing.
    fn roadside_things(
        &self,
        g: &mut SplitMix64,
        things: &mut Vec<(f64, Thing)>,
        side: f64,
        zone: Zone,
        a: usize,
        b: usize,
    ) {
        let rh = self.road_half;
        let n = self.sidewalk.len();
        let mut s = self.s_lo + a as f64 + g.range(0.0, 10.0);
        let s_end = self.s_lo + b as f64;
        let lamp_every = g.range(22.0, 34.0);
        let mut next_lamp = s + g.range(0.0, lamp_every);
        while s < s_end {
            let sw = self.sidewalk[((s - self.s_lo) as usize).min(n - 1)];
            let curb = side * (rh + 0.5);
            if s >= next_lamp {
                things.push((s, Thing::Pole { u: curb, s, hgt: 7.0, lamp: true }));
                next_lamp += lamp_every;
            }
            match g.below(12) {
                0 => things.push((s, Thing::Pole { u: curb, s, hgt: g.range(3.0, 6.0), lamp: false })),
                1 => {
                    let colors = [[0.7, 0.1, 0.1], [0.1, 0.2, 0.7], [0.8, 0.8, 0.8], [0.85, 0.7, 0.1]];
                    things.push((s, Thing::Sign { u: curb, s, color: colors[g.below(4)] }))
                }
                2 if zone != Zone::Open => things.push((s, Thing::Light { u: curb, s, phase: g.f64() })),
                3..=5 if zone != Zone::City || g.chance(0.3) => {
                    // Just inside the sidewalk's outer edge where there is one, else 4–14 m off the road.
                    let u = if zone == Zone::Open || sw == 0.0 {
                        side * (rh + g.range(4.0, 14.0))
                    } else {
                        side * (rh + sw - 0.6)
                    };
                    things.push((s, Thing::Tree { u, s, crown: g.range(1.2, 2.8), hgt: g.range(3.0, 6.0) }))
                }
                6 if sw > 0.0 => {
                    let (class, size, color) = match g.below(3) {
                        0 => (tag::STATIC, [0.3, 0.45, 0.9], [0.3, 0.25, 0.2]),
                        1 => (tag::DYNAMIC, [0.35, 0.5, 0.35], [0.15, 0.35, 0.2]),
                        _ => (tag::OTHER, [0.6, 1.1, 0.6], [0.5, 0.5, 0.2]),
                    };
                    let u = side * (rh + sw * g.range(0.6, 0.9));
                    things.push((s, Thing::Prop { u, s, class, size, color }))
                }
                _ => {}
            }
            s += g.range(6.0, 14.0);
        }
    }

    /// Now and then a bridge crosses the road: an overpass in the city, a road bridge in
    /// the open (zones longer than 30 m, four in ten of them; never in a suburb).
    fn bridges(&self, g: &mut SplitMix64, zones: &[(usize, usize, Zone)], things: &mut Vec<(f64, Thing)>) {
        for &(a, b, zone) in zones {
            if zone != Zone::Suburb && b - a > 30 && g.chance(0.4) {
                let s = self.s_lo + g.range(a as f64 + 10.0, b as f64 - 10.0);
                things.push((s, Thing::Bridge { s, width: g.range(6.0, 10.0) }));
            }
        }
    }

    /// Where the lamp posts' lights shine from, keyed by `s`: just under the lamp head at
    /// the end of the arm, 1.2 m from the pole towards the road's centre.
    fn lamp_lights(&self) -> Vec<(f64, V3)> {
        self.things
            .iter()
            .filter_map(|&(s, t)| match t {
                Thing::Pole { u, lamp: true, hgt, .. } => {
                    let (x, z) = self.road.to_world(u - u.signum() * 1.2, s);
                    Some((s, [x, hgt - 0.3, z]))
                }
                _ => None,
            })
            .collect()
    }
}
