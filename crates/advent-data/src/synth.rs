//! Writes the weather world to disk in the CARLA layout: `ROOT/<sequence>/rgb/%06d.png`,
//! `ROOT/<sequence>/semantic/%06d.png` (tag in the red channel), `ROOT/<sequence>/weather.toml`
//! and, last, `ROOT/manifest.toml` with the generator's version, seed, arguments and the
//! split of every sequence with its reason.
//!
//! Splits are by weather: train and val hold the seen conditions, test holds held-out
//! conditions and mixtures, so that the test measures generalisation across weather. The
//! output is a pure function of [`SynthConfig`]: the same arguments give byte-identical
//! files on any machine, whatever the number of threads. Frames are rendered and encoded in
//! parallel (rayon). Progress is reported through a callback; this module never prints.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder};
use rayon::prelude::*;

use crate::dataset::Split;
use crate::error::{DataError, Result};
use crate::manifest::{GeneratorInfo, Manifest, ManifestSequence, MANIFEST_FILE};
use crate::rng::{hash, SplitMix64};
use crate::weather::{Condition, Drift, FrameWeather, WeatherFile, WeatherParameters};
use crate::world::{RenderConfig, Scene};

/// Name of the generator in manifests.
pub const GENERATOR: &str = "advent-weather-world";
/// Version of the generator: bumped whenever the output for the same arguments changes.
pub const GENERATOR_VERSION: u32 = 1;

/// Conditions of the train and val splits when the user names none.
pub const SEEN: &[&str] = &[
    "ClearNoon",
    "CloudyNoon",
    "WetNoon",
    "SoftRainNoon",
    "HardRainNoon",
    "ClearSunset",
    "ClearNight",
    "FogNoon",
    "SnowNoon",
];

/// Conditions held out for the test split when the user names none: unseen presets and
/// mixtures of seen ones.
pub const HELD_OUT: &[&str] = &[
    "HardRainNight",
    "FogNoon+ClearNight",
    "HardRainNoon+FogNoon",
    "DenseFogNoon",
    "SnowNoon+ClearNight",
    "SoftRainSunset+FogNoon",
    "SnowNight",
    "HardSnowNoon+FogNoon",
];

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Number of sequences.
    pub sequences: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Frame height in pixels.
    pub height: u32,
    /// Frame width in pixels.
    pub width: u32,
    /// The seed.
    pub seed: u64,
    /// Weathers to use (preset names or `A+B` mixtures); empty for the default plan
    /// ([`SEEN`] for train/val, [`HELD_OUT`] for test).
    pub weathers: Vec<String>,
    /// Frames per second of the simulated recording.
    pub fps: f64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig { sequences: 24, frames: 40, height: 128, width: 256, seed: 0, weathers: Vec::new(), fps: 10.0 }
    }
}

/// One sequence of the plan: its split, its weather and why.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedSequence {
    /// Folder name.
    pub name: String,
    /// Split.
    pub split: Split,
    /// Condition.
    pub condition: Condition,
    /// Drift over the sequence, if any.
    pub drift: Option<Drift>,
    /// Why it is in its split.
    pub reason: String,
}

impl PlannedSequence {
    /// The weather at frame `f` of `frames`.
    pub fn weather_at(&self, f: usize, frames: usize) -> WeatherParameters {
        let base = self.condition.parameters();
        match self.drift {
            None => base,
            Some(d) => {
                let (a, b) = d.endpoints(&base);
                a.lerp(&b, if frames > 1 { f as f64 / (frames - 1) as f64 } else { 0.0 })
            }
        }
    }

    /// The sequence's name in manifests: the condition, with the drift where there is one.
    pub fn weather_name(&self) -> String {
        match self.drift {
            None => self.condition.to_string(),
            Some(d) => format!("{}~{}", self.condition, serde_plain(d)),
        }
    }
}

fn serde_plain(d: Drift) -> &'static str {
    match d {
        Drift::FogRollingIn => "fog-rolling-in",
        Drift::DuskFalling => "dusk-falling",
        Drift::RainStarting => "rain-starting",
    }
}

impl SynthConfig {
    /// The manifest's record of this generator and these arguments, for a folder of
    /// `sequences` sequences of `weathers`.
    pub(crate) fn generator_info(&self, sequences: usize, weathers: Vec<String>) -> GeneratorInfo {
        GeneratorInfo {
            name: GENERATOR.into(),
            version: GENERATOR_VERSION,
            seed: self.seed,
            sequences,
            frames: self.frames,
            height: self.height,
            width: self.width,
            fps: self.fps,
            weathers,
        }
    }

    /// Checks the arguments; each error names the option.
    pub fn validate(&self) -> Result<()> {
        if self.sequences == 0 {
            return Err(DataError::invalid("sequences", "must be at least 1"));
        }
        if self.frames == 0 {
            return Err(DataError::invalid("frames", "must be at least 1"));
        }
        if self.height < 8 || self.width < 8 || self.height > 4096 || self.width > 4096 {
            return Err(DataError::invalid(
                "size",
                format!("{}x{} is outside 8x8..=4096x4096", self.height, self.width),
            ));
        }
        if !(self.fps > 0.0 && self.fps <= 120.0) {
            return Err(DataError::invalid("fps", format!("{} is outside (0, 120]", self.fps)));
        }
        for w in &self.weathers {
            Condition::parse(w)?;
        }
        Ok(())
    }

    /// The plan: which sequence gets which split and weather. With `weathers` empty, train
    /// and val cycle through [`SEEN`] and test through [`HELD_OUT`]. With `weathers` given, a
    /// mixture or a [`HELD_OUT`] preset is held out for test, the others are seen; if none is
    /// held out, the last one given is, and if all are, the first one is seen.
    pub fn plan(&self) -> Result<Vec<PlannedSequence>> {
        self.validate()?;
        let (seen, held): (Vec<Condition>, Vec<Condition>) = if self.weathers.is_empty() {
            (
                SEEN.iter().map(|w| Condition::parse(w)).collect::<Result<_>>()?,
                HELD_OUT.iter().map(|w| Condition::parse(w)).collect::<Result<_>>()?,
            )
        } else {
            let all: Vec<Condition> = self.weathers.iter().map(|w| Condition::parse(w)).collect::<Result<_>>()?;
            let is_held = |c: &Condition| c.is_mixture() || HELD_OUT.contains(&c.to_string().as_str());
            let mut seen: Vec<Condition> = all.iter().filter(|c| !is_held(c)).cloned().collect();
            let mut held: Vec<Condition> = all.iter().filter(|c| is_held(c)).cloned().collect();
            if held.is_empty() && seen.len() > 1 {
                held.push(seen.pop().expect("non-empty"));
            }
            if seen.is_empty() {
                seen.push(held.remove(0));
            }
            if held.is_empty() {
                held = seen.clone(); // a single weather: test on it too, and say so
            }
            (seen, held)
        };
        let n = self.sequences;
        let (n_val, n_test) = match n {
            1 => (0, 0),
            2 => (0, 1),
            _ => (((n as f64) * 0.125).round().max(1.0) as usize, ((n as f64) * 0.25).round().max(1.0) as usize),
        };
        let n_train = n - n_val - n_test;
        let mut g = SplitMix64::new(&[self.seed, 0x91a7]);
        let offset = g.below(seen.len());
        let single = seen == held;
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let (split, k) = if i < n_train {
                (Split::Train, i)
            } else if i < n_train + n_val {
                (Split::Val, i - n_train)
            } else {
                (Split::Test, i - n_train - n_val)
            };
            let (condition, mut reason) = match split {
                Split::Test => {
                    let c = held[k % held.len()].clone();
                    let r = if single {
                        "the only weather asked for (nothing held out)"
                    } else if c.is_mixture() {
                        "held-out mixture"
                    } else {
                        "held-out condition"
                    };
                    (c, r.to_string())
                }
                // Val walks the seen list from the other end, so it covers other conditions.
                Split::Val => {
                    (seen[(seen.len() - 1 - (k + offset) % seen.len()) % seen.len()].clone(), "seen condition".into())
                }
                Split::Train => (seen[(k + offset) % seen.len()].clone(), "seen condition".into()),
            };
            // Every fourth train sequence and every third test sequence drifts.
            let drift = match split {
                Split::Train if k % 4 == 3 => Some([Drift::DuskFalling, Drift::RainStarting][(k / 4) % 2]),
                Split::Test if k % 3 == 2 => Some(Drift::ALL[(k / 3) % 3]),
                _ => None,
            };
            if let Some(d) = drift {
                reason = format!("{reason}, drifting ({})", serde_plain(d));
            }
            out.push(PlannedSequence { name: format!("seq{i:04}"), split, condition, drift, reason });
        }
        Ok(out)
    }
}

pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    let mut f = fs::File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    f.write_all(bytes).map_err(|e| DataError::io(&tmp, e))?;
    f.sync_all().map_err(|e| DataError::io(&tmp, e))?;
    fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

/// Encodes 8-bit RGB as PNG: fast compression, no timestamps or other chunks that vary, so
/// the bytes depend on the pixels alone.
pub fn encode_png_rgb(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>> {
    let mut buf = Vec::with_capacity(rgb.len() / 2);
    PngEncoder::new_with_quality(&mut buf, CompressionType::Fast, FilterType::Sub)
        .write_image(rgb, width, height, ExtendedColorType::Rgb8)
        .map_err(|e| DataError::invalid("png", e.to_string()))?;
    Ok(buf)
}

/// Generates the data set into `out`, which must not exist or be empty. `progress` is called
/// with (frames done, frames in all) from worker threads. Returns the manifest written.
pub fn synthesize(out: &Path, cfg: &SynthConfig, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<Manifest> {
    let plan = cfg.plan()?;
    if out.exists() {
        let mut entries = fs::read_dir(out).map_err(|e| DataError::io(out, e))?;
        if entries.next().is_some() {
            return Err(DataError::layout(out, "output folder exists and is not empty; choose another or remove it"));
        }
    }
    let render = RenderConfig { height: cfg.height, width: cfg.width, fps: cfg.fps, ..RenderConfig::default() };
    let scenes: Vec<Scene> =
        (0..plan.len()).into_par_iter().map(|i| Scene::generate(cfg.seed, i as u64, cfg.frames, cfg.fps)).collect();
    for p in &plan {
        let dir = out.join(&p.name);
        for sub in ["rgb", "semantic"] {
            let d = dir.join(sub);
            fs::create_dir_all(&d).map_err(|e| DataError::io(&d, e))?;
        }
        let file = if p.drift.is_some() {
            WeatherFile {
                condition: p.weather_name(),
                drift: p.drift,
                parameters: None,
                frames: (0..cfg.frames)
                    .map(|f| FrameWeather { index: f as u64, parameters: p.weather_at(f, cfg.frames) })
                    .collect(),
            }
        } else {
            WeatherFile {
                condition: p.weather_name(),
                drift: None,
                parameters: Some(p.weather_at(0, cfg.frames)),
                frames: vec![],
            }
        };
        let text = toml::to_string(&file).map_err(|e| DataError::invalid("weather", e.to_string()))?;
        write_atomic(&dir.join("weather.toml"), text.as_bytes())?;
    }
    let total = plan.len() * cfg.frames;
    let done = AtomicUsize::new(0);
    (0..total).into_par_iter().try_for_each(|job| -> Result<()> {
        let (i, f) = (job / cfg.frames, job % cfg.frames);
        let p = &plan[i];
        let weather = p.weather_at(f, cfg.frames);
        let frame = scenes[i].render(f, &weather, &render, hash(&[cfg.seed, i as u64, f as u64, 0xf7a3e]));
        let label_rgb: Vec<u8> = frame.label.iter().flat_map(|&t| [t, 0, 0]).collect();
        let dir = out.join(&p.name);
        let name = format!("{f:06}.png");
        write_file(&dir.join("rgb").join(&name), &encode_png_rgb(frame.width, frame.height, &frame.rgb)?)?;
        write_file(&dir.join("semantic").join(&name), &encode_png_rgb(frame.width, frame.height, &label_rgb)?)?;
        progress(done.fetch_add(1, Ordering::Relaxed) + 1, total);
        Ok(())
    })?;
    let manifest = Manifest {
        carla_version: "0.9.13".into(),
        generator: Some(cfg.generator_info(cfg.sequences, cfg.weathers.clone())),
        sequences: plan
            .iter()
            .map(|p| ManifestSequence {
                name: p.name.clone(),
                split: p.split,
                weather: Some(p.weather_name()),
                reason: Some(p.reason.clone()),
            })
            .collect(),
    };
    // The manifest goes last: a folder without one is an unfinished generation.
    write_atomic(&out.join(MANIFEST_FILE), manifest.to_toml().as_bytes())?;
    Ok(manifest)
}

fn write_file(path: &PathBuf, bytes: &[u8]) -> Result<()> {
    fs::write(path, bytes).map_err(|e| DataError::io(path, e))
}

/// Whether `root` holds a complete weather world generated with exactly `cfg`.
pub fn is_generated(root: &Path, cfg: &SynthConfig) -> bool {
    let Ok(m) = Manifest::read(&root.join(MANIFEST_FILE)) else { return false };
    m.generator.is_some_and(|g| {
        g.name == GENERATOR
            && g.version == GENERATOR_VERSION
            && g.seed == cfg.seed
            && g.sequences == cfg.sequences
            && g.frames == cfg.frames
            && g.height == cfg.height
            && g.width == cfg.width
            && g.fps == cfg.fps
            && g.weathers == cfg.weathers
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn splits(n: usize) -> [usize; 3] {
        let plan = SynthConfig { sequences: n, ..SynthConfig::default() }.plan().unwrap();
        let mut c = [0; 3];
        for p in plan {
            c[p.split as usize] += 1;
        }
        c
    }

    #[test]
    fn split_sizes() {
        // (sequences, [train, val, test]) worked out from the 1/8 and 1/4 shares.
        for (n, want) in [(1, [1, 0, 0]), (2, [1, 0, 1]), (3, [1, 1, 1]), (8, [5, 1, 2]), (24, [15, 3, 6])] {
            assert_eq!(splits(n), want, "{n} sequences");
        }
    }

    #[test]
    fn test_weathers_are_held_out_and_train_weathers_seen() {
        let plan = SynthConfig { sequences: 24, ..SynthConfig::default() }.plan().unwrap();
        for p in &plan {
            let name = p.condition.to_string();
            match p.split {
                Split::Test => assert!(HELD_OUT.contains(&name.as_str()), "{name}"),
                _ => assert!(SEEN.contains(&name.as_str()), "{name}"),
            }
        }
        assert!(plan.iter().any(|p| p.split == Split::Test && p.condition.is_mixture()));
        assert!(plan.iter().any(|p| p.drift.is_some()));
    }

    #[test]
    fn user_weathers_hold_out_mixtures() {
        let cfg = SynthConfig {
            sequences: 8,
            weathers: vec!["ClearNoon".into(), "FogNoon".into(), "FogNoon+ClearNight".into()],
            ..SynthConfig::default()
        };
        for p in cfg.plan().unwrap() {
            assert_eq!(p.split == Split::Test, p.condition.is_mixture(), "{}", p.condition);
        }
        let bad = SynthConfig { weathers: vec!["Tornado".into()], ..SynthConfig::default() };
        assert!(bad.plan().unwrap_err().to_string().contains("Tornado"));
    }

    #[test]
    fn drifting_weather_moves_from_start_to_end() {
        let p = PlannedSequence {
            name: "x".into(),
            split: Split::Test,
            condition: Condition::parse("ClearNoon").unwrap(),
            drift: Some(Drift::FogRollingIn),
            reason: String::new(),
        };
        let (a, b) = (p.weather_at(0, 11), p.weather_at(10, 11));
        assert!(a.fog_density <= 5.0 && b.fog_density >= 70.0);
        assert!((p.weather_at(5, 11).fog_density - (a.fog_density + b.fog_density) / 2.0).abs() < 1e-9);
    }
}
