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

/// For a fieldless enum whose every variant has one name (its serde name, kebab-case):
/// `ALL`, `as_str` and a `FromStr` whose error lists the names, written once.
macro_rules! keywords {
    ($ty:ident { $($v:ident => $s:literal),+ $(,)? }) => {
        impl $ty {
            /// Every value, in declaration order.
            pub const ALL: &'static [$ty] = &[$($ty::$v),+];

            /// The name, as a config file or the command line spells it.
            pub fn as_str(self) -> &'static str {
                match self {
                    $($ty::$v => $s),+
                }
            }
        }

        impl std::str::FromStr for $ty {
            type Err = String;
            fn from_str(s: &str) -> std::result::Result<Self, String> {
                Self::ALL.iter().copied().find(|v| v.as_str() == s).ok_or_else(|| {
                    let names: Vec<String> = Self::ALL.iter().map(|v| format!("`{}`", v.as_str())).collect();
                    format!("`{s}` is not one of {}", names.join(", "))
                })
            }
        }
    };
}

pub mod bench;
pub mod checkpoint;
pub mod class_weights;
pub mod config;
pub mod curves;
pub mod data;
mod error;
pub mod eval;
pub mod init;
pub mod network;
pub mod observer;
pub mod predict;
pub mod robustness;
pub mod train;

pub use config::{Config, EvalLabels, Preset, RegKind};
pub use error::{Result, TrainError};
pub use eval::{evaluate, EvalRecord, Evaluation};
pub use network::Network;
pub use observer::{EpochLog, Observer, Quiet, StepReport};
pub use train::{train, Outcome, RunDir, RunLock};
