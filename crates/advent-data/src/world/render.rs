//! Rendering one frame: the camera where the ego car is at that time, the frame's light
//! and the objects and lamps in view, then per pixel the nearest hit among the static
//! scene and the objects, its label, depth and radiance, and last the screen-space
//! effects of `post`.
//!
//! The frame depends on (scene, frame, weather, size, noise key) alone, so frames can be
//! rendered in any order on any thread.

use super::geometry::{intersect, screen_box, Camera, ScreenBox};
use super::math::{dot, norm, scale, V3};
use super::objects::Obj;
use super::post::post;
use super::raycast::{ColumnHit, Hit};
use super::shade::Light;
use super::{RenderConfig, RenderedFrame, Scene, CAM_HEIGHT, LOOKAHEAD};
use crate::classes::carla as tag;
use crate::weather::WeatherParameters;

/// Per frame state shared by all rows.
pub(super) struct FrameCtx {
    pub(super) cam: Camera,
    pub(super) light: Light,
    pub(super) time: f64,
    /// Objects in view with their screen boxes.
    pub(super) objs: Vec<(Obj, ScreenBox)>,
    /// Street lamps near enough to light the frame (none by day).
    pub(super) lamps: Vec<V3>,
    /// Ego headlights: origin and direction.
    pub(super) head: (V3, V3),
    /// Indices of the lateral surfaces present in view, nearest first.
    pub(super) surfaces: Vec<usize>,
}

/// Side of the square screen tiles objects are sorted into (pixels).
const TILE: usize = 8;

/// Objects by 8×8 tile, so that a pixel tests only the objects whose screen box covers
/// its tile.
struct Tiles {
    /// Tiles in a row.
    across: usize,
    /// Per tile, row-major: indices into `FrameCtx::objs`, in their order.
    lists: Vec<Vec<u32>>,
}

impl Tiles {
    fn new(objs: &[(Obj, ScreenBox)], wi: usize, hi: usize) -> Tiles {
        let across = wi.div_ceil(TILE);
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); across * hi.div_ceil(TILE)];
        for (k, (_, (i0, i1, j0, j1))) in objs.iter().enumerate() {
            for ti in i0 / TILE..=i1 / TILE {
                for tj in j0 / TILE..=j1 / TILE {
                    lists[ti * across + tj].push(k as u32);
                }
            }
        }
        Tiles { across, lists }
    }

    /// The objects that may cover pixel (i, j).
    fn at(&self, i: usize, j: usize) -> &[u32] {
        &self.lists[(i / TILE) * self.across + j / TILE]
    }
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
        let ctx = self.frame_ctx(frame, weather, cfg);
        let cam = ctx.cam;
        let (wi, hi) = (cfg.width as usize, cfg.height as usize);
        let mut color = vec![[0.0f64; 3]; wi * hi];
        let mut label = vec![0u8; wi * hi];
        let mut depth = vec![0f32; wi * hi];
        let tiles = Tiles::new(&ctx.objs, wi, hi);
        let columns: Vec<Vec<ColumnHit>> = (0..wi).map(|j| self.column_hits(&ctx, cam.ray(0, j))).collect();
        for i in 0..hi {
            for (j, column) in columns.iter().enumerate() {
                let raw = cam.ray(i, j);
                let inv = 1.0 / dot(raw, raw).sqrt();
                let d = scale(raw, inv);
                let hit = self.cast_static(&ctx, column, raw, inv);
                let hit = nearest_object(&ctx, tiles.at(i, j), i, j, d, hit);
                let k = i * wi + j;
                label[k] = hit.class;
                depth[k] = hit.t as f32;
                color[k] = self.shade(&ctx, d, &hit);
            }
        }
        let rgb = post(&ctx.light, &color, &depth, wi, hi, noise_key);
        RenderedFrame { width: cfg.width, height: cfg.height, rgb, label, depth }
    }

    /// The state of frame `frame` that every pixel shares: the camera (swaying gently in
    /// its lane, pitching with the speed), the light, the objects on screen, the lamps in
    /// reach and the lateral surfaces in view.
    fn frame_ctx(&self, frame: usize, weather: &WeatherParameters, cfg: &RenderConfig) -> FrameCtx {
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
        FrameCtx { cam, light, time, objs, lamps, head, surfaces }
    }
}

/// `hit`, or the nearest of the objects `candidates` whose screen box holds pixel (i, j)
/// and whose primitive the unit ray `d` meets nearer; on a tie the earlier hit stays.
fn nearest_object(ctx: &FrameCtx, candidates: &[u32], i: usize, j: usize, d: V3, mut hit: Hit) -> Hit {
    for &k in candidates {
        let (o, (i0, i1, j0, j1)) = &ctx.objs[k as usize];
        if i < *i0 || i > *i1 || j < *j0 || j > *j1 {
            continue;
        }
        if let Some((t, n)) = intersect(&o.prim, ctx.cam.pos, d) {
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
    hit
}
