//! Loader of ApolloScape scene parsing in its native layout:
//! `ROOT/<road>/ColorImage/<Record>/Camera N/<YYMMDD_HHMMSSmmm>_Camera_N.jpg` with labels
//! at `ROOT/<road>/Label/<Record>/Camera N/<YYMMDD_HHMMSSmmm>_Camera_N_bin.png` (one
//! channel of raw class ids), `<road>` ending in `_ins` or `_seg` (`road02_ins`). The
//! camera folder has a space (`Camera 5`), the file names an underscore (`Camera_5`).
//! It lists files and, with [`LoadOptions::verify`], decodes them.
//!
//! A sequence is the frames of one road, Record and camera, sorted by timestamp, named
//! `<road>/<Record>/Camera N`; [`Frame::index`] is the frame's rank in that order. Other
//! files in the Label folders (`_instanceIds.png`, `.json`) and other folders of the
//! root are ignored. Labels map through [`APOLLO_IDS`] onto [`APOLLO`]'s 22 classes.
//!
//! Splits come from an optional `ROOT/splits.toml` ([`Splits`]); without it every
//! sequence is `train`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::classes::{APOLLO, APOLLO_IDS};
use crate::dataset::{Dataset, Frame, LabelFormat, Layout, LoadOptions, Split};
use crate::error::{DataError, Result};
use crate::loader::{drop_frames, finish, list_dir, Listed, Parts, Problems};

/// Folder of the colour images in a road folder.
pub const COLOR_DIR: &str = "ColorImage";
/// Folder of the labels in a road folder.
pub const LABEL_DIR: &str = "Label";
/// File name of the optional split table in the root.
pub const SPLITS_FILE: &str = "splits.toml";

/// Whether a folder name is an ApolloScape road folder (`road02_ins`, `road03_seg`).
pub fn is_road_dir(name: &str) -> bool {
    name.len() > 4 && (name.ends_with("_ins") || name.ends_with("_seg"))
}

/// The label format of ApolloScape: [`APOLLO_IDS`] as a lookup table.
pub fn label_format() -> LabelFormat {
    LabelFormat::from_pairs(APOLLO_IDS)
}

/// Parses a `YYMMDD_HHMMSSmmm` timestamp into the number `YYMMDDHHMMSSmmm`, which sorts
/// in time order; `None` when it is not one (wrong shape, month 13, minute 60, ...).
pub fn parse_timestamp(stamp: &str) -> Option<u64> {
    let b = stamp.as_bytes();
    if b.len() != 16 || b[6] != b'_' {
        return None;
    }
    let digits: Vec<u64> = b[..6]
        .iter()
        .chain(&b[7..])
        .map(|&c| c.is_ascii_digit().then(|| u64::from(c - b'0')))
        .collect::<Option<_>>()?;
    let two = |i: usize| digits[i] * 10 + digits[i + 1];
    let (month, day, hour, minute, second) = (two(2), two(4), two(6), two(8), two(10));
    if !(1..=12).contains(&month) || !(1..=31).contains(&day) || hour > 23 || minute > 59 || second > 59 {
        return None;
    }
    Some(digits.iter().fold(0, |acc, d| acc * 10 + d))
}

/// `ROOT/splits.toml`: which sequences of an ApolloScape tree are in which split.
///
/// ```toml
/// # entries are sequence names or their prefixes: a road, road/Record, or road/Record/Camera N
/// val = ["road02_ins/Record001/Camera 6"]
/// test = ["road03_seg"]
/// # train = [...] is allowed too; a sequence that no entry matches is train
/// ```
///
/// An entry matches a sequence whose name equals it or starts with it followed by `/`;
/// where several match, the longest wins. An entry that matches no sequence, or that
/// appears twice, is an error; so is an unknown key.
#[derive(Debug, Clone, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Splits {
    /// Entries of the train split.
    #[serde(default)]
    pub train: Vec<String>,
    /// Entries of the validation split.
    #[serde(default)]
    pub val: Vec<String>,
    /// Entries of the test split.
    #[serde(default)]
    pub test: Vec<String>,
}

impl Splits {
    /// Reads and checks `path`.
    pub fn read(path: &Path) -> Result<Splits> {
        let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
        let splits: Splits =
            toml::from_str(&text).map_err(|e| DataError::Toml { path: path.to_path_buf(), message: e.to_string() })?;
        let mut seen = BTreeSet::new();
        for (entry, _) in splits.entries() {
            if !seen.insert(entry) {
                return Err(DataError::layout(path, format!("entry `{entry}` appears twice")));
            }
        }
        Ok(splits)
    }

    fn entries(&self) -> Vec<(&str, Split)> {
        let mut all = Vec::new();
        for (list, split) in [(&self.train, Split::Train), (&self.val, Split::Val), (&self.test, Split::Test)] {
            all.extend(list.iter().map(|e| (e.trim_end_matches('/'), split)));
        }
        all
    }

    fn matches(entry: &str, name: &str) -> bool {
        name == entry || (name.starts_with(entry) && name.as_bytes().get(entry.len()) == Some(&b'/'))
    }

    /// The split of the sequence `name`: the longest matching entry's, else train.
    pub fn split_of(&self, name: &str) -> Split {
        self.entries()
            .into_iter()
            .filter(|(e, _)| Self::matches(e, name))
            .max_by_key(|(e, _)| e.len())
            .map_or(Split::Train, |(_, s)| s)
    }
}

/// Opens an ApolloScape scene-parsing tree (see the module documentation).
pub fn open(root: &Path, opts: &LoadOptions) -> Result<Dataset> {
    let mut problems = Problems::new(opts);
    let entries = list_dir(root, Some(&mut problems))?;
    let roads: Vec<_> = entries.iter().filter(|e| e.is_dir && is_road_dir(&e.name)).collect();
    if roads.is_empty() {
        if entries.is_empty() {
            return Err(DataError::EmptyFolder {
                path: root.to_path_buf(),
                what: "no ApolloScape road folders".into(),
            });
        }
        return Err(DataError::layout(
            root,
            "no ApolloScape road folder (<road>_ins/ or <road>_seg/ holding ColorImage/)",
        ));
    }
    let splits_path = root.join(SPLITS_FILE);
    let splits = if splits_path.is_file() { Some(Splits::read(&splits_path)?) } else { None };

    let mut listed = Vec::new();
    let mut names = Vec::new();
    for road in roads {
        let color = road.path.join(COLOR_DIR);
        if !color.is_dir() {
            problems
                .report(DataError::layout(&road.path, "road folder without a ColorImage/ folder"), "road skipped")?;
            continue;
        }
        let records = sub_dirs(&color, "Record folders", &mut problems)?;
        for record in records {
            let cameras = sub_dirs(&record.path, "Camera folders", &mut problems)?;
            for cam in cameras {
                let name = format!("{}/{}/{}", road.name, record.name, cam.name);
                names.push(name.clone());
                let label_dir = road.path.join(LABEL_DIR).join(&record.name).join(&cam.name);
                let split = splits.as_ref().map_or(Split::Train, |s| s.split_of(&name));
                if let Some(l) = list_camera(name, &cam.path, &cam.name, &label_dir, split, &mut problems)? {
                    listed.push(l);
                }
            }
        }
    }
    if let Some(splits) = &splits {
        for (entry, _) in splits.entries() {
            if !names.iter().any(|n| Splits::matches(entry, n)) {
                return Err(DataError::layout(&splits_path, format!("entry `{entry}` matches no sequence")));
            }
        }
    }
    let parts = Parts {
        layout: Layout::Apollo,
        root: root.to_path_buf(),
        classes: APOLLO,
        label_format: label_format(),
        listed,
    };
    finish(parts, problems, opts)
}

/// The sub-folders of `dir`; files there are reported, and no sub-folder at all is an
/// empty folder.
fn sub_dirs(dir: &Path, what: &str, problems: &mut Problems) -> Result<Vec<crate::loader::Entry>> {
    let mut out = Vec::new();
    for e in list_dir(dir, Some(problems))? {
        if e.is_dir {
            out.push(e);
        } else {
            problems
                .report(DataError::layout(&e.path, format!("unexpected file: expected {what} here")), "file ignored")?;
        }
    }
    if out.is_empty() {
        problems
            .report(DataError::EmptyFolder { path: dir.to_path_buf(), what: format!("no {what}") }, "folder skipped")?;
    }
    Ok(out)
}

/// `<stamp>_<camera>` + `suffix` → the parsed stamp, where `camera` is the folder name
/// with its spaces as underscores.
fn stamp_of(file: &str, camera: &str, suffix: &str) -> Option<(u64, String)> {
    let stem = file.strip_suffix(suffix)?.strip_suffix(camera)?.strip_suffix('_')?;
    parse_timestamp(stem).map(|t| (t, stem.to_string()))
}

fn list_camera(
    name: String,
    dir: &Path,
    cam_folder: &str,
    label_dir: &Path,
    split: Split,
    problems: &mut Problems,
) -> Result<Option<Listed>> {
    let camera = cam_folder.replace(' ', "_");
    let mut images: BTreeMap<u64, (String, PathBuf)> = BTreeMap::new();
    for e in list_dir(dir, Some(problems))? {
        let parsed = if e.is_dir { None } else { stamp_of(&e.name, &camera, ".jpg") };
        let Some((t, stem)) = parsed else {
            let err =
                DataError::layout(&e.path, format!("not a frame: expected a file named YYMMDD_HHMMSSmmm_{camera}.jpg"));
            problems.report(err, "file ignored")?;
            continue;
        };
        images.insert(t, (stem, e.path));
    }
    if images.is_empty() {
        let err = DataError::EmptyFolder {
            path: dir.to_path_buf(),
            what: format!("no YYMMDD_HHMMSSmmm_{camera}.jpg frames"),
        };
        problems.report(err, "sequence skipped")?;
        return Ok(None);
    }
    // Labels without their image.
    if label_dir.is_dir() {
        for e in list_dir(label_dir, Some(problems))? {
            if e.is_dir || !e.name.ends_with("_bin.png") {
                continue; // _instanceIds.png, .json and the like
            }
            match stamp_of(&e.name, &camera, "_bin.png") {
                Some((t, _)) if images.contains_key(&t) => {}
                Some(_) => problems
                    .report(DataError::layout(&e.path, "label without its ColorImage frame"), "label ignored")?,
                None => {
                    let err =
                        DataError::layout(&e.path, format!("not a label: expected YYMMDD_HHMMSSmmm_{camera}_bin.png"));
                    problems.report(err, "file ignored")?
                }
            }
        }
    }
    let mut frames = Vec::with_capacity(images.len());
    for (rank, (_, (stem, image))) in images.into_iter().enumerate() {
        let expected = label_dir.join(format!("{stem}_{camera}_bin.png"));
        let label = if expected.is_file() {
            Some(expected)
        } else {
            problems.report(
                DataError::MissingLabel { image: image.clone(), expected },
                "frame skipped, sequence split there",
            )?;
            None
        };
        frames.push(Frame { index: rank as u64, image, label });
    }
    let runs = drop_frames(vec![frames], |f| f.label.is_none());
    Ok(Some(Listed { name, dir: dir.to_path_buf(), split, weather: None, runs }))
}
