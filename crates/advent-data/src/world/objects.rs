//! Objects: what the roadside things and the agents are made of at time `t`, as
//! primitives with a class, an albedo and emitted light.
//!
//! Built afresh every frame for the stretch of road in view, since traffic lights change
//! and vehicles and pedestrians move. One function per kind of thing or agent; each pushes
//! its parts in a fixed order, which matters: of two hits at exactly the same distance the
//! earlier object wins.

use super::agents::{Vehicle, Walker};
use super::geometry::Prim;
use super::layout::Thing;
use super::math::{fract, lerp3, scale, V3};
use super::Scene;
use crate::classes::carla as tag;

/// One primitive of an object, with what the pixels that see it show.
#[derive(Debug, Clone, Copy)]
pub(super) struct Obj {
    pub(super) prim: Prim,
    pub(super) class: u8,
    pub(super) albedo: V3,
    /// Emitted light, scaled by the night factor where `night_only`.
    pub(super) emit: V3,
    pub(super) night_only: bool,
}

impl Obj {
    /// A part that only reflects light.
    fn solid(prim: Prim, class: u8, albedo: V3) -> Obj {
        Obj { prim, class, albedo, emit: [0.0; 3], night_only: false }
    }
}

impl Scene {
    /// Primitives of every object near the road stretch [s0, s1] at time `t`: things
    /// (from 20 m before `s0`), then vehicles, then pedestrians.
    pub(super) fn objects(&self, t: f64, s0: f64, s1: f64) -> Vec<Obj> {
        let mut out = Vec::new();
        let lo = self.things.partition_point(|(s, _)| *s < s0 - 20.0);
        for &(s, thing) in &self.things[lo..] {
            if s > s1 {
                break;
            }
            let hd = self.road.heading(s);
            match thing {
                Thing::Pole { u, s, hgt, lamp } => self.pole(&mut out, u, s, hgt, lamp, hd),
                Thing::Sign { u, s, color } => self.sign(&mut out, u, s, color, hd),
                Thing::Light { u, s, phase } => self.traffic_light(&mut out, u, s, phase, t, hd),
                Thing::Tree { u, s, crown, hgt } => self.tree(&mut out, u, s, crown, hgt),
                Thing::Prop { u, s, class, size, color } => {
                    out.push(Obj::solid(Prim::Box { c: self.pos(u, s, size[1]), h: size, hd }, class, color))
                }
                Thing::Bridge { s, width } => self.bridge(&mut out, s, width, hd),
            }
        }
        for v in &self.vehicles {
            self.vehicle(&mut out, v, t, s0, s1);
        }
        for w in &self.walkers {
            self.walker(&mut out, w, t, s0, s1);
        }
        out
    }

    /// World position of road position (u, s) at height `y`.
    fn pos(&self, u: f64, s: f64, y: f64) -> V3 {
        let (x, z) = self.road.to_world(u, s);
        [x, y, z]
    }

    /// A pole of height `hgt`; a lamp post has an arm towards the road and a lamp head
    /// that glows at night.
    fn pole(&self, out: &mut Vec<Obj>, u: f64, s: f64, hgt: f64, lamp: bool, hd: (f64, f64)) {
        out.push(Obj::solid(Prim::Cyl { c: self.pos(u, s, 0.0), r: 0.12, hgt }, tag::POLE, [0.45; 3]));
        if lamp {
            let arm = u - u.signum() * 0.6;
            out.push(Obj::solid(
                Prim::Box { c: self.pos(arm, s, hgt - 0.1), h: [0.6, 0.08, 0.12], hd },
                tag::POLE,
                [0.4; 3],
            ));
            out.push(Obj {
                prim: Prim::Box { c: self.pos(u - u.signum() * 1.2, s, hgt - 0.22), h: [0.25, 0.06, 0.15], hd },
                class: tag::POLE,
                albedo: [0.8; 3],
                emit: [3.0, 2.6, 1.8],
                night_only: true,
            });
        }
    }

    /// A traffic sign: a thin pole and a square plate.
    fn sign(&self, out: &mut Vec<Obj>, u: f64, s: f64, color: V3, hd: (f64, f64)) {
        out.push(Obj::solid(Prim::Cyl { c: self.pos(u, s, 0.0), r: 0.05, hgt: 2.3 }, tag::POLE, [0.5; 3]));
        out.push(Obj::solid(Prim::Box { c: self.pos(u, s, 2.5), h: [0.35, 0.35, 0.03], hd }, tag::TRAFFIC_SIGN, color));
    }

    /// A traffic light: a pole and a head lit red, amber or green by a 30 s cycle shifted
    /// by `phase`, day and night.
    fn traffic_light(&self, out: &mut Vec<Obj>, u: f64, s: f64, phase: f64, t: f64, hd: (f64, f64)) {
        out.push(Obj::solid(Prim::Cyl { c: self.pos(u, s, 0.0), r: 0.1, hgt: 4.0 }, tag::POLE, [0.3; 3]));
        let cycle = fract(t / 30.0 + phase);
        let lamp = if cycle < 0.45 {
            [2.5, 0.15, 0.1]
        } else if cycle < 0.55 {
            [2.5, 1.6, 0.1]
        } else {
            [0.1, 2.2, 0.6]
        };
        out.push(Obj {
            prim: Prim::Box { c: self.pos(u, s, 4.4), h: [0.18, 0.45, 0.15], hd },
            class: tag::TRAFFIC_LIGHT,
            albedo: [0.12, 0.12, 0.1],
            emit: scale(lamp, 0.5),
            night_only: false,
        });
    }

    /// A tree: a trunk of height `hgt` and a round crown of radius `crown`.
    fn tree(&self, out: &mut Vec<Obj>, u: f64, s: f64, crown: f64, hgt: f64) {
        let bark = [0.25, 0.18, 0.1];
        out.push(Obj::solid(Prim::Cyl { c: self.pos(u, s, 0.0), r: 0.18, hgt }, tag::VEGETATION, bark));
        out.push(Obj::solid(
            Prim::Sphere { c: self.pos(u, s, hgt + crown * 0.7), r: crown },
            tag::VEGETATION,
            [0.13, 0.3, 0.08],
        ));
    }

    /// A bridge across the road: a deck reaching 25 m beyond the road on either side, and a
    /// pier 2.5 m off each edge of the road.
    fn bridge(&self, out: &mut Vec<Obj>, s: f64, width: f64, hd: (f64, f64)) {
        let span = self.road_half + 25.0;
        out.push(Obj::solid(
            Prim::Box { c: self.pos(0.0, s, 6.2), h: [span, 0.7, width * 0.5], hd },
            tag::BRIDGE,
            [0.5, 0.47, 0.42],
        ));
        for side in [-1.0, 1.0] {
            out.push(Obj::solid(
                Prim::Box { c: self.pos(side * (self.road_half + 2.5), s, 2.75), h: [0.6, 2.75, 0.8], hd },
                tag::BRIDGE,
                [0.45, 0.43, 0.4],
            ));
        }
    }

    /// A vehicle where it is at time `t`, if within [s0 − 10 m, s1]: body, cabin, and head
    /// and rear lights lit at night.
    fn vehicle(&self, out: &mut Vec<Obj>, v: &Vehicle, t: f64, s0: f64, s1: f64) {
        let s = v.s0 + v.v * t;
        if s < s0 - 10.0 || s > s1 {
            return;
        }
        let hd = self.road.heading(s);
        let body_h = v.hgt * 0.55;
        out.push(Obj::solid(
            Prim::Box { c: self.pos(v.u, s, 0.3 + body_h * 0.5), h: [v.wid * 0.5, body_h * 0.5, v.len * 0.5], hd },
            tag::VEHICLES,
            v.color,
        ));
        let cab = v.hgt - 0.3 - body_h;
        out.push(Obj::solid(
            Prim::Box {
                c: self.pos(v.u, s - v.v.signum() * v.len * 0.05, 0.3 + body_h + cab * 0.5),
                h: [v.wid * 0.45, cab * 0.5, v.len * 0.3],
                hd,
            },
            tag::VEHICLES,
            lerp3(v.color, [0.08, 0.1, 0.12], 0.6),
        ));
        // Head lights (front, white) and rear lights (red), lit at night.
        let fwd = v.v.signum();
        for (ds, col) in [(fwd * v.len * 0.5, [4.0, 3.8, 3.2]), (-fwd * v.len * 0.5, [1.5, 0.05, 0.05])] {
            for lat in [-0.35, 0.35] {
                out.push(Obj {
                    prim: Prim::Box { c: self.pos(v.u + lat * v.wid, s + ds, 0.75), h: [0.16, 0.07, 0.05], hd },
                    class: tag::VEHICLES,
                    albedo: [0.8; 3],
                    emit: col,
                    night_only: true,
                });
            }
        }
    }

    /// A pedestrian where it is at time `t`, if within [s0 − 5 m, s1]: a body bobbing with
    /// its gait and a head.
    fn walker(&self, out: &mut Vec<Obj>, w: &Walker, t: f64, s0: f64, s1: f64) {
        let s = w.s0 + w.v * t;
        if s < s0 - 5.0 || s > s1 {
            return;
        }
        let bob = 0.03 * libm::sin(t * 6.0 + w.phase).abs();
        out.push(Obj::solid(
            Prim::Cyl { c: self.pos(w.u, s, 0.0), r: 0.22, hgt: 1.45 + bob },
            tag::PEDESTRIAN,
            w.color,
        ));
        out.push(Obj::solid(
            Prim::Sphere { c: self.pos(w.u, s, 1.6 + bob), r: 0.13 },
            tag::PEDESTRIAN,
            [0.55, 0.4, 0.3],
        ));
    }
}
