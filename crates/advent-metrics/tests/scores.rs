//! Scores against hand-worked confusion matrices (both absent-class conventions) and
//! against an independent brute-force count over random label maps. Expected numbers come
//! from the paper computations in the comments or from plain per-class loops, never from
//! the matrix code.

use advent_metrics::{Absent, ClassScores, ConfusionMatrix};

const IGNORE: u32 = 255;
const TOL: f64 = 1e-9;

/// `[IoU, Pre, Rec, F1]` in percent, `None` undefined.
type Row = [Option<f64>; 4];

fn row(s: &ClassScores) -> Row {
    [s.iou, s.precision, s.recall, s.f1]
}

fn close(a: Option<f64>, b: Option<f64>) -> bool {
    match (a, b) {
        (None, None) => true,
        (Some(a), Some(b)) => (a - b).abs() < TOL,
        _ => false,
    }
}

fn check_rows(what: &str, got: &[Row], expected: &[Row]) {
    assert_eq!(got.len(), expected.len(), "{what}");
    for (k, (g, e)) in got.iter().zip(expected).enumerate() {
        for m in 0..4 {
            assert!(close(g[m], e[m]), "{what}: class {k} metric {m}: got {:?}, expected {:?}", g[m], e[m]);
        }
    }
}

/// Accumulates `pred`/`gt`, then checks the matrix, the per-class scores and the means
/// `[mIoU, mPre, mRec, mF1]` under skip and zero.
fn check_case(c: usize, gt: &[u8], pred: &[u8], matrix: &[u64], per_class: &[Row], skip: Row, zero: Row) {
    let mut m = ConfusionMatrix::new(c).unwrap();
    m.accumulate(pred, gt, IGNORE).unwrap();
    assert_eq!(m.counts(), matrix);
    let got: Vec<Row> = m.class_scores().iter().map(row).collect();
    check_rows("per class", &got, per_class);
    for (absent, means) in [(Absent::Skip, skip), (Absent::Zero, zero)] {
        let r = m.report(absent);
        check_rows(&format!("means {absent}"), &[[r.miou, r.mpre, r.mrec, r.mf1]], &[means]);
        assert_eq!(r.absent, absent);
        check_rows("report per class", &r.per_class.iter().map(row).collect::<Vec<_>>(), per_class);
    }
}

const U: Option<f64> = None;
fn d(x: f64) -> Option<f64> {
    Some(x)
}

#[test]
fn three_classes_with_an_ignored_pixel_and_an_absent_class() {
    // 2×4 frame, C = 3, ignore 255:
    //   gt   = 0 0 0 1 / 1 1 255 0
    //   pred = 0 0 1 1 / 1 1 2   1
    // Pixel 6 is ignored (its prediction 2 is not counted). Rows gt, columns pred:
    //   gt 0 (pixels 0,1,2,7 → 0,0,1,1): [2, 2, 0]
    //   gt 1 (pixels 3,4,5 → 1,1,1):     [0, 3, 0]
    //   gt 2:                            [0, 0, 0]
    // Class 0: TP 2, FP 0, FN 2 → IoU 2/4 = 50, Pre 2/2 = 100, Rec 2/4 = 50,
    //          F1 = 2·1·0.5/1.5 = 66.667.
    // Class 1: TP 3, FP 2, FN 0 → IoU 3/5 = 60, Pre 3/5 = 60, Rec 3/3 = 100,
    //          F1 = 2·0.6·1/1.6 = 75.
    // Class 2: TP = FP = FN = 0 → all undefined.
    // Skip: mIoU (50+60)/2 = 55, mPre (100+60)/2 = 80, mRec (50+100)/2 = 75,
    //       mF1 (66.667+75)/2 = 70.833.
    // Zero: mIoU 110/3, mPre 160/3, mRec 150/3 = 50, mF1 (200/3 + 75)/3.
    check_case(
        3,
        &[0, 0, 0, 1, 1, 1, 255, 0],
        &[0, 0, 1, 1, 1, 1, 2, 1],
        &[2, 2, 0, 0, 3, 0, 0, 0, 0],
        &[[d(50.0), d(100.0), d(50.0), d(200.0 / 3.0)], [d(60.0), d(60.0), d(100.0), d(75.0)], [U, U, U, U]],
        [d(55.0), d(80.0), d(75.0), d((200.0 / 3.0 + 75.0) / 2.0)],
        [d(110.0 / 3.0), d(160.0 / 3.0), d(50.0), d((200.0 / 3.0 + 75.0) / 3.0)],
    );
}

#[test]
fn four_classes_with_every_kind_of_undefined_value() {
    // 2×4 frame, C = 4, no ignored pixel:
    //   gt   = 0 0 1 1 / 0 1 3 3
    //   pred = 1 2 0 0 / 1 1 0 1
    // Rows: gt 0 (pixels 0,1,4 → 1,2,1): [0,2,1,0]; gt 1 (2,3,5 → 0,0,1): [2,1,0,0];
    //       gt 2: [0,0,0,0]; gt 3 (6,7 → 0,1): [1,1,0,0]. Columns sum to 3, 4, 1, 0.
    // Class 0: TP 0, FP 3, FN 3 → IoU 0, Pre 0, Rec 0, F1 0 (Pre = Rec = 0: the limit).
    // Class 1: TP 1, FP 3, FN 2 → IoU 1/6, Pre 1/4, Rec 1/3, F1 = 2·(1/12)/(7/12) = 2/7.
    // Class 2: TP 0, FP 1, FN 0 → IoU 0, Pre 0, Rec 0/0 undefined, F1 undefined.
    // Class 3: TP 0, FP 0, FN 2 → IoU 0, Pre 0/0 undefined, Rec 0, F1 undefined.
    // Skip: mIoU (100/6)/4, mPre 25/3, mRec (100/3)/3, mF1 (200/7)/2.
    // Zero: mIoU (100/6)/4, mPre 25/4, mRec (100/3)/4, mF1 (200/7)/4.
    check_case(
        4,
        &[0, 0, 1, 1, 0, 1, 3, 3],
        &[1, 2, 0, 0, 1, 1, 0, 1],
        &[0, 2, 1, 0, 2, 1, 0, 0, 0, 0, 0, 0, 1, 1, 0, 0],
        &[
            [d(0.0), d(0.0), d(0.0), d(0.0)],
            [d(100.0 / 6.0), d(25.0), d(100.0 / 3.0), d(200.0 / 7.0)],
            [d(0.0), d(0.0), U, U],
            [d(0.0), U, d(0.0), U],
        ],
        [d(100.0 / 24.0), d(25.0 / 3.0), d(100.0 / 9.0), d(100.0 / 7.0)],
        [d(100.0 / 24.0), d(6.25), d(100.0 / 12.0), d(50.0 / 7.0)],
    );
}

#[test]
fn a_matrix_with_nothing_counted_has_undefined_means_only_under_skip() {
    // Every pixel ignored: all 0/0. Skip has nothing to average; zero averages zeros.
    check_case(2, &[255, 255], &[0, 1], &[0, 0, 0, 0], &[[U; 4], [U; 4]], [U; 4], [d(0.0); 4]);
}

#[test]
fn a_perfect_prediction_scores_100() {
    check_case(
        2,
        &[0, 1, 1, 0, 255],
        &[0, 1, 1, 0, 7],
        &[2, 0, 0, 2],
        &[[d(100.0); 4], [d(100.0); 4]],
        [d(100.0); 4],
        [d(100.0); 4],
    );
}

fn check_counts(tp: u64, fp: u64, fn_: u64, expected: Row) {
    check_rows(&format!("tp {tp} fp {fp} fn {fn_}"), &[row(&ClassScores::from_counts(tp, fp, fn_))], &[expected]);
}

#[test]
fn scores_from_counts() {
    check_counts(0, 0, 0, [U, U, U, U]);
    check_counts(1, 0, 0, [d(100.0), d(100.0), d(100.0), d(100.0)]);
    check_counts(0, 5, 0, [d(0.0), d(0.0), U, U]);
    check_counts(0, 0, 5, [d(0.0), U, d(0.0), U]);
    check_counts(0, 1, 1, [d(0.0), d(0.0), d(0.0), d(0.0)]);
    // TP 3, FP 1, FN 4: IoU 3/8, Pre 3/4, Rec 3/7, F1 2·(9/28)/(33/28) = 18/33 = 6/11.
    check_counts(3, 1, 4, [d(37.5), d(75.0), d(300.0 / 7.0), d(600.0 / 11.0)]);
}

// ---------------------------------------------------------------- brute force

/// A small deterministic generator for the test data (not the code under test).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self, n: u64) -> u64 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 33) % n
    }
}

/// Per class, TP/FP/FN counted pixel by pixel, then the §5 formulas written out again.
fn brute_force(c: usize, gt: &[u32], pred: &[u32]) -> (Vec<Row>, Row, Row) {
    let mut rows = Vec::new();
    for k in 0..c as u32 {
        let (mut tp, mut fp, mut fn_) = (0f64, 0f64, 0f64);
        for (&g, &p) in gt.iter().zip(pred) {
            if g == IGNORE {
                continue;
            }
            if g == k && p == k {
                tp += 1.0;
            } else if p == k {
                fp += 1.0;
            } else if g == k {
                fn_ += 1.0;
            }
        }
        let div = |a: f64, b: f64| if b == 0.0 { None } else { Some(100.0 * a / b) };
        let pre = div(tp, tp + fp);
        let rec = div(tp, tp + fn_);
        let f1 = match (pre, rec) {
            (Some(p), Some(r)) if p + r == 0.0 => Some(0.0),
            (Some(p), Some(r)) => Some(2.0 * p * r / (p + r)),
            _ => None,
        };
        rows.push([div(tp, tp + fp + fn_), pre, rec, f1]);
    }
    let mut skip = [None; 4];
    let mut zero = [None; 4];
    for m in 0..4 {
        let defined: Vec<f64> = rows.iter().filter_map(|r| r[m]).collect();
        skip[m] = if defined.is_empty() { None } else { Some(defined.iter().sum::<f64>() / defined.len() as f64) };
        zero[m] = Some(defined.iter().sum::<f64>() / c as f64);
    }
    (rows, skip, zero)
}

/// Random maps of `pixels` pixels over `classes_used` of `c` classes (the rest absent),
/// a fraction `ignored` of ground truth set to the ignore index, predictions right with
/// probability `right`, accumulated in `frames` pieces.
fn check_brute_force(seed: u64, c: usize, classes_used: u64, pixels: usize, ignored: u64, right: u64, frames: usize) {
    let mut rng = Lcg(seed);
    let mut gt = Vec::new();
    let mut pred = Vec::new();
    for _ in 0..pixels {
        let g = if rng.next(100) < ignored { IGNORE } else { rng.next(classes_used) as u32 };
        let p = if g != IGNORE && rng.next(100) < right { g } else { rng.next(classes_used) as u32 };
        gt.push(g);
        pred.push(p);
    }
    let mut m = ConfusionMatrix::new(c).unwrap();
    for (p, g) in pred.chunks(pixels.div_ceil(frames)).zip(gt.chunks(pixels.div_ceil(frames))) {
        m.accumulate(p, g, IGNORE).unwrap();
    }
    let (rows, skip, zero) = brute_force(c, &gt, &pred);
    let what = format!("seed {seed} c {c}");
    check_rows(&what, &m.class_scores().iter().map(row).collect::<Vec<_>>(), &rows);
    for (absent, means) in [(Absent::Skip, skip), (Absent::Zero, zero)] {
        let r = m.report(absent);
        check_rows(&format!("{what} {absent}"), &[[r.miou, r.mpre, r.mrec, r.mf1]], &[means]);
    }
    let valid = gt.iter().filter(|&&g| g != IGNORE).count() as u64;
    assert_eq!(m.total(), valid, "{what}");
    // The same counts through the byte-wide and the u16 paths, in one piece.
    let mut m8 = ConfusionMatrix::new(c).unwrap();
    let (p8, g8): (Vec<u8>, Vec<u8>) = pred.iter().zip(&gt).map(|(&p, &g)| (p as u8, g as u8)).unzip();
    m8.accumulate(&p8, &g8, IGNORE).unwrap();
    assert_eq!(m8, m, "{what}: u8");
    let mut m16 = ConfusionMatrix::new(c).unwrap();
    let (p16, g16): (Vec<u16>, Vec<u16>) = pred.iter().zip(&gt).map(|(&p, &g)| (p as u16, g as u16)).unzip();
    m16.accumulate(&p16, &g16, IGNORE).unwrap();
    assert_eq!(m16, m, "{what}: u16");
}

#[test]
fn matrix_scores_equal_a_brute_force_count() {
    check_brute_force(1, 5, 3, 1000, 10, 70, 1);
    check_brute_force(2, 23, 19, 10_000, 5, 80, 3);
    check_brute_force(3, 23, 23, 4097, 0, 50, 7);
    check_brute_force(4, 8, 8, 3001, 30, 0, 2);
    check_brute_force(5, 2, 1, 100, 20, 90, 1);
    check_brute_force(6, 40, 30, 20_000, 15, 60, 4);
}
