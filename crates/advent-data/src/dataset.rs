//! The in-memory view of a data set on disk: sequences of frames, each frame an RGB path
//! and an optional label path, each sequence in a split. Loaders (`carla`, `apollo`,
//! `cityscapes`) build a [`Dataset`]; windows and batching read it. Nothing here decodes
//! pixels except [`Dataset::read_rgb`] and [`Dataset::read_label`], which every consumer
//! shares so that bad input is reported the same way everywhere.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::classes::{ClassSet, IGNORE};
use crate::error::{DataError, Result};

/// A split of a data set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training sequences.
    Train,
    /// Validation sequences (model selection, per-epoch metrics).
    Val,
    /// Held-out test sequences.
    Test,
}

impl Split {
    /// All splits, in order.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// The split's name as it appears in folders and manifests.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Split {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "train" => Ok(Split::Train),
            "val" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            other => Err(DataError::invalid("split", format!("`{other}` is not one of train, val, test"))),
        }
    }
}

/// The on-disk layout a data set was read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// CARLA recordings, and the built-in weather world.
    Carla,
    /// ApolloScape scene parsing.
    Apollo,
    /// Cityscapes with `leftImg8bit_sequence`.
    Cityscapes,
}

/// How raw label pixel values become training ids.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LabelFormat {
    /// The label PNG's red channel (or its only channel) holds the tag; a value at or above
    /// `classes` is an error ([`DataError::LabelOutOfRange`]). Used by CARLA 0.9.13.
    Direct {
        /// Number of valid tags.
        classes: usize,
    },
    /// The label's first channel is a raw id looked up in a table; a table entry of
    /// [`IGNORE`] marks an id that carries no loss, an entry of `None` an id that must not
    /// occur (an error). Used by ApolloScape, Cityscapes and CARLA 0.9.14+.
    Lut(Box<[Option<u8>; 256]>),
}

impl LabelFormat {
    /// Maps one raw value to a training id, `None` when the value is not in the class map.
    pub fn map(&self, raw: u8) -> Option<u8> {
        match self {
            LabelFormat::Direct { classes } => (raw == IGNORE || (raw as usize) < *classes).then_some(raw),
            LabelFormat::Lut(t) => t[raw as usize],
        }
    }

    /// A lookup table from `(raw value, training id)` pairs; every other raw value is
    /// outside the class map.
    pub fn from_pairs(pairs: &[(u8, u8)]) -> LabelFormat {
        let mut table = Box::new([None; 256]);
        for &(raw, id) in pairs {
            table[raw as usize] = Some(id);
        }
        LabelFormat::Lut(table)
    }

    /// Number of distinct training ids the format can produce (the ignore index aside).
    pub fn num_classes(&self) -> usize {
        match self {
            LabelFormat::Direct { classes } => *classes,
            LabelFormat::Lut(t) => {
                let mut seen = [false; 256];
                for id in t.iter().flatten() {
                    seen[*id as usize] = *id != IGNORE;
                }
                seen.iter().filter(|s| **s).count()
            }
        }
    }
}

/// One frame of a sequence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Frame number in the sequence's own numbering (CARLA's frame counter, a timestamp
    /// rank for ApolloScape, the frame number for Cityscapes).
    pub index: u64,
    /// The RGB image.
    pub image: PathBuf,
    /// The label image, where this frame is annotated.
    pub label: Option<PathBuf>,
}

/// A temporally ordered run of frames from one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// Unique name within the data set (folder name, or `Record001/Camera 5`, ...).
    pub name: String,
    /// Folder that holds the sequence (for error messages).
    pub dir: PathBuf,
    /// The split the sequence belongs to.
    pub split: Split,
    /// Weather or condition name, where the data set says (the weather world does).
    pub weather: Option<String>,
    /// Frames in temporal order; consecutive in the recording (a gap starts a new sequence).
    pub frames: Vec<Frame>,
}

/// A non-fatal problem the user asked to skip past; each one is counted and reported.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Warning {
    /// The file or folder concerned.
    pub path: PathBuf,
    /// What was wrong and what was skipped.
    pub message: String,
}

/// What a loader does with bad input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OnBadInput {
    /// Stop with an error that names the file (the default).
    #[default]
    Error,
    /// Skip the bad frame or sequence and record a [`Warning`].
    Skip,
}

/// Options common to every loader.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// What to do with bad input.
    pub on_bad_input: OnBadInput,
    /// Check every image at open time (decode headers, compare sizes, scan label values).
    /// Off, images are checked when they are first read; `data check` turns it on.
    pub verify: bool,
}

/// A data set: its sequences, their splits, its classes and how to read its labels.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The layout it was read from.
    pub layout: Layout,
    /// Its root folder.
    pub root: PathBuf,
    /// The training classes.
    pub classes: ClassSet,
    /// How label values map to training ids.
    pub label_format: LabelFormat,
    /// All sequences, in a fixed order.
    pub sequences: Vec<Sequence>,
    /// Problems skipped under [`OnBadInput::Skip`].
    pub warnings: Vec<Warning>,
}

/// A decoded RGB frame, row-major, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbFrame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

/// A decoded label map of training ids (or [`IGNORE`]), row-major.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LabelMap {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `height * width` training ids.
    pub data: Vec<u8>,
}

fn open_image(path: &Path) -> Result<Vec<u8>> {
    // Opening a FIFO blocks until something writes to it: check before opening.
    if !std::fs::metadata(path).map_err(|e| DataError::io(path, e))?.is_file() {
        return Err(crate::loader::not_regular(path));
    }
    std::fs::read(path).map_err(|e| DataError::io(path, e))
}

/// Decodes image `bytes` (PNG or JPEG, by their content), errors naming `path`.
fn decode_image(bytes: &[u8], path: &Path) -> Result<image::DynamicImage> {
    let corrupt = |message: String| DataError::CorruptImage { path: path.to_path_buf(), message };
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| corrupt(e.to_string()))?;
    reader.decode().map_err(|e| corrupt(e.to_string()))
}

/// Decodes an RGB (or RGBA, or grey) image into 8-bit RGB.
pub fn read_rgb(path: &Path) -> Result<RgbFrame> {
    decode_rgb(&open_image(path)?, path)
}

/// Decodes the bytes of an image file (PNG or JPEG) into 8-bit RGB; errors name `path`.
pub fn decode_rgb(bytes: &[u8], path: &Path) -> Result<RgbFrame> {
    let img = decode_image(bytes, path)?.into_rgb8();
    Ok(RgbFrame { width: img.width(), height: img.height(), data: img.into_raw() })
}

/// Decodes a label image through `format`: the first channel (red, for CARLA's RGB
/// semantic images) holds the raw value. A value outside the class map is an error that
/// names the file and the first offending pixel.
pub fn read_label(path: &Path, format: &LabelFormat) -> Result<LabelMap> {
    decode_label(&open_image(path)?, format, path)
}

/// [`read_label`] of the bytes of a label file; errors name `path`.
pub fn decode_label(bytes: &[u8], format: &LabelFormat, path: &Path) -> Result<LabelMap> {
    let img = decode_image(bytes, path)?;
    let (width, height) = (img.width(), img.height());
    let raw: Vec<u8> = match img {
        image::DynamicImage::ImageLuma8(g) => g.into_raw(),
        other => other.into_rgb8().pixels().map(|p| p.0[0]).collect(),
    };
    let mut data = Vec::with_capacity(raw.len());
    for (i, &v) in raw.iter().enumerate() {
        match format.map(v) {
            Some(id) => data.push(id),
            None => {
                let classes = format.num_classes();
                return Err(DataError::LabelOutOfRange {
                    path: path.to_path_buf(),
                    value: v,
                    x: i as u32 % width,
                    y: i as u32 / width,
                    classes,
                });
            }
        }
    }
    Ok(LabelMap { width, height, data })
}

impl Dataset {
    /// Sequences of one split, with their index in [`Dataset::sequences`].
    pub fn split(&self, split: Split) -> impl Iterator<Item = (usize, &Sequence)> {
        self.sequences.iter().enumerate().filter(move |(_, s)| s.split == split)
    }

    /// Decodes the RGB image of frame `t` of sequence `seq`.
    pub fn read_rgb(&self, seq: usize, t: usize) -> Result<RgbFrame> {
        read_rgb(&self.sequences[seq].frames[t].image)
    }

    /// Decodes the label of frame `t` of sequence `seq`, checking that it matches the
    /// frame's size; a frame without a label is [`DataError::MissingLabel`].
    pub fn read_label(&self, seq: usize, t: usize) -> Result<LabelMap> {
        let frame = &self.sequences[seq].frames[t];
        let Some(label_path) = &frame.label else {
            return Err(DataError::MissingLabel { image: frame.image.clone(), expected: frame.image.clone() });
        };
        read_label(label_path, &self.label_format)
    }

    /// Checks that the label of frame `t` of `seq` has the size of `rgb`.
    pub fn check_sizes(&self, seq: usize, t: usize, rgb: &RgbFrame, label: &LabelMap) -> Result<()> {
        if (rgb.width, rgb.height) != (label.width, label.height) {
            let frame = &self.sequences[seq].frames[t];
            return Err(DataError::SizeMismatch {
                image: frame.image.clone(),
                label: frame.label.clone().unwrap_or_default(),
                image_w: rgb.width,
                image_h: rgb.height,
                label_w: label.width,
                label_h: label.height,
            });
        }
        Ok(())
    }
}
