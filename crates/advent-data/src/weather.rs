//! Weather of the weather world: parameters that mirror `carla.WeatherParameters`, named
//! presets in CARLA's style (plus fog and snow, which CARLA lacks as presets), mixtures of
//! several presets at once (`HardRainNoon+FogNoon`), drift within a sequence (fog rolling
//! in, dusk falling), and the `weather.toml` file written beside each sequence.
//!
//! Pure data: nothing here renders. How each parameter looks is `world`'s business.

use std::fmt;

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};

/// Weather at one moment; ranges as in CARLA (0–100 unless noted).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeatherParameters {
    /// Cloud cover: lower direct light, contrast and saturation; a grey sky.
    pub cloudiness: f64,
    /// Rain intensity: streaks per frame, darkening.
    pub precipitation: f64,
    /// Puddles on the road.
    pub precipitation_deposits: f64,
    /// Wind: slant of rain and snow, speed of the clouds.
    pub wind_intensity: f64,
    /// Sun azimuth in degrees, relative to the road's initial heading.
    pub sun_azimuth_angle: f64,
    /// Sun altitude in degrees (−90..90); below about −6 it is night.
    pub sun_altitude_angle: f64,
    /// Fog density: extinction coefficient of Koschmieder's law.
    pub fog_density: f64,
    /// Distance in metres before which there is no fog.
    pub fog_distance: f64,
    /// Wetness of surfaces: dark, reflective road.
    pub wetness: f64,
    /// Snowfall (not a CARLA parameter): flakes per frame, white ground, haze.
    pub snow: f64,
}

impl WeatherParameters {
    /// Linear interpolation between two weathers (`f` in 0..=1).
    pub fn lerp(&self, other: &Self, f: f64) -> Self {
        let l = |a: f64, b: f64| a + (b - a) * f;
        WeatherParameters {
            cloudiness: l(self.cloudiness, other.cloudiness),
            precipitation: l(self.precipitation, other.precipitation),
            precipitation_deposits: l(self.precipitation_deposits, other.precipitation_deposits),
            wind_intensity: l(self.wind_intensity, other.wind_intensity),
            sun_azimuth_angle: l(self.sun_azimuth_angle, other.sun_azimuth_angle),
            sun_altitude_angle: l(self.sun_altitude_angle, other.sun_altitude_angle),
            fog_density: l(self.fog_density, other.fog_density),
            fog_distance: l(self.fog_distance, other.fog_distance),
            wetness: l(self.wetness, other.wetness),
            snow: l(self.snow, other.snow),
        }
    }

    /// Several conditions at once: each adverse component takes its strongest value, the
    /// sun its lowest altitude (night wins over noon), fog its nearest start.
    pub fn mix(&self, other: &Self) -> Self {
        WeatherParameters {
            cloudiness: self.cloudiness.max(other.cloudiness),
            precipitation: self.precipitation.max(other.precipitation),
            precipitation_deposits: self.precipitation_deposits.max(other.precipitation_deposits),
            wind_intensity: self.wind_intensity.max(other.wind_intensity),
            sun_azimuth_angle: if self.sun_altitude_angle <= other.sun_altitude_angle {
                self.sun_azimuth_angle
            } else {
                other.sun_azimuth_angle
            },
            sun_altitude_angle: self.sun_altitude_angle.min(other.sun_altitude_angle),
            fog_density: self.fog_density.max(other.fog_density),
            fog_distance: self.fog_distance.min(other.fog_distance),
            wetness: self.wetness.max(other.wetness),
            snow: self.snow.max(other.snow),
        }
    }

    /// Checks every value against its range; the error names the parameter.
    pub fn validate(&self) -> Result<()> {
        let pct = [
            ("cloudiness", self.cloudiness),
            ("precipitation", self.precipitation),
            ("precipitation_deposits", self.precipitation_deposits),
            ("wind_intensity", self.wind_intensity),
            ("fog_density", self.fog_density),
            ("wetness", self.wetness),
            ("snow", self.snow),
        ];
        for (k, v) in pct {
            if !(0.0..=100.0).contains(&v) {
                return Err(DataError::invalid(format!("weather.{k}"), format!("{v} is outside 0..=100")));
            }
        }
        if !(-90.0..=90.0).contains(&self.sun_altitude_angle) {
            return Err(DataError::invalid("weather.sun_altitude_angle", "outside -90..=90"));
        }
        if self.fog_distance.is_nan() || self.fog_distance < 0.0 {
            return Err(DataError::invalid("weather.fog_distance", "must be >= 0"));
        }
        Ok(())
    }
}

/// Builds a parameter set; argument order as in `carla.WeatherParameters`' constructor.
#[allow(clippy::too_many_arguments)]
const fn w(
    cloudiness: f64,
    precipitation: f64,
    precipitation_deposits: f64,
    wind_intensity: f64,
    sun_azimuth_angle: f64,
    sun_altitude_angle: f64,
    fog_density: f64,
    fog_distance: f64,
    wetness: f64,
    snow: f64,
) -> WeatherParameters {
    WeatherParameters {
        cloudiness,
        precipitation,
        precipitation_deposits,
        wind_intensity,
        sun_azimuth_angle,
        sun_altitude_angle,
        fog_density,
        fog_distance,
        wetness,
        snow,
    }
}

/// Named presets: CARLA's names and spirit (noon 45°, sunset 15°, night −90°), plus fog and
/// snow presets of our own.
pub const PRESETS: &[(&str, WeatherParameters)] = &[
    ("ClearNoon", w(5.0, 0.0, 0.0, 10.0, -30.0, 45.0, 2.0, 60.0, 0.0, 0.0)),
    ("CloudyNoon", w(60.0, 0.0, 0.0, 10.0, -30.0, 45.0, 3.0, 60.0, 0.0, 0.0)),
    ("WetNoon", w(5.0, 0.0, 50.0, 10.0, -30.0, 45.0, 3.0, 60.0, 60.0, 0.0)),
    ("WetCloudyNoon", w(60.0, 0.0, 50.0, 10.0, -30.0, 45.0, 3.0, 60.0, 60.0, 0.0)),
    ("SoftRainNoon", w(20.0, 30.0, 50.0, 30.0, -30.0, 45.0, 3.0, 60.0, 60.0, 0.0)),
    ("MidRainyNoon", w(60.0, 60.0, 60.0, 60.0, -30.0, 45.0, 3.0, 60.0, 80.0, 0.0)),
    ("HardRainNoon", w(100.0, 100.0, 90.0, 100.0, -30.0, 45.0, 7.0, 40.0, 100.0, 0.0)),
    ("ClearSunset", w(5.0, 0.0, 0.0, 10.0, 20.0, 12.0, 2.0, 60.0, 0.0, 0.0)),
    ("CloudySunset", w(60.0, 0.0, 0.0, 10.0, 20.0, 12.0, 3.0, 60.0, 0.0, 0.0)),
    ("WetSunset", w(5.0, 0.0, 50.0, 10.0, 20.0, 12.0, 2.0, 60.0, 60.0, 0.0)),
    ("SoftRainSunset", w(20.0, 30.0, 50.0, 30.0, 20.0, 12.0, 2.0, 60.0, 60.0, 0.0)),
    ("HardRainSunset", w(100.0, 100.0, 90.0, 100.0, 20.0, 12.0, 7.0, 40.0, 100.0, 0.0)),
    ("ClearNight", w(5.0, 0.0, 0.0, 10.0, -30.0, -90.0, 2.0, 60.0, 0.0, 0.0)),
    ("CloudyNight", w(60.0, 0.0, 0.0, 10.0, -30.0, -90.0, 3.0, 60.0, 0.0, 0.0)),
    ("WetNight", w(5.0, 0.0, 50.0, 10.0, -30.0, -90.0, 3.0, 60.0, 60.0, 0.0)),
    ("SoftRainNight", w(20.0, 30.0, 50.0, 30.0, -30.0, -90.0, 3.0, 60.0, 60.0, 0.0)),
    ("HardRainNight", w(100.0, 100.0, 90.0, 100.0, -30.0, -90.0, 7.0, 40.0, 100.0, 0.0)),
    ("FogNoon", w(40.0, 0.0, 0.0, 5.0, -30.0, 45.0, 45.0, 5.0, 20.0, 0.0)),
    ("DenseFogNoon", w(70.0, 0.0, 0.0, 5.0, -30.0, 45.0, 85.0, 0.0, 30.0, 0.0)),
    ("FogNight", w(40.0, 0.0, 0.0, 5.0, -30.0, -90.0, 45.0, 5.0, 20.0, 0.0)),
    ("SnowNoon", w(70.0, 0.0, 0.0, 30.0, -30.0, 45.0, 10.0, 20.0, 10.0, 50.0)),
    ("HardSnowNoon", w(90.0, 0.0, 0.0, 70.0, -30.0, 45.0, 25.0, 10.0, 20.0, 100.0)),
    ("SnowNight", w(70.0, 0.0, 0.0, 30.0, -30.0, -90.0, 10.0, 20.0, 10.0, 50.0)),
];

/// Looks up a preset by name.
pub fn preset(name: &str) -> Option<WeatherParameters> {
    PRESETS.iter().find(|(n, _)| *n == name).map(|(_, p)| *p)
}

/// A weather condition by name: one preset, or several joined by `+` (a mixture). Made only
/// by [`Condition::parse`], so every name in it is a known preset.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Condition {
    /// The preset names, in the order given.
    presets: Vec<String>,
}

impl Condition {
    /// Parses `Preset` or `PresetA+PresetB+...`; an unknown preset is an error that lists
    /// the known ones.
    pub fn parse(name: &str) -> Result<Self> {
        let presets: Vec<String> = name.split('+').map(|s| s.trim().to_string()).collect();
        for p in &presets {
            if preset(p).is_none() {
                let known: Vec<&str> = PRESETS.iter().map(|(n, _)| *n).collect();
                return Err(DataError::invalid(
                    "weathers",
                    format!("unknown weather `{p}` in `{name}`; known presets: {}", known.join(", ")),
                ));
            }
        }
        Ok(Condition { presets })
    }

    /// The parameters of the condition (the mixture of its presets).
    pub fn parameters(&self) -> WeatherParameters {
        let mut it = self.presets.iter().map(|p| preset(p).expect("checked in parse"));
        let first = it.next().expect("a condition has at least one preset");
        it.fold(first, |acc, p| acc.mix(&p))
    }

    /// The preset names, in the order given.
    pub fn presets(&self) -> &[String] {
        &self.presets
    }

    /// Whether the condition mixes several presets.
    pub fn is_mixture(&self) -> bool {
        self.presets.len() > 1
    }
}

impl fmt::Display for Condition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.presets.join("+"))
    }
}

/// A change of weather over a sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Drift {
    /// Fog thickens from none to dense.
    FogRollingIn,
    /// The sun sets: from afternoon light to night.
    DuskFalling,
    /// Rain starts and the road gets wet.
    RainStarting,
}

impl Drift {
    /// All drifts.
    pub const ALL: [Drift; 3] = [Drift::FogRollingIn, Drift::DuskFalling, Drift::RainStarting];

    /// The weather at the start and at the end of the sequence, around a base condition.
    pub fn endpoints(self, base: &WeatherParameters) -> (WeatherParameters, WeatherParameters) {
        let mut start = *base;
        let mut end = *base;
        match self {
            Drift::FogRollingIn => {
                start.fog_density = base.fog_density.min(5.0);
                end.fog_density = base.fog_density.max(70.0);
                end.fog_distance = 0.0;
            }
            Drift::DuskFalling => {
                start.sun_altitude_angle = base.sun_altitude_angle.max(25.0);
                end.sun_altitude_angle = -20.0;
            }
            Drift::RainStarting => {
                start.precipitation = 0.0;
                start.wetness = 0.0;
                start.precipitation_deposits = 0.0;
                end.precipitation = base.precipitation.max(80.0);
                end.wetness = base.wetness.max(90.0);
                end.precipitation_deposits = base.precipitation_deposits.max(70.0);
                end.cloudiness = base.cloudiness.max(80.0);
            }
        }
        (start, end)
    }
}

/// `ROOT/<sequence>/weather.toml`: the condition, and the parameters of every frame where
/// they drift (one `[[frame]]` table each) or once where they do not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeatherFile {
    /// The condition's name (`HardRainNoon`, `FogNoon+ClearNight`).
    pub condition: String,
    /// The drift, if the weather changes over the sequence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drift: Option<Drift>,
    /// The parameters, when they are constant.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parameters: Option<WeatherParameters>,
    /// Per-frame parameters, when they drift.
    #[serde(default, rename = "frame", skip_serializing_if = "Vec::is_empty")]
    pub frames: Vec<FrameWeather>,
}

/// One frame's weather in a drifting sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameWeather {
    /// The frame number.
    pub index: u64,
    /// Its parameters.
    #[serde(flatten)]
    pub parameters: WeatherParameters,
}

/// File name of a sequence's weather file.
pub const WEATHER_FILE: &str = "weather.toml";

/// A sequence's `weather.toml`, read back and checked ([`read_weather_file`]).
#[derive(Debug, Clone, PartialEq)]
pub enum SequenceWeather {
    /// The weather world's own file.
    World(WeatherFile),
    /// A recording's flat table of `carla.WeatherParameters` fields (any of them), with an
    /// optional `preset` or `condition` name.
    Recording {
        /// The `preset` or `condition` value, if any.
        name: Option<String>,
        /// The numeric fields, by name.
        fields: std::collections::BTreeMap<String, f64>,
    },
}

impl SequenceWeather {
    /// The condition's name, where the file gives one.
    pub fn condition(&self) -> Option<&str> {
        match self {
            SequenceWeather::World(w) => Some(&w.condition),
            SequenceWeather::Recording { name, .. } => name.as_deref(),
        }
    }
}

/// The fields of `carla.WeatherParameters` (CARLA 0.9.13+) and the weather world's `snow`,
/// with their ranges.
const RECORDING_FIELDS: &[(&str, f64, f64)] = &[
    ("cloudiness", 0.0, 100.0),
    ("precipitation", 0.0, 100.0),
    ("precipitation_deposits", 0.0, 100.0),
    ("wind_intensity", 0.0, 100.0),
    ("sun_azimuth_angle", -360.0, 360.0),
    ("sun_altitude_angle", -90.0, 90.0),
    ("fog_density", 0.0, 100.0),
    ("fog_distance", 0.0, f64::MAX),
    ("fog_falloff", 0.0, f64::MAX),
    ("wetness", 0.0, 100.0),
    ("scattering_intensity", 0.0, f64::MAX),
    ("mie_scattering_scale", 0.0, f64::MAX),
    ("rayleigh_scattering_scale", 0.0, f64::MAX),
    ("dust_storm", 0.0, 100.0),
    ("snow", 0.0, 100.0),
];

/// Reads and checks a sequence's `weather.toml`: the weather world's form (a `condition`
/// with `parameters` or per-frame `[[frame]]` tables, every value in its range) or a
/// recording's flat table of `carla.WeatherParameters` fields. Anything else (not TOML, an
/// unknown key, a value of the wrong type or out of its range, not a regular file) is a
/// [`DataError::Toml`] naming the file and the key.
pub fn read_weather_file(path: &std::path::Path) -> Result<SequenceWeather> {
    if !std::fs::metadata(path).map_err(|e| DataError::io(path, e))?.is_file() {
        return Err(crate::loader::not_regular(path));
    }
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    parse_weather_file(&text, path)
}

/// [`read_weather_file`] of a file's text; errors name `path`.
pub fn parse_weather_file(text: &str, path: &std::path::Path) -> Result<SequenceWeather> {
    let bad = |message: String| DataError::Toml { path: path.to_path_buf(), message };
    let table: toml::Table = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
    let world = table.values().any(toml::Value::is_table)
        || ["parameters", "frame", "drift"].iter().any(|k| table.contains_key(*k));
    if world {
        let file: WeatherFile = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        let check = |p: &WeatherParameters, at: &str| p.validate().map_err(|e| bad(format!("{at}{e}")));
        if let Some(p) = &file.parameters {
            check(p, "")?;
        }
        for f in &file.frames {
            check(&f.parameters, &format!("frame {}: ", f.index))?;
        }
        if file.parameters.is_none() && file.frames.is_empty() {
            return Err(bad("has neither `parameters` nor `[[frame]]` tables".to_string()));
        }
        return Ok(SequenceWeather::World(file));
    }
    let mut name = None;
    let mut fields = std::collections::BTreeMap::new();
    for (key, value) in &table {
        if key == "preset" || key == "condition" {
            match value.as_str() {
                Some(s) => name = Some(s.to_string()),
                None => return Err(bad(format!("`{key}` must be a string, found {value}"))),
            }
            continue;
        }
        let Some(&(_, lo, hi)) = RECORDING_FIELDS.iter().find(|(k, _, _)| k == key) else {
            return Err(bad(format!(
                "unknown key `{key}`: expected `preset`, `condition` or a carla.WeatherParameters field"
            )));
        };
        let v = match value {
            toml::Value::Float(f) => *f,
            toml::Value::Integer(i) => *i as f64,
            other => return Err(bad(format!("`{key}` must be a number, found {other}"))),
        };
        if !(v.is_finite() && (lo..=hi).contains(&v)) {
            let hi = if hi == f64::MAX { "∞".to_string() } else { hi.to_string() };
            return Err(bad(format!("`{key}` = {v} is outside {lo}..={hi}")));
        }
        fields.insert(key.clone(), v);
    }
    Ok(SequenceWeather::Recording { name, fields })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_is_valid_and_named_once() {
        for (i, (name, p)) in PRESETS.iter().enumerate() {
            p.validate().unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(PRESETS[i + 1..].iter().all(|(n, _)| n != name), "{name} twice");
        }
    }

    #[test]
    fn mixtures_take_the_worst_of_each() {
        let c = Condition::parse("HardRainNoon+FogNight").unwrap();
        let p = c.parameters();
        assert!(c.is_mixture());
        assert_eq!(p.precipitation, 100.0);
        assert_eq!(p.fog_density, 45.0);
        assert_eq!(p.sun_altitude_angle, -90.0);
        assert_eq!(c.to_string(), "HardRainNoon+FogNight");
    }

    #[test]
    fn out_of_range_parameters_are_named() {
        let base = preset("ClearNoon").unwrap();
        let cases: [(WeatherParameters, &str); 4] = [
            (WeatherParameters { precipitation: 101.0, ..base }, "weather.precipitation"),
            (WeatherParameters { snow: -1.0, ..base }, "weather.snow"),
            (WeatherParameters { fog_distance: f64::NAN, ..base }, "weather.fog_distance"),
            (WeatherParameters { sun_altitude_angle: 95.0, ..base }, "weather.sun_altitude_angle"),
        ];
        for (p, key) in cases {
            let e = p.validate().unwrap_err().to_string();
            assert!(e.contains(key), "{key}: {e}");
        }
    }

    #[test]
    fn unknown_presets_are_named() {
        let e = Condition::parse("ClearNoon+Sandstorm").unwrap_err().to_string();
        assert!(e.contains("Sandstorm") && e.contains("ClearNoon"), "{e}");
    }

    #[test]
    fn weather_files_round_trip() {
        let base = preset("ClearNoon").unwrap();
        let (a, b) = Drift::FogRollingIn.endpoints(&base);
        let file = WeatherFile {
            condition: "ClearNoon".into(),
            drift: Some(Drift::FogRollingIn),
            parameters: None,
            frames: vec![FrameWeather { index: 0, parameters: a }, FrameWeather { index: 1, parameters: b }],
        };
        let text = toml::to_string(&file).unwrap();
        assert_eq!(toml::from_str::<WeatherFile>(&text).unwrap(), file);
        assert!(a.fog_density < b.fog_density);
    }
}
