//! Loader of Cityscapes sequences in their native layout:
//! `ROOT/leftImg8bit_sequence/{split}/{city}/{city}_{seq:06}_{frame:06}_leftImg8bit.png`,
//! 30-frame snippets around an annotated frame (the 20th) whose label is
//! `ROOT/gtFine/{split}/{city}/{city}_{seq:06}_{frame:06}_gtFine_labelIds.png`. It lists
//! files and, with [`LoadOptions::verify`], decodes them.
//!
//! A sequence is one snippet (one city and sequence number), named `{city}_{seq:06}`
//! (`aachen_000000`), its split that of its folder; [`Frame::index`] is the frame number,
//! and only the annotated frames have a label. A snippet without any label is
//! [`DataError::MissingLabel`], naming the frame expected to be annotated (the 20th of
//! the snippet, or its last frame when it has fewer). Other gtFine files (`_color.png`,
//! `_instanceIds.png`, `_polygons.json`) and other folders of the root (`leftImg8bit`,
//! `gtCoarse`, ...) are ignored. Labels map through [`CITYSCAPES_IDS`] onto the 19
//! [`CITYSCAPES`] classes.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use crate::classes::{CITYSCAPES, CITYSCAPES_IDS};
use crate::dataset::{Dataset, Frame, LabelFormat, Layout, LoadOptions, Split};
use crate::error::{DataError, Result};
use crate::loader::{finish, list_dir, runs_by_step, Listed, Parts, Problems};

/// Folder of the image sequences in the root.
pub const IMAGE_DIR: &str = "leftImg8bit_sequence";
/// Folder of the fine labels in the root.
pub const LABEL_DIR: &str = "gtFine";
/// Suffix of an image file.
pub const IMAGE_SUFFIX: &str = "_leftImg8bit.png";
/// Suffix of a label file.
pub const LABEL_SUFFIX: &str = "_gtFine_labelIds.png";
/// Position of the annotated frame in a full snippet (the 20th frame).
pub const ANNOTATED_POSITION: usize = 19;

/// The label format of Cityscapes: [`CITYSCAPES_IDS`] as a lookup table.
pub fn label_format() -> LabelFormat {
    LabelFormat::from_pairs(CITYSCAPES_IDS)
}

/// Parses `{city}_{seq:06}_{frame:06}{suffix}` into `(seq, frame)`.
pub fn parse_name(file: &str, city: &str, suffix: &str) -> Option<(u32, u32)> {
    let middle = file.strip_suffix(suffix)?.strip_prefix(city)?.strip_prefix('_')?;
    let (seq, frame) = middle.split_once('_')?;
    let number = |s: &str| (s.len() == 6 && s.bytes().all(|b| b.is_ascii_digit())).then(|| s.parse().ok()).flatten();
    Some((number(seq)?, number(frame)?))
}

/// Opens a Cityscapes `leftImg8bit_sequence` tree (see the module documentation).
pub fn open(root: &Path, opts: &LoadOptions) -> Result<Dataset> {
    let mut problems = Problems::new(opts);
    let image_root = root.join(IMAGE_DIR);
    if !image_root.is_dir() {
        if list_dir(root, Some(&mut problems))?.is_empty() {
            return Err(DataError::EmptyFolder { path: root.to_path_buf(), what: format!("no {IMAGE_DIR}/ folder") });
        }
        return Err(DataError::layout(root, format!("no {IMAGE_DIR}/ folder")));
    }
    let mut splits = Vec::new();
    for e in list_dir(&image_root, Some(&mut problems))?.into_iter().filter(|e| e.is_dir) {
        match e.name.parse::<Split>() {
            Ok(split) => splits.push((split, e)),
            Err(_) => problems.report(
                DataError::layout(&e.path, "not a split folder: expected train/, val/ or test/"),
                "folder ignored",
            )?,
        }
    }
    if splits.is_empty() {
        return Err(DataError::EmptyFolder { path: image_root, what: "no split folders (train/, val/, test/)".into() });
    }
    let mut listed = Vec::new();
    let mut names = BTreeSet::new();
    for (split, split_entry) in splits {
        let cities: Vec<_> =
            list_dir(&split_entry.path, Some(&mut problems))?.into_iter().filter(|e| e.is_dir).collect();
        if cities.is_empty() {
            problems.report(
                DataError::EmptyFolder { path: split_entry.path.clone(), what: "no city folders".into() },
                "split skipped",
            )?;
        }
        for city in cities {
            let label_dir = root.join(LABEL_DIR).join(&split_entry.name).join(&city.name);
            for l in list_city(split, &city.name, &city.path, &label_dir, &mut problems)? {
                if names.insert(l.name.clone()) {
                    listed.push(l);
                } else {
                    let err = DataError::layout(&l.dir, format!("snippet `{}` appears in two splits", l.name));
                    problems.report(err, "snippet skipped")?;
                }
            }
        }
    }
    let parts = Parts {
        layout: Layout::Cityscapes,
        root: root.to_path_buf(),
        classes: CITYSCAPES,
        label_format: label_format(),
        listed,
    };
    finish(parts, problems, opts)
}

fn list_city(split: Split, city: &str, dir: &Path, label_dir: &Path, problems: &mut Problems) -> Result<Vec<Listed>> {
    // (seq, frame) → image
    let mut images: BTreeMap<(u32, u32), PathBuf> = BTreeMap::new();
    for e in list_dir(dir, Some(problems))? {
        let parsed = if e.is_dir { None } else { parse_name(&e.name, city, IMAGE_SUFFIX) };
        let Some(key) = parsed else {
            let err = DataError::layout(&e.path, format!("not a frame: expected {city}_######_######{IMAGE_SUFFIX}"));
            problems.report(err, "file ignored")?;
            continue;
        };
        images.insert(key, e.path);
    }
    if images.is_empty() {
        let err = DataError::EmptyFolder {
            path: dir.to_path_buf(),
            what: format!("no {city}_######_######{IMAGE_SUFFIX} frames"),
        };
        problems.report(err, "city skipped")?;
        return Ok(Vec::new());
    }
    let mut labels: BTreeMap<(u32, u32), PathBuf> = BTreeMap::new();
    if label_dir.is_dir() {
        for e in list_dir(label_dir, Some(problems))? {
            if e.is_dir || !e.name.ends_with(LABEL_SUFFIX) {
                continue; // _color.png, _instanceIds.png, _polygons.json
            }
            match parse_name(&e.name, city, LABEL_SUFFIX) {
                Some(key) if images.contains_key(&key) => {
                    labels.insert(key, e.path);
                }
                Some(_) => problems.report(DataError::layout(&e.path, "label without its frame"), "label ignored")?,
                None => {
                    let err =
                        DataError::layout(&e.path, format!("not a label: expected {city}_######_######{LABEL_SUFFIX}"));
                    problems.report(err, "file ignored")?
                }
            }
        }
    }
    let mut snippets: BTreeMap<u32, Vec<Frame>> = BTreeMap::new();
    for ((seq, frame), image) in images {
        let label = labels.remove(&(seq, frame));
        snippets.entry(seq).or_default().push(Frame { index: u64::from(frame), image, label });
    }
    let mut out = Vec::new();
    for (seq, frames) in snippets {
        if !frames.iter().any(|f| f.label.is_some()) {
            let at = &frames[ANNOTATED_POSITION.min(frames.len() - 1)];
            let expected = label_dir.join(format!("{city}_{seq:06}_{:06}{LABEL_SUFFIX}", at.index));
            problems.report(DataError::MissingLabel { image: at.image.clone(), expected }, "snippet skipped")?;
            continue;
        }
        let name = format!("{city}_{seq:06}");
        out.push(Listed { name, dir: dir.to_path_buf(), split, weather: None, runs: runs_by_step(frames) });
    }
    Ok(out)
}
