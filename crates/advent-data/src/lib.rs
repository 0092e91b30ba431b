//! Data for Advent: the built-in weather world (a procedural, temporally coherent driving
//! world in adverse weather), loaders for CARLA 0.9.13 recordings, ApolloScape scene
//! parsing and Cityscapes sequences in their native layouts, LSM segment windows,
//! batching into candle tensors, and the CPU side of the BASeg baseline (OpenCV's Canny in
//! [`edges`], label boundaries by a distance transform in [`boundary`]).
//!
//! This crate knows nothing of models, LSM fusion or training: it hands out frames and
//! labels. It never prints; progress is reported through callbacks, problems through
//! [`DataError`] (every variant names the file) or counted [`Warning`]s.
//!
//! ```no_run
//! use advent_data::{Dataset, LoadOptions, Split};
//! let ds = Dataset::open("ww".as_ref(), &LoadOptions::default())?;
//! for (_, seq) in ds.split(Split::Test) {
//!     println!("{} ({:?}): {} frames", seq.name, seq.weather, seq.frames.len());
//! }
//! # Ok::<(), advent_data::DataError>(())
//! ```

pub mod apollo;
pub mod batch;
pub mod boundary;
pub mod carla;
pub mod check;
pub mod cityscapes;
pub mod classes;
pub mod dataset;
pub mod edges;
pub mod error;
mod loader;
pub mod manifest;
mod open;
/// The seeded generator (the `advent-rng` crate), under its old path.
pub use advent_rng as rng;
pub mod sweep;
pub mod synth;
pub mod weather;
pub mod window;
pub mod world;

pub use classes::{ClassInfo, ClassSet, CARLA, IGNORE};
pub use dataset::{
    Dataset, Frame, LabelFormat, LabelMap, Layout, LoadOptions, OnBadInput, RgbFrame, Sequence, Split, Warning,
};
pub use error::{DataError, Result};
