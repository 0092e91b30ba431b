//! The one error type of `advent-data`: every variant names the file (or folder) and what
//! is wrong with it, so that a user can find the bad input without a debugger.

use std::path::PathBuf;

/// Result alias of this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

/// What can go wrong while generating, reading or batching data.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// Reading or writing a file or folder failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The operating system's error.
        source: std::io::Error,
    },
    /// An image that cannot be decoded (corrupt, truncated, not an image).
    #[error("{}: cannot decode image: {message}", path.display())]
    CorruptImage {
        /// The image file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// An RGB frame and its label have different sizes.
    #[error("{}: label is {label_w}x{label_h} but its frame {} is {image_w}x{image_h}", label.display(), image.display())]
    SizeMismatch {
        /// The RGB frame.
        image: PathBuf,
        /// The label image.
        label: PathBuf,
        /// Frame width.
        image_w: u32,
        /// Frame height.
        image_h: u32,
        /// Label width.
        label_w: u32,
        /// Label height.
        label_h: u32,
    },
    /// A label pixel holds a value that the data set's class map does not know.
    #[error("{}: label value {value} at pixel (x={x}, y={y}) is outside the class map ({classes} classes)", path.display())]
    LabelOutOfRange {
        /// The label image.
        path: PathBuf,
        /// The offending value.
        value: u8,
        /// Column of the first offending pixel.
        x: u32,
        /// Row of the first offending pixel.
        y: u32,
        /// Number of classes of the class map.
        classes: usize,
    },
    /// A frame that must have a label has none.
    #[error("{}: missing label (expected {})", image.display(), expected.display())]
    MissingLabel {
        /// The RGB frame.
        image: PathBuf,
        /// Where the label was looked for.
        expected: PathBuf,
    },
    /// A folder that must hold frames holds none.
    #[error("{}: empty folder: {what}", path.display())]
    EmptyFolder {
        /// The folder.
        path: PathBuf,
        /// What was expected in it.
        what: String,
    },
    /// A sequence has fewer frames than one LSM window needs.
    #[error("{}: sequence has {frames} frames, fewer than the {needed} an LSM window of depth {depth} needs", path.display())]
    ShortSequence {
        /// The sequence's folder.
        path: PathBuf,
        /// Its number of frames.
        frames: usize,
        /// Frames needed (depth + 1).
        needed: usize,
        /// The LSM depth.
        depth: usize,
    },
    /// A file whose name or contents do not follow the layout.
    #[error("{}: {message}", path.display())]
    Layout {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A TOML file (manifest, weather) that does not parse.
    #[error("{}: {message}", path.display())]
    Toml {
        /// The TOML file.
        path: PathBuf,
        /// The parser's message (it names the key).
        message: String,
    },
    /// An argument or option with an impossible value.
    #[error("invalid {key}: {message}")]
    Invalid {
        /// The option's name, as the user wrote it.
        key: String,
        /// What is wrong with its value.
        message: String,
    },
    /// A tensor operation failed while batching.
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

impl DataError {
    /// Wraps an I/O error with the path it concerns.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io { path: path.into(), source }
    }

    /// A layout error at `path`.
    pub fn layout(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        DataError::Layout { path: path.into(), message: message.into() }
    }

    /// The file or folder the error is about, where it names one (for a
    /// [`DataError::SizeMismatch`], the label).
    pub fn path(&self) -> Option<&std::path::Path> {
        match self {
            DataError::Io { path, .. }
            | DataError::CorruptImage { path, .. }
            | DataError::LabelOutOfRange { path, .. }
            | DataError::EmptyFolder { path, .. }
            | DataError::ShortSequence { path, .. }
            | DataError::Layout { path, .. }
            | DataError::Toml { path, .. } => Some(path),
            DataError::SizeMismatch { label, .. } => Some(label),
            DataError::MissingLabel { image, .. } => Some(image),
            DataError::Invalid { .. } | DataError::Candle(_) => None,
        }
    }

    /// An invalid option `key`.
    pub fn invalid(key: impl Into<String>, message: impl Into<String>) -> Self {
        DataError::Invalid { key: key.into(), message: message.into() }
    }
}
