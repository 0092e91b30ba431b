//! Mean ± std against hand values, the rendered tables against literal strings, and the
//! JSON form of a report. Every expected string is written out by hand from the inputs.

use advent_metrics::table::{self, ClassRow, SummaryRow};
use advent_metrics::{Absent, ClassScores, ConfusionMatrix, Format, MeanStd, MetricsError, Report, Welch};

// ---------------------------------------------------------------- mean ± std

fn check_mean_std(values: &[f64], mean: f64, std: Option<f64>) {
    let m = MeanStd::of(values).unwrap();
    assert!((m.mean - mean).abs() < 1e-12, "{values:?}: mean {}", m.mean);
    match (m.std, std) {
        (None, None) => {}
        (Some(a), Some(b)) => assert!((a - b).abs() < 1e-12, "{values:?}: std {a} vs {b}"),
        (a, b) => panic!("{values:?}: std {a:?} vs {b:?}"),
    }
    assert_eq!(m.n, values.len());
}

#[test]
fn mean_and_sample_std() {
    // 1,2,3,4: mean 2.5; squared deviations 2.25+0.25+0.25+2.25 = 5; 5/3; √(5/3) = 1.29099…
    check_mean_std(&[1.0, 2.0, 3.0, 4.0], 2.5, Some((5.0f64 / 3.0).sqrt()));
    assert!((MeanStd::of(&[1.0, 2.0, 3.0, 4.0]).unwrap().std.unwrap() - 1.2910).abs() < 5e-5);
    // One run: the std is undefined.
    check_mean_std(&[71.5], 71.5, None);
    check_mean_std(&[2.0, 2.0, 2.0], 2.0, Some(0.0));
    // 10, 20: mean 15, deviations ±5, 50/1, √50.
    check_mean_std(&[10.0, 20.0], 15.0, Some(50f64.sqrt()));
    // Around a large mean, the two-pass std stays exact: 1e9 + {1, 2, 3} → std 1.
    check_mean_std(&[1e9 + 1.0, 1e9 + 2.0, 1e9 + 3.0], 1e9 + 2.0, Some(1.0));
}

// ---------------------------------------------------------------- Welch's test

fn check_welch(a: &[f64], b: &[f64], t: f64, df: f64, p_greater: f64) {
    let w = Welch::test(&MeanStd::of(a).unwrap(), &MeanStd::of(b).unwrap()).unwrap();
    assert!((w.t - t).abs() < 1e-9, "{a:?} vs {b:?}: t {} vs {t}", w.t);
    assert!((w.df - df).abs() < 1e-9, "{a:?} vs {b:?}: df {} vs {df}", w.df);
    assert!((w.p_greater - p_greater).abs() < 1e-7, "{a:?} vs {b:?}: p {} vs {p_greater}", w.p_greater);
    assert!((w.p_greater + w.p_less - 1.0).abs() < 1e-12);
}

#[test]
fn welch_test_against_scipy() {
    // Expected values from SciPy 1.x: stats.ttest_ind(a, b, equal_var=False,
    // alternative="greater") → statistic, df, pvalue.
    check_welch(&[42.0, 43.5, 41.0], &[40.0, 40.5, 39.0], 2.7456258919345706, 3.297560975609756, 0.03195299160024077);
    check_welch(&[10.0, 12.0], &[11.0, 11.5, 10.0], 0.15249857033260414, 1.400227186671715, 0.448902089850121);
    // By hand: a = {1, 3}, b = {0, 2}: diff 1, variances 2 and 2, se = √(2/2 + 2/2) = √2,
    // t = 1/√2, df = (1 + 1)² / (1/1 + 1/1) = 2.
    let w = Welch::test(&MeanStd::of(&[1.0, 3.0]).unwrap(), &MeanStd::of(&[0.0, 2.0]).unwrap()).unwrap();
    assert!((w.diff - 1.0).abs() < 1e-12 && (w.se - 2f64.sqrt()).abs() < 1e-12 && (w.df - 2.0).abs() < 1e-12);
    // One run, or no spread at all: no test.
    assert!(Welch::test(&MeanStd::of(&[1.0]).unwrap(), &MeanStd::of(&[0.0, 2.0]).unwrap()).is_none());
    assert!(Welch::test(&MeanStd::of(&[1.0, 1.0]).unwrap(), &MeanStd::of(&[2.0, 2.0]).unwrap()).is_none());
}

#[test]
fn mean_std_errors() {
    assert_eq!(MeanStd::of(&[]).unwrap_err().to_string(), "a mean over runs needs at least one value");
    let err = MeanStd::of(&[1.0, f64::NAN]).unwrap_err();
    assert!(matches!(err, MetricsError::NotFinite { index: 1, .. }), "{err:?}");
    assert_eq!(err.to_string(), "value 1 is NaN, not a finite number");
}

// ---------------------------------------------------------------- per-class tables

/// One frame, C = 3: gt = 0 2 2 2, pred = 0 0 0 0.
/// Class 0: TP 1, FP 3, FN 0 → IoU 1/4 = 25, Pre 25, Rec 100, F1 2/(2+3) = 40.
/// Class 1: absent → all undefined.
/// Class 2: TP 0, FP 0, FN 3 → IoU 0, Pre undefined, Rec 0, F1 undefined.
/// Skip means: mIoU (25+0)/2 = 12.5, mPre 25, mRec (100+0)/2 = 50, mF1 40.
fn tiny(absent: Absent) -> Report {
    let mut m = ConfusionMatrix::new(3).unwrap();
    m.accumulate(&[0u8, 0, 0, 0], &[0u8, 2, 2, 2], 255).unwrap();
    m.report(absent)
}

const NAMES: [&str; 3] = ["Road", "Sky", "Car"];

fn check_per_class(runs: &[Report], names: &[&str], format: Format, expected: &str) {
    let rows = table::class_rows(runs).unwrap();
    let got = table::per_class(&rows, names, format).unwrap();
    assert_eq!(got, expected, "{format:?}:\n{got}");
}

#[test]
fn per_class_table_of_one_run() {
    let skip = [tiny(Absent::Skip)];
    check_per_class(
        &skip,
        &NAMES,
        Format::Markdown,
        "| Class | IoU | Pre | Rec | F1 |\n\
         |:--|--:|--:|--:|--:|\n\
         | Road | 25.00 | 25.00 | 100.00 | 40.00 |\n\
         | Sky | — | — | — | — |\n\
         | Car | 0.00 | — | 0.00 | — |\n",
    );
    check_per_class(
        &skip,
        &NAMES,
        Format::Latex,
        "\\begin{tabular}{lrrrr}\n\
         \\hline\n\
         Class & IoU & Pre & Rec & F1 \\\\\n\
         \\hline\n\
         Road & 25.00 & 25.00 & 100.00 & 40.00 \\\\\n\
         Sky & --- & --- & --- & --- \\\\\n\
         Car & 0.00 & --- & 0.00 & --- \\\\\n\
         \\hline\n\
         \\end{tabular}\n",
    );
    check_per_class(
        &skip,
        &NAMES,
        Format::Csv,
        "class,IoU,IoU_std,Pre,Pre_std,Rec,Rec_std,F1,F1_std\n\
         Road,25.00,,25.00,,100.00,,40.00,\n\
         Sky,,,,,,,,\n\
         Car,0.00,,,,0.00,,,\n",
    );
    // Under zero, undefined values show as 0.
    check_per_class(
        &[tiny(Absent::Zero)],
        &NAMES,
        Format::Markdown,
        "| Class | IoU | Pre | Rec | F1 |\n\
         |:--|--:|--:|--:|--:|\n\
         | Road | 25.00 | 25.00 | 100.00 | 40.00 |\n\
         | Sky | 0.00 | 0.00 | 0.00 | 0.00 |\n\
         | Car | 0.00 | 0.00 | 0.00 | 0.00 |\n",
    );
}

fn scores(iou: Option<f64>) -> ClassScores {
    ClassScores { iou, precision: Some(50.0), recall: None, f1: Some(1.0) }
}

#[test]
fn per_class_table_over_runs() {
    // One class over three runs: IoU 10, undefined, 20; Pre 50 each; Rec undefined; F1 1.
    // Skip: IoU over the two defined runs, 15 ± √50 = 7.07; Pre 50 ± 0; Rec —; F1 1 ± 0.
    // Zero: IoU 10, 0, 20 → 10 ± 10; Rec 0 ± 0.
    let runs = |absent| -> Vec<Report> {
        [Some(10.0), None, Some(20.0)].into_iter().map(|v| Report::from_scores(vec![scores(v)], absent)).collect()
    };
    check_per_class(
        &runs(Absent::Skip),
        &["Pole"],
        Format::Markdown,
        "| Class | IoU | Pre | Rec | F1 |\n|:--|--:|--:|--:|--:|\n| Pole | 15.00 ± 7.07 | 50.00 ± 0.00 | — | 1.00 ± 0.00 |\n",
    );
    check_per_class(
        &runs(Absent::Zero),
        &["Pole"],
        Format::Latex,
        "\\begin{tabular}{lrrrr}\n\\hline\nClass & IoU & Pre & Rec & F1 \\\\\n\\hline\n\
         Pole & 10.00 $\\pm$ 10.00 & 50.00 $\\pm$ 0.00 & 0.00 $\\pm$ 0.00 & 1.00 $\\pm$ 0.00 \\\\\n\\hline\n\\end{tabular}\n",
    );
    check_per_class(
        &runs(Absent::Skip),
        &["Pole"],
        Format::Csv,
        "class,IoU,IoU_std,Pre,Pre_std,Rec,Rec_std,F1,F1_std\nPole,15.00,7.07,50.00,0.00,,,1.00,0.00\n",
    );
}

fn check_name(name: &str, format: Format, expected_line: &str) {
    let rows = [ClassRow { iou: None, precision: None, recall: None, f1: None }];
    let got = table::per_class(&rows, &[name], format).unwrap();
    let line = got.lines().nth(if format == Format::Csv {
        1
    } else if format == Format::Markdown {
        2
    } else {
        4
    });
    assert_eq!(line, Some(expected_line), "{format:?}:\n{got}");
}

#[test]
fn names_are_escaped_per_format() {
    check_name("Traffic_Sign", Format::Markdown, "| Traffic_Sign | — | — | — | — |");
    check_name("a|b", Format::Markdown, "| a\\|b | — | — | — | — |");
    check_name("Traffic_Sign", Format::Latex, "Traffic\\_Sign & --- & --- & --- & --- \\\\");
    check_name("50% & $#{x}", Format::Latex, "50\\% \\& \\$\\#\\{x\\} & --- & --- & --- & --- \\\\");
    check_name(
        "a\\b~c^d|e",
        Format::Latex,
        "a\\textbackslash{}b\\textasciitilde{}c\\textasciicircum{}d\\textbar{}e & --- & --- & --- & --- \\\\",
    );
    check_name("Plain", Format::Csv, "Plain,,,,,,,,");
    check_name("a, b", Format::Csv, "\"a, b\",,,,,,,,");
    check_name("say \"hi\"", Format::Csv, "\"say \"\"hi\"\"\",,,,,,,,");
}

// ---------------------------------------------------------------- summary tables

fn means(miou: Option<f64>, mpre: Option<f64>, mrec: Option<f64>, mf1: Option<f64>) -> Report {
    Report { miou, mpre, mrec, mf1, absent: Absent::Skip, per_class: Vec::new() }
}

fn summary_rows() -> Vec<SummaryRow> {
    // Baseline, 4 seeds: mIoU 1..4 → 2.50 ± 1.29; mPre 10 each → 10.00 ± 0.00; mRec
    // undefined in every run → —; mF1 5..8 → 6.50 ± 1.29. Ours, one seed: the values alone.
    let baseline: Vec<Report> =
        (1..=4).map(|i| means(Some(i as f64), Some(10.0), None, Some(4.0 + i as f64))).collect();
    let ours = [means(Some(71.234), Some(80.0), Some(65.426), Some(70.1249))];
    vec![SummaryRow::from_reports("Baseline", &baseline).unwrap(), SummaryRow::from_reports("Ours", &ours).unwrap()]
}

fn check_summary(format: Format, expected: &str) {
    let got = table::summary(&summary_rows(), format);
    assert_eq!(got, expected, "{format:?}:\n{got}");
}

#[test]
fn summary_tables() {
    check_summary(
        Format::Markdown,
        "| Method | mIoU | mPre | mRec | mF1 |\n\
         |:--|--:|--:|--:|--:|\n\
         | Baseline | 2.50 ± 1.29 | 10.00 ± 0.00 | — | 6.50 ± 1.29 |\n\
         | Ours | 71.23 | 80.00 | 65.43 | 70.12 |\n",
    );
    check_summary(
        Format::Latex,
        "\\begin{tabular}{lrrrr}\n\
         \\hline\n\
         Method & mIoU & mPre & mRec & mF1 \\\\\n\
         \\hline\n\
         Baseline & 2.50 $\\pm$ 1.29 & 10.00 $\\pm$ 0.00 & --- & 6.50 $\\pm$ 1.29 \\\\\n\
         Ours & 71.23 & 80.00 & 65.43 & 70.12 \\\\\n\
         \\hline\n\
         \\end{tabular}\n",
    );
    check_summary(
        Format::Csv,
        "method,mIoU,mIoU_std,mPre,mPre_std,mRec,mRec_std,mF1,mF1_std\n\
         Baseline,2.50,1.29,10.00,0.00,,,6.50,1.29\n\
         Ours,71.23,,80.00,,65.43,,70.12,\n",
    );
}

#[test]
fn best_cells_in_bold() {
    // Column by column: mIoU best is Ours (71.23); mPre Third (90 > 80 > 10); mRec only Ours
    // has one (65.43); mF1 Ours (70.12 > 6.50 > 1).
    let mut rows = summary_rows();
    // A third row that wins mPre alone: mPre 90.
    rows.push(SummaryRow::from_reports("Third", &[means(Some(1.0), Some(90.0), None, Some(1.0))]).unwrap());
    let md = table::summary_best(&rows, "Row", Format::Markdown);
    assert_eq!(
        md,
        "| Row | mIoU | mPre | mRec | mF1 |\n\
         |:--|--:|--:|--:|--:|\n\
         | Baseline | 2.50 ± 1.29 | 10.00 ± 0.00 | — | 6.50 ± 1.29 |\n\
         | Ours | **71.23** | 80.00 | **65.43** | **70.12** |\n\
         | Third | 1.00 | **90.00** | — | 1.00 |\n"
    );
    let tex = table::summary_best(&rows[..2], "Row", Format::Latex);
    assert!(
        tex.contains("Ours & \\textbf{71.23} & \\textbf{80.00} & \\textbf{65.43} & \\textbf{70.12} \\\\\n"),
        "{tex}"
    );
    // Ties go to the earlier row.
    let tie = [
        SummaryRow::from_reports("A", &[means(Some(5.0), None, None, None)]).unwrap(),
        SummaryRow::from_reports("B", &[means(Some(5.0), None, None, None)]).unwrap(),
    ];
    let md = table::summary_best(&tie, "Row", Format::Markdown);
    assert!(md.contains("| A | **5.00** |") && md.contains("| B | 5.00 |"), "{md}");
    // CSV carries no emphasis.
    assert_eq!(table::summary_best(&rows[..2], "Method", Format::Csv), table::summary(&rows[..2], Format::Csv));
}

#[test]
fn table_errors() {
    let err = SummaryRow::from_reports("x", &[]).unwrap_err();
    assert_eq!(err.to_string(), "a table cell over runs needs at least one value");
    let mixed = [tiny(Absent::Skip), tiny(Absent::Zero)];
    let err = table::class_rows(&mixed).unwrap_err();
    assert_eq!(err.to_string(), "run 1 uses absent = \"zero\" but run 0 uses \"skip\"; a cell cannot mix them");
    let short = Report::from_scores(vec![ClassScores::default()], Absent::Skip);
    let err = table::class_rows(&[tiny(Absent::Skip), short]).unwrap_err();
    assert_eq!(err.to_string(), "class count mismatch: run 1 has 1 classes, expected 3");
    let rows = table::class_rows(&[tiny(Absent::Skip)]).unwrap();
    let err = table::per_class(&rows, &["Road"], Format::Csv).unwrap_err();
    assert_eq!(err.to_string(), "class count mismatch: the class names has 1 classes, expected 3");
}

// ---------------------------------------------------------------- JSON

#[test]
fn report_json_has_percent_means_and_nulls() {
    let r = tiny(Absent::Skip);
    let expected = concat!(
        r#"{"mIoU":12.5,"mPre":25.0,"mRec":50.0,"mF1":40.0,"absent":"skip","per_class":["#,
        r#"{"IoU":25.0,"Pre":25.0,"Rec":100.0,"F1":40.0},"#,
        r#"{"IoU":null,"Pre":null,"Rec":null,"F1":null},"#,
        r#"{"IoU":0.0,"Pre":null,"Rec":0.0,"F1":null}]}"#
    );
    assert_eq!(r.to_json(), expected);
    assert_eq!(Report::from_json(expected).unwrap(), r);
    // Zero: means over all three classes, 25/3, 25/3, 100/3, 40/3; per-class values as
    // computed (null stays null).
    let z = tiny(Absent::Zero);
    let v: serde_json::Value = serde_json::from_str(&z.to_json()).unwrap();
    assert_eq!(v["absent"], "zero");
    for (key, want) in [("mIoU", 25.0 / 3.0), ("mPre", 25.0 / 3.0), ("mRec", 100.0 / 3.0), ("mF1", 40.0 / 3.0)] {
        assert!((v[key].as_f64().unwrap() - want).abs() < 1e-12, "{key}: {}", v[key]);
    }
    assert!(v["per_class"][1]["IoU"].is_null());
    assert_eq!(Report::from_json(&z.to_json()).unwrap(), z);
}

#[test]
fn bad_json_and_convention_names() {
    assert!(matches!(Report::from_json("{\"mIoU\": 1}"), Err(MetricsError::Json(_))));
    assert_eq!("skip".parse::<Absent>().unwrap(), Absent::Skip);
    assert_eq!("zero".parse::<Absent>().unwrap(), Absent::Zero);
    assert_eq!(
        "nan".parse::<Absent>().unwrap_err().to_string(),
        "unknown absent-class convention \"nan\": expected \"skip\" or \"zero\""
    );
}
