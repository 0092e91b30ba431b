//! The error type of this crate: every variant names the offending value and where it was.
//! It must not carry anything but plain values.

/// What can go wrong when accumulating, combining or rendering metrics.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    /// A label too large for the consistency's ring (65535 at most).
    #[error("label {value} at pixel {index} is above 65535")]
    LabelTooLarge {
        /// The value found.
        value: u32,
        /// Its flat position.
        index: usize,
    },
    /// A consistency window needs at least two frames.
    #[error("a video-consistency window needs at least 2 frames, got {0}")]
    BadWindow(usize),
    /// A confusion matrix needs at least one class and at most 1024.
    #[error("the number of classes must be in 1..=1024, got {0}")]
    BadClassCount(usize),
    /// Counts handed to [`crate::ConfusionMatrix::from_counts`] are not `num_classes²`.
    #[error("{num_classes} classes need {expected} counts, got {got}")]
    BadCountLength {
        /// Number of classes.
        num_classes: usize,
        /// `num_classes²`.
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// The prediction and ground-truth slices differ in length.
    #[error("prediction has {pred} pixels but ground truth has {gt}")]
    LengthMismatch {
        /// Pixels in the prediction.
        pred: usize,
        /// Pixels in the ground truth.
        gt: usize,
    },
    /// A ground-truth value that is neither a class nor the ignore index.
    #[error("ground truth value {value} at pixel {index} is neither a class (0..{num_classes}) nor the ignore index {ignore_index}")]
    GtOutOfRange {
        /// The value found.
        value: usize,
        /// Its flat position in the slice (row-major: `y · width + x` for a frame).
        index: usize,
        /// Number of classes.
        num_classes: usize,
        /// The ignore index in force.
        ignore_index: u32,
    },
    /// A prediction that is not a class, at a pixel whose ground truth is not ignored.
    #[error("prediction {value} at pixel {index} is not a class (0..{num_classes})")]
    PredOutOfRange {
        /// The value found.
        value: usize,
        /// Its flat position in the slice (row-major: `y · width + x` for a frame).
        index: usize,
        /// Number of classes.
        num_classes: usize,
    },
    /// Two things that must have the same number of classes do not.
    #[error("class count mismatch: {what} has {got} classes, expected {expected}")]
    ClassCountMismatch {
        /// What has the wrong count (e.g. "the merged matrix", "run 2", "the class names").
        what: String,
        /// Its count.
        got: usize,
        /// The count expected.
        expected: usize,
    },
    /// Reports combined into one table cell use different absent-class conventions.
    #[error("run {run} uses absent = \"{got}\" but run 0 uses \"{expected}\"; a cell cannot mix them")]
    MixedAbsent {
        /// Index of the first differing run.
        run: usize,
        /// Its convention.
        got: String,
        /// The first run's convention.
        expected: String,
    },
    /// A statistic over no values, or over no runs.
    #[error("{0} needs at least one value")]
    Empty(&'static str),
    /// A value that is NaN or infinite.
    #[error("value {index} is {value}, not a finite number")]
    NotFinite {
        /// Its position among the values.
        index: usize,
        /// The value.
        value: f64,
    },
    /// An `absent` convention name other than `skip` or `zero`.
    #[error("unknown absent-class convention {0:?}: expected \"skip\" or \"zero\"")]
    UnknownAbsent(String),
    /// JSON that does not parse as a [`crate::Report`].
    #[error("bad report JSON: {0}")]
    Json(String),
}
