//! The error type of this crate. Only construction and resumption can fail; producing an
//! epoch cannot. It must not carry anything but plain values.

/// What can go wrong when building a [`crate::Sampler`] or resuming an epoch.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GsmError {
    /// The batch size is 0.
    #[error("the batch size must be at least 1, got 0")]
    ZeroBatchSize,
    /// The segment list is empty.
    #[error("the training set has no segments")]
    NoSegments,
    /// The same `(sequence, t)` appears twice in the segment list.
    #[error("segment (sequence {seq}, t {t}) appears twice: at indices {first} and {second}")]
    DuplicateSegment {
        /// Sequence index of the duplicated segment.
        seq: usize,
        /// Frame index of the duplicated segment.
        t: usize,
        /// Its first position in the segment list.
        first: usize,
        /// Its second position in the segment list.
        second: usize,
    },
    /// With [`crate::ShortBatch::Drop`], not one full batch can be formed.
    #[error("no full batch of {batch_size} can be formed from {segments} segments when short batches are dropped")]
    NoFullBatch {
        /// Number of segments.
        segments: usize,
        /// The batch size asked for.
        batch_size: usize,
    },
    /// A resume point past the end of the epoch.
    #[error("cannot resume at batch {batch}: the epoch has {batches} batches (0..={batches} allowed)")]
    BatchOutOfRange {
        /// The batch asked for.
        batch: usize,
        /// Batches in the epoch.
        batches: usize,
    },
}
