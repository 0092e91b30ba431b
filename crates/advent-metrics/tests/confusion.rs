//! The confusion matrix's bookkeeping: what is counted where, label types, merging, and the
//! errors for bad input (which leave the matrix unchanged). Expected counts are written out
//! by hand.

use advent_metrics::{ClassCounts, ConfusionMatrix, MetricsError};

fn check_counts(c: usize, pred: &[u32], gt: &[u32], ignore: u32, expected: &[u64]) {
    let mut m = ConfusionMatrix::new(c).unwrap();
    m.accumulate(pred, gt, ignore).unwrap();
    assert_eq!(m.counts(), expected, "pred {pred:?} gt {gt:?} ignore {ignore}");
    // The same through u8 and u16 maps, and mixed types.
    if pred.iter().chain(gt).all(|&v| v < 256) && ignore < 256 {
        let p8: Vec<u8> = pred.iter().map(|&v| v as u8).collect();
        let g8: Vec<u8> = gt.iter().map(|&v| v as u8).collect();
        let g16: Vec<u16> = gt.iter().map(|&v| v as u16).collect();
        let mut m8 = ConfusionMatrix::new(c).unwrap();
        m8.accumulate(&p8, &g8, ignore).unwrap();
        assert_eq!(m8, m);
        let mut mixed = ConfusionMatrix::new(c).unwrap();
        mixed.accumulate(&p8, &g16, ignore).unwrap();
        assert_eq!(mixed, m);
    }
}

#[test]
fn pixels_are_counted_at_ground_truth_row_and_prediction_column() {
    check_counts(2, &[], &[], 255, &[0, 0, 0, 0]);
    check_counts(2, &[1], &[0], 255, &[0, 1, 0, 0]);
    check_counts(2, &[0, 1, 1, 0, 0], &[0, 1, 0, 1, 0], 255, &[2, 1, 1, 1]);
    // Ignored ground truth is left out whatever the prediction, in range or not.
    check_counts(2, &[0, 1, 200, 255], &[255, 255, 255, 255], 255, &[0, 0, 0, 0]);
    // (gt, pred): ignored, (2, 2), (1, 0).
    check_counts(3, &[2, 2, 0], &[255, 2, 1], 255, &[0, 0, 0, 1, 0, 0, 0, 0, 1]);
    // An ignore index inside the class range: class 1 is never ground truth, but may be
    // predicted. (gt, pred): ignored, (0, 1), (2, 0), (2, 2).
    check_counts(3, &[1, 1, 0, 2], &[1, 0, 2, 2], 1, &[0, 1, 0, 0, 0, 0, 1, 0, 1]);
    // No ignore index: u32::MAX.
    check_counts(2, &[1, 0, 1], &[1, 1, 1], u32::MAX, &[0, 0, 1, 2]);
    // More than 30 classes (the general tally): 31 classes, (gt, pred) (30, 30), (0, 30).
    let mut big = vec![0u64; 31 * 31];
    big[30 * 31 + 30] = 1;
    big[30] = 1;
    check_counts(31, &[30, 30, 5], &[30, 0, 255], 255, &big);
    // More pixels than lanes, with a remainder (7 = 4 + 3): every pixel once.
    check_counts(2, &[0, 0, 0, 0, 0, 0, 1], &[0, 0, 0, 0, 0, 1, 1], 255, &[5, 0, 1, 1]);
}

#[test]
fn byte_maps_with_an_ignore_index_no_byte_takes_ignore_nothing() {
    // u8 labels, ignore 256 and u32::MAX: 255 is then an out-of-range ground truth.
    for ignore in [256, u32::MAX] {
        let mut m = ConfusionMatrix::new(2).unwrap();
        m.accumulate(&[0u8, 1, 1], &[0u8, 0, 1], ignore).unwrap();
        assert_eq!(m.counts(), [1, 1, 0, 1]);
        let err = m.accumulate(&[0u8], &[255u8], ignore).unwrap_err();
        assert_eq!(err, MetricsError::GtOutOfRange { value: 255, index: 0, num_classes: 2, ignore_index: ignore });
    }
}

#[test]
fn class_counts_are_diagonal_column_and_row_remainders() {
    // Rows gt: [3, 1, 0], [2, 5, 4], [0, 6, 7].
    // TP = diagonal 3, 5, 7; FP = column − TP: (3+2+0)−3 = 2, (1+5+6)−5 = 7, (0+4+7)−7 = 4;
    // FN = row − TP: (3+1+0)−3 = 1, (2+5+4)−5 = 6, (0+6+7)−7 = 6.
    let m = ConfusionMatrix::from_counts(3, vec![3, 1, 0, 2, 5, 4, 0, 6, 7]).unwrap();
    let k = |tp, fp, fn_| ClassCounts { tp, fp, fn_ };
    assert_eq!(m.class_counts(), [k(3, 2, 1), k(5, 7, 6), k(7, 4, 6)]);
    assert_eq!(m.total(), 28);
    assert_eq!(m.get(1, 2), 4);
}

#[test]
fn merging_equals_accumulating_the_union() {
    let (p1, g1) = ([0u8, 1, 2, 2, 1, 0, 0], [0u8, 1, 1, 2, 255, 2, 0]);
    let (p2, g2) = ([2u8, 2, 1, 0], [2u8, 0, 1, 255]);
    let mut a = ConfusionMatrix::new(3).unwrap();
    a.accumulate(&p1, &g1, 255).unwrap();
    let mut b = ConfusionMatrix::new(3).unwrap();
    b.accumulate(&p2, &g2, 255).unwrap();
    a.merge(&b).unwrap();
    let mut union = ConfusionMatrix::new(3).unwrap();
    union.accumulate(&[p1.as_slice(), &p2].concat(), &[g1.as_slice(), &g2].concat(), 255).unwrap();
    assert_eq!(a, union);
    // By hand, (gt, pred) pairs: 00 11 12 22 (ignored) 20 00 | 22 02 11 (ignored)
    // → rows gt 0 [2, 0, 1], gt 1 [0, 2, 1], gt 2 [1, 0, 2].
    assert_eq!(union.counts(), [2, 0, 1, 0, 2, 1, 1, 0, 2]);
    let other = ConfusionMatrix::new(4).unwrap();
    let err = a.merge(&other).unwrap_err();
    assert_eq!(err.to_string(), "class count mismatch: the merged matrix has 4 classes, expected 3");
    assert_eq!(a, union, "a failed merge changed the matrix");
}

fn check_error(pred: &[u32], gt: &[u32], expected: MetricsError, text: &str) {
    let mut m = ConfusionMatrix::new(3).unwrap();
    m.accumulate(&[0u8, 1], &[0u8, 1], 255).unwrap();
    let before = m.clone();
    let err = m.accumulate(pred, gt, 255).unwrap_err();
    assert_eq!(err, expected);
    assert_eq!(err.to_string(), text);
    assert_eq!(m, before, "a failed accumulate changed the matrix");
}

#[test]
fn bad_values_are_errors_naming_value_and_position() {
    check_error(
        &[0, 1, 3],
        &[0, 1, 1],
        MetricsError::PredOutOfRange { value: 3, index: 2, num_classes: 3 },
        "prediction 3 at pixel 2 is not a class (0..3)",
    );
    check_error(
        &[0, 0, 0, 0, 0],
        &[0, 2, 255, 7, 9],
        MetricsError::GtOutOfRange { value: 7, index: 3, num_classes: 3, ignore_index: 255 },
        "ground truth value 7 at pixel 3 is neither a class (0..3) nor the ignore index 255",
    );
    // The first offending pixel is named, whichever kind it is.
    check_error(
        &[0, 0, 0, 0, 5, 0],
        &[0, 0, 0, 1, 1, 3],
        MetricsError::PredOutOfRange { value: 5, index: 4, num_classes: 3 },
        "prediction 5 at pixel 4 is not a class (0..3)",
    );
    // A prediction equal to the ignore value at a counted pixel is out of range.
    check_error(
        &[255],
        &[0],
        MetricsError::PredOutOfRange { value: 255, index: 0, num_classes: 3 },
        "prediction 255 at pixel 0 is not a class (0..3)",
    );
    check_error(
        &[0, 1],
        &[0],
        MetricsError::LengthMismatch { pred: 2, gt: 1 },
        "prediction has 2 pixels but ground truth has 1",
    );
}

#[test]
fn construction_errors() {
    assert_eq!(ConfusionMatrix::new(0).unwrap_err(), MetricsError::BadClassCount(0));
    assert_eq!(ConfusionMatrix::new(1025).unwrap_err(), MetricsError::BadClassCount(1025));
    let err = ConfusionMatrix::from_counts(2, vec![1, 2, 3]).unwrap_err();
    assert_eq!(err.to_string(), "2 classes need 4 counts, got 3");
}
