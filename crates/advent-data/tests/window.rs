//! Tests of the LSM segment index (`advent_data::window`): which `(seq, t)` pairs form full
//! windows with a labelled current frame, for depths 0..4, on a hand-built data set of
//! sequences of different lengths with unlabelled frames; short sequences as errors and as
//! counted warnings; empty splits. No pixel is read, so the frames need no files.

use std::path::PathBuf;

use advent_data::window::{segments, window, Segment};
use advent_data::{DataError, Dataset, Frame, LabelFormat, Layout, OnBadInput, Sequence, Split, CARLA};

/// A sequence whose frame `t` is labelled when `labels[t]` is `'L'` (`'.'` for none).
fn seq(name: &str, split: Split, labels: &str) -> Sequence {
    let dir = PathBuf::from("/data").join(name);
    let frames = labels
        .chars()
        .enumerate()
        .map(|(t, c)| Frame {
            index: 100 + t as u64,
            image: dir.join("rgb").join(format!("{t:06}.png")),
            label: (c == 'L').then(|| dir.join("semantic").join(format!("{t:06}.png"))),
        })
        .collect();
    Sequence { name: name.to_string(), dir, split, weather: None, frames }
}

/// Sequences (index: name, split, labels):
/// 0 `a` train `LLLLL`; 1 `v` val `LLL`; 2 `b` train `L.L`; 3 `c` train `.L..LL`; 4 `d` train `L`.
fn dataset() -> Dataset {
    Dataset {
        layout: Layout::Carla,
        root: PathBuf::from("/data"),
        classes: CARLA,
        label_format: LabelFormat::Direct { classes: 23 },
        sequences: vec![
            seq("a", Split::Train, "LLLLL"),
            seq("v", Split::Val, "LLL"),
            seq("b", Split::Train, "L.L"),
            seq("c", Split::Train, ".L..LL"),
            seq("d", Split::Train, "L"),
        ],
        warnings: Vec::new(),
    }
}

fn s(seq: usize, t: usize) -> Segment {
    Segment { seq, t }
}

/// Segments under `Skip`: the expected `(seq, t)` list and the folders of skipped sequences.
fn check_segments(split: Split, depth: usize, expected: &[(usize, usize)], skipped: &[&str]) {
    let (segs, warnings) = segments(&dataset(), split, depth, OnBadInput::Skip)
        .unwrap_or_else(|e| panic!("{split} depth {depth}: unexpected error {e}"));
    let got: Vec<(usize, usize)> = segs.iter().map(|g| (g.seq, g.t)).collect();
    assert_eq!(got, expected, "{split} depth {depth}: segments");
    let paths: Vec<PathBuf> = warnings.iter().map(|w| w.path.clone()).collect();
    let want: Vec<PathBuf> = skipped.iter().map(|n| PathBuf::from("/data").join(n)).collect();
    assert_eq!(paths, want, "{split} depth {depth}: skipped sequences");
}

#[test]
fn segments_by_depth() {
    check_segments(
        Split::Train,
        0,
        &[(0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (2, 0), (2, 2), (3, 1), (3, 4), (3, 5), (4, 0)],
        &[],
    );
    check_segments(Split::Train, 1, &[(0, 1), (0, 2), (0, 3), (0, 4), (2, 2), (3, 1), (3, 4), (3, 5)], &["d"]);
    check_segments(Split::Train, 2, &[(0, 2), (0, 3), (0, 4), (2, 2), (3, 4), (3, 5)], &["d"]);
    check_segments(Split::Train, 3, &[(0, 3), (0, 4), (3, 4), (3, 5)], &["b", "d"]);
    check_segments(Split::Train, 4, &[(0, 4), (3, 4), (3, 5)], &["b", "d"]);
    check_segments(Split::Val, 0, &[(1, 0), (1, 1), (1, 2)], &[]);
    check_segments(Split::Val, 2, &[(1, 2)], &[]);
}

/// Under `Error`, the first too-short sequence of the split in order stops the index.
fn check_short(split: Split, depth: usize, folder: &str, frames: usize) {
    match segments(&dataset(), split, depth, OnBadInput::Error) {
        Err(DataError::ShortSequence { path, frames: f, needed, depth: d }) => {
            assert_eq!(path, PathBuf::from("/data").join(folder), "{split} depth {depth}: path");
            assert_eq!((f, needed, d), (frames, depth + 1, depth), "{split} depth {depth}: counts");
        }
        other => panic!("{split} depth {depth}: expected ShortSequence, got {other:?}"),
    }
}

#[test]
fn short_sequence_is_an_error() {
    check_short(Split::Train, 1, "d", 1);
    check_short(Split::Train, 3, "b", 3);
    check_short(Split::Val, 3, "v", 3);
}

#[test]
fn short_sequence_warning_names_the_folder() {
    let (_, warnings) = segments(&dataset(), Split::Train, 3, OnBadInput::Skip).unwrap();
    assert_eq!(warnings.len(), 2);
    assert!(warnings[0].message.contains("3 frames"), "{}", warnings[0].message);
    assert!(warnings[0].message.contains("depth 3"), "{}", warnings[0].message);
}

/// A split without segments is an error naming the root and the split, whatever `on_bad`.
fn check_empty(split: Split, depth: usize, on_bad: OnBadInput) {
    match segments(&dataset(), split, depth, on_bad) {
        Err(e @ DataError::Layout { .. }) => {
            let msg = e.to_string();
            assert!(msg.starts_with("/data:"), "{msg}");
            assert!(msg.contains(&format!("`{split}`")), "{msg}");
        }
        other => panic!("{split} depth {depth} {on_bad:?}: expected an empty-split error, got {other:?}"),
    }
}

#[test]
fn empty_split_is_an_error() {
    check_empty(Split::Test, 0, OnBadInput::Skip);
    check_empty(Split::Test, 0, OnBadInput::Error);
    check_empty(Split::Val, 3, OnBadInput::Skip);
    check_empty(Split::Train, 6, OnBadInput::Skip);
}

fn check_window(seg: Segment, depth: usize, expected: std::ops::RangeInclusive<usize>) {
    assert_eq!(window(seg, depth), expected, "{seg:?} depth {depth}");
}

#[test]
fn window_ranges() {
    check_window(s(0, 4), 0, 4..=4);
    check_window(s(0, 4), 1, 3..=4);
    check_window(s(3, 5), 4, 1..=5);
    check_window(s(0, 3), 3, 0..=3);
}

#[test]
fn segments_order_by_sequence_then_frame() {
    let mut v = vec![s(2, 0), s(0, 4), s(1, 9), s(0, 1)];
    v.sort();
    assert_eq!(v, [s(0, 1), s(0, 4), s(1, 9), s(2, 0)]);
}
