//! Loader of CARLA recordings in their native layout, which the built-in weather world
//! writes too: `ROOT/<sequence>/rgb/%06d.png`, `ROOT/<sequence>/semantic/%06d.png` (the
//! tag in the red channel), an optional `ROOT/<sequence>/weather.toml` and an optional
//! `ROOT/manifest.toml`. It lists files and, with [`LoadOptions::verify`], decodes them
//! and checks each `weather.toml` ([`read_weather_file`]: it parses, its values are in
//! range, and its condition is the manifest's weather for the sequence).
//!
//! Sequences and splits:
//! - with a manifest, the sequences are those it lists, with its splits and weathers; a
//!   listed folder that does not exist, and a folder under the root that it does not
//!   list, are errors (warnings under [`OnBadInput::Skip`](crate::OnBadInput::Skip));
//! - without one, if `ROOT/train/`, `ROOT/val/` or `ROOT/test/` hold sequences, those are
//!   the splits (a sequence is then named `train/<folder>`); else every folder under the
//!   root is a `train` sequence.
//!
//! Frames are numbered by the simulator's frame counter. The smallest step between two
//! frame numbers of a sequence is its stride (1, or more when the camera saved every
//! n-th tick); a larger step is a gap that splits the sequence (parts named
//! `NAME@NNNNNN` after their first frame, see [`Dataset::open`]). Other folders in a sequence (depth,
//! instance, ...) are ignored.
//!
//! Tags: `carla_version` "0.9.13" (also the default without a manifest) reads the tags
//! directly ([`LabelFormat::Direct`], 23 classes); "0.9.14" and later 0.x versions map the
//! renumbered tags onto the 0.9.13 classes ([`CARLA_0914_TAGS`]); any other version is an
//! error.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use crate::classes::{CARLA, CARLA_0914_TAGS};
use crate::dataset::{Dataset, Frame, LabelFormat, Layout, LoadOptions, Split};
use crate::error::{DataError, Result};
use crate::loader::{drop_frames, finish, list_dir, runs_by_step, Listed, Parts, Problems};
use crate::manifest::{Manifest, MANIFEST_FILE};
use crate::weather::{read_weather_file, WEATHER_FILE};

/// Folder of the RGB frames in a sequence.
pub const RGB_DIR: &str = "rgb";
/// Folder of the semantic frames in a sequence.
pub const SEMANTIC_DIR: &str = "semantic";
/// Split folders a manifest-less root may hold.
pub const SPLIT_DIRS: [&str; 3] = ["train", "val", "test"];

/// How the semantic images of a CARLA version are read: 0.9.13 directly, 0.9.14 and later
/// (0.9.14+, 0.10.x, ...) through [`CARLA_0914_TAGS`]. Versions before 0.9.13, 1.0 and
/// later, and anything that is not `MAJOR.MINOR[.PATCH]` are [`DataError::Invalid`].
pub fn label_format(carla_version: &str) -> Result<LabelFormat> {
    let bad = || {
        DataError::invalid(
            "carla_version",
            format!("`{carla_version}` is not a supported CARLA version (0.9.13, or 0.9.14 and later 0.x versions)"),
        )
    };
    let parts: Vec<u32> =
        carla_version.trim().split('.').map(|p| p.parse::<u32>().map_err(|_| bad())).collect::<Result<_>>()?;
    let v = match parts[..] {
        [a, b] => (a, b, 0),
        [a, b, c] => (a, b, c),
        _ => return Err(bad()),
    };
    match v {
        (0, 9, 13) => Ok(LabelFormat::Direct { classes: CARLA.len() }),
        (0, 9, p) if p >= 14 => Ok(LabelFormat::from_pairs(CARLA_0914_TAGS)),
        (0, m, _) if m >= 10 => Ok(LabelFormat::from_pairs(CARLA_0914_TAGS)),
        _ => Err(bad()),
    }
}

/// The label format of the CARLA data set a sequence folder `seq` belongs to: that of the
/// first `manifest.toml` in `seq`, its parent or its grandparent (a root's or a split
/// folder's manifest), or 0.9.13's (the default without a manifest, as [`open`] reads it).
pub fn label_format_near(seq: &Path) -> Result<LabelFormat> {
    for dir in seq.ancestors().take(3) {
        let path = dir.join(MANIFEST_FILE);
        if path.is_file() {
            let manifest = Manifest::read(&path)?;
            return label_format(&manifest.carla_version)
                .map_err(|e| DataError::layout(&path, format!("carla_version: {e}")));
        }
    }
    Ok(LabelFormat::Direct { classes: CARLA.len() })
}

/// A folder that should be a sequence.
struct Candidate {
    name: String,
    dir: PathBuf,
    split: Split,
    weather: Option<String>,
}

/// Opens a CARLA-layout data set (see the module documentation).
pub fn open(root: &Path, opts: &LoadOptions) -> Result<Dataset> {
    let mut problems = Problems::new(opts);
    let entries = list_dir(root, Some(&mut problems))?;
    let manifest_path = root.join(MANIFEST_FILE);
    let (label_format, candidates) = if manifest_path.is_file() {
        let manifest = Manifest::read(&manifest_path)?;
        let format = label_format(&manifest.carla_version)
            .map_err(|e| DataError::layout(&manifest_path, format!("carla_version: {e}")))?;
        (format, from_manifest(root, &manifest_path, &manifest, &entries, &mut problems)?)
    } else {
        if !entries.iter().any(|e| e.is_dir) {
            return Err(DataError::EmptyFolder {
                path: root.to_path_buf(),
                what: "no sequence folders (<sequence>/rgb/%06d.png) and no manifest.toml".into(),
            });
        }
        (LabelFormat::Direct { classes: CARLA.len() }, from_folders(&entries, &mut problems)?)
    };
    if opts.verify {
        for c in &candidates {
            check_weather_file(c, &mut problems)?;
        }
    }
    let mut listed = Vec::new();
    for c in candidates {
        if let Some(l) = list_sequence(c, &mut problems)? {
            listed.push(l);
        }
    }
    let parts = Parts { layout: Layout::Carla, root: root.to_path_buf(), classes: CARLA, label_format, listed };
    finish(parts, problems, opts)
}

/// Checks the `weather.toml` of a sequence, where it has one.
fn check_weather_file(c: &Candidate, problems: &mut Problems) -> Result<()> {
    let path = c.dir.join(WEATHER_FILE);
    if std::fs::symlink_metadata(&path).is_err() {
        return Ok(());
    }
    let found = match read_weather_file(&path) {
        Ok(w) => w,
        Err(e) => return problems.report(e, "weather.toml ignored"),
    };
    if let (Some(listed), Some(file)) = (c.weather.as_deref(), found.condition()) {
        if listed != file {
            let e = DataError::Toml {
                path,
                message: format!("condition `{file}` is not the manifest's weather `{listed}` for `{}`", c.name),
            };
            return problems.report(e, "weather.toml ignored");
        }
    }
    Ok(())
}

fn from_manifest(
    root: &Path,
    manifest_path: &Path,
    manifest: &Manifest,
    entries: &[crate::loader::Entry],
    problems: &mut Problems,
) -> Result<Vec<Candidate>> {
    let mut seen = BTreeSet::new();
    let mut out = Vec::new();
    for s in &manifest.sequences {
        if !seen.insert(s.name.as_str()) {
            return Err(DataError::layout(manifest_path, format!("sequence `{}` is listed twice", s.name)));
        }
        let dir = root.join(&s.name);
        if !dir.is_dir() {
            problems.report(DataError::layout(&dir, "listed in manifest.toml but not found"), "sequence skipped")?;
            continue;
        }
        out.push(Candidate { name: s.name.clone(), dir, split: s.split, weather: s.weather.clone() });
    }
    // Folders of the root that the manifest does not account for.
    let listed_tops: BTreeSet<&str> =
        manifest.sequences.iter().filter_map(|s| s.name.split(['/', '\\']).next()).collect();
    for e in entries.iter().filter(|e| e.is_dir && !listed_tops.contains(e.name.as_str())) {
        problems.report(DataError::layout(&e.path, "folder is not listed in manifest.toml"), "folder ignored")?;
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

fn from_folders(entries: &[crate::loader::Entry], problems: &mut Problems) -> Result<Vec<Candidate>> {
    let is_split =
        |e: &crate::loader::Entry| e.is_dir && SPLIT_DIRS.contains(&e.name.as_str()) && !e.path.join(RGB_DIR).is_dir();
    let mut out = Vec::new();
    if entries.iter().any(is_split) {
        for e in entries.iter().filter(|e| e.is_dir) {
            if !is_split(e) {
                problems.report(
                    DataError::layout(&e.path, "not a split folder: beside train/, val/ or test/ only those may be"),
                    "folder ignored",
                )?;
                continue;
            }
            let split: Split = e.name.parse()?;
            let seqs: Vec<_> = list_dir(&e.path, Some(problems))?.into_iter().filter(|s| s.is_dir).collect();
            if seqs.is_empty() {
                problems.report(
                    DataError::EmptyFolder { path: e.path.clone(), what: "no sequence folders".into() },
                    "split skipped",
                )?;
            }
            for s in seqs {
                out.push(Candidate { name: format!("{}/{}", e.name, s.name), dir: s.path, split, weather: None });
            }
        }
    } else {
        for e in entries.iter().filter(|e| e.is_dir) {
            out.push(Candidate { name: e.name.clone(), dir: e.path.clone(), split: Split::Train, weather: None });
        }
    }
    Ok(out)
}

/// Parses a frame file name `%06d.png` (six digits or more).
fn frame_number(name: &str) -> Option<u64> {
    let digits = name.strip_suffix(".png")?;
    if digits.len() < 6 || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// The `%06d.png` frames of `dir`, by number.
fn list_frames(dir: &Path, problems: &mut Problems) -> Result<BTreeMap<u64, PathBuf>> {
    let mut frames = BTreeMap::new();
    for e in list_dir(dir, Some(problems))? {
        let number = if e.is_dir { None } else { frame_number(&e.name) };
        let Some(n) = number else {
            problems
                .report(DataError::layout(&e.path, "not a frame: expected a file named %06d.png"), "file ignored")?;
            continue;
        };
        if frames.contains_key(&n) {
            problems.report(DataError::layout(&e.path, format!("a second file for frame {n}")), "file ignored")?;
            continue;
        }
        frames.insert(n, e.path);
    }
    Ok(frames)
}

fn list_sequence(c: Candidate, problems: &mut Problems) -> Result<Option<Listed>> {
    let rgb_dir = c.dir.join(RGB_DIR);
    if !rgb_dir.is_dir() {
        problems.report(DataError::layout(&c.dir, "not a CARLA sequence: no rgb/ folder"), "folder skipped")?;
        return Ok(None);
    }
    let rgb = list_frames(&rgb_dir, problems)?;
    if rgb.is_empty() {
        problems.report(
            DataError::EmptyFolder { path: rgb_dir, what: "no %06d.png frames in rgb/".into() },
            "sequence skipped",
        )?;
        return Ok(None);
    }
    let sem_dir = c.dir.join(SEMANTIC_DIR);
    let mut sem = if sem_dir.is_dir() { list_frames(&sem_dir, problems)? } else { BTreeMap::new() };
    let mut frames = Vec::with_capacity(rgb.len());
    for (n, image) in rgb {
        let label = sem.remove(&n);
        if label.is_none() {
            let file_name = image.file_name().map(PathBuf::from).unwrap_or_default();
            let err = DataError::MissingLabel { image: image.clone(), expected: sem_dir.join(file_name) };
            problems.report(err, "frame skipped, sequence split there")?;
        }
        frames.push(Frame { index: n, image, label });
    }
    for path in sem.into_values() {
        problems.report(DataError::layout(&path, "semantic frame without its rgb frame"), "label ignored")?;
    }
    // The stride is taken over all frames, those about to be dropped included, so that a
    // dropped frame always leaves a gap.
    let runs = drop_frames(runs_by_step(frames), |f| f.label.is_none());
    Ok(Some(Listed { name: c.name, dir: c.dir, split: c.split, weather: c.weather, runs }))
}
