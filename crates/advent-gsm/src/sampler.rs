//! The samplers: [`Sampler`] turns the segment list into one [`Epoch`] per epoch number, an
//! order of segment indices cut into batches. Pure: an epoch depends on (segments, batch
//! size, order, short-batch policy, epoch) and nothing else. This module must not hold RNG
//! state across epochs or look at what a segment contains.

use std::ops::Range;

use advent_rng::shuffle;

use crate::rng::for_epoch;
use crate::GsmError;

/// How segments are ordered within an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// GSM on: every epoch a uniform random permutation of all segments, a pure function of
    /// `(seed, epoch)`, cut into consecutive batches.
    Shuffled {
        /// The run's seed.
        seed: u64,
    },
    /// GSM off ("GSM-free"): sequences in ascending sequence index, each in ascending `t`;
    /// every batch holds consecutive segments of one sequence. The same every epoch.
    Sequential,
}

/// What happens to a batch shorter than the batch size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ShortBatch {
    /// Keep it (the default): every segment is seen once per epoch.
    #[default]
    Keep,
    /// Drop it: every batch is full. Shuffled: the last batch of the epoch, if short, is
    /// dropped (which segments that hits changes every epoch). Sequential: the short tail
    /// of every sequence is dropped (the same segments every epoch).
    Drop,
}

/// Batches of segment indices for every epoch. See the crate documentation.
#[derive(Debug, Clone)]
pub struct Sampler {
    order: Order,
    batch_size: usize,
    short: ShortBatch,
    len: usize,
    /// Sequential only: segment indices in (sequence, t) order.
    sequential: Vec<usize>,
    /// Batch boundaries into the epoch's order; the same every epoch.
    bounds: Vec<Range<usize>>,
}

impl Sampler {
    /// A sampler over `segments`, the training set's `(sequence, t)` pairs in any order;
    /// batches hold indices into that list (the `i`-th item yielded is index `i`).
    ///
    /// Errors: a batch size of 0, an empty list, a pair that appears twice, or
    /// [`ShortBatch::Drop`] with not one full batch.
    pub fn new(
        segments: impl IntoIterator<Item = (usize, usize)>,
        batch_size: usize,
        order: Order,
        short: ShortBatch,
    ) -> Result<Self, GsmError> {
        if batch_size == 0 {
            return Err(GsmError::ZeroBatchSize);
        }
        let pairs: Vec<(usize, usize)> = segments.into_iter().collect();
        if pairs.is_empty() {
            return Err(GsmError::NoSegments);
        }
        // Indices sorted by (seq, t, index): duplicates become neighbours.
        let mut sorted: Vec<usize> = (0..pairs.len()).collect();
        sorted.sort_by_key(|&i| (pairs[i], i));
        for w in sorted.windows(2) {
            if pairs[w[0]] == pairs[w[1]] {
                let (seq, t) = pairs[w[0]];
                return Err(GsmError::DuplicateSegment { seq, t, first: w[0], second: w[1] });
            }
        }
        let full = |r: &Range<usize>| short == ShortBatch::Keep || r.len() == batch_size;
        let (sequential, bounds) = match order {
            Order::Shuffled { .. } => {
                let bounds = chunks(0..pairs.len(), batch_size).filter(full).collect();
                (Vec::new(), bounds)
            }
            Order::Sequential => {
                let mut bounds = Vec::new();
                let mut start = 0;
                while start < sorted.len() {
                    let seq = pairs[sorted[start]].0;
                    let end = start + sorted[start..].iter().take_while(|&&i| pairs[i].0 == seq).count();
                    bounds.extend(chunks(start..end, batch_size).filter(full));
                    start = end;
                }
                (sorted, bounds)
            }
        };
        if bounds.is_empty() {
            return Err(GsmError::NoFullBatch { segments: pairs.len(), batch_size });
        }
        Ok(Sampler { order, batch_size, short, len: pairs.len(), sequential, bounds })
    }

    /// A GSM-on sampler: [`Sampler::new`] with [`Order::Shuffled`].
    pub fn shuffled(
        segments: impl IntoIterator<Item = (usize, usize)>,
        batch_size: usize,
        seed: u64,
        short: ShortBatch,
    ) -> Result<Self, GsmError> {
        Self::new(segments, batch_size, Order::Shuffled { seed }, short)
    }

    /// A GSM-off sampler: [`Sampler::new`] with [`Order::Sequential`].
    pub fn sequential(
        segments: impl IntoIterator<Item = (usize, usize)>,
        batch_size: usize,
        short: ShortBatch,
    ) -> Result<Self, GsmError> {
        Self::new(segments, batch_size, Order::Sequential, short)
    }

    /// The ordering this sampler was built with.
    pub fn order(&self) -> Order {
        self.order
    }

    /// The batch size B.
    pub fn batch_size(&self) -> usize {
        self.batch_size
    }

    /// The short-batch policy.
    pub fn short_batch(&self) -> ShortBatch {
        self.short
    }

    /// Number of segments in the training set.
    pub fn num_segments(&self) -> usize {
        self.len
    }

    /// Batches per epoch; the same for every epoch. Shuffled: ⌈N/B⌉ (keep) or ⌊N/B⌋
    /// (drop). Sequential: the sum over sequences of ⌈Nₛ/B⌉ (keep) or ⌊Nₛ/B⌋ (drop).
    pub fn batches_in_epoch(&self) -> usize {
        self.bounds.len()
    }

    /// Number of segments one epoch visits (less than [`Sampler::num_segments`] only under
    /// [`ShortBatch::Drop`]).
    pub fn segments_in_epoch(&self) -> usize {
        self.bounds.iter().map(|r| r.len()).sum()
    }

    /// The order and batches of epoch `epoch`: a pure function of the sampler and `epoch`
    /// (for [`Order::Shuffled`], of `(seed, epoch)`), so any epoch can be produced at any
    /// time, in any order, and comes out identical.
    pub fn epoch(&self, epoch: u64) -> Epoch<'_> {
        let order = match self.order {
            Order::Shuffled { seed } => {
                let mut v: Vec<usize> = (0..self.len).collect();
                let mut rng = for_epoch(seed, epoch);
                shuffle(&mut v, |n| rng.below_exact(n));
                v
            }
            Order::Sequential => self.sequential.clone(),
        };
        Epoch { number: epoch, order, bounds: &self.bounds }
    }

    /// The batches of epoch `epoch` from batch `from_batch` on, owned: what a run resumed
    /// after `from_batch` finished batches still has to do. `from_batch` equal to
    /// [`Sampler::batches_in_epoch`] gives nothing; beyond it is an error.
    pub fn remaining(&self, epoch: u64, from_batch: usize) -> Result<Vec<Vec<usize>>, GsmError> {
        let e = self.epoch(epoch);
        Ok(e.iter_from(from_batch)?.map(<[usize]>::to_vec).collect())
    }
}

/// `range` cut into consecutive pieces of `size`, the last one possibly shorter.
fn chunks(range: Range<usize>, size: usize) -> impl Iterator<Item = Range<usize>> {
    let end = range.end;
    range.step_by(size).map(move |s| s..(s + size).min(end))
}

/// One epoch: the visiting order of segment indices and its batches.
#[derive(Debug, Clone)]
pub struct Epoch<'a> {
    number: u64,
    order: Vec<usize>,
    bounds: &'a [Range<usize>],
}

impl<'a> Epoch<'a> {
    /// The epoch number this was produced for.
    pub fn number(&self) -> u64 {
        self.number
    }

    /// Number of batches.
    pub fn len(&self) -> usize {
        self.bounds.len()
    }

    /// Whether there is no batch (never true for an epoch of a [`Sampler`]).
    pub fn is_empty(&self) -> bool {
        self.bounds.is_empty()
    }

    /// Batch `k` (segment indices), or `None` past the end.
    pub fn batch(&self, k: usize) -> Option<&[usize]> {
        self.bounds.get(k).map(|r| &self.order[r.clone()])
    }

    /// All segment indices in visiting order, including any that a dropped short batch
    /// leaves out.
    pub fn order(&self) -> &[usize] {
        &self.order
    }

    /// All batches in order.
    pub fn iter(&self) -> Batches<'_> {
        Batches { order: &self.order, bounds: self.bounds.iter() }
    }

    /// The batches from batch `j` on (resume after `j` finished batches); `j` equal to
    /// [`Epoch::len`] gives nothing, beyond it is [`GsmError::BatchOutOfRange`].
    pub fn iter_from(&self, j: usize) -> Result<Batches<'_>, GsmError> {
        let rest = self.bounds.get(j..).ok_or(GsmError::BatchOutOfRange { batch: j, batches: self.len() })?;
        Ok(Batches { order: &self.order, bounds: rest.iter() })
    }
}

impl<'e> IntoIterator for &'e Epoch<'_> {
    type Item = &'e [usize];
    type IntoIter = Batches<'e>;
    fn into_iter(self) -> Batches<'e> {
        self.iter()
    }
}

/// Iterator over the batches of an [`Epoch`], each a slice of segment indices.
#[derive(Debug, Clone)]
pub struct Batches<'e> {
    order: &'e [usize],
    bounds: std::slice::Iter<'e, Range<usize>>,
}

impl<'e> Iterator for Batches<'e> {
    type Item = &'e [usize];
    fn next(&mut self) -> Option<&'e [usize]> {
        self.bounds.next().map(|r| &self.order[r.clone()])
    }
    fn size_hint(&self) -> (usize, Option<usize>) {
        self.bounds.size_hint()
    }
}

impl ExactSizeIterator for Batches<'_> {}
