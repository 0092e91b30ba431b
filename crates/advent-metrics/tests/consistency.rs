//! mVC_k against hand computations on tiny label sequences.

use advent_metrics::{Consistency, MetricsError};

const IGNORE: u32 = 255;

/// A frame: (prediction, ground truth).
type Frame<'a> = (&'a [u8], &'a [u8]);

fn vc(k: usize, clips: &[(u64, &[Frame])]) -> Consistency {
    let mut c = Consistency::new(k, IGNORE).unwrap();
    for &(clip, frames) in clips {
        for (t, (pred, gt)) in frames.iter().enumerate() {
            c.push(clip, t as u64, pred, gt).unwrap();
        }
    }
    c
}

/// Three frames of four pixels, k = 2. Ground truth: pixel 3 changes class between frames
/// 1 and 2, pixel 2 is ignored. Prediction: pixel 0 flickers at frame 1.
///   window (0,1): stable gt pixels {0, 1, 3}; prediction stable at {1, 3} → 2/3
///   window (1,2): stable gt pixels {0, 1};    prediction stable at {1}    → 1/2
/// mVC_2 = (2/3 + 1/2) / 2 = 7/12.
#[test]
fn two_frame_windows_by_hand() {
    let gt: [&[u8]; 3] = [&[1, 2, 255, 0], &[1, 2, 255, 0], &[1, 2, 255, 4]];
    let pred: [&[u8]; 3] = [&[1, 2, 7, 0], &[3, 2, 7, 0], &[1, 2, 7, 4]];
    let frames: Vec<(&[u8], &[u8])> = pred.iter().copied().zip(gt.iter().copied()).collect();
    let c = vc(2, &[(0, &frames)]);
    assert_eq!(c.windows(), 2);
    assert!((c.value().unwrap() - 100.0 * 7.0 / 12.0).abs() < 1e-12);
    // k = 3: one window; gt stable at {0, 1}; prediction stable over all three at {1}: 1/2.
    assert_eq!(vc(3, &[(0, &frames)]).value(), Some(50.0));
}

/// The mean over clips of each clip's mean: a perfect clip of 1 window and a clip of 2
/// windows at 0 and 50 give (100 + 25) / 2, not the window mean (100 + 0 + 50) / 3.
#[test]
fn clips_count_equally() {
    let perfect: Vec<(&[u8], &[u8])> = vec![(&[1, 1], &[1, 1]), (&[1, 1], &[1, 1])];
    let flicker: Vec<(&[u8], &[u8])> = vec![(&[0, 0], &[1, 1]), (&[1, 1], &[1, 1]), (&[1, 0], &[1, 1])];
    let c = vc(2, &[(0, &perfect), (1, &flicker)]);
    assert_eq!(c.windows(), 3);
    assert_eq!(c.value(), Some(62.5));
    assert_eq!(c.clip_values(), [(0, 100.0), (1, 25.0)]);
}

/// A gap in the frame indices breaks the run: no window spans it.
#[test]
fn a_gap_breaks_the_window() {
    let mut c = Consistency::new(2, IGNORE).unwrap();
    c.push(0, 0, &[1u8], &[1u8]).unwrap();
    c.push(0, 20, &[2u8], &[1u8]).unwrap(); // Cityscapes-like: frames 20 apart
    assert_eq!((c.windows(), c.value()), (0, None), "no consecutive frames, no value");
    c.push(0, 21, &[2u8], &[1u8]).unwrap();
    assert_eq!((c.windows(), c.value()), (1, Some(100.0)));
}

/// A clip shorter than k, windows without stable labelled pixels, and bad input.
#[test]
fn no_window_no_value_and_errors() {
    let short: Vec<(&[u8], &[u8])> = vec![(&[1], &[1]); 3];
    assert_eq!(vc(4, &[(0, &short)]).value(), None);
    let all_ignored: Vec<(&[u8], &[u8])> = vec![(&[1], &[255]); 3];
    assert_eq!(vc(2, &[(0, &all_ignored)]).windows(), 0);
    assert!(matches!(Consistency::new(1, IGNORE), Err(MetricsError::BadWindow(1))));
    let mut c = Consistency::new(2, IGNORE).unwrap();
    assert!(matches!(c.push(0, 0, &[1u8, 2], &[1u8]), Err(MetricsError::LengthMismatch { .. })));
    c.push(0, 0, &[1u8, 2], &[1u8, 2]).unwrap();
    assert!(matches!(c.push(0, 1, &[1u8], &[1u8]), Err(MetricsError::LengthMismatch { .. })));
    assert!(matches!(c.push(0, 1, &[1u32, 70_000], &[1u32, 1]), Err(MetricsError::LabelTooLarge { index: 1, .. })));
}

/// VSPW's ratio on a larger random case, against a direct transcription of the definition
/// (all windows, the mean over windows, one clip): stable = gt equal over the window and not
/// ignored; kept = stable and prediction equal over the window.
#[test]
fn matches_the_definition_on_random_labels() {
    let (t, n, k) = (9usize, 50usize, 4usize);
    let mut s = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = |m: u64| {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s % m) as u8
    };
    // Ground truth mostly stable (class 0 or 1, changed with probability 1/8), prediction noisy.
    let mut gt = vec![vec![0u8; n]; t];
    let mut pred = vec![vec![0u8; n]; t];
    for i in 0..n {
        let mut g = next(2);
        for f in 0..t {
            if next(8) == 0 {
                g = if next(10) == 0 { 255 } else { next(2) };
            }
            gt[f][i] = g;
            pred[f][i] = if next(5) == 0 { next(3) } else { g.min(2) };
        }
    }
    let mut c = Consistency::new(k, IGNORE).unwrap();
    for f in 0..t {
        c.push(7, f as u64, &pred[f], &gt[f]).unwrap();
    }
    let mut values = Vec::new();
    for start in 0..=t - k {
        let w = start..start + k;
        let stable: Vec<usize> =
            (0..n).filter(|&i| gt[start][i] != 255 && w.clone().all(|f| gt[f][i] == gt[start][i])).collect();
        let kept = stable.iter().filter(|&&i| w.clone().all(|f| pred[f][i] == pred[start][i])).count();
        if !stable.is_empty() {
            values.push(100.0 * kept as f64 / stable.len() as f64);
        }
    }
    let expected = values.iter().sum::<f64>() / values.len() as f64;
    assert_eq!(c.windows(), values.len());
    assert!((c.value().unwrap() - expected).abs() < 1e-9);
}
