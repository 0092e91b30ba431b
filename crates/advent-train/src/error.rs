//! The engine's error type. Every variant names what the user has to look at: the config key,
//! the file, the step. Tensor errors from candle pass through as [`TrainError::Tensor`].

use std::path::PathBuf;

/// What went wrong in a training, evaluation or prediction run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A config value that cannot work, named by its dotted key (`lsm.depth`).
    #[error("config key `{key}`: {message}")]
    Config {
        /// The dotted key.
        key: String,
        /// What is wrong with its value.
        message: String,
    },
    /// A config file or `--set` text that does not parse as our TOML.
    #[error("{source_name}: {message}")]
    ConfigParse {
        /// The file, or `--set` with its argument.
        source_name: String,
        /// The parser's message (it names the key and the line).
        message: String,
    },
    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A checkpoint or run folder that is missing, corrupt or does not fit the model.
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint {
        /// The checkpoint file or run folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Another live process trains in this run folder (it holds the folder's lock).
    #[error("{}: another training process (PID {holder}) is using this run folder; wait for it or stop it", run.display())]
    RunLocked {
        /// The run folder.
        run: PathBuf,
        /// The PID the lock file names (`unknown` if it names none).
        holder: String,
    },
    /// An output folder that writing into would lose data (`predict --out`).
    #[error("{}: {message}", path.display())]
    Output {
        /// The folder.
        path: PathBuf,
        /// Why nothing was written there.
        message: String,
    },
    /// `--resume` with a config that changes the computation.
    #[error("cannot resume {}: config key `{key}` is {requested} but the run was started with {saved}", run.display())]
    ResumeMismatch {
        /// The run folder.
        run: PathBuf,
        /// The first differing key.
        key: String,
        /// Its value in the requested config.
        requested: String,
        /// Its value in the run's saved config.
        saved: String,
    },
    /// A checkpoint written under another computation than the config it is used with.
    #[error("checkpoint {}: written with `{key}` = {checkpoint}, but the config says {config} (a checkpoint of another run, or an edited config.toml)", path.display())]
    CheckpointMismatch {
        /// The checkpoint.
        path: PathBuf,
        /// The first differing key.
        key: String,
        /// Its value in the config in use.
        config: String,
        /// Its value in the checkpoint's metadata.
        checkpoint: String,
    },
    /// The loss became NaN or infinite: the run stops rather than train on garbage.
    #[error("loss is {loss} at step {step} (epoch {epoch}); last good checkpoint: {}", checkpoint.as_ref().map_or("none yet".to_string(), |p| p.display().to_string()))]
    NonFiniteLoss {
        /// Global step (0-based) whose loss was not finite.
        step: u64,
        /// Its epoch (0-based).
        epoch: u64,
        /// The value.
        loss: f64,
        /// The checkpoint `--resume` would start from.
        checkpoint: Option<PathBuf>,
    },
    /// A variable became NaN or infinite (a non-finite gradient with a finite loss): the
    /// run stops before writing it into a checkpoint.
    #[error("variable `{name}` is not finite after step {step}; last good checkpoint: {}", checkpoint.as_ref().map_or("none yet".to_string(), |p| p.display().to_string()))]
    NonFiniteWeights {
        /// Steps taken.
        step: u64,
        /// The first variable (by name) with a non-finite value.
        name: String,
        /// The checkpoint `--resume` would start from.
        checkpoint: Option<PathBuf>,
    },
    /// A data set problem (it names the file).
    #[error(transparent)]
    Data(#[from] advent_data::DataError),
    /// A sampler problem.
    #[error(transparent)]
    Sampler(#[from] advent_gsm::GsmError),
    /// A metrics problem.
    #[error(transparent)]
    Metrics(#[from] advent_metrics::MetricsError),
    /// A tensor operation failed.
    #[error(transparent)]
    Tensor(#[from] candle_core::Error),
    /// `model.init` could not be applied (the message names the file and the tensor).
    #[error("model.init: {0}")]
    Init(Box<advent_models::pretrained::PretrainedError>),
}

impl From<advent_models::pretrained::PretrainedError> for TrainError {
    fn from(e: advent_models::pretrained::PretrainedError) -> Self {
        TrainError::Init(Box::new(e))
    }
}

impl TrainError {
    /// A [`TrainError::Config`].
    pub fn config(key: impl Into<String>, message: impl Into<String>) -> Self {
        TrainError::Config { key: key.into(), message: message.into() }
    }

    /// A [`TrainError::Io`].
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        TrainError::Io { path: path.into(), source }
    }

    /// A [`TrainError::Checkpoint`].
    pub fn checkpoint(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        TrainError::Checkpoint { path: path.into(), message: message.into() }
    }
}

/// The engine's result type.
pub type Result<T, E = TrainError> = std::result::Result<T, E>;
