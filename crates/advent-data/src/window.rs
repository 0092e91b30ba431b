//! The LSM segment index (SPEC.md §1): which `(sequence, t)` pairs of a split form a full
//! window `I_{t-D} ..= I_t` whose current frame `I_t` has a label.
//!
//! This module only looks at the frame lists of a [`Dataset`]; it never decodes a pixel and
//! never orders segments for training (shuffling is the sampler's job, advent-gsm).

use std::ops::RangeInclusive;

use crate::dataset::{Dataset, OnBadInput, Split, Warning};
use crate::error::{DataError, Result};

/// One training or evaluation sample: frame `t` of sequence `seq` and the `depth` frames
/// before it. `seq` indexes [`Dataset::sequences`], `t` that sequence's `frames`.
///
/// Segments order by `(seq, t)`, the order [`segments`] returns them in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Segment {
    /// Index into [`Dataset::sequences`].
    pub seq: usize,
    /// Index of the current frame into the sequence's `frames`.
    pub t: usize,
}

/// All segments of `split` for LSM depth `depth`, in `(seq, t)` order: every `t ≥ depth`
/// whose frame `t` has a label. `depth = 0` is a single-frame model (LSM off). This is what
/// training uses: only full windows.
///
/// A sequence with fewer than `depth + 1` frames is [`DataError::ShortSequence`] naming its
/// folder, or under [`OnBadInput::Skip`] a [`Warning`] (one per sequence, returned beside
/// the segments). A split that yields no segment at all is an error naming the data set's
/// root and the split, whatever `on_bad` says.
pub fn segments(ds: &Dataset, split: Split, depth: usize, on_bad: OnBadInput) -> Result<(Vec<Segment>, Vec<Warning>)> {
    collect(ds, split, depth, on_bad, depth)
}

/// Every labelled frame of `split` whose sequence can hold an LSM window of `depth`, in
/// `(seq, t)` order, the first `depth` frames of each sequence included: what evaluation
/// scores, a frame before `t = depth` through the padded window a stream gives it. Short
/// sequences and an empty split are treated as by [`segments`], so that a sequence too short
/// for the model is reported, never scored on fewer frames than its window.
pub fn labelled_frames(
    ds: &Dataset,
    split: Split,
    depth: usize,
    on_bad: OnBadInput,
) -> Result<(Vec<Segment>, Vec<Warning>)> {
    collect(ds, split, depth, on_bad, 0)
}

/// The labelled frames `t ≥ first` of the sequences of `split` with at least `depth + 1`
/// frames.
fn collect(
    ds: &Dataset,
    split: Split,
    depth: usize,
    on_bad: OnBadInput,
    first: usize,
) -> Result<(Vec<Segment>, Vec<Warning>)> {
    let needed = depth.saturating_add(1);
    let mut out = Vec::new();
    let mut warnings = Vec::new();
    let (mut sequences, mut labelled) = (0usize, 0usize);
    for (seq, s) in ds.split(split) {
        sequences += 1;
        labelled += s.frames.iter().filter(|f| f.label.is_some()).count();
        if s.frames.len() < needed {
            let err = DataError::ShortSequence { path: s.dir.clone(), frames: s.frames.len(), needed, depth };
            match on_bad {
                OnBadInput::Error => return Err(err),
                OnBadInput::Skip => {
                    warnings.push(Warning {
                        path: s.dir.clone(),
                        message: format!(
                            "sequence `{}` has {} frames, fewer than the {needed} of an LSM window of depth {depth}; skipped",
                            s.name,
                            s.frames.len()
                        ),
                    });
                    continue;
                }
            }
        }
        out.extend(
            s.frames.iter().enumerate().skip(first).filter(|(_, f)| f.label.is_some()).map(|(t, _)| Segment { seq, t }),
        );
    }
    if sequences == 0 {
        return Err(DataError::layout(
            &ds.root,
            format!(
                "split `{split}` has no sequences (a CARLA data set without manifest.toml or train/ val/ test/ \
                 folders puts every sequence in train)"
            ),
        ));
    }
    if out.is_empty() {
        return Err(DataError::layout(
            &ds.root,
            format!(
                "split `{split}` has no segment of depth {depth} ({sequences} sequences, {labelled} labelled frames, \
                 {} skipped as too short; a segment needs a labelled frame with at least {depth} frames before it)",
                warnings.len()
            ),
        ));
    }
    Ok((out, warnings))
}

/// The frame indices of a segment's window, oldest first: `seg.t - depth ..= seg.t`.
///
/// Segments from [`segments`] always have `t ≥ depth`; for one that does not, the window
/// starts at frame 0 (it is shorter than `depth + 1`), and batching rejects such a segment.
pub fn window(seg: Segment, depth: usize) -> RangeInclusive<usize> {
    seg.t.saturating_sub(depth)..=seg.t
}
