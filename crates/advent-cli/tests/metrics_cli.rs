//! `advent-cli metrics` run as a user would: label PNGs written into a temporary folder, the
//! binary run on them, its table and JSON read back. The expected scores come from a plain
//! per-class count over pixel pairs written here (or from a hand computation), never from
//! advent-metrics.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::Value;

const IGNORE: u8 = 255;

fn cli(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_advent-cli")).args(args).output().expect("advent-cli runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A small seeded generator (SplitMix64), so that the test needs no random-number crate.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }

    fn pick(&mut self, from: &[u8]) -> u8 {
        from[self.below(from.len() as u64) as usize]
    }
}

/// How a label map is stored on disk.
enum Img {
    /// 8-bit grey: the value is the class.
    Grey(u32, u32, Vec<u8>),
    /// 8-bit RGB: the class in red, green and blue from the seed.
    Rgb(u32, u32, Vec<u8>, u64),
    /// 8-bit RGBA: the class in red, the rest from the seed.
    Rgba(u32, u32, Vec<u8>, u64),
    /// 16-bit grey (refused by the command).
    Grey16(u32, u32, Vec<u16>),
    /// Arbitrary bytes.
    Raw(Vec<u8>),
}

fn write(path: &Path, img: &Img) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    match img {
        Img::Grey(w, h, v) => image::GrayImage::from_raw(*w, *h, v.clone()).unwrap().save(path).unwrap(),
        Img::Rgb(w, h, v, seed) => {
            let mut rng = Rng(*seed);
            let px: Vec<u8> = v.iter().flat_map(|&r| [r, rng.next() as u8, rng.next() as u8]).collect();
            image::RgbImage::from_raw(*w, *h, px).unwrap().save(path).unwrap()
        }
        Img::Rgba(w, h, v, seed) => {
            let mut rng = Rng(*seed);
            let px: Vec<u8> =
                v.iter().flat_map(|&r| [r, rng.next() as u8, rng.next() as u8, 128 + rng.below(128) as u8]).collect();
            image::RgbaImage::from_raw(*w, *h, px).unwrap().save(path).unwrap()
        }
        Img::Grey16(w, h, v) => {
            image::ImageBuffer::<image::Luma<u16>, _>::from_raw(*w, *h, v.clone()).unwrap().save(path).unwrap()
        }
        Img::Raw(bytes) => std::fs::write(path, bytes).unwrap(),
    }
}

/// A temporary folder with `pred/` and `gt/` holding the given files.
fn folders(pred: &[(&str, Img)], gt: &[(&str, Img)]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("pred")).unwrap();
    std::fs::create_dir_all(dir.path().join("gt")).unwrap();
    for (name, img) in pred {
        write(&dir.path().join("pred").join(name), img);
    }
    for (name, img) in gt {
        write(&dir.path().join("gt").join(name), img);
    }
    dir
}

/// Runs `metrics` on `dir`'s folders with `extra` arguments.
fn metrics(dir: &Path, extra: &[&str]) -> Output {
    let (pred, gt) = (dir.join("pred"), dir.join("gt"));
    let mut args = vec!["metrics", "--pred", pred.to_str().unwrap(), "--gt", gt.to_str().unwrap()];
    args.extend_from_slice(extra);
    cli(&args)
}

/// Runs `metrics` with `--json`, checks it succeeded, and returns stdout and the JSON.
fn metrics_json(dir: &Path, extra: &[&str]) -> (String, Value) {
    let json = dir.join("report.json");
    let mut args = extra.to_vec();
    args.extend_from_slice(&["--json", json.to_str().unwrap()]);
    let o = metrics(dir, &args);
    assert!(o.status.success(), "{}{}", stdout(&o), stderr(&o));
    (stdout(&o), serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap())
}

/// IoU, Pre, Rec, F1 of every class (fractions; `None` where 0/0) and their four means
/// under skip (`zero = false`) or zero, from (prediction, ground truth) pairs.
fn expected(pairs: &[(u8, u8)], c: usize, zero: bool) -> (Vec<[Option<f64>; 4]>, [Option<f64>; 4]) {
    let ratio = |a: usize, b: usize| if b == 0 { None } else { Some(a as f64 / b as f64) };
    let mut per_class = Vec::new();
    for k in 0..c as u8 {
        let (mut tp, mut fp, mut fn_) = (0, 0, 0);
        for &(p, g) in pairs {
            if g == IGNORE {
                continue;
            }
            if p == k && g == k {
                tp += 1;
            } else if p == k {
                fp += 1;
            } else if g == k {
                fn_ += 1;
            }
        }
        let (pre, rec) = (ratio(tp, tp + fp), ratio(tp, tp + fn_));
        // F1 = 2PR/(P+R), defined when both are; at P = R = 0 its limit, 0 (SPEC §5 as the
        // metrics crate documents it).
        let f1 = match (pre, rec) {
            (Some(p), Some(r)) if p + r > 0.0 => Some(2.0 * p * r / (p + r)),
            (Some(_), Some(_)) => Some(0.0),
            _ => None,
        };
        per_class.push([ratio(tp, tp + fp + fn_), pre, rec, f1]);
    }
    let mut means = [None; 4];
    for (m, mean) in means.iter_mut().enumerate() {
        let vals: Vec<f64> =
            per_class.iter().filter_map(|s| if zero { Some(s[m].unwrap_or(0.0)) } else { s[m] }).collect();
        *mean = (!vals.is_empty()).then(|| vals.iter().sum::<f64>() / vals.len() as f64);
    }
    (per_class, means)
}

/// Checks the JSON (percent) against expected fractions, to 1e-9.
fn check_json(json: &Value, per_class: &[[Option<f64>; 4]], means: [Option<f64>; 4]) {
    let close = |got: &Value, want: Option<f64>, what: &str| match want {
        None => assert!(got.is_null(), "{what}: want null, got {got}"),
        Some(w) => {
            let g = got.as_f64().unwrap_or_else(|| panic!("{what}: want {w}, got {got}")) / 100.0;
            assert!((g - w).abs() < 1e-9, "{what}: want {w}, got {g}");
        }
    };
    for (key, want) in ["mIoU", "mPre", "mRec", "mF1"].iter().zip(means) {
        close(&json[key], want, key);
    }
    let rows = json["per_class"].as_array().unwrap();
    assert_eq!(rows.len(), per_class.len());
    for (k, (row, want)) in rows.iter().zip(per_class).enumerate() {
        assert_eq!(row["class"].as_u64(), Some(k as u64));
        for (key, w) in ["IoU", "Pre", "Rec", "F1"].iter().zip(want) {
            close(&row[key], *w, &format!("class {k} {key}"));
        }
    }
}

#[test]
fn random_maps_match_an_independent_count_under_both_conventions() {
    const C: usize = 23;
    const ABSENT: u8 = 5; // in neither predictions nor ground truth
    const PRED_ONLY: u8 = 7; // predicted, never ground truth
    let gt_classes: Vec<u8> = (0..C as u8).filter(|&k| k != ABSENT && k != PRED_ONLY).collect();
    let pred_classes: Vec<u8> = (0..C as u8).filter(|&k| k != ABSENT).collect();
    let mut rng = Rng(20240611);
    let mut pairs = Vec::new();
    let mut maps = |w: u32, h: u32, rng: &mut Rng| {
        let (mut pred, mut gt) = (Vec::new(), Vec::new());
        for _ in 0..w * h {
            let g = if rng.below(10) == 0 { IGNORE } else { rng.pick(&gt_classes) };
            // Mostly right; sometimes the ignore index (a miss); else any class.
            let p = match rng.below(100) {
                0..=59 if g != IGNORE => g,
                60..=62 => IGNORE,
                _ => rng.pick(&pred_classes),
            };
            pairs.push((p, g));
            pred.push(p);
            gt.push(g);
        }
        (pred, gt)
    };
    let (p1, g1) = maps(17, 11, &mut rng);
    let (p2, g2) = maps(9, 14, &mut rng);
    let (p3, g3) = maps(12, 12, &mut rng);
    let (p4, g4) = maps(8, 5, &mut rng);
    let dir = folders(
        &[
            ("000001.png", Img::Grey(17, 11, p1)),
            ("seq_a/000002.png", Img::Grey(9, 14, p2)),
            ("seq_a/deep/000003.png", Img::Rgb(12, 12, p3, 1)),
            ("seq_b/000004.png", Img::Grey(8, 5, p4)),
        ],
        &[
            ("000001.png", Img::Grey(17, 11, g1)),
            ("seq_a/000002.png", Img::Grey(9, 14, g2)),
            ("seq_a/deep/000003.png", Img::Rgb(12, 12, g3, 2)),
            ("seq_b/000004.png", Img::Rgba(8, 5, g4, 3)),
        ],
    );
    assert!(pairs.iter().any(|&(p, g)| p == PRED_ONLY && g != IGNORE), "the seed must predict class 7 somewhere");

    for (absent, zero) in [("skip", false), ("zero", true)] {
        let (out, json) = metrics_json(dir.path(), &["--num-classes", "23", "--absent", absent]);
        let (per_class, means) = expected(&pairs, C, zero);
        check_json(&json, &per_class, means);
        assert_eq!(json["absent"], absent);
        assert_eq!(json["per_class"][7]["name"], "Road");
        assert_eq!(json["per_class"][13]["name"], "Sky");
        // The absent class is undefined throughout; the predicted-only one has IoU = Pre = 0
        // and no recall.
        assert!(["IoU", "Pre", "Rec", "F1"].iter().all(|k| json["per_class"][5][k].is_null()), "{json}");
        assert_eq!(json["per_class"][7]["IoU"], 0.0);
        assert!(json["per_class"][7]["Rec"].is_null());
        let counted = pairs.iter().filter(|(_, g)| *g != IGNORE).count();
        assert_eq!(json["pixels"].as_u64(), Some(counted as u64));
        assert!(out.contains("4 label maps"), "{out}");
        let pole = if zero { "| 5 Pole | 0.00 | 0.00 | 0.00 | 0.00 |" } else { "| 5 Pole | — | — | — | — |" };
        assert!(out.contains(pole), "{out}");
        let miou = format!("mIoU {:.2}", 100.0 * means[0].unwrap());
        assert!(out.contains(&miou), "`{miou}` not in\n{out}");
    }
}

#[test]
fn hand_example() {
    // 2×3, three classes. Ground truth   Prediction
    //                    0 0 1          0 1 1
    //                    1 2 255        1 1 2
    // Pairs (gt, pred) counted: (0,0) (0,1) (1,1) (1,1) (2,1); the last pixel is ignored.
    // Class 0: TP 1, FP 0, FN 1 → IoU 1/2 = 50, Pre 100, Rec 50, F1 2·1/(2+1) = 66.67.
    // Class 1: TP 2, FP 2, FN 0 → IoU 2/4 = 50, Pre 50, Rec 100, F1 4/6 = 66.67.
    // Class 2: TP 0, FP 0 (its prediction is on the ignored pixel), FN 1 → IoU 0, Pre
    // undefined, Rec 0, F1 undefined.
    // skip: mIoU (50 + 50 + 0)/3 = 33.33, mPre (100 + 50)/2 = 75, mRec (50 + 100 + 0)/3 = 50,
    //       mF1 (66.67 + 66.67)/2 = 66.67.
    // zero: mIoU 33.33, mPre (100 + 50 + 0)/3 = 50, mRec 50, mF1 (66.67 + 66.67 + 0)/3 = 44.44.
    let dir = folders(
        &[("x.png", Img::Grey(3, 2, vec![0, 1, 1, 1, 1, 2]))],
        &[("x.png", Img::Grey(3, 2, vec![0, 0, 1, 1, 2, 255]))],
    );
    let f1 = 200.0 / 3.0;
    let per_class = [
        [Some(0.5), Some(1.0), Some(0.5), Some(f1 / 100.0)],
        [Some(0.5), Some(0.5), Some(1.0), Some(f1 / 100.0)],
        [Some(0.0), None, Some(0.0), None],
    ];
    let (out, json) = metrics_json(dir.path(), &["--num-classes", "3"]);
    check_json(&json, &per_class, [Some(1.0 / 3.0), Some(0.75), Some(0.5), Some(f1 / 100.0)]);
    assert!(json["per_class"][0].get("name").is_none(), "no names unless C = 23: {json}");
    for want in [
        "| 0 | 50.00 | 100.00 | 50.00 | 66.67 |",
        "| 1 | 50.00 | 50.00 | 100.00 | 66.67 |",
        "| 2 | 0.00 | — | 0.00 | — |",
        "mIoU 33.33  mPre 75.00  mRec 50.00  mF1 66.67",
        "5 pixels counted, 1 ignored",
    ] {
        assert!(out.contains(want), "`{want}` not in\n{out}");
    }
    let (out, json) = metrics_json(dir.path(), &["--num-classes", "3", "--absent", "zero"]);
    check_json(&json, &per_class, [Some(1.0 / 3.0), Some(0.5), Some(0.5), Some(2.0 * f1 / 300.0)]);
    assert!(out.contains("mIoU 33.33  mPre 50.00  mRec 50.00  mF1 44.44"), "{out}");
}

/// Runs `metrics` (3 classes) on the given folders and checks that it fails with every
/// `want` in its stderr.
fn check_fails(pred: &[(&str, Img)], gt: &[(&str, Img)], want: &[&str]) {
    let dir = folders(pred, gt);
    let o = metrics(dir.path(), &["--num-classes", "3"]);
    let err = stderr(&o);
    assert!(!o.status.success(), "should fail: {}{err}", stdout(&o));
    for w in want {
        assert!(err.contains(w), "`{w}` not in stderr:\n{err}");
    }
}

fn grey(w: u32, h: u32, v: u8) -> Img {
    Img::Grey(w, h, vec![v; (w * h) as usize])
}

#[test]
fn bad_input_is_named() {
    // A prediction without ground truth, and many: a few names, then a count.
    check_fails(
        &[("a.png", grey(2, 2, 0)), ("sub/extra.png", grey(2, 2, 0))],
        &[("a.png", grey(2, 2, 0))],
        &["1 of 2 predictions", "no ground truth", "extra.png"],
    );
    let names: Vec<String> = (0..8).map(|i| format!("p{i}.png")).collect();
    let many: Vec<(&str, Img)> = names.iter().map(|n| (n.as_str(), grey(1, 1, 0))).collect();
    check_fails(&many, &[("p0.png", grey(1, 1, 0))], &["7 of 8 predictions", "p1.png", "p5.png", "and 2 more"]);
    // Ground truth without a prediction.
    check_fails(
        &[("a.png", grey(2, 2, 0))],
        &[("a.png", grey(2, 2, 0)), ("b.png", grey(2, 2, 0))],
        &["no prediction", "b.png"],
    );
    // Different sizes.
    check_fails(&[("a.png", grey(3, 2, 0))], &[("a.png", grey(2, 3, 0))], &["a.png", "3x2", "2x3"]);
    // A prediction that is not a class, also where the ground truth is ignored.
    check_fails(
        &[("a.png", Img::Grey(2, 1, vec![0, 3]))],
        &[("a.png", grey(2, 1, 0))],
        &["pred/a.png", "prediction value 3", "x=1, y=0"],
    );
    check_fails(
        &[("a.png", Img::Grey(2, 1, vec![0, 200]))],
        &[("a.png", Img::Grey(2, 1, vec![0, 255]))],
        &["pred/a.png", "value 200"],
    );
    // Ground truth that is neither a class nor ignored.
    check_fails(
        &[("a.png", grey(2, 2, 0))],
        &[("a.png", Img::Grey(2, 2, vec![0, 0, 0, 9]))],
        &["gt/a.png", "ground truth value 9"],
    );
    // Not a PNG, and a 16-bit one.
    check_fails(&[("a.png", Img::Raw(b"not an image".to_vec()))], &[("a.png", grey(2, 2, 0))], &["pred/a.png"]);
    check_fails(&[("a.png", grey(2, 2, 0))], &[("a.png", Img::Grey16(2, 2, vec![0, 1, 2, 1]))], &["gt/a.png", "8-bit"]);
    // An empty folder.
    check_fails(&[], &[("a.png", grey(2, 2, 0))], &["pred", "no PNG files"]);
    check_fails(&[("a.png", grey(2, 2, 0))], &[("notes.txt", Img::Raw(b"x".to_vec()))], &["gt", "no PNG files"]);
}
