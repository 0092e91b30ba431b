//! The confusion matrix over a split: counts of (ground truth, prediction) pairs, and the
//! per-class TP/FP/FN they give. Accumulation is branch-light and vectorised where it can
//! be (see [`ConfusionMatrix::accumulate`]); a frame with a bad value leaves the matrix
//! unchanged. This module must not compute scores (that is `scores.rs`) nor know of
//! tensors.

use crate::MetricsError;

/// Largest supported number of classes (a tally of (C + 2)(C + 1) cells is made per call).
const MAX_CLASSES: usize = 1024;

/// Independent tallies per pass: consecutive pixels of the same class would otherwise
/// increment the same counter back to back and wait on each other's stores.
const LANES: usize = 4;

/// Side of the fixed tally used up to 30 classes (C + 2 rows must fit).
const SMALL: usize = 32;

/// Pixels per index pass.
const CHUNK: usize = 1024;

/// Pixels per pass, so that a lane's `u32` counters cannot overflow.
const BLOCK: usize = 1 << 30;

mod sealed {
    pub trait Sealed {}
    impl Sealed for u8 {}
    impl Sealed for u16 {}
    impl Sealed for u32 {}
}

/// A label type a prediction or ground-truth map may hold: `u8`, `u16` or `u32`.
pub trait Label: Copy + sealed::Sealed {
    /// The label widened to `u32`.
    fn to_u32(self) -> u32;
    /// The slice as bytes if the type is `u8` (which takes a faster, byte-wide path).
    #[doc(hidden)]
    #[inline(always)]
    fn as_bytes(_: &[Self]) -> Option<&[u8]> {
        None
    }
}

impl Label for u8 {
    #[inline(always)]
    fn to_u32(self) -> u32 {
        u32::from(self)
    }
    #[inline(always)]
    fn as_bytes(s: &[u8]) -> Option<&[u8]> {
        Some(s)
    }
}

impl Label for u16 {
    #[inline(always)]
    fn to_u32(self) -> u32 {
        u32::from(self)
    }
}

impl Label for u32 {
    #[inline(always)]
    fn to_u32(self) -> u32 {
        self
    }
}

/// TP, FP and FN of one class.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ClassCounts {
    /// Pixels of the class predicted as the class.
    pub tp: u64,
    /// Pixels of another class predicted as the class.
    pub fp: u64,
    /// Pixels of the class predicted as another class.
    pub fn_: u64,
}

/// Counts of (ground truth, prediction) over all valid pixels, `C × C`, row = ground truth.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfusionMatrix {
    num_classes: usize,
    /// Row-major: `counts[gt * C + pred]`.
    counts: Vec<u64>,
}

impl ConfusionMatrix {
    /// An empty matrix for `num_classes` classes (1..=1024).
    pub fn new(num_classes: usize) -> Result<Self, MetricsError> {
        if num_classes == 0 || num_classes > MAX_CLASSES {
            return Err(MetricsError::BadClassCount(num_classes));
        }
        Ok(ConfusionMatrix { num_classes, counts: vec![0; num_classes * num_classes] })
    }

    /// A matrix from its row-major counts (`counts[gt * C + pred]`), e.g. one saved earlier.
    pub fn from_counts(num_classes: usize, counts: Vec<u64>) -> Result<Self, MetricsError> {
        let mut m = Self::new(num_classes)?;
        if counts.len() != m.counts.len() {
            return Err(MetricsError::BadCountLength { num_classes, expected: m.counts.len(), got: counts.len() });
        }
        m.counts = counts;
        Ok(m)
    }

    /// Number of classes C.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// The row-major counts, `counts[gt * C + pred]`.
    pub fn counts(&self) -> &[u64] {
        &self.counts
    }

    /// Pixels of ground-truth class `gt` predicted as `pred` (both `< C`, else panics).
    pub fn get(&self, gt: usize, pred: usize) -> u64 {
        assert!(gt < self.num_classes && pred < self.num_classes, "({gt}, {pred}) outside {0}×{0}", self.num_classes);
        self.counts[gt * self.num_classes + pred]
    }

    /// All valid pixels counted so far.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// TP, FP and FN of every class.
    pub fn class_counts(&self) -> Vec<ClassCounts> {
        let c = self.num_classes;
        let mut out = vec![ClassCounts::default(); c];
        for g in 0..c {
            for p in 0..c {
                let n = self.counts[g * c + p];
                if g == p {
                    out[g].tp += n;
                } else {
                    out[g].fn_ += n;
                    out[p].fp += n;
                }
            }
        }
        out
    }

    /// Adds another matrix's counts (same class count) to this one.
    pub fn merge(&mut self, other: &ConfusionMatrix) -> Result<(), MetricsError> {
        if other.num_classes != self.num_classes {
            return Err(MetricsError::ClassCountMismatch {
                what: "the merged matrix".into(),
                got: other.num_classes,
                expected: self.num_classes,
            });
        }
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        Ok(())
    }

    /// Adds one prediction/ground-truth pair of label maps (same length; for a frame,
    /// row-major pixels). Pixels whose ground truth equals `ignore_index` are left out,
    /// whatever their prediction (so a prediction masked with the ignore value there is
    /// fine); pass a value no label takes (`u32::MAX`) to ignore nothing. `ignore_index`
    /// may also be a class index, which then is never ground truth.
    ///
    /// Any other ground truth `≥ C`, or a prediction `≥ C` at a counted pixel, is an error
    /// naming the value and the flat position of the first such pixel; the matrix is then
    /// left as it was.
    pub fn accumulate<P: Label, G: Label>(
        &mut self,
        pred: &[P],
        gt: &[G],
        ignore_index: u32,
    ) -> Result<(), MetricsError> {
        if pred.len() != gt.len() {
            return Err(MetricsError::LengthMismatch { pred: pred.len(), gt: gt.len() });
        }
        let c = self.num_classes;
        // A tally has C + 2 rows (the classes, "ground truth out of range", "ignored") and
        // C + 1 columns (the classes, "prediction out of range") in rows of `w ≥ C + 1`, so
        // every pixel lands in a cell with no branch and the checks happen once per frame,
        // on the tally. Two passes per chunk of pixels: the cell indices (straight-line
        // arithmetic the compiler vectorises), then the increments. Up to 30 classes the
        // increments go to four interleaved 32×32 `u32` tallies (consecutive pixels of one
        // class would otherwise wait on each other's stores) whose indices the compiler
        // can prove in bounds; beyond, to one `u64` tally.
        let (w, mut tally) = if c + 2 <= SMALL {
            let mut lanes = Box::new([[0u32; SMALL * SMALL]; LANES]);
            let mut tally = vec![0u64; SMALL * SMALL];
            for (pb, gb) in pred.chunks(BLOCK).zip(gt.chunks(BLOCK)) {
                if let (Some(pb), Some(gb)) = (P::as_bytes(pb), G::as_bytes(gb)) {
                    let mut idx = [0u16; CHUNK];
                    for (pc, gc) in pb.chunks(CHUNK).zip(gb.chunks(CHUNK)) {
                        let idx = &mut idx[..pc.len()];
                        indices_u8(pc, gc, c as u8, ignore_index, idx);
                        increment(&mut lanes, idx);
                    }
                } else {
                    let mut idx = [0u32; CHUNK];
                    for (pc, gc) in pb.chunks(CHUNK).zip(gb.chunks(CHUNK)) {
                        let idx = &mut idx[..pc.len()];
                        indices(pc, gc, c as u32, ignore_index, SMALL as u32, idx);
                        increment(&mut lanes, idx);
                    }
                }
                for lane in lanes.iter_mut() {
                    for (t, l) in tally.iter_mut().zip(lane.iter_mut()) {
                        *t += u64::from(*l);
                        *l = 0;
                    }
                }
            }
            (SMALL, tally)
        } else {
            let w = c + 1;
            let mut tally = vec![0u64; (c + 2) * w];
            let mut idx = [0u32; CHUNK];
            for (pc, gc) in pred.chunks(CHUNK).zip(gt.chunks(CHUNK)) {
                let idx = &mut idx[..pc.len()];
                indices(pc, gc, c as u32, ignore_index, w as u32, idx);
                for &i in idx.iter() {
                    tally[i as usize] += 1;
                }
            }
            (w, tally)
        };
        let pred_bad = (0..=c).any(|g| tally[g * w + c] != 0);
        let gt_bad = tally[c * w..c * w + c + 1].iter().any(|&n| n != 0);
        if pred_bad || gt_bad {
            return Err(first_bad(pred, gt, c, ignore_index));
        }
        for g in 0..c {
            for (dst, src) in self.counts[g * c..(g + 1) * c].iter_mut().zip(&mut tally[g * w..g * w + c]) {
                *dst += *src;
            }
        }
        Ok(())
    }
}

/// Adds one to each cell of `idx` (a chunk's indices into the 32×32 tally), pixel i into
/// lane i mod 4. The mask proves the index in bounds, so there is no check per pixel.
#[inline(always)]
fn increment<I: Copy + Into<u32>>(lanes: &mut [[u32; SMALL * SMALL]; LANES], idx: &[I]) {
    const MASK: usize = SMALL * SMALL - 1;
    let [l0, l1, l2, l3] = lanes;
    let quads = idx.chunks_exact(LANES);
    for &i in quads.remainder() {
        l0[i.into() as usize & MASK] += 1;
    }
    for q in quads {
        l0[q[0].into() as usize & MASK] += 1;
        l1[q[1].into() as usize & MASK] += 1;
        l2[q[2].into() as usize & MASK] += 1;
        l3[q[3].into() as usize & MASK] += 1;
    }
}

/// [`indices`] for byte labels and the 32×32 tally (`c ≤ 30`), computed byte-wide:
/// `row · 32 + col` fits a `u16`. An ignore index above 255 matches no byte.
#[inline(always)]
fn indices_u8(pred: &[u8], gt: &[u8], c: u8, ignore: u32, out: &mut [u16]) {
    let has_ignore = ignore <= 255;
    let ignore = ignore as u8;
    for ((o, &g), &p) in out.iter_mut().zip(gt).zip(pred) {
        let row = if (g == ignore) & has_ignore { c + 1 } else { g.min(c) };
        *o = u16::from(row) << 5 | u16::from(p.min(c));
    }
}

/// The tally cells of a chunk of pixels: row `C + 1` if the ground truth is ignored, else
/// row `min(gt, C)`; column `min(pred, C)`; rows `w` long. In `u32` throughout, with no
/// branch, so that it vectorises.
#[inline(always)]
fn indices<P: Label, G: Label>(pred: &[P], gt: &[G], c: u32, ignore: u32, w: u32, out: &mut [u32]) {
    for ((o, &g), &p) in out.iter_mut().zip(gt).zip(pred) {
        let (g, p) = (g.to_u32(), p.to_u32());
        let row = if g == ignore { c + 1 } else { g.min(c) };
        *o = row * w + p.min(c);
    }
}

/// The error for the first offending pixel (the slow path, taken only for a bad frame).
fn first_bad<P: Label, G: Label>(pred: &[P], gt: &[G], c: usize, ignore_index: u32) -> MetricsError {
    for (index, (p, g)) in pred.iter().zip(gt).enumerate() {
        let (p, g) = (p.to_u32() as usize, g.to_u32() as usize);
        if g == ignore_index as usize {
            continue;
        }
        if g >= c {
            return MetricsError::GtOutOfRange { value: g, index, num_classes: c, ignore_index };
        }
        if p >= c {
            return MetricsError::PredOutOfRange { value: p, index, num_classes: c };
        }
    }
    unreachable!("the tally saw a bad pixel that the scan did not find")
}
