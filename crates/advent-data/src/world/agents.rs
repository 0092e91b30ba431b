//! Agents: vehicles in the lanes both ways and pedestrians on the sidewalks, each moving at
//! constant speed along the road, so that where an agent is at time `t` is a pure function
//! of (scene, `t`) and frames can be rendered in any order.
//!
//! They are drawn from the scene's sequential generator after the layout (the order of the
//! draws is part of the output), enough of them for the whole sequence plus the view ahead.

use super::math::V3;
use super::{Scene, LANE, LOOKAHEAD};
use crate::rng::SplitMix64;

/// A vehicle: lateral offset, position at `t = 0`, signed speed (m/s, negative for
/// oncoming traffic), size and paint.
#[derive(Debug, Clone, Copy)]
pub(super) struct Vehicle {
    pub(super) u: f64,
    pub(super) s0: f64,
    pub(super) v: f64,
    pub(super) len: f64,
    pub(super) wid: f64,
    pub(super) hgt: f64,
    pub(super) color: V3,
}

/// A pedestrian: lateral offset, position at `t = 0`, signed speed, clothes and the phase
/// of its gait.
#[derive(Debug, Clone, Copy)]
pub(super) struct Walker {
    pub(super) u: f64,
    pub(super) s0: f64,
    pub(super) v: f64,
    pub(super) color: V3,
    pub(super) phase: f64,
}

/// Paints and clothes, both drawn from this list.
const PALETTE: [V3; 7] = [
    [0.6, 0.05, 0.05],
    [0.05, 0.1, 0.4],
    [0.8, 0.8, 0.8],
    [0.08, 0.08, 0.08],
    [0.5, 0.5, 0.52],
    [0.7, 0.6, 0.1],
    [0.1, 0.3, 0.15],
];

impl Scene {
    /// Traffic in every lane both ways, then pedestrians, for `frames` frames of a drive
    /// whose camera starts at `s_start`.
    pub(super) fn build_agents(&mut self, g: &mut SplitMix64, frames: usize, s_start: f64) {
        let dur = frames as f64 / self.fps;
        let span = self.speed * dur + LOOKAHEAD;
        for lane in 0..self.lanes {
            for dir in [-1.0f64, 1.0] {
                let cars = self.lane_traffic(g, lane, dir, dur, span, s_start);
                self.vehicles.extend(cars);
            }
        }
        self.walkers = self.pedestrians(g, span, s_start);
    }

    /// The vehicles of lane `lane` (0 is next to the centre line) in direction `dir` (+1
    /// with the ego car, −1 oncoming), 14–60 m apart over `span` metres, front first.
    fn lane_traffic(
        &self,
        g: &mut SplitMix64,
        lane: usize,
        dir: f64,
        dur: f64,
        span: f64,
        s_start: f64,
    ) -> Vec<Vehicle> {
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
                color: PALETTE[g.below(PALETTE.len())],
            });
            s += g.range(14.0, 60.0) + if ego_lane { 10.0 } else { 0.0 };
        }
        keep_gaps(&mut lane_cars, dir, dur);
        lane_cars
    }

    /// Pedestrians every 4–18 m where there is a sidewalk, on a random side, walking either
    /// way at 0.8–1.7 m/s.
    fn pedestrians(&self, g: &mut SplitMix64, span: f64, s_start: f64) -> Vec<Walker> {
        let mut walkers = Vec::new();
        let mut s = self.s_lo + 10.0;
        let s_end = s_start + span;
        while s < s_end {
            let k = ((s - self.s_lo) as usize).min(self.sidewalk.len() - 1);
            let sw = self.sidewalk[k];
            if sw > 0.0 {
                let side = if g.chance(0.5) { -1.0 } else { 1.0 };
                walkers.push(Walker {
                    u: side * (self.road_half + sw * g.range(0.25, 0.75)),
                    s0: s,
                    v: g.range(0.8, 1.7) * if g.chance(0.5) { -1.0 } else { 1.0 },
                    color: PALETTE[g.below(PALETTE.len())],
                    phase: g.range(0.0, 6.3),
                });
            }
            s += g.range(4.0, 18.0);
        }
        walkers
    }
}

/// No vehicle catches up with the one ahead of it within the `dur` seconds of the
/// sequence: sorted front first (in direction `dir`), each follower is slowed to at most
/// the speed that keeps a 2 m gap to its leader at the end.
fn keep_gaps(lane_cars: &mut [Vehicle], dir: f64, dur: f64) {
    lane_cars.sort_by(|a, b| (dir * b.s0).total_cmp(&(dir * a.s0)));
    for k in 1..lane_cars.len() {
        let lead = lane_cars[k - 1];
        let car = &mut lane_cars[k];
        let gap = dir * (lead.s0 - car.s0) - 0.5 * (lead.len + car.len) - 2.0;
        let max_speed = lead.v.abs() + gap.max(0.0) / dur.max(1e-9);
        car.v = dir * car.v.abs().min(max_speed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
}
