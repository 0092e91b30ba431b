//! The weather world's renderer: a procedural 3-D street ray cast per pixel.
//!
//! A [`Scene`] is one drive: a road (straight, or a circular arc of gentle curvature, both
//! intersected exactly), its layout along the road (zones of city blocks, suburbs and open
//! road with buildings, walls, fences, guard rails, hedges, poles, lamps, signs, traffic
//! lights, trees, props, water, rail tracks and bridges), and agents that move as pure
//! functions of time (vehicles in lanes both ways, pedestrians on the sidewalks). Frame `f`
//! of a scene under a [`WeatherParameters`] renders to an RGB image, a label image of CARLA
//! 0.9.13 tags taken from the geometry the pixel's ray hit, and a depth map.
//!
//! Road coordinates: `s` is the distance along the road, `u` the signed lateral offset
//! (positive to the right of the driving direction), `y` the height above the ground.
//! World coordinates: x right, y up, z forward at the start of the road.
//!
//! Weather (see `shade` and `post`): Koschmieder's law `I = J·t + A·(1 − t)`,
//! `t = exp(−β·d)` on the per-pixel depth; rain streaks and snow flakes drawn anew every
//! frame; a darker, wet, reflective road; night as a low sun, gamma darkening, street lamps,
//! headlights and Poisson–Gaussian sensor noise drawn anew every frame; clouds as lower
//! contrast and saturation. Labels never depend on the weather, as in CARLA.
//!
//! Everything is a pure function of (seed, sequence, frame): frames can be rendered in any
//! order on any number of threads with byte-identical results, and transcendental functions
//! come from the pure-Rust `libm` crate rather than the platform's, so the bytes do not
//! depend on the C library either. This module does no I/O.

use crate::classes::carla as tag;
use crate::rng::{hash, unit, SplitMix64};
use crate::weather::WeatherParameters;

type V3 = [f64; 3];

#[inline]
fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
fn scale(a: V3, k: f64) -> V3 {
    [a[0] * k, a[1] * k, a[2] * k]
}
#[inline]
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
#[inline]
fn norm(a: V3) -> V3 {
    scale(a, 1.0 / dot(a, a).sqrt())
}
#[inline]
fn mul3(a: V3, b: V3) -> V3 {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}
#[inline]
fn lerp3(a: V3, b: V3, f: f64) -> V3 {
    add(a, scale(sub(b, a), f))
}
#[inline]
fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}
/// floor for |x| < 2^52, without a libm call (baseline x86-64 has no rounding instruction).
#[inline]
fn ffloor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}
#[inline]
fn fract(x: f64) -> f64 {
    x - ffloor(x)
}

/// atan2 to within 2e-6 rad (an odd degree-11 polynomial on [0, 1] after octant
/// reduction; the bound is checked against libm in the tests): at the radii of our roads
/// (250–700 m) that is under 1.5 mm along the road, far below a pixel, and it is several
/// times faster than libm's.
#[inline]
fn fast_atan2(y: f64, x: f64) -> f64 {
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
fn vnoise(x: f64, y: f64, key: u64) -> f64 {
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

/// Size and optics of the rendered frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderConfig {
    /// Image height in pixels.
    pub height: u32,
    /// Image width in pixels.
    pub width: u32,
    /// Horizontal field of view in degrees (CARLA's default camera: 90).
    pub fov_deg: f64,
    /// Frames per second of the simulated recording.
    pub fps: f64,
}

impl Default for RenderConfig {
    fn default() -> Self {
        RenderConfig { height: 128, width: 256, fov_deg: 90.0, fps: 10.0 }
    }
}

/// One rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedFrame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// RGB, row-major, 3 bytes a pixel.
    pub rgb: Vec<u8>,
    /// CARLA 0.9.13 tags, row-major.
    pub label: Vec<u8>,
    /// Distance along each pixel's ray in metres (`f32::INFINITY` for sky).
    pub depth: Vec<f32>,
}

// ---------------------------------------------------------------------------------------
// The road

/// A road of constant signed curvature `kappa` (1/m; positive turns left, 0 is straight),
/// starting at the world origin heading +z.
#[derive(Debug, Clone, Copy)]
struct Road {
    kappa: f64,
}

impl Road {
    fn sigma_r(&self) -> (f64, f64) {
        (self.kappa.signum(), 1.0 / self.kappa.abs())
    }

    /// World (x, z) → road (u, s).
    fn to_road(self, x: f64, z: f64) -> (f64, f64) {
        if self.kappa == 0.0 {
            return (x, z);
        }
        let (sg, r) = self.sigma_r();
        let dx = x + sg * r;
        let rho = (dx * dx + z * z).sqrt();
        (sg * (rho - r), r * fast_atan2(z, sg * dx))
    }

    /// Road (u, s) → world (x, z).
    fn to_world(self, u: f64, s: f64) -> (f64, f64) {
        if self.kappa == 0.0 {
            return (u, s);
        }
        let (sg, r) = self.sigma_r();
        let th = s / r;
        let rho = r + sg * u;
        (-sg * r + sg * rho * libm::cos(th), rho * libm::sin(th))
    }

    /// Unit tangent (x, z) at arclength `s`.
    fn heading(&self, s: f64) -> (f64, f64) {
        if self.kappa == 0.0 {
            return (0.0, 1.0);
        }
        let (sg, r) = self.sigma_r();
        let th = s / r;
        (-sg * libm::sin(th), libm::cos(th))
    }

    /// Ray parameters `t` where the ray (origin `o`, direction `d`, both (x, z)) meets the
    /// vertical surface of constant lateral offset `u`; up to two, NaN where none.
    fn lateral_hits(&self, o: (f64, f64), d: (f64, f64), u: f64) -> [f64; 2] {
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

// ---------------------------------------------------------------------------------------
// The layout along the road

/// Kinds of zone a drive passes through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Zone {
    City,
    Suburb,
    Open,
}

/// How a vertical lateral surface looks.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Pattern {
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
struct Seg {
    class: u8,
    y0: f64,
    y1: f64,
    albedo: V3,
    pattern: Pattern,
    key: u64,
}

/// A vertical surface at constant lateral offset, present in some 1 m cells.
#[derive(Debug, Clone)]
struct Surface {
    u: f64,
    /// Per cell: index into `segs` plus one, 0 where absent.
    cells: Vec<u16>,
    segs: Vec<Seg>,
}

/// What the ground is beyond the sidewalk, per side and cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Far {
    Terrain,
    Ground,
    Water,
    Rail,
}

#[derive(Debug, Clone, Copy)]
enum Prim {
    /// Oriented box: centre, half extents (right, up, forward), heading (x, z).
    Box {
        c: V3,
        h: V3,
        hd: (f64, f64),
    },
    /// Vertical cylinder: base centre, radius, height.
    Cyl {
        c: V3,
        r: f64,
        hgt: f64,
    },
    Sphere {
        c: V3,
        r: f64,
    },
}

#[derive(Debug, Clone, Copy)]
struct Obj {
    prim: Prim,
    class: u8,
    albedo: V3,
    /// Emitted light, scaled by the night factor where `night_only`.
    emit: V3,
    night_only: bool,
}

/// Something placed in road coordinates that can be built into primitives at a time.
#[derive(Debug, Clone, Copy)]
enum Thing {
    Pole { u: f64, s: f64, hgt: f64, lamp: bool },
    Sign { u: f64, s: f64, color: V3 },
    Light { u: f64, s: f64, phase: f64 },
    Tree { u: f64, s: f64, crown: f64, hgt: f64 },
    Prop { u: f64, s: f64, class: u8, size: V3, color: V3 },
    Bridge { s: f64, width: f64 },
}

#[derive(Debug, Clone, Copy)]
struct Vehicle {
    u: f64,
    s0: f64,
    v: f64,
    len: f64,
    wid: f64,
    hgt: f64,
    color: V3,
}

#[derive(Debug, Clone, Copy)]
struct Walker {
    u: f64,
    s0: f64,
    v: f64,
    color: V3,
    phase: f64,
}

/// One drive: road, layout, agents, camera motion. Built once per sequence.
#[derive(Debug, Clone)]
pub struct Scene {
    key: u64,
    road: Road,
    s_lo: f64,
    zones: Vec<Zone>,
    road_half: f64,
    lanes: usize,
    sidewalk: Vec<f64>,
    far: [Vec<Far>; 2],
    surfaces: Vec<Surface>,
    things: Vec<(f64, Thing)>,
    lamps: Vec<(f64, V3)>,
    vehicles: Vec<Vehicle>,
    walkers: Vec<Walker>,
    speed: f64,
    cam_u: f64,
    fps: f64,
}

const LANE: f64 = 3.5;
const LOOKAHEAD: f64 = 260.0;
const CAM_HEIGHT: f64 = 1.6;

impl Scene {
    /// Builds the drive of sequence `index` of a data set with `seed`, long enough for
    /// `frames` frames at `fps`.
    pub fn generate(seed: u64, index: u64, frames: usize, fps: f64) -> Scene {
        let key = hash(&[seed, index, 0x5ce4e]);
        let mut g = SplitMix64::new(&[key, 1]);
        let kappa = if g.chance(0.35) { 0.0 } else { (if g.chance(0.5) { 1.0 } else { -1.0 }) / g.range(250.0, 700.0) };
        let speed = g.range(5.0, 13.0);
        let lanes = if g.chance(0.7) { 1 } else { 2 };
        let road_half = LANE * lanes as f64;
        let s_start = 30.0;
        let s_lo = s_start - 40.0;
        let s_hi = s_start + speed * 1.2 * frames as f64 / fps + LOOKAHEAD + 40.0;
        let n = (s_hi - s_lo).ceil() as usize + 1;

        // Zones of 60–160 m.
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
        let sidewalk: Vec<f64> = zones
            .iter()
            .map(|z| match z {
                Zone::City => 3.0,
                Zone::Suburb => 2.0,
                Zone::Open => 0.0,
            })
            .collect();

        let mut scene = Scene {
            key,
            road: Road { kappa },
            s_lo,
            zones,
            road_half,
            lanes,
            sidewalk,
            far: [vec![Far::Terrain; n], vec![Far::Terrain; n]],
            surfaces: Vec::new(),
            things: Vec::new(),
            lamps: Vec::new(),
            vehicles: Vec::new(),
            walkers: Vec::new(),
            speed,
            cam_u: LANE * 0.5,
            fps,
        };
        scene.build_layout(&mut g, n);
        scene.build_agents(&mut g, frames, s_start);
        scene
    }

    fn cell(&self, s: f64) -> Option<usize> {
        let k = (s - self.s_lo).floor();
        (k >= 0.0 && (k as usize) < self.zones.len()).then_some(k as usize)
    }

    fn zone_range(&self, n: usize) -> Vec<(usize, usize, Zone)> {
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

    fn build_layout(&mut self, g: &mut SplitMix64, n: usize) {
        let rh = self.road_half;
        let mut surfaces: Vec<Surface> = Vec::new();
        let mut surface = |u: f64| -> usize {
            if let Some(i) = surfaces.iter().position(|s: &Surface| (s.u - u).abs() < 1e-9) {
                return i;
            }
            surfaces.push(Surface { u, cells: vec![0; n], segs: Vec::new() });
            surfaces.len() - 1
        };
        let mut placements: Vec<(usize, usize, usize, Seg)> = Vec::new(); // (surface, a, b, seg)
        let mut things: Vec<(f64, Thing)> = Vec::new();
        let zones = self.zone_range(n);
        for side in [-1.0f64, 1.0] {
            let si = usize::from(side > 0.0);
            for &(a, b, zone) in &zones {
                let edge = rh + self.sidewalk[a];
                match zone {
                    Zone::City => {
                        // Buildings at two setbacks, alleys between, a back wall behind.
                        let (front, back, wall) =
                            (surface(side * edge), surface(side * (edge + 3.0)), surface(side * (edge + 14.0)));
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
                            placements.push((if g.chance(0.65) { front } else { back }, k, end, seg));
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
                                placements.push((front, k, gend, seg));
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
                        placements.push((wall, a, b, seg));
                        for f in &mut self.far[si][a..b] {
                            *f = Far::Ground;
                        }
                    }
                    Zone::Suburb => {
                        // A hedge or a fence along the sidewalk, low houses set back.
                        let line = surface(side * (edge + 0.3));
                        let houses = surface(side * (edge + 9.0));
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
                                placements.push((line, k, end, seg));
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
                                placements.push((houses, k + 2.min(end - k), end.saturating_sub(2).max(k), seg));
                            }
                            k = end;
                        }
                    }
                    Zone::Open => {
                        // Guard rails; water or a rail track now and then; terrain and ground.
                        let rail = surface(side * (rh + 1.2));
                        if g.chance(0.7) {
                            let seg = Seg {
                                class: tag::GUARD_RAIL,
                                y0: 0.35,
                                y1: 0.8,
                                albedo: [0.62, 0.64, 0.66],
                                pattern: Pattern::Plain,
                                key: g.next_u64(),
                            };
                            placements.push((rail, a, b, seg));
                        }
                        let far = match g.below(6) {
                            0 => Far::Water,
                            1 => Far::Rail,
                            2 => Far::Ground,
                            _ => Far::Terrain,
                        };
                        for f in &mut self.far[si][a..b] {
                            *f = far;
                        }
                    }
                }
                // Things along this side of the zone.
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
        }
        // Now and then a bridge crosses the road: an overpass in the city, a road bridge in
        // the open.
        for &(a, b, zone) in &zones {
            if zone != Zone::Suburb && b - a > 30 && g.chance(0.4) {
                let s = self.s_lo + g.range(a as f64 + 10.0, b as f64 - 10.0);
                things.push((s, Thing::Bridge { s, width: g.range(6.0, 10.0) }));
            }
        }
        for (si, a, b, seg) in placements {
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
        things.sort_by(|x, y| x.0.total_cmp(&y.0));
        self.lamps = things
            .iter()
            .filter_map(|&(s, t)| match t {
                Thing::Pole { u, lamp: true, hgt, .. } => {
                    let (x, z) = self.road.to_world(u - u.signum() * 1.2, s);
                    Some((s, [x, hgt - 0.3, z]))
                }
                _ => None,
            })
            .collect();
        self.surfaces = surfaces;
        self.things = things;
    }

    fn build_agents(&mut self, g: &mut SplitMix64, frames: usize, s_start: f64) {
        let dur = frames as f64 / self.fps;
        let span = self.speed * dur + LOOKAHEAD;
        let palette = [
            [0.6, 0.05, 0.05],
            [0.05, 0.1, 0.4],
            [0.8, 0.8, 0.8],
            [0.08, 0.08, 0.08],
            [0.5, 0.5, 0.52],
            [0.7, 0.6, 0.1],
            [0.1, 0.3, 0.15],
        ];
        for lane in 0..self.lanes {
            for dir in [-1.0f64, 1.0] {
                let u = dir * LANE * (lane as f64 + 0.5);
                let ego_lane = dir > 0.0 && lane == 0;
                let mut s = s_start + if ego_lane { g.range(12.0, 30.0) } else { g.range(-30.0, 20.0) };
                let count = (span / g.range(30.0, 70.0)) as usize + 1;
                let mut lane_cars: Vec<Vehicle> = Vec::with_capacity(count);
                for _ in 0..count {
                    let big = g.chance(0.15);
                    // Each its own speed; ego-lane traffic is faster than the ego car.
                    let v = if ego_lane { self.speed * g.range(1.15, 1.5) } else { dir * g.range(6.0, 14.0) };
                    lane_cars.push(Vehicle {
                        u: u + g.range(-0.3, 0.3),
                        s0: s,
                        v,
                        len: if big { g.range(7.0, 11.0) } else { g.range(3.8, 5.0) },
                        wid: if big { 2.4 } else { g.range(1.7, 1.95) },
                        hgt: if big { g.range(2.8, 3.4) } else { g.range(1.4, 1.7) },
                        color: palette[g.below(palette.len())],
                    });
                    s += g.range(14.0, 60.0) + if ego_lane { 10.0 } else { 0.0 };
                }
                // No vehicle catches up with the one ahead of it within the sequence: going
                // from the front of the queue backwards, a follower is slowed to at most the
                // speed that keeps a 2 m gap at the end.
                lane_cars.sort_by(|a, b| (dir * b.s0).total_cmp(&(dir * a.s0)));
                for k in 1..lane_cars.len() {
                    let lead = lane_cars[k - 1];
                    let car = &mut lane_cars[k];
                    let gap = dir * (lead.s0 - car.s0) - 0.5 * (lead.len + car.len) - 2.0;
                    let max_speed = lead.v.abs() + gap.max(0.0) / dur.max(1e-9);
                    car.v = dir * car.v.abs().min(max_speed);
                }
                self.vehicles.extend(lane_cars);
            }
        }
        let mut s = self.s_lo + 10.0;
        let s_end = s_start + span;
        while s < s_end {
            let k = ((s - self.s_lo) as usize).min(self.sidewalk.len() - 1);
            let sw = self.sidewalk[k];
            if sw > 0.0 {
                let side = if g.chance(0.5) { -1.0 } else { 1.0 };
                self.walkers.push(Walker {
                    u: side * (self.road_half + sw * g.range(0.25, 0.75)),
                    s0: s,
                    v: g.range(0.8, 1.7) * if g.chance(0.5) { -1.0 } else { 1.0 },
                    color: palette[g.below(palette.len())],
                    phase: g.range(0.0, 6.3),
                });
            }
            s += g.range(4.0, 18.0);
        }
    }

    /// Distance along the road of the camera at time `t` (seconds): speed varies gently.
    fn cam_s(&self, t: f64) -> f64 {
        let w = 0.35;
        30.0 + self.speed * t + 0.08 * self.speed / w * libm::sin(w * t)
    }

    /// Primitives of every object near the road stretch [s0, s1] at time `t`.
    fn objects(&self, t: f64, s0: f64, s1: f64) -> Vec<Obj> {
        let mut out = Vec::new();
        let pos = |u: f64, s: f64, y: f64| -> V3 {
            let (x, z) = self.road.to_world(u, s);
            [x, y, z]
        };
        let lo = self.things.partition_point(|(s, _)| *s < s0 - 20.0);
        let none = [0.0; 3];
        for &(s, thing) in &self.things[lo..] {
            if s > s1 {
                break;
            }
            let hd = self.road.heading(s);
            match thing {
                Thing::Pole { u, s, hgt, lamp } => {
                    out.push(Obj {
                        prim: Prim::Cyl { c: pos(u, s, 0.0), r: 0.12, hgt },
                        class: tag::POLE,
                        albedo: [0.45; 3],
                        emit: none,
                        night_only: false,
                    });
                    if lamp {
                        let arm = u - u.signum() * 0.6;
                        out.push(Obj {
                            prim: Prim::Box { c: pos(arm, s, hgt - 0.1), h: [0.6, 0.08, 0.12], hd },
                            class: tag::POLE,
                            albedo: [0.4; 3],
                            emit: none,
                            night_only: false,
                        });
                        out.push(Obj {
                            prim: Prim::Box { c: pos(u - u.signum() * 1.2, s, hgt - 0.22), h: [0.25, 0.06, 0.15], hd },
                            class: tag::POLE,
                            albedo: [0.8; 3],
                            emit: [3.0, 2.6, 1.8],
                            night_only: true,
                        });
                    }
                }
                Thing::Sign { u, s, color } => {
                    out.push(Obj {
                        prim: Prim::Cyl { c: pos(u, s, 0.0), r: 0.05, hgt: 2.3 },
                        class: tag::POLE,
                        albedo: [0.5; 3],
                        emit: none,
                        night_only: false,
                    });
                    out.push(Obj {
                        prim: Prim::Box { c: pos(u, s, 2.5), h: [0.35, 0.35, 0.03], hd },
                        class: tag::TRAFFIC_SIGN,
                        albedo: color,
                        emit: none,
                        night_only: false,
                    });
                }
                Thing::Light { u, s, phase } => {
                    out.push(Obj {
                        prim: Prim::Cyl { c: pos(u, s, 0.0), r: 0.1, hgt: 4.0 },
                        class: tag::POLE,
                        albedo: [0.3; 3],
                        emit: none,
                        night_only: false,
                    });
                    let cycle = fract(t / 30.0 + phase);
                    let lamp = if cycle < 0.45 {
                        [2.5, 0.15, 0.1]
                    } else if cycle < 0.55 {
                        [2.5, 1.6, 0.1]
                    } else {
                        [0.1, 2.2, 0.6]
                    };
                    out.push(Obj {
                        prim: Prim::Box { c: pos(u, s, 4.4), h: [0.18, 0.45, 0.15], hd },
                        class: tag::TRAFFIC_LIGHT,
                        albedo: [0.12, 0.12, 0.1],
                        emit: scale(lamp, 0.5),
                        night_only: false,
                    });
                }
                Thing::Tree { u, s, crown, hgt } => {
                    let bark = [0.25, 0.18, 0.1];
                    out.push(Obj {
                        prim: Prim::Cyl { c: pos(u, s, 0.0), r: 0.18, hgt },
                        class: tag::VEGETATION,
                        albedo: bark,
                        emit: none,
                        night_only: false,
                    });
                    out.push(Obj {
                        prim: Prim::Sphere { c: pos(u, s, hgt + crown * 0.7), r: crown },
                        class: tag::VEGETATION,
                        albedo: [0.13, 0.3, 0.08],
                        emit: none,
                        night_only: false,
                    });
                }
                Thing::Prop { u, s, class, size, color } => out.push(Obj {
                    prim: Prim::Box { c: pos(u, s, size[1]), h: size, hd },
                    class,
                    albedo: color,
                    emit: none,
                    night_only: false,
                }),
                Thing::Bridge { s, width } => {
                    let span = self.road_half + 25.0;
                    out.push(Obj {
                        prim: Prim::Box { c: pos(0.0, s, 6.2), h: [span, 0.7, width * 0.5], hd },
                        class: tag::BRIDGE,
                        albedo: [0.5, 0.47, 0.42],
                        emit: none,
                        night_only: false,
                    });
                    for side in [-1.0, 1.0] {
                        out.push(Obj {
                            prim: Prim::Box { c: pos(side * (self.road_half + 2.5), s, 2.75), h: [0.6, 2.75, 0.8], hd },
                            class: tag::BRIDGE,
                            albedo: [0.45, 0.43, 0.4],
                            emit: none,
                            night_only: false,
                        });
                    }
                }
            }
        }
        for v in &self.vehicles {
            let s = v.s0 + v.v * t;
            if s < s0 - 10.0 || s > s1 {
                continue;
            }
            let hd = self.road.heading(s);
            let body_h = v.hgt * 0.55;
            out.push(Obj {
                prim: Prim::Box { c: pos(v.u, s, 0.3 + body_h * 0.5), h: [v.wid * 0.5, body_h * 0.5, v.len * 0.5], hd },
                class: tag::VEHICLES,
                albedo: v.color,
                emit: none,
                night_only: false,
            });
            let cab = v.hgt - 0.3 - body_h;
            out.push(Obj {
                prim: Prim::Box {
                    c: pos(v.u, s - v.v.signum() * v.len * 0.05, 0.3 + body_h + cab * 0.5),
                    h: [v.wid * 0.45, cab * 0.5, v.len * 0.3],
                    hd,
                },
                class: tag::VEHICLES,
                albedo: lerp3(v.color, [0.08, 0.1, 0.12], 0.6),
                emit: none,
                night_only: false,
            });
            // Head lights (front, white) and rear lights (red), lit at night.
            let fwd = v.v.signum();
            for (ds, col) in [(fwd * v.len * 0.5, [4.0, 3.8, 3.2]), (-fwd * v.len * 0.5, [1.5, 0.05, 0.05])] {
                for lat in [-0.35, 0.35] {
                    out.push(Obj {
                        prim: Prim::Box { c: pos(v.u + lat * v.wid, s + ds, 0.75), h: [0.16, 0.07, 0.05], hd },
                        class: tag::VEHICLES,
                        albedo: [0.8; 3],
                        emit: col,
                        night_only: true,
                    });
                }
            }
        }
        for w in &self.walkers {
            let s = w.s0 + w.v * t;
            if s < s0 - 5.0 || s > s1 {
                continue;
            }
            let bob = 0.03 * libm::sin(t * 6.0 + w.phase).abs();
            out.push(Obj {
                prim: Prim::Cyl { c: pos(w.u, s, 0.0), r: 0.22, hgt: 1.45 + bob },
                class: tag::PEDESTRIAN,
                albedo: w.color,
                emit: none,
                night_only: false,
            });
            out.push(Obj {
                prim: Prim::Sphere { c: pos(w.u, s, 1.6 + bob), r: 0.13 },
                class: tag::PEDESTRIAN,
                albedo: [0.55, 0.4, 0.3],
                emit: none,
                night_only: false,
            });
        }
        out
    }
}

// ---------------------------------------------------------------------------------------
// Ray casting

#[derive(Debug, Clone, Copy)]
struct Hit {
    t: f64,
    class: u8,
    albedo: V3,
    normal: V3,
    emit: V3,
    /// Wet-able ground (road, lines, sidewalk): darker and reflective when wet.
    wet: bool,
    /// Shininess of the surface (water, glass, car paint).
    gloss: f64,
}

/// Distance at which the sky is taken to be for fog (m).
const SKY_T: f64 = 400.0;
/// Extinction of clear air (1/m).
const HAZE: f64 = 0.0015;

impl Hit {
    fn sky() -> Hit {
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

fn intersect(prim: &Prim, o: V3, d: V3) -> Option<(f64, V3)> {
    match *prim {
        Prim::Sphere { c, r } => {
            let oc = sub(o, c);
            let b = dot(oc, d);
            let disc = b * b - (dot(oc, oc) - r * r);
            if disc < 0.0 {
                return None;
            }
            let t = -b - disc.sqrt();
            (t > 1e-3).then(|| (t, norm(sub(add(o, scale(d, t)), c))))
        }
        Prim::Cyl { c, r, hgt } => {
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
        Prim::Box { c, h, hd } => {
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
    }
}

/// Screen-space bounding box (rows, columns, inclusive) of a primitive, or None when it is
/// behind the camera or off screen.
fn screen_box(prim: &Prim, cam: &Camera) -> Option<(usize, usize, usize, usize)> {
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

#[derive(Debug, Clone, Copy)]
/// A pinhole camera with a vertical image plane: `fwd` and `right` are horizontal, `up` is
/// +y, and the pitch is a shift of the principal point (row `cy`). The look is that of a
/// slightly tilted camera (tilt-shift: verticals stay vertical), and every column of the
/// image shares one horizontal direction, so lateral surfaces are intersected once per
/// column rather than once per pixel.
struct Camera {
    pos: V3,
    right: V3,
    up: V3,
    fwd: V3,
    focal: f64,
    w: f64,
    h: f64,
    cy: f64,
}

impl Camera {
    /// Unnormalised ray of pixel (i, j): horizontal part `fwd + x·right`, height `y`.
    fn ray(&self, i: usize, j: usize) -> V3 {
        let x = (j as f64 + 0.5 - self.w * 0.5) / self.focal;
        let y = (self.cy - (i as f64 + 0.5)) / self.focal;
        add(add(self.fwd, scale(self.right, x)), [0.0, y, 0.0])
    }
}

/// A lateral surface crossed by a column's horizontal ray: at horizontal distance `l`
/// (along the unnormalised ray's horizontal part), at road position `s`.
#[derive(Debug, Clone, Copy)]
struct ColumnHit {
    l: f64,
    s: f64,
    surface: u16,
    seg: u16,
}

/// Light and atmosphere of one frame, derived once from the weather.
#[derive(Debug, Clone, Copy)]
struct Light {
    day: f64,
    night: f64,
    sun_dir: V3,
    sun_col: V3,
    sun: f64,
    ambient: V3,
    cloud: f64,
    rain: f64,
    wet: f64,
    deposits: f64,
    snow: f64,
    beta: f64,
    fog_start: f64,
    airlight: V3,
    wind: f64,
    /// Sky colour at the horizon (warm at sunset).
    horizon: V3,
}

impl Light {
    fn new(w: &WeatherParameters) -> Light {
        let alt = w.sun_altitude_angle;
        let day = smoothstep(-8.0, 10.0, alt);
        let cloud = w.cloudiness / 100.0;
        let rain = w.precipitation / 100.0;
        let snow = w.snow / 100.0;
        let (e, az) = (alt.max(2.0).to_radians(), w.sun_azimuth_angle.to_radians());
        let sun_dir = [libm::cos(e) * libm::sin(az), libm::sin(e), libm::cos(e) * libm::cos(az)];
        let warm = 1.0 - smoothstep(4.0, 25.0, alt);
        let sun_col = lerp3([1.0, 0.96, 0.88], [1.0, 0.55, 0.3], warm);
        let sun = day * (1.0 - 0.85 * cloud) * (1.0 - 0.5 * rain) * 1.1;
        let sky_amb = lerp3([0.35, 0.4, 0.5], [0.45, 0.45, 0.47], cloud);
        let ambient = add(scale(sky_amb, day * (0.55 + 0.2 * cloud) * (1.0 - 0.35 * rain)), [0.012, 0.014, 0.022]);
        let fog = w.fog_density / 100.0;
        let beta = HAZE + 0.11 * libm::pow(fog, 1.5) + 0.012 * snow + 0.008 * rain;
        let airlight = add(
            scale(lerp3([0.72, 0.76, 0.82], [0.62, 0.63, 0.65], cloud), day * (1.0 - 0.4 * rain)),
            [0.02, 0.02, 0.025],
        );
        Light {
            day,
            night: 1.0 - day,
            sun_dir,
            sun_col,
            sun,
            ambient,
            cloud,
            rain,
            wet: w.wetness / 100.0,
            deposits: w.precipitation_deposits / 100.0,
            snow,
            beta,
            fog_start: w.fog_distance,
            airlight,
            wind: w.wind_intensity / 100.0,
            horizon: lerp3([0.62, 0.72, 0.86], [1.0, 0.62, 0.4], 1.0 - smoothstep(3.0, 25.0, alt.max(2.0))),
        }
    }

    fn sky(&self, d: V3, time: f64, key: u64, clouds: bool) -> V3 {
        let up = d[1].max(0.0);
        let clear = lerp3(self.horizon, [0.16, 0.36, 0.78], libm::sqrt(up));
        let overcast = lerp3([0.62, 0.63, 0.66], [0.5, 0.52, 0.56], up);
        let mut col = scale(lerp3(clear, overcast, self.cloud), self.day * (1.0 - 0.45 * self.rain));
        col = add(col, [0.006, 0.008, 0.018]);
        if clouds && d[1] > 0.01 {
            let (px, pz) = (d[0] / d[1] * 2.0 + time * (0.05 + 0.3 * self.wind), d[2] / d[1] * 2.0);
            let n = vnoise(px, pz, key) * 0.6 + vnoise(px * 2.7, pz * 2.7, key ^ 1) * 0.4;
            let cover = smoothstep(0.75 - 0.7 * self.cloud, 1.0, n) * smoothstep(0.0, 0.15, d[1]);
            let cloud_col = scale([0.85, 0.86, 0.9], self.day * (1.0 - 0.5 * self.cloud) + 0.02);
            col = lerp3(col, cloud_col, cover * (0.3 + 0.7 * self.cloud.max(0.3)));
        }
        let sd = dot(d, self.sun_dir);
        if sd > 0.9994 && self.day > 0.0 {
            col = add(col, scale(self.sun_col, 6.0 * self.day * (1.0 - self.cloud)));
        }
        col
    }
}

/// Koschmieder's law: radiance `j` seen through `d` metres of fog of extinction `beta`
/// against the airlight `a`: `I = J·t + A·(1 − t)`, `t = exp(−β·d)`.
fn koschmieder(j: V3, a: V3, beta: f64, d: f64) -> V3 {
    let t = libm::exp(-beta * d);
    add(scale(j, t), scale(a, 1.0 - t))
}

/// Per frame state shared by all rows.
struct FrameCtx {
    cam: Camera,
    light: Light,
    time: f64,
    objs: Vec<(Obj, (usize, usize, usize, usize))>,
    lamps: Vec<V3>,
    /// Ego headlights: origin and direction.
    head: (V3, V3),
    /// Indices of the lateral surfaces present in view, nearest first.
    surfaces: Vec<usize>,
}

impl Scene {
    /// Renders frame `frame` under `weather`. `noise_key` keys the frame's random
    /// effects (rain, snow, sensor noise); the synthesiser passes a hash of (seed,
    /// sequence, frame).
    pub fn render(
        &self,
        frame: usize,
        weather: &WeatherParameters,
        cfg: &RenderConfig,
        noise_key: u64,
    ) -> RenderedFrame {
        let time = frame as f64 / self.fps;
        let s_cam = self.cam_s(time);
        let u_cam = self.cam_u + 0.12 * libm::sin(0.4 * time + (self.key % 7) as f64);
        let (cx, cz) = self.road.to_world(u_cam, s_cam);
        let (hx, hz) = self.road.heading(s_cam + 2.0);
        let pitch = (-2.0f64 + 0.25 * libm::sin(3.1 * time) * (self.speed / 10.0)).to_radians();
        let fwd = norm([hx, 0.0, hz]);
        let right = [fwd[2], 0.0, -fwd[0]];
        let (w, h) = (cfg.width as f64, cfg.height as f64);
        let focal = w * 0.5 / libm::tan(cfg.fov_deg.to_radians() * 0.5);
        // Looking down by −pitch puts the horizon above the centre: principal point up.
        let cy = h * 0.5 + focal * libm::tan(pitch);
        let cam = Camera { pos: [cx, CAM_HEIGHT, cz], right, up: [0.0, 1.0, 0.0], fwd, focal, w, h, cy };
        let light = Light::new(weather);
        let mut objs = Vec::new();
        for o in self.objects(time, s_cam - 15.0, s_cam + LOOKAHEAD) {
            if let Some(bb) = screen_box(&o.prim, &cam) {
                objs.push((o, bb));
            }
        }
        let lamps = if light.night > 0.0 {
            let lo = self.lamps.partition_point(|(s, _)| *s < s_cam - 30.0);
            self.lamps[lo..].iter().take_while(|(s, _)| *s < s_cam + 120.0).map(|(_, p)| *p).collect()
        } else {
            Vec::new()
        };
        let head = ([cx, 0.75, cz], norm([hx, -0.04, hz]));
        // Lateral surfaces present in view, nearest first: a near hit lets farther ones skip
        // their road-coordinate lookup.
        let (ka, kb) =
            (self.cell(s_cam - 15.0).unwrap_or(0), self.cell(s_cam + LOOKAHEAD).unwrap_or(self.zones.len() - 1));
        let mut surfaces: Vec<usize> =
            (0..self.surfaces.len()).filter(|&i| self.surfaces[i].cells[ka..=kb].iter().any(|&c| c != 0)).collect();
        surfaces.sort_by(|&a, &b| (self.surfaces[a].u - u_cam).abs().total_cmp(&(self.surfaces[b].u - u_cam).abs()));
        let ctx = FrameCtx { cam, light, time, objs, lamps, head, surfaces };

        let (wi, hi) = (cfg.width as usize, cfg.height as usize);
        let mut color = vec![[0.0f64; 3]; wi * hi];
        let mut label = vec![0u8; wi * hi];
        let mut depth = vec![0f32; wi * hi];
        // Objects by 8×8 tile, so that a pixel tests only the objects whose screen box
        // covers its tile.
        const TILE: usize = 8;
        let tiles_x = wi.div_ceil(TILE);
        let mut tiles: Vec<Vec<u32>> = vec![Vec::new(); tiles_x * hi.div_ceil(TILE)];
        for (k, (_, (i0, i1, j0, j1))) in ctx.objs.iter().enumerate() {
            for ti in i0 / TILE..=i1 / TILE {
                for tj in j0 / TILE..=j1 / TILE {
                    tiles[ti * tiles_x + tj].push(k as u32);
                }
            }
        }
        let columns: Vec<Vec<ColumnHit>> = (0..wi).map(|j| self.column_hits(&ctx, cam.ray(0, j))).collect();
        for i in 0..hi {
            for j in 0..wi {
                let raw = cam.ray(i, j);
                let inv = 1.0 / dot(raw, raw).sqrt();
                let d = scale(raw, inv);
                let mut hit = self.cast_static(&ctx, &columns[j], raw, inv);
                for &k in &tiles[(i / TILE) * tiles_x + j / TILE] {
                    let (o, (i0, i1, j0, j1)) = &ctx.objs[k as usize];
                    if i < *i0 || i > *i1 || j < *j0 || j > *j1 {
                        continue;
                    }
                    if let Some((t, n)) = intersect(&o.prim, cam.pos, d) {
                        if t < hit.t {
                            let glow = if o.night_only { ctx.light.night } else { 1.0 };
                            hit = Hit {
                                t,
                                class: o.class,
                                albedo: o.albedo,
                                normal: n,
                                emit: scale(o.emit, glow),
                                wet: false,
                                gloss: if o.class == tag::VEHICLES { 0.25 } else { 0.0 },
                            };
                        }
                    }
                }
                let k = i * wi + j;
                label[k] = hit.class;
                depth[k] = hit.t as f32;
                color[k] = self.shade(&ctx, d, &hit);
            }
        }
        let rgb = post(&ctx, &color, &depth, wi, hi, noise_key);
        RenderedFrame { width: cfg.width, height: cfg.height, rgb, label, depth }
    }

    /// The lateral surfaces a column's horizontal ray crosses, nearest first. `raw` is the
    /// column's unnormalised ray (its horizontal part is the same for every row); slat gaps
    /// depend on `s` alone and are left out here.
    fn column_hits(&self, ctx: &FrameCtx, raw: V3) -> Vec<ColumnHit> {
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
    fn cast_static(&self, ctx: &FrameCtx, column: &[ColumnHit], raw: V3, inv: f64) -> Hit {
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
                            emit = scale([1.0, 0.8, 0.5], 0.7 * ctx.light.night);
                        }
                    } else {
                        albedo = scale(albedo, 0.9 + 0.2 * vnoise(s * 0.3, y * 0.3, seg.key));
                    }
                }
            }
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

    /// Radiance of a hit (linear RGB), fog included.
    fn shade(&self, ctx: &FrameCtx, d: V3, hit: &Hit) -> V3 {
        let l = &ctx.light;
        if hit.class == tag::SKY {
            let sky = l.sky(d, ctx.time, self.key ^ 99, true);
            // The sky is seen through fog and precipitation, not through the clear-air haze.
            return koschmieder(sky, l.airlight, l.beta - HAZE, (SKY_T - l.fog_start).max(0.0));
        }
        let p = add(ctx.cam.pos, scale(d, hit.t));
        let n = hit.normal;
        let mut albedo = hit.albedo;
        let mut reflect = 0.0;
        if hit.wet && l.wet > 0.0 {
            albedo = scale(albedo, 1.0 - 0.45 * l.wet);
            let (u, s) = self.road.to_road(p[0], p[2]);
            let puddle = smoothstep(0.55, 0.7, vnoise(u * 0.6, s * 0.4, self.key ^ 21) + 0.35 * l.deposits);
            reflect = l.wet * (0.2 + 0.5 * puddle);
        }
        reflect = reflect.max(hit.gloss);
        let diffuse = l.sun * dot(n, l.sun_dir).max(0.0);
        let mut lit = add(l.ambient, scale(l.sun_col, diffuse));
        if l.night > 0.0 {
            for &lp in &ctx.lamps {
                let v = sub(lp, p);
                let d2 = dot(v, v);
                if d2 > 900.0 {
                    continue;
                }
                let cosn = (dot(n, v) / d2.sqrt()).max(0.0);
                lit = add(lit, scale([1.0, 0.85, 0.6], l.night * 22.0 * cosn / (d2 + 6.0)));
            }
            let (ho, hd) = ctx.head;
            let v = sub(p, ho);
            let d2 = dot(v, v).max(0.25);
            let cosang = dot(v, hd) / d2.sqrt();
            let cone = smoothstep(0.88, 0.97, cosang);
            if cone > 0.0 {
                let cosn = (-dot(n, v) / d2.sqrt()).max(0.0);
                lit = add(lit, scale([1.0, 0.97, 0.9], l.night * 45.0 * cone * cosn / (d2 + 4.0)));
            }
        }
        let mut col = add(mul3(albedo, lit), hit.emit);
        if reflect > 0.0 {
            let r = [d[0], -d[1], d[2]];
            let sky = l.sky(r, ctx.time, self.key ^ 99, false); // reflections are blurry: no clouds
            col = lerp3(col, scale(sky, 0.8), reflect * 0.45);
        }
        koschmieder(col, l.airlight, l.beta, (hit.t - l.fog_start).max(0.0))
    }
}

/// Screen-space weather (rain streaks, snow flakes), clouds' contrast and saturation, night
/// gamma, sensor noise, quantisation. Random effects are keyed by `key`, so they are new
/// every frame yet reproducible.
fn post(ctx: &FrameCtx, color: &[V3], depth: &[f32], w: usize, h: usize, key: u64) -> Vec<u8> {
    let l = &ctx.light;
    let mut img = color.to_vec();
    let px = (w * h) as f64;
    let sc = h as f64 / 128.0;
    let mut g = SplitMix64::new(&[key, 0x9a1]);
    // Rain: short bright slanted streaks, in front of the scene (nearer than 15 m).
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
    // Snow: soft flakes of 0.6–2.2 px radius.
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
    for (k, (c, px)) in img.iter().zip(out.chunks_exact_mut(3)).enumerate() {
        if k % w == 0 {
            g = SplitMix64::new(&[key, 0x5e45, (k / w) as u64]); // one noise stream per row
        }
        // Three unit normal deviates, to within the Irwin–Hall approximation: each the sum
        // of three uniform 7-bit draws, centred and scaled to variance 1 (one draw of 64
        // bits per pixel).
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
    out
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

    #[test]
    fn vehicles_never_drive_through_each_other_or_the_ego_car() {
        for index in 0..20 {
            let frames = 60;
            let scene = Scene::generate(3, index, frames, 10.0);
            for f in 0..frames {
                let t = f as f64 / 10.0;
                let cam = scene.cam_s(t);
                for (i, a) in scene.vehicles.iter().enumerate() {
                    let sa = a.s0 + a.v * t;
                    if (a.u - scene.cam_u).abs() < 1.0 {
                        assert!(sa - cam > 0.5 * a.len + 1.0, "scene {index} frame {f}: vehicle {i} at the ego car");
                    }
                    for b in &scene.vehicles[i + 1..] {
                        if (a.u - b.u).abs() < 1.0 {
                            let sb = b.s0 + b.v * t;
                            assert!((sa - sb).abs() >= 0.5 * (a.len + b.len), "scene {index} frame {f}: overlap");
                        }
                    }
                }
            }
        }
    }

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

    #[test]
    fn koschmieder_attenuates_by_exp_minus_beta_d() {
        // t = exp(-0.1 * 10) = 0.36787944; J = (1, 0.5, 0), A = (0, 0, 1).
        let i = koschmieder([1.0, 0.5, 0.0], [0.0, 0.0, 1.0], 0.1, 10.0);
        let t = 0.367_879_441_171_442_3;
        assert!((i[0] - t).abs() < 1e-12 && (i[1] - 0.5 * t).abs() < 1e-12 && (i[2] - (1.0 - t)).abs() < 1e-12);
        assert_eq!(koschmieder([0.3; 3], [0.9; 3], 0.05, 0.0), [0.3; 3]);
    }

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
