//! The Globally Shuffled Mechanism of SPEC.md §2: which segments go into which mini-batch,
//! epoch after epoch. A [`Sampler`] is built from the training set's segments as
//! `(sequence, t)` pairs and hands out batches of *indices into that list*, so any segment
//! type (advent-data's `Segment` included) plugs in without a dependency:
//!
//! ```
//! use advent_gsm::{Order, Sampler, ShortBatch};
//! let segments = [(0, 1), (0, 2), (0, 3), (1, 1), (1, 2)]; // (sequence, t)
//! let sampler = Sampler::new(segments.iter().copied(), 2, Order::Sequential, ShortBatch::Keep).unwrap();
//! let epoch = sampler.epoch(0);
//! let batches: Vec<&[usize]> = epoch.iter().collect();
//! assert_eq!(batches, [&[0, 1][..], &[2], &[3, 4]]);
//! ```
//!
//! - [`Order::Shuffled`] (GSM on): every epoch a uniform permutation of all segments,
//!   cut into batches of B. The permutation is a pure function of (seed, epoch).
//! - [`Order::Sequential`] (GSM off): temporal order, one sequence after another; a batch
//!   never straddles two sequences.
//!
//! Resuming at batch j of epoch e ([`Epoch::iter_from`], [`Sampler::remaining`]) gives
//! exactly the batches an uninterrupted epoch would still have given.
//!
//! This crate knows nothing of candle, tensors, data loading or the training loop, keeps no
//! state between epochs and never prints.

mod error;
mod rng;
mod sampler;

pub use error::GsmError;
pub use sampler::{Batches, Epoch, Order, Sampler, ShortBatch};
