//! Per-class scores and their class means (SPEC.md §5), in percent, from a confusion
//! matrix, and the JSON form of a [`Report`]. This module must not render tables (that is
//! `table.rs`) nor round: full precision here, two decimals only when rendered.
//!
//! Definitions, per class: IoU = TP/(TP+FP+FN), Pre = TP/(TP+FP), Rec = TP/(TP+FN),
//! F1 = 2·Pre·Rec/(Pre+Rec). A 0/0 is undefined (`None`).
//!
//! F1 is defined exactly when Pre and Rec both are. When both are 0 (TP = 0 with FP > 0
//! and FN > 0: the class is present and predicted, never correctly) the formula is 0/0 and
//! we take its limit, 0; it equals 2TP/(2TP+FP+FN) whenever defined, which is how it is
//! computed. mmsegmentation computes F1 from its precision and recall arrays and so gets
//! NaN there, which its NaN-skipping mean then leaves out: that would reward a model for
//! getting a class entirely wrong, so we do not follow it in this one case.

use serde::{Deserialize, Serialize};

use crate::{ConfusionMatrix, MetricsError};

/// How an undefined (0/0) per-class value enters a class mean and a table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Absent {
    /// Left out of the mean, as mmsegmentation does (the default); a mean over no defined
    /// value is itself undefined. Tables show "—".
    #[default]
    Skip,
    /// Counted as 0 (the convention of the paper's authors' earlier code): the mean is over
    /// all C classes. Tables show 0.00.
    Zero,
}

impl Absent {
    /// The name used in configs and JSON: `"skip"` or `"zero"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Absent::Skip => "skip",
            Absent::Zero => "zero",
        }
    }

    /// An undefined value under this convention: `None` (skip) or `Some(0)` (zero).
    pub fn resolve(self, value: Option<f64>) -> Option<f64> {
        match self {
            Absent::Skip => value,
            Absent::Zero => Some(value.unwrap_or(0.0)),
        }
    }

    /// The class mean of `values` under this convention (`None` if nothing to average).
    pub fn mean(self, values: impl IntoIterator<Item = Option<f64>>) -> Option<f64> {
        let (mut sum, mut n) = (0.0, 0usize);
        for v in values.into_iter().filter_map(|v| self.resolve(v)) {
            sum += v;
            n += 1;
        }
        (n > 0).then(|| sum / n as f64)
    }
}

impl std::str::FromStr for Absent {
    type Err = MetricsError;
    fn from_str(s: &str) -> Result<Self, MetricsError> {
        match s {
            "skip" => Ok(Absent::Skip),
            "zero" => Ok(Absent::Zero),
            _ => Err(MetricsError::UnknownAbsent(s.to_string())),
        }
    }
}

impl std::fmt::Display for Absent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The scores of one class in percent (0–100); `None` where undefined (0/0).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ClassScores {
    /// Intersection over union.
    #[serde(rename = "IoU")]
    pub iou: Option<f64>,
    /// Precision.
    #[serde(rename = "Pre")]
    pub precision: Option<f64>,
    /// Recall.
    #[serde(rename = "Rec")]
    pub recall: Option<f64>,
    /// F1 (see the module documentation for Pre = Rec = 0).
    #[serde(rename = "F1")]
    pub f1: Option<f64>,
}

impl ClassScores {
    /// The scores from one class's counts.
    pub fn from_counts(tp: u64, fp: u64, fn_: u64) -> Self {
        let pct = |num: u64, den: u64| (den > 0).then(|| 100.0 * num as f64 / den as f64);
        let precision = pct(tp, tp + fp);
        let recall = pct(tp, tp + fn_);
        let f1 = if precision.is_some() && recall.is_some() { pct(2 * tp, 2 * tp + fp + fn_) } else { None };
        ClassScores { iou: pct(tp, tp + fp + fn_), precision, recall, f1 }
    }
}

/// An evaluation: per-class scores and class means in percent under one convention. Its
/// JSON (field order as listed): `{"mIoU":…, "mPre":…, "mRec":…, "mF1":…, "absent":
/// "skip"|"zero", "per_class":[{"IoU":…, "Pre":…, "Rec":…, "F1":…}, …]}`, `per_class` in
/// class-index order, undefined values `null` (per-class values are stored as computed,
/// under either convention; only the means apply it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Mean IoU over classes.
    #[serde(rename = "mIoU")]
    pub miou: Option<f64>,
    /// Mean precision.
    #[serde(rename = "mPre")]
    pub mpre: Option<f64>,
    /// Mean recall.
    #[serde(rename = "mRec")]
    pub mrec: Option<f64>,
    /// Mean F1.
    #[serde(rename = "mF1")]
    pub mf1: Option<f64>,
    /// The convention the means were taken under.
    pub absent: Absent,
    /// Scores of every class, by class index.
    pub per_class: Vec<ClassScores>,
}

impl Report {
    /// The report of per-class scores `per_class` with their means under `absent`.
    pub fn from_scores(per_class: Vec<ClassScores>, absent: Absent) -> Self {
        Report {
            miou: absent.mean(per_class.iter().map(|s| s.iou)),
            mpre: absent.mean(per_class.iter().map(|s| s.precision)),
            mrec: absent.mean(per_class.iter().map(|s| s.recall)),
            mf1: absent.mean(per_class.iter().map(|s| s.f1)),
            absent,
            per_class,
        }
    }

    /// Number of classes.
    pub fn num_classes(&self) -> usize {
        self.per_class.len()
    }

    /// Compact one-line JSON (a line of a JSON-lines log).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a report always serialises")
    }

    /// A report read back from [`Report::to_json`]'s form.
    pub fn from_json(s: &str) -> Result<Self, MetricsError> {
        serde_json::from_str(s).map_err(|e| MetricsError::Json(e.to_string()))
    }
}

impl ConfusionMatrix {
    /// The scores of every class.
    pub fn class_scores(&self) -> Vec<ClassScores> {
        self.class_counts().iter().map(|k| ClassScores::from_counts(k.tp, k.fp, k.fn_)).collect()
    }

    /// The full report under `absent`.
    pub fn report(&self, absent: Absent) -> Report {
        Report::from_scores(self.class_scores(), absent)
    }
}
