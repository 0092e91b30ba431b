//! What `advent-cli data check` reports: sequences, frames, labelled frames and labelled
//! pixels per split and per weather, and pixels per class, from one parallel pass over the
//! labels of an opened (and verified) [`Dataset`]. Counting only; validation is the loaders'.

use std::collections::BTreeMap;
use std::fmt::{self, Write as _};

use rayon::prelude::*;

use crate::classes::IGNORE;
use crate::dataset::{Dataset, Split};
use crate::error::Result;

/// Counts over a group of sequences.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Counts {
    /// Sequences.
    pub sequences: usize,
    /// Frames.
    pub frames: usize,
    /// Frames with a label.
    pub labelled_frames: usize,
    /// Label pixels that carry a class (not the ignore index).
    pub labelled_pixels: u64,
    /// Label pixels with the ignore index.
    pub ignored_pixels: u64,
}

impl Counts {
    fn add(&mut self, o: &Counts) {
        self.sequences += o.sequences;
        self.frames += o.frames;
        self.labelled_frames += o.labelled_frames;
        self.labelled_pixels += o.labelled_pixels;
        self.ignored_pixels += o.ignored_pixels;
    }
}

/// The report on a data set.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// Per split.
    pub splits: BTreeMap<Split, Counts>,
    /// Per split and weather (`-` where the data set names none).
    pub weathers: BTreeMap<(Split, String), Counts>,
    /// Labelled pixels per class id.
    pub class_pixels: Vec<u64>,
    /// Class names, by id.
    pub class_names: Vec<&'static str>,
    /// Number of warnings the loader counted (bad input skipped).
    pub warnings: usize,
}

/// Counts a data set, decoding every label once (in parallel).
pub fn summarize(ds: &Dataset) -> Result<Summary> {
    let n_classes = ds.classes.len();
    let per_seq: Vec<(Counts, Vec<u64>)> = ds
        .sequences
        .par_iter()
        .enumerate()
        .map(|(si, seq)| -> Result<(Counts, Vec<u64>)> {
            let mut c = Counts { sequences: 1, frames: seq.frames.len(), ..Counts::default() };
            let mut hist = vec![0u64; n_classes];
            for (t, f) in seq.frames.iter().enumerate() {
                if f.label.is_none() {
                    continue;
                }
                let label = ds.read_label(si, t)?;
                c.labelled_frames += 1;
                for &v in &label.data {
                    if v == IGNORE {
                        c.ignored_pixels += 1;
                    } else {
                        c.labelled_pixels += 1;
                        hist[v as usize] += 1;
                    }
                }
            }
            Ok((c, hist))
        })
        .collect::<Result<_>>()?;
    let mut splits: BTreeMap<Split, Counts> = BTreeMap::new();
    let mut weathers: BTreeMap<(Split, String), Counts> = BTreeMap::new();
    let mut class_pixels = vec![0u64; n_classes];
    for (seq, (c, hist)) in ds.sequences.iter().zip(&per_seq) {
        splits.entry(seq.split).or_default().add(c);
        let w = seq.weather.clone().unwrap_or_else(|| "-".into());
        weathers.entry((seq.split, w)).or_default().add(c);
        for (a, b) in class_pixels.iter_mut().zip(hist) {
            *a += b;
        }
    }
    Ok(Summary {
        splits,
        weathers,
        class_pixels,
        class_names: ds.classes.classes.iter().map(|c| c.name).collect(),
        warnings: ds.warnings.len(),
    })
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let row = |out: &mut String, name: &str, c: &Counts| {
            let _ = writeln!(
                out,
                "{name:<44} {:>5} {:>7} {:>9} {:>14}",
                c.sequences, c.frames, c.labelled_frames, c.labelled_pixels
            );
        };
        let mut out = String::new();
        let _ = writeln!(
            out,
            "{:<44} {:>5} {:>7} {:>9} {:>14}",
            "split / weather", "seqs", "frames", "labelled", "labelled px"
        );
        for (split, c) in &self.splits {
            row(&mut out, split.as_str(), c);
            for ((s, w), c) in &self.weathers {
                if s == split {
                    row(&mut out, &format!("  {w}"), c);
                }
            }
        }
        let total: u64 = self.class_pixels.iter().sum();
        let _ = writeln!(out, "\nclass pixels (all splits):");
        for (i, (name, n)) in self.class_names.iter().zip(&self.class_pixels).enumerate() {
            let pct = if total > 0 { 100.0 * *n as f64 / total as f64 } else { 0.0 };
            let _ = writeln!(out, "  {i:>3} {name:<14} {n:>12} {pct:>6.2}%");
        }
        if self.warnings > 0 {
            let _ = writeln!(out, "\n{} warning(s): bad input skipped", self.warnings);
        }
        f.write_str(&out)
    }
}
