//! The metrics of SPEC.md §5 and the tables that report them.
//!
//! - [`ConfusionMatrix`]: one matrix over a whole split, accumulated frame by frame from
//!   label maps (`u8`, `u16` or `u32`); pixels whose ground truth is the ignore index are
//!   left out. Fast: a branch-light loop over flat counts (see `benches/accumulate.rs`).
//! - [`Report`]: per-class IoU, precision, recall and F1 ([`ClassScores`]) and their class
//!   means mIoU/mPre/mRec/mF1, all in percent, under an [`Absent`] convention for the
//!   undefined (0/0) values; it serialises to JSON with keys `mIoU`, `mPre`, `mRec`, `mF1`,
//!   `absent` and `per_class` (undefined values as `null`) and reads back.
//! - [`Consistency`]: the video consistency mVC_k of VSPW over clips of consecutive
//!   frames, which per-frame scores cannot see.
//! - [`MeanStd`]: mean ± sample standard deviation over runs (seeds).
//! - [`table`]: per-class and summary tables, one run or several, as Markdown, LaTeX
//!   (plain `tabular`) or CSV, with class and row names supplied by the caller.
//!
//! ```
//! use advent_metrics::{table, Absent, ConfusionMatrix, Format};
//! let mut cm = ConfusionMatrix::new(2).unwrap();
//! // gt 0 1 (ignored), pred 0 1 1: both classes perfect, the ignored pixel left out.
//! cm.accumulate(&[0u8, 1, 1], &[0u8, 1, 255], 255).unwrap();
//! let report = cm.report(Absent::Skip);
//! assert_eq!(report.miou, Some(100.0));
//! let rows = table::class_rows(&[report]).unwrap();
//! let md = table::per_class(&rows, &["Road", "Sky"], Format::Markdown).unwrap();
//! assert!(md.contains("| Road | 100.00 | 100.00 | 100.00 | 100.00 |"));
//! ```
//!
//! This crate knows nothing of candle, tensors, models, data loading or training, and never
//! prints; the caller turns its tensors into label slices.

mod confusion;
mod consistency;
mod error;
mod scores;
mod stats;
pub mod table;

pub use confusion::{ClassCounts, ConfusionMatrix, Label};
pub use consistency::Consistency;
pub use error::MetricsError;
pub use scores::{Absent, ClassScores, Report};
pub use stats::{MeanStd, Welch};
pub use table::Format;
