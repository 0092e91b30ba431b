//! The weather world's renderer: a procedural 3-D street ray cast per pixel.
//!
//! A [`Scene`] is one drive: a road (straight, or a circular arc of gentle curvature, both
//! intersected exactly), its layout along the road (zones of city blocks, suburbs and open
//! road with buildings, walls, fences, guard rails, hedges, poles, lamps, signs, traffic
//! lights, trees, props, water, rail tracks and bridges), and agents that move as pure
//! functions of time (vehicles in lanes both ways, pedestrians on the sidewalks). Frame `f`
//! of a scene under a [`WeatherParameters`](crate::weather::WeatherParameters) renders to an
//! RGB image, a label image of CARLA 0.9.13 tags taken from the geometry the pixel's ray
//! hit, and a depth map.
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

// The renderer's rooms: shared arithmetic (`math`) and the road (`road`); what is built once
// per drive (`layout`, `agents`) and once per frame (`objects`, `render`); the per-pixel
// work (`geometry`, `raycast`, `shade`) and the screen-space effects (`post`).
mod agents;
mod geometry;
mod layout;
mod math;
mod objects;
mod post;
mod raycast;
mod render;
mod road;
mod shade;

use self::agents::{Vehicle, Walker};
use self::layout::{draw_zones, Far, Surface, Thing, Zone};
use self::math::V3;
use self::road::Road;
use crate::rng::{hash, SplitMix64};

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

/// One drive: road, layout, agents, camera motion. Built once per sequence.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Key of the scene's hashed textures (asphalt, terrain, puddles, clouds).
    key: u64,
    road: Road,
    /// Road position of the start of cell 0 (m).
    s_lo: f64,
    /// Zone of each 1 m cell.
    zones: Vec<Zone>,
    /// Half the road's width: `lanes` lanes each way.
    road_half: f64,
    /// Lanes each way (1 or 2).
    lanes: usize,
    /// Sidewalk width per cell (m).
    sidewalk: Vec<f64>,
    /// What the ground beyond the sidewalk is, per cell, on the left (0) and right (1).
    far: [Vec<Far>; 2],
    surfaces: Vec<Surface>,
    /// Roadside things and bridges, sorted by `s`.
    things: Vec<(f64, Thing)>,
    /// Street lamps' light positions, sorted by `s`.
    lamps: Vec<(f64, V3)>,
    vehicles: Vec<Vehicle>,
    walkers: Vec<Walker>,
    /// Mean speed of the ego car (m/s).
    speed: f64,
    /// Lateral offset the camera drives at (the middle of the right-hand lane).
    cam_u: f64,
    fps: f64,
}

/// Width of a lane (m).
const LANE: f64 = 3.5;
/// How far ahead of the camera the scene is built and drawn (m).
const LOOKAHEAD: f64 = 260.0;
/// Height of the camera above the road (m).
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
        let zones = draw_zones(&mut g, n);
        let sidewalk: Vec<f64> = zones.iter().map(|z| z.sidewalk()).collect();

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
        // The layout draws first, then the agents: the order of the draws is part of the output.
        scene.build_layout(&mut g, n);
        scene.build_agents(&mut g, frames, s_start);
        scene
    }

    /// The 1 m cell of road position `s`, if within the scene.
    fn cell(&self, s: f64) -> Option<usize> {
        let k = (s - self.s_lo).floor();
        (k >= 0.0 && (k as usize) < self.zones.len()).then_some(k as usize)
    }

    /// Distance along the road of the camera at time `t` (seconds): speed varies gently.
    fn cam_s(&self, t: f64) -> f64 {
        let w = 0.35;
        30.0 + self.speed * t + 0.08 * self.speed / w * libm::sin(w * t)
    }
}
