//! Shading: the light of a frame derived from its weather, the sky, and the radiance of
//! a hit under sun, ambient, street lamps and headlights, with wet-road reflections and
//! fog by Koschmieder's law.
//!
//! Most of the weather enters the pixels here; snow cover and lit windows are part of the
//! materials in `raycast`, and rain streaks, snow flakes and sensor noise come after, in
//! `post`. Labels never pass through any of it, so they do not depend on the weather.

use super::math::{add, dot, lerp3, mul3, scale, smoothstep, sub, vnoise, V3};
use super::raycast::Hit;
use super::render::FrameCtx;
use super::Scene;
use crate::classes::carla as tag;
use crate::weather::WeatherParameters;

/// Distance at which the sky is taken to be for fog (m).
const SKY_T: f64 = 400.0;
/// Extinction of clear air (1/m).
const HAZE: f64 = 0.0015;

/// Light and atmosphere of one frame, derived once from the weather.
#[derive(Debug, Clone, Copy)]
pub(super) struct Light {
    pub(super) day: f64,
    pub(super) night: f64,
    pub(super) sun_dir: V3,
    pub(super) sun_col: V3,
    pub(super) sun: f64,
    pub(super) ambient: V3,
    pub(super) cloud: f64,
    pub(super) rain: f64,
    pub(super) wet: f64,
    pub(super) deposits: f64,
    pub(super) snow: f64,
    pub(super) beta: f64,
    pub(super) fog_start: f64,
    pub(super) airlight: V3,
    pub(super) wind: f64,
    /// Sky colour at the horizon (warm at sunset).
    pub(super) horizon: V3,
}

impl Light {
    /// Derives the frame's light from the weather: day from the sun's altitude, sun and sky
    /// dimmed by clouds and rain, fog's extinction from fog, snow and rain.
    pub(super) fn new(w: &WeatherParameters) -> Light {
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

    /// Radiance of the sky in direction `d` at `time`: horizon to zenith, overcast with
    /// clouds, drifting cloud noise keyed by `key` where `clouds`, the sun's disc.
    pub(super) fn sky(&self, d: V3, time: f64, key: u64, clouds: bool) -> V3 {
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
pub(super) fn koschmieder(j: V3, a: V3, beta: f64, d: f64) -> V3 {
    let t = libm::exp(-beta * d);
    add(scale(j, t), scale(a, 1.0 - t))
}

impl Scene {
    /// Radiance of a hit (linear RGB), fog included.
    pub(super) fn shade(&self, ctx: &FrameCtx, d: V3, hit: &Hit) -> V3 {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn koschmieder_attenuates_by_exp_minus_beta_d() {
        // t = exp(-0.1 * 10) = 0.36787944; J = (1, 0.5, 0), A = (0, 0, 1).
        let i = koschmieder([1.0, 0.5, 0.0], [0.0, 0.0, 1.0], 0.1, 10.0);
        let t = 0.367_879_441_171_442_3;
        assert!((i[0] - t).abs() < 1e-12 && (i[1] - 0.5 * t).abs() < 1e-12 && (i[2] - (1.0 - t)).abs() < 1e-12);
        assert_eq!(koschmieder([0.3; 3], [0.9; 3], 0.05, 0.0), [0.3; 3]);
    }
}
