//! Severity sweeps: the same drives of a weather world rendered again and again with only
//! the weather changed, from clear to the worst of one axis, so a model's decline can be
//! read level by level. The drive (road, buildings, vehicles, pedestrians, camera path) and
//! so its labels are the world's own; only the RGB changes.
//!
//! A level `x` in 0..=1 interpolates linearly from ClearNoon (level 0 on every axis: the
//! same clear render) to the axis's end, in CARLA's parameter ranges:
//!
//! | axis | level 0 (ClearNoon) → level 1 |
//! |---|---|
//! | `fog` | fog density 2 → 100, fog distance 60 → 0 m, cloudiness 5 → 70 |
//! | `rain` | precipitation and deposits 0 → 100, wetness 0 → 100, cloudiness 5 → 100, wind 10 → 100 |
//! | `snow` | snow 0 → 100, cloudiness 5 → 90, wind 10 → 70, fog density 2 → 25 and distance 60 → 10 m (its haze) |
//! | `night` | sun altitude 45° → −10° (ClearNoon's sun to full night; the lamps and headlights come on as the day fades) |
//! | `noise` | ClearNoon, plus Gaussian sensor noise of standard deviation 0 → 0.1 of the 8-bit range on each channel |
//!
//! The night axis ends at −10°, not at CARLA's −90°: the world's daylight fades between 10°
//! and −8° of altitude, so every altitude below −8° renders exactly as ClearNight's −90°
//! (a test checks it), and a scale down to −90° would spend its upper 60% on identical
//! frames. It starts at ClearNoon's 45°, not at 90°, so that level 0 is the one clear render
//! every axis shares.
//!
//! Each (axis, level) is a small data set in the CARLA layout with a manifest (every drive
//! in the test split), kept in a cache folder named by the world's generator arguments, so
//! that a second model, or a second call, reuses it; a drive is written to a temporary
//! folder and renamed into place, so an interrupted render leaves nothing half-made.

use std::fs;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::dataset::Split;
use crate::error::{DataError, Result};
use crate::manifest::{Manifest, ManifestSequence, MANIFEST_FILE};
use crate::rng::{hash, SplitMix64};
use crate::synth::{encode_png_rgb, write_atomic, SynthConfig, GENERATOR_VERSION};
use crate::weather::{preset, WeatherFile, WeatherParameters, WEATHER_FILE};
use crate::world::{RenderConfig, Scene};

/// A direction of worsening weather.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Axis {
    /// Thicker fog, nearer.
    Fog,
    /// Heavier rain, wetter roads.
    Rain,
    /// Heavier snow.
    Snow,
    /// The sun going down to night.
    Night,
    /// Sensor noise.
    Noise,
}

impl Axis {
    /// Every axis.
    pub const ALL: [Axis; 5] = [Axis::Fog, Axis::Rain, Axis::Snow, Axis::Night, Axis::Noise];

    /// `fog`, `rain`, `snow`, `night` or `noise`.
    pub fn as_str(self) -> &'static str {
        match self {
            Axis::Fog => "fog",
            Axis::Rain => "rain",
            Axis::Snow => "snow",
            Axis::Night => "night",
            Axis::Noise => "noise",
        }
    }
}

impl std::str::FromStr for Axis {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self> {
        Axis::ALL
            .into_iter()
            .find(|a| a.as_str() == s)
            .ok_or_else(|| DataError::invalid("axis", format!("`{s}` is not one of fog, rain, snow, night, noise")))
    }
}

/// The sun's altitude at level 1 of the `night` axis (degrees).
pub const NIGHT_END: f64 = -10.0;

/// The standard deviation of the `noise` axis's added noise at level 1, as a fraction of the
/// 8-bit range.
pub const NOISE_SIGMA: f64 = 0.1;

/// The weather of `axis` at `level` (0..=1), as the module's table says.
pub fn weather(axis: Axis, level: f64) -> Result<WeatherParameters> {
    if !(0.0..=1.0).contains(&level) {
        return Err(DataError::invalid("level", format!("{level} is outside 0..=1")));
    }
    let clear = preset("ClearNoon").expect("ClearNoon is a preset");
    let end = match axis {
        Axis::Fog => WeatherParameters { fog_density: 100.0, fog_distance: 0.0, cloudiness: 70.0, ..clear },
        Axis::Rain => WeatherParameters {
            precipitation: 100.0,
            precipitation_deposits: 100.0,
            wetness: 100.0,
            cloudiness: 100.0,
            wind_intensity: 100.0,
            ..clear
        },
        Axis::Snow => WeatherParameters {
            snow: 100.0,
            cloudiness: 90.0,
            wind_intensity: 70.0,
            fog_density: 25.0,
            fog_distance: 10.0,
            ..clear
        },
        Axis::Night => WeatherParameters { sun_altitude_angle: NIGHT_END, ..clear },
        Axis::Noise => clear,
    };
    Ok(clear.lerp(&end, level))
}

/// The name of a level in folders and manifests: `clear` at 0 (shared by every axis),
/// `fog-0.40` otherwise.
pub fn level_name(axis: Axis, level: f64) -> String {
    if level == 0.0 {
        "clear".to_string()
    } else {
        format!("{}-{level:.2}", axis.as_str())
    }
}

/// The first `n` test drives of the world `cfg` describes (sequence indices of its plan).
pub fn test_drives(cfg: &SynthConfig, n: usize) -> Result<Vec<usize>> {
    let plan = cfg.plan()?;
    let drives: Vec<usize> =
        plan.iter().enumerate().filter(|(_, p)| p.split == Split::Test).map(|(i, _)| i).take(n).collect();
    if drives.is_empty() {
        return Err(DataError::invalid("sequences", "the world has no test drive".to_string()));
    }
    Ok(drives)
}

/// The folder of `axis` at `level` for the world `cfg` under `cache`: one per generator
/// version, seed, size, frame count and frame rate.
pub fn level_dir(cache: &Path, cfg: &SynthConfig, axis: Axis, level: f64) -> PathBuf {
    let world =
        format!("v{GENERATOR_VERSION}-seed{}-{}x{}-{}f-{}fps", cfg.seed, cfg.height, cfg.width, cfg.frames, cfg.fps);
    cache.join(world).join(level_name(axis, level))
}

/// Renders the drives `drives` of the world `cfg` at `axis` and `level` into `dir` (see
/// [`level_dir`]), skipping those already there with every frame and this level's weather
/// in their `weather.toml` (a drive rendered under another mapping is rendered again), and
/// (re)writes its manifest. Returns how many drives it rendered; `progress(done, total)`
/// counts frames.
pub fn render(
    cfg: &SynthConfig,
    axis: Axis,
    level: f64,
    drives: &[usize],
    dir: &Path,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<usize> {
    let params = weather(axis, level)?;
    let plan = cfg.plan()?;
    fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
    let name = level_name(axis, level);
    for &i in drives {
        if i >= plan.len() {
            return Err(DataError::invalid("drive", format!("{i} is not a sequence of the world ({})", plan.len())));
        }
    }
    let todo: Vec<usize> = drives
        .iter()
        .copied()
        .filter(|&i| {
            let seq = dir.join(&plan[i].name);
            let frames_there = fs::read_dir(seq.join("rgb")).is_ok_and(|d| d.count() == cfg.frames);
            let same_weather = crate::weather::read_weather_file(&seq.join(WEATHER_FILE)).is_ok_and(|w| {
                matches!(w, crate::weather::SequenceWeather::World(f) if f.parameters == Some(params) && f.condition == name)
            });
            !(frames_there && same_weather)
        })
        .collect();
    let render = RenderConfig { height: cfg.height, width: cfg.width, fps: cfg.fps, ..RenderConfig::default() };
    let total = todo.len() * cfg.frames;
    let done = std::sync::atomic::AtomicUsize::new(0);
    for &i in &todo {
        let final_dir = dir.join(&plan[i].name);
        let tmp = dir.join(format!(".{}.tmp", plan[i].name));
        for d in [&tmp, &final_dir] {
            if d.exists() {
                fs::remove_dir_all(d).map_err(|e| DataError::io(d, e))?;
            }
        }
        for sub in ["rgb", "semantic"] {
            fs::create_dir_all(tmp.join(sub)).map_err(|e| DataError::io(tmp.join(sub), e))?;
        }
        let scene = Scene::generate(cfg.seed, i as u64, cfg.frames, cfg.fps);
        (0..cfg.frames).into_par_iter().try_for_each(|f| -> Result<()> {
            // The world's own noise key for this frame, so that level 0 is its clear render.
            let frame = scene.render(f, &params, &render, hash(&[cfg.seed, i as u64, f as u64, 0xf7a3e]));
            let mut rgb = frame.rgb;
            if axis == Axis::Noise && level > 0.0 {
                add_noise(&mut rgb, level * NOISE_SIGMA * 255.0, hash(&[cfg.seed, i as u64, f as u64, 0x5e45e]));
            }
            let label: Vec<u8> = frame.label.iter().flat_map(|&t| [t, 0, 0]).collect();
            let file = format!("{f:06}.png");
            let write = |p: PathBuf, bytes: Vec<u8>| fs::write(&p, bytes).map_err(|e| DataError::io(&p, e));
            write(tmp.join("rgb").join(&file), encode_png_rgb(frame.width, frame.height, &rgb)?)?;
            write(tmp.join("semantic").join(&file), encode_png_rgb(frame.width, frame.height, &label)?)?;
            progress(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1, total);
            Ok(())
        })?;
        let wf = WeatherFile { condition: name.clone(), drift: None, parameters: Some(params), frames: vec![] };
        let text = toml::to_string(&wf).map_err(|e| DataError::invalid("weather", e.to_string()))?;
        write_atomic(&tmp.join(WEATHER_FILE), text.as_bytes())?;
        fs::rename(&tmp, &final_dir).map_err(|e| DataError::io(&final_dir, e))?;
    }
    let mut present: Vec<usize> = (0..plan.len()).filter(|&i| dir.join(&plan[i].name).join("rgb").is_dir()).collect();
    present.sort_unstable();
    let manifest = Manifest {
        carla_version: "0.9.13".into(),
        generator: Some(cfg.generator_info(present.len(), vec![name.clone()])),
        sequences: present
            .iter()
            .map(|&i| ManifestSequence {
                name: plan[i].name.clone(),
                split: Split::Test,
                weather: Some(name.clone()),
                reason: Some(format!("drive {i} of the world, re-rendered at {name}")),
            })
            .collect(),
    };
    write_atomic(&dir.join(MANIFEST_FILE), manifest.to_toml().as_bytes())?;
    Ok(todo.len())
}

/// Adds Gaussian noise of standard deviation `sigma` (8-bit units) to every channel, from
/// the stream `key` (Box–Muller on SplitMix64 draws), rounding and clamping to 0..=255.
fn add_noise(rgb: &mut [u8], sigma: f64, key: u64) {
    let mut g = SplitMix64::new(&[key]);
    for pair in rgb.chunks_mut(2) {
        let (u1, u2) = (1.0 - g.f64(), g.f64());
        let r = (-2.0 * u1.ln()).sqrt();
        let z = [r * (std::f64::consts::TAU * u2).cos(), r * (std::f64::consts::TAU * u2).sin()];
        for (v, z) in pair.iter_mut().zip(z) {
            *v = (f64::from(*v) + sigma * z).round().clamp(0.0, 255.0) as u8;
        }
    }
}
