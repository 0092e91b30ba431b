//! `advent-cli metrics`: scores a folder of predicted label maps against a folder of ground
//! truth (SPEC.md §5) and prints the per-class table and the class means, optionally as
//! JSON too. Pairing files, decoding them and naming bad input is done here; the counting
//! and the scores are advent-metrics' ([`ConfusionMatrix`], [`Report`]) and the table is its
//! Markdown rendering. This module must not compute a score itself.
//!
//! Label PNGs pair by their path relative to the two folders (searched recursively; other
//! files are not looked at). An 8-bit grey PNG holds the class id; an 8-bit RGB or RGBA PNG
//! holds it in its red channel, as CARLA writes its semantic images; other pixel formats
//! (16-bit, float) are refused rather than silently rescaled.
//!
//! Ground-truth pixels equal to the ignore index are left out whatever their prediction.
//! A prediction equal to the ignore index (when that index is not a class) at a counted
//! pixel predicts no class: it is a false negative of the ground-truth class and a false
//! positive of none, as mmsegmentation counts it.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use advent_data::dataset::{read_label, LabelFormat, LabelMap};
use advent_metrics::{table, Absent, ClassScores, ConfusionMatrix, Format, Report};
use anyhow::{bail, Context, Result};
use clap::builder::TypedValueParser;
use image::{ColorType, ImageDecoder};
use serde::Serialize;

/// How many names of unpaired files an error lists before it only counts the rest.
const LIST_AT_MOST: usize = 5;

/// Arguments of `advent-cli metrics`.
#[derive(clap::Args, Debug)]
pub struct MetricsArgs {
    /// Folder of predicted label PNGs (searched recursively).
    #[arg(long, value_name = "DIR")]
    pub pred: PathBuf,
    /// Folder of ground-truth label PNGs, at the same relative paths as the predictions.
    #[arg(long, value_name = "DIR")]
    pub gt: PathBuf,
    /// Number of classes C: label values 0..C are classes. With 23, classes are named after
    /// CARLA 0.9.13's semantic tags.
    #[arg(long, value_name = "C")]
    pub num_classes: usize,
    /// Label value that marks a pixel to leave out: ground-truth pixels with it are not
    /// counted; a prediction with it predicts no class (a miss). A value above 255 ignores
    /// nothing.
    #[arg(long, value_name = "N", default_value_t = 255)]
    pub ignore_index: u32,
    /// How an undefined (0/0) per-class value enters the class means: `skip` leaves it out
    /// (mmsegmentation), `zero` counts it as 0 (and the table shows 0.00).
    #[arg(
        long,
        default_value = "skip",
        value_parser = clap::builder::PossibleValuesParser::new(["skip", "zero"])
            .map(|s| s.parse::<Absent>().expect("one of the possible values")),
    )]
    pub absent: Absent,
    /// Also write the scores as JSON to this file: mIoU, mPre, mRec, mF1 and per_class
    /// (class id, name when C = 23, IoU, Pre, Rec, F1, TP/FP/FN), in percent; undefined
    /// values are null.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// Runs `advent-cli metrics`.
pub fn run(args: &MetricsArgs) -> Result<()> {
    let c = args.num_classes;
    let mut cm = ConfusionMatrix::new(c).with_context(|| format!("--num-classes {c}"))?;
    let preds = list_pngs(&args.pred, "prediction")?;
    let gts = list_pngs(&args.gt, "ground-truth")?;
    check_pairs(&preds, &gts, &args.pred, &args.gt)?;

    // Every 8-bit value reads as itself; the ranges are checked below, against C and the
    // ignore index given here rather than the data set's.
    let identity: Vec<(u8, u8)> = (0..=255u8).map(|v| (v, v)).collect();
    let format = LabelFormat::from_pairs(&identity);
    let ignore = args.ignore_index;
    // A prediction of the ignore index is a miss only when the index is not a class.
    let abstains = ignore as usize >= c && ignore <= 255;
    // Per ground-truth class, counted pixels predicted as the ignore index.
    let mut missed = vec![0u64; c];
    let mut ignored = 0u64;
    for rel in &preds {
        let (pred_path, gt_path) = (args.pred.join(rel), args.gt.join(rel));
        let pred = read(&pred_path, &format)?;
        let gt = read(&gt_path, &format)?;
        if (pred.width, pred.height) != (gt.width, gt.height) {
            bail!(
                "{}: prediction is {}x{} but its ground truth {} is {}x{}",
                pred_path.display(),
                pred.width,
                pred.height,
                gt_path.display(),
                gt.width,
                gt.height
            );
        }
        check_values(&pred, &pred_path, "prediction", c, ignore)?;
        check_values(&gt, &gt_path, "ground truth", c, ignore)?;
        ignored += gt.data.iter().filter(|&&g| u32::from(g) == ignore).count() as u64;
        let mut gt_data = gt.data;
        if abstains {
            // Such pixels leave the matrix (which has no column for them) and are counted
            // as misses of their ground-truth class instead.
            for (g, &p) in gt_data.iter_mut().zip(&pred.data) {
                if u32::from(p) == ignore && u32::from(*g) != ignore {
                    missed[*g as usize] += 1;
                    *g = ignore as u8;
                }
            }
        }
        cm.accumulate(&pred.data, &gt_data, ignore)
            .with_context(|| format!("{} against {}", pred_path.display(), gt_path.display()))?;
    }

    let mut counts = cm.class_counts();
    for (k, m) in counts.iter_mut().zip(&missed) {
        k.fn_ += m;
    }
    let report =
        Report::from_scores(counts.iter().map(|k| ClassScores::from_counts(k.tp, k.fp, k.fn_)).collect(), args.absent);
    let names = class_names(c);

    let counted = cm.total() + missed.iter().sum::<u64>();
    println!(
        "{} label maps, {counted} pixels counted, {ignored} ignored; {c} classes, absent = {}",
        preds.len(),
        args.absent
    );
    let rows = table::class_rows(std::slice::from_ref(&report))?;
    let labels: Vec<String> =
        names.iter().enumerate().map(|(k, n)| n.map_or(k.to_string(), |n| format!("{k} {n}"))).collect();
    print!("{}", table::per_class(&rows, &labels, Format::Markdown)?);
    let pct = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.2}"));
    println!(
        "mIoU {}  mPre {}  mRec {}  mF1 {}",
        pct(report.miou),
        pct(report.mpre),
        pct(report.mrec),
        pct(report.mf1)
    );

    if let Some(path) = &args.json {
        let json = JsonReport {
            miou: report.miou,
            mpre: report.mpre,
            mrec: report.mrec,
            mf1: report.mf1,
            absent: report.absent,
            num_classes: c,
            ignore_index: ignore,
            files: preds.len(),
            pixels: counted,
            per_class: report
                .per_class
                .iter()
                .zip(&counts)
                .enumerate()
                .map(|(k, (s, n))| JsonClass {
                    class: k,
                    name: names[k],
                    iou: s.iou,
                    precision: s.precision,
                    recall: s.recall,
                    f1: s.f1,
                    tp: n.tp,
                    fp: n.fp,
                    fn_: n.fn_,
                })
                .collect(),
        };
        let text = serde_json::to_string_pretty(&json).expect("the report serialises") + "\n";
        std::fs::write(path, text).with_context(|| format!("{}: cannot write the JSON report", path.display()))?;
    }
    Ok(())
}

/// The JSON written by `--json`.
#[derive(Serialize)]
struct JsonReport {
    #[serde(rename = "mIoU")]
    miou: Option<f64>,
    #[serde(rename = "mPre")]
    mpre: Option<f64>,
    #[serde(rename = "mRec")]
    mrec: Option<f64>,
    #[serde(rename = "mF1")]
    mf1: Option<f64>,
    absent: Absent,
    num_classes: usize,
    ignore_index: u32,
    /// Label-map pairs scored.
    files: usize,
    /// Pixels counted (ground truth not ignored).
    pixels: u64,
    per_class: Vec<JsonClass>,
}

/// One class of [`JsonReport`]: its scores in percent and the counts they come from.
#[derive(Serialize)]
struct JsonClass {
    class: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    name: Option<&'static str>,
    #[serde(rename = "IoU")]
    iou: Option<f64>,
    #[serde(rename = "Pre")]
    precision: Option<f64>,
    #[serde(rename = "Rec")]
    recall: Option<f64>,
    #[serde(rename = "F1")]
    f1: Option<f64>,
    tp: u64,
    fp: u64,
    #[serde(rename = "fn")]
    fn_: u64,
}

/// Class names: CARLA 0.9.13's tags for 23 classes, none otherwise.
fn class_names(c: usize) -> Vec<Option<&'static str>> {
    let carla = &advent_data::CARLA.classes;
    if c == carla.len() {
        carla.iter().map(|k| Some(k.name)).collect()
    } else {
        vec![None; c]
    }
}

/// The PNG files under `root`, as paths relative to it, sorted; an error if there are none.
fn list_pngs(root: &Path, what: &str) -> Result<BTreeSet<PathBuf>> {
    if !root.is_dir() {
        bail!("{}: no such folder (the {what} folder)", root.display());
    }
    let mut out = BTreeSet::new();
    let mut todo = vec![root.to_path_buf()];
    while let Some(dir) = todo.pop() {
        let entries = std::fs::read_dir(&dir).with_context(|| format!("{}: cannot list the folder", dir.display()))?;
        for entry in entries {
            let path = entry.with_context(|| format!("{}: cannot list the folder", dir.display()))?.path();
            if path.is_dir() {
                todo.push(path);
            } else if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
                out.insert(path.strip_prefix(root).expect("listed under the root").to_path_buf());
            }
        }
    }
    if out.is_empty() {
        bail!("{}: no PNG files in the {what} folder", root.display());
    }
    Ok(out)
}

/// Fails unless both folders hold the same relative paths, naming some of the strays.
fn check_pairs(preds: &BTreeSet<PathBuf>, gts: &BTreeSet<PathBuf>, pred_dir: &Path, gt_dir: &Path) -> Result<()> {
    let list = |names: Vec<&PathBuf>| {
        let mut s: Vec<String> = names.iter().take(LIST_AT_MOST).map(|p| p.display().to_string()).collect();
        if names.len() > LIST_AT_MOST {
            s.push(format!("and {} more", names.len() - LIST_AT_MOST));
        }
        s.join(", ")
    };
    let no_gt: Vec<&PathBuf> = preds.difference(gts).collect();
    let no_pred: Vec<&PathBuf> = gts.difference(preds).collect();
    let mut problems = Vec::new();
    if !no_gt.is_empty() {
        problems.push(format!(
            "{} of {} predictions under {} have no ground truth under {}: {}",
            no_gt.len(),
            preds.len(),
            pred_dir.display(),
            gt_dir.display(),
            list(no_gt)
        ));
    }
    if !no_pred.is_empty() {
        problems.push(format!(
            "{} of {} ground truths under {} have no prediction under {}: {}",
            no_pred.len(),
            gts.len(),
            gt_dir.display(),
            pred_dir.display(),
            list(no_pred)
        ));
    }
    if !problems.is_empty() {
        bail!("{}", problems.join("; "));
    }
    Ok(())
}

/// Decodes a label PNG through `format`: 8-bit grey as is, 8-bit RGB(A) through its red
/// channel (advent-data's reading of CARLA labels).
fn read(path: &Path, format: &LabelFormat) -> Result<LabelMap> {
    let color = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(anyhow::Error::from)
        .and_then(|r| Ok(r.into_decoder()?.color_type()))
        .with_context(|| format!("{}: cannot read the label image", path.display()))?;
    if !matches!(color, ColorType::L8 | ColorType::La8 | ColorType::Rgb8 | ColorType::Rgba8) {
        bail!("{}: a label image must be 8-bit grey or RGB(A), this one is {color:?}", path.display());
    }
    Ok(read_label(path, format)?)
}

/// Fails at the first value of `map` that is neither a class (0..c) nor `ignore`, naming the
/// file and the pixel.
fn check_values(map: &LabelMap, path: &Path, what: &str, c: usize, ignore: u32) -> Result<()> {
    if let Some(i) = map.data.iter().position(|&v| v as usize >= c && u32::from(v) != ignore) {
        let w = map.width as usize;
        bail!(
            "{}: {what} value {} at pixel (x={}, y={}) is neither a class (0..{c}) nor the ignore index {ignore}",
            path.display(),
            map.data[i],
            i % w,
            i / w
        );
    }
    Ok(())
}
