//! What the three loaders (`carla`, `apollo`, `cityscapes`) share: reporting bad input as
//! an error or a counted [`Warning`] ([`Problems`]), listing folders ([`list_dir`]),
//! splitting sequences into runs of consecutive frames and naming the parts, and the
//! optional verification pass that decodes every file once, in parallel ([`finish`]). The
//! loaders import from here and nothing else of each other; [`Dataset::open`] dispatches to
//! them.
//!
//! Nothing here prints; nothing panics on bad input.

use std::fs;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::classes::ClassSet;
use crate::dataset::{read_label, read_rgb, Dataset, Frame, LabelFormat, Layout, LoadOptions, OnBadInput, Sequence};
use crate::dataset::{Split, Warning};
use crate::error::{DataError, Result};

/// Collects problems: an error under [`OnBadInput::Error`], a [`Warning`] under
/// [`OnBadInput::Skip`].
pub(crate) struct Problems {
    on_bad_input: OnBadInput,
    pub(crate) warnings: Vec<Warning>,
}

impl Problems {
    pub(crate) fn new(opts: &LoadOptions) -> Self {
        Problems { on_bad_input: opts.on_bad_input, warnings: Vec::new() }
    }

    /// Returns `err` under [`OnBadInput::Error`]; records it with what was `skipped`
    /// under [`OnBadInput::Skip`].
    pub(crate) fn report(&mut self, err: DataError, skipped: &str) -> Result<()> {
        match self.on_bad_input {
            OnBadInput::Error => Err(err),
            OnBadInput::Skip => {
                let path = err.path().map(Path::to_path_buf).unwrap_or_default();
                self.warnings.push(Warning { path, message: format!("{err} ({skipped})") });
                Ok(())
            }
        }
    }
}

/// One entry of a listed folder.
pub(crate) struct Entry {
    pub(crate) name: String,
    pub(crate) path: PathBuf,
    pub(crate) is_dir: bool,
}

/// The entries of `dir`, sorted by name, without hidden ones (`.DS_Store`, ...). A name
/// that is not UTF-8, and an entry that is neither a folder nor a regular file (a FIFO, a
/// socket, a device: reading one can block forever), is reported (and left out when
/// skipped); without `problems` it is left out silently (layout detection only).
pub(crate) fn list_dir(dir: &Path, mut problems: Option<&mut Problems>) -> Result<Vec<Entry>> {
    let mut out = Vec::new();
    for entry in fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
        let entry = entry.map_err(|e| DataError::io(dir, e))?;
        let path = entry.path();
        let Some(name) = entry.file_name().to_str().map(str::to_owned) else {
            if let Some(p) = problems.as_deref_mut() {
                p.report(DataError::layout(&path, "file name is not valid UTF-8"), "file ignored")?;
            }
            continue;
        };
        if name.starts_with('.') {
            continue;
        }
        // Follows symbolic links: data sets are often linked in.
        let meta = fs::metadata(&path).map_err(|e| DataError::io(&path, e))?;
        if !meta.is_dir() && !meta.is_file() {
            if let Some(p) = problems.as_deref_mut() {
                p.report(not_regular(&path), "file ignored")?;
            }
            continue;
        }
        out.push(Entry { name, path, is_dir: meta.is_dir() });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// The error for a path that is not a regular file where one is expected.
pub(crate) fn not_regular(path: &Path) -> DataError {
    DataError::layout(path, "not a regular file (a FIFO, socket or device?): only files and folders are read")
}

/// A sequence as a loader lists it, before verification: runs of consecutive frames.
pub(crate) struct Listed {
    pub(crate) name: String,
    pub(crate) dir: PathBuf,
    pub(crate) split: Split,
    pub(crate) weather: Option<String>,
    pub(crate) runs: Vec<Vec<Frame>>,
}

/// Cuts frames sorted by index into runs wherever the step between two frames is larger
/// than the smallest step of the sequence (a recording saved every second tick has step
/// 2 and stays whole).
pub(crate) fn runs_by_step(frames: Vec<Frame>) -> Vec<Vec<Frame>> {
    let step = frames.windows(2).map(|w| w[1].index.saturating_sub(w[0].index)).filter(|&d| d > 0).min().unwrap_or(1);
    let mut runs: Vec<Vec<Frame>> = Vec::new();
    for f in frames {
        match runs.last_mut() {
            Some(run) if run.last().is_some_and(|p| f.index.saturating_sub(p.index) <= step) => run.push(f),
            _ => runs.push(vec![f]),
        }
    }
    runs
}

/// Removes the frames for which `bad` holds, cutting their run there; empty runs go.
pub(crate) fn drop_frames(runs: Vec<Vec<Frame>>, mut bad: impl FnMut(&Frame) -> bool) -> Vec<Vec<Frame>> {
    let mut out = Vec::new();
    for run in runs {
        let mut cur = Vec::new();
        for f in run {
            if bad(&f) {
                if !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
            } else {
                cur.push(f);
            }
        }
        if !cur.is_empty() {
            out.push(cur);
        }
    }
    out
}

/// Decodes a frame and its label, checking the label's values and its size.
fn check_frame(frame: &Frame, format: &LabelFormat) -> Result<()> {
    let rgb = read_rgb(&frame.image)?;
    if let Some(label_path) = &frame.label {
        let label = read_label(label_path, format)?;
        if (rgb.width, rgb.height) != (label.width, label.height) {
            return Err(DataError::SizeMismatch {
                image: frame.image.clone(),
                label: label_path.clone(),
                image_w: rgb.width,
                image_h: rgb.height,
                label_w: label.width,
                label_h: label.height,
            });
        }
    }
    Ok(())
}

/// What a loader hands to [`finish`].
pub(crate) struct Parts {
    pub(crate) layout: Layout,
    pub(crate) root: PathBuf,
    pub(crate) classes: ClassSet,
    pub(crate) label_format: LabelFormat,
    pub(crate) listed: Vec<Listed>,
}

/// Verifies (when asked), splits and names the sequences, and builds the [`Dataset`].
pub(crate) fn finish(parts: Parts, mut problems: Problems, opts: &LoadOptions) -> Result<Dataset> {
    let Parts { layout, root, classes, label_format, mut listed } = parts;
    listed.sort_by(|a, b| a.name.cmp(&b.name));

    if opts.verify {
        let frames: Vec<&Frame> = listed.iter().flat_map(|l| l.runs.iter().flatten()).collect();
        let results: Vec<Result<()>> = frames.par_iter().map(|f| check_frame(f, &label_format)).collect();
        let mut bad = std::collections::HashSet::new();
        for (frame, result) in frames.iter().zip(results) {
            if let Err(e) = result {
                problems.report(e, "frame skipped, sequence split there")?;
                bad.insert(frame.image.clone());
            }
        }
        if !bad.is_empty() {
            for l in &mut listed {
                l.runs = drop_frames(std::mem::take(&mut l.runs), |f| bad.contains(&f.image));
            }
        }
    }

    let mut sequences = Vec::new();
    for l in listed {
        let parts = l.runs.len();
        for run in l.runs.into_iter().filter(|r| !r.is_empty()) {
            let name = if parts == 1 { l.name.clone() } else { format!("{}@{:06}", l.name, run[0].index) };
            sequences.push(Sequence {
                name,
                dir: l.dir.clone(),
                split: l.split,
                weather: l.weather.clone(),
                frames: run,
            });
        }
    }
    if sequences.is_empty() {
        return Err(DataError::EmptyFolder { path: root, what: "no usable sequence left".into() });
    }
    Ok(Dataset { layout, root, classes, label_format, sequences, warnings: problems.warnings })
}
