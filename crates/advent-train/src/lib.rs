//! The Advent experiment engine: a typed config ([`Config`], presets, `--set` overrides) →
//! the data it names (the weather world is generated on first use) → the network (plain,
//! LSM-CE or LSM-FI, with or without the unfolded regularizers) → the training loop with
//! atomic, resumable checkpoints → evaluation (label-free by default, oracle by name) →
//! prediction over a sequence, and a benchmark of a config's cost.
//!
//! Architecture invariant: this crate never prints. Progress goes to an [`Observer`], results
//! come back as values and as files in the run folder ([`RunDir`]), which is the interface
//! to everything that reports on a run. advent-cli is a thin front over it.
//!
//! ```no_run
//! use advent_train::{Config, Preset, Quiet};
//! let cfg = Config::load(Some(Preset::Smoke), None, &["train.epochs=1".to_string()])?;
//! let outcome = advent_train::train(&cfg, "runs/smoke".as_ref(), false, &mut Quiet)?;
//! println!("test mIoU {:?}", outcome.evals[0].overall.miou);
//! # Ok::<(), advent_train::TrainError>(())
//! ```

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod data;
mod error;
pub mod eval;
pub mod init;
pub mod network;
pub mod observer;
pub mod predict;
pub mod train;

pub use config::{Config, EvalLabels, Preset, RegKind};
pub use error::{Result, TrainError};
pub use eval::{evaluate, EvalRecord, Evaluation};
pub use network::Network;
pub use observer::{EpochLog, Observer, Quiet, StepReport};
pub use train::{train, Outcome, RunDir, RunLock};
