//! The InfoNCE regularizer of SPEC §3.2 on the logits: the seeded host-side anchor
//! sampling, the loss and the closed-form per-pixel gradient `G_con`. The sampling depends
//! only on the labels, the configuration and the seed, never on the logits; the tensor math
//! is a composition of differentiable ops (keys are not detached here).

use std::collections::BTreeMap;

use advent_rng::SplitMix64;
use candle_core::{DType, Device, Result, Tensor};
use rayon::prelude::*;

use crate::{check_inputs, softmax_rows, DEN_FLOOR, NEG_BIG};

/// Settings of the InfoNCE regularizer (SPEC §3.2).
#[derive(Debug, Clone, PartialEq)]
pub struct ContrastConfig {
    /// Temperature τ of the similarities `e_a · e_k / τ` (SPEC default 0.1).
    pub tau: f64,
    /// M: at most this many anchors per class and image (SPEC default 64).
    pub anchors_per_class: usize,
    /// Label of pixels that are never anchors.
    pub ignore_index: u32,
    /// Seed of the anchor sampling; the same seed and labels give the same anchors.
    pub seed: u64,
}

impl Default for ContrastConfig {
    fn default() -> Self {
        Self { tau: 0.1, anchors_per_class: 64, ignore_index: 255, seed: 0 }
    }
}

/// The anchors sampled from one image: pixel `pixels[i]` (a flat index `y · W + x`) with
/// label `classes[i]`, grouped by ascending class and sorted by pixel within a class.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ImageAnchors {
    /// Flat pixel indices into the image's `H · W` pixels.
    pub pixels: Vec<u32>,
    /// The label of each anchor.
    pub classes: Vec<u32>,
}

/// The generator of one (seed, image, class) stream.
fn stream(seed: u64, image: usize, class: u32) -> SplitMix64 {
    let s = SplitMix64::from_state(seed).next_u64() ^ image as u64;
    SplitMix64::from_state(SplitMix64::from_state(s).next_u64() ^ u64::from(class))
}

/// The valid pixels of one image by class: `(class, pixels)` in ascending class order, the
/// pixels (flat indices) ascending within a class.
pub(crate) type ClassPixels = Vec<(u32, Vec<u32>)>;

/// Groups the pixels of each image by label, `labels` holding `b` images of `p` pixels;
/// pixels labelled `ignore` (when given) are left out. One entry per image, images in
/// parallel.
pub(crate) fn bucket_by_class(labels: &[u32], b: usize, p: usize, ignore: Option<u32>) -> Vec<ClassPixels> {
    (0..b).into_par_iter().map(|img| bucket_image(&labels[img * p..(img + 1) * p], ignore)).collect()
}

/// Labels below this are counted into a dense table; an image with a larger one takes an
/// ordered map instead (the same result).
const DENSE_LABELS: u32 = 1 << 12;

/// One image's [`ClassPixels`].
fn bucket_image(labels: &[u32], ignore: Option<u32>) -> ClassPixels {
    let kept = |y: &u32| Some(*y) != ignore;
    let Some(max) = labels.iter().copied().filter(kept).max() else { return Vec::new() };
    if max >= DENSE_LABELS {
        let mut by_class: BTreeMap<u32, Vec<u32>> = BTreeMap::new();
        for (i, &y) in labels.iter().enumerate().filter(|(_, y)| kept(y)) {
            by_class.entry(y).or_default().push(i as u32);
        }
        return by_class.into_iter().collect();
    }
    let mut counts = vec![0usize; max as usize + 1];
    for &y in labels.iter().filter(|y| kept(y)) {
        counts[y as usize] += 1;
    }
    let mut slot = vec![usize::MAX; counts.len()];
    let mut out: ClassPixels = Vec::new();
    for (class, &n) in counts.iter().enumerate().filter(|(_, &n)| n > 0) {
        slot[class] = out.len();
        out.push((class as u32, Vec::with_capacity(n)));
    }
    for (i, &y) in labels.iter().enumerate().filter(|(_, y)| kept(y)) {
        out[slot[y as usize]].1.push(i as u32);
    }
    out
}

/// Draws the anchors of every image from its class buckets: per class at most `m` pixels
/// without replacement (a partial Fisher–Yates shuffle driven by a SplitMix64 keyed by
/// `(seed, image, class)`, the drawn pixels then sorted); a class with at most `m` pixels
/// gives all of them. The buckets are not modified; images in parallel.
pub(crate) fn draw_anchors(buckets: &[ClassPixels], m: usize, seed: u64) -> Vec<ImageAnchors> {
    buckets
        .par_iter()
        .enumerate()
        .map(|(img, classes)| {
            let mut anchors = ImageAnchors::default();
            for (class, pix) in classes {
                let class = *class;
                if m >= pix.len() {
                    anchors.pixels.extend_from_slice(pix);
                    anchors.classes.extend(std::iter::repeat_n(class, pix.len()));
                    continue;
                }
                let mut pix = pix.clone();
                let mut rng = stream(seed, img, class);
                for i in 0..m {
                    let j = i + (rng.next_u64() % (pix.len() - i) as u64) as usize;
                    pix.swap(i, j);
                }
                pix.truncate(m);
                pix.sort_unstable();
                anchors.classes.extend(std::iter::repeat_n(class, m));
                anchors.pixels.extend(pix);
            }
            anchors
        })
        .collect()
}

/// Samples the anchors of SPEC §3.2 on the host: per image and class, at most
/// `cfg.anchors_per_class` of its valid pixels, without replacement (a partial Fisher–Yates
/// shuffle driven by a SplitMix64 keyed by `(seed, image, class)`); a class with at most M
/// pixels gives all of them. `target` (B, H, W) u32; one entry per image.
pub fn sample_anchors(target: &Tensor, cfg: &ContrastConfig) -> Result<Vec<ImageAnchors>> {
    if target.dtype() != DType::U32 {
        candle_core::bail!("sample_anchors: target must be u32, got {:?}", target.dtype());
    }
    let (b, h, w) = target.dims3()?;
    let labels = target.flatten_all()?.to_vec1::<u32>()?;
    let buckets = bucket_by_class(&labels, b, h * w, Some(cfg.ignore_index));
    Ok(draw_anchors(&buckets, cfg.anchors_per_class, cfg.seed))
}

/// Softmax of each row of `s` (n, n) over the entries where `mask` (u8, n × n) is set,
/// with the row max subtracted; rows with an empty mask are all zero.
fn masked_softmax(s: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let neg = Tensor::full(NEG_BIG, s.shape(), s.device())?.to_dtype(s.dtype())?;
    let sm = mask.where_cond(s, &neg)?;
    let m = sm.max_keepdim(1)?.detach();
    let e = (sm.broadcast_sub(&m)?.exp()? * mask.to_dtype(s.dtype())?)?;
    e.broadcast_div(&e.sum_keepdim(1)?.maximum(DEN_FLOOR)?)
}

/// Masked log-sum-exp of each row of `s` (n, n) over `mask`: (n,). An empty row gives a
/// finite junk value (about `NEG_BIG`) that callers multiply by 0.
fn masked_lse(s: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let neg = Tensor::full(NEG_BIG, s.shape(), s.device())?.to_dtype(s.dtype())?;
    let sm = mask.where_cond(s, &neg)?;
    let m = sm.max_keepdim(1)?.detach(); // (n, 1)
    let e = (sm.broadcast_sub(&m)?.exp()? * mask.to_dtype(s.dtype())?)?;
    (e.sum_keepdim(1)?.maximum(DEN_FLOOR)?.log()? + m)?.squeeze(1)
}

/// One image's anchor set, ready for tensor math.
struct ImageSet {
    /// Anchor pixel indices, u32 (n,).
    idx: Tensor,
    /// Anchor embeddings `e_a`, (n, C).
    e: Tensor,
    /// `U_a` mask, u8 (n, n).
    pos: Tensor,
    /// `U_a ∪ V_a` mask, u8 (n, n).
    all: Tensor,
    /// `[U_a ≠ ∅ and V_a ≠ ∅]`, dtype of the logits (n,).
    valid: Tensor,
    /// Number of anchors with a loss.
    n_valid: usize,
}

/// The per-image anchor sets with at least one anchor; the embeddings are the softmax of the
/// logits gathered at the anchors (no full-size softmax).
fn contrast_sets(logits: &Tensor, target: &Tensor, cfg: &ContrastConfig, what: &str) -> Result<Vec<(usize, ImageSet)>> {
    let (b, c, h, w) = check_inputs(logits, target, what)?;
    if cfg.tau <= 0.0 || !cfg.tau.is_finite() {
        candle_core::bail!("{what}: tau must be positive and finite, got {}", cfg.tau);
    }
    let dev = logits.device();
    let dt = logits.dtype();
    let p = h * w;
    let x = logits.reshape((b, c, p))?; // (B, C, P)
    let anchors = sample_anchors(target, cfg)?;
    let mut sets = Vec::new();
    for (img, a) in anchors.iter().enumerate() {
        let n = a.pixels.len();
        if n == 0 {
            continue;
        }
        let idx = Tensor::from_vec(a.pixels.clone(), n, dev)?;
        // The raw logits at the anchors, then their softmax: (C, n) → (n, C).
        let e = softmax_rows(&x.get(img)?.index_select(&idx, 1)?.t()?.contiguous()?)?;
        let lab = Tensor::from_vec(a.classes.clone(), n, dev)?;
        let ar = Tensor::arange(0u32, n as u32, dev)?;
        let not_self = ar.unsqueeze(1)?.broadcast_ne(&ar.unsqueeze(0)?)?; // (n, n)
        let same = lab.unsqueeze(1)?.broadcast_eq(&lab.unsqueeze(0)?)?;
        let pos = (same * &not_self)?;
        let all = not_self;
        let counts: Vec<usize> = a.classes.iter().map(|&k| a.classes.iter().filter(|&&j| j == k).count()).collect();
        let valid_host: Vec<f64> = counts.iter().map(|&k| if k > 1 && k < n { 1.0 } else { 0.0 }).collect();
        let n_valid = valid_host.iter().filter(|&&v| v > 0.0).count();
        let valid = Tensor::from_vec(valid_host, n, dev)?.to_dtype(dt)?;
        sets.push((img, ImageSet { idx, e, pos, all, valid, n_valid }));
    }
    Ok(sets)
}

/// The InfoNCE loss of SPEC §3.2, a scalar: the mean of
/// `ℓ_a = −log(Σ_{u∈U_a} exp(e_a·e_u/τ) / Σ_{k∈U_a∪V_a} exp(e_a·e_k/τ))` over the sampled
/// anchors that have a loss (non-empty `U_a` and `V_a`), computed as a difference of
/// masked log-sum-exps. 0 when no anchor has a loss (then it is a constant, with zero
/// gradient). Differentiable with respect to `logits` through anchors and keys alike.
pub fn info_nce_loss(logits: &Tensor, target: &Tensor, cfg: &ContrastConfig) -> Result<Tensor> {
    let sets = contrast_sets(logits, target, cfg, "info_nce_loss")?;
    let mut total = Tensor::zeros((), logits.dtype(), logits.device())?;
    let mut count = 0usize;
    for (_, set) in &sets {
        let s = (set.e.matmul(&set.e.t()?)? / cfg.tau)?; // (n, n)
        let l = (masked_lse(&s, &set.all)? - masked_lse(&s, &set.pos)?)?; // (n,)
        total = (total + (l * &set.valid)?.sum_all()?)?;
        count += set.n_valid;
    }
    total / count.max(1) as f64
}

/// The per-pixel InfoNCE gradient `G_con` of SPEC §3.2, of the shape of `logits`: at each
/// anchor pixel with a loss `∂ℓ_a/∂x_a = e_a ⊙ (h_a − e_a·h_a)` with keys held constant,
/// `h_a = (1/τ)(Σ_k w^B_k e_k − Σ_u w^A_u e_u)`; 0 at every other pixel. Not divided by the
/// number of anchors. Built from differentiable ops (the per-anchor rows are placed with
/// `index_add`), the keys not detached.
pub fn info_nce_grad(logits: &Tensor, target: &Tensor, cfg: &ContrastConfig) -> Result<Tensor> {
    let (b, c, h, w) = check_inputs(logits, target, "info_nce_grad")?;
    let sets = contrast_sets(logits, target, cfg, "info_nce_grad")?;
    let dev: &Device = logits.device();
    let dt = logits.dtype();
    let p = h * w;
    let mut per_image: Vec<Tensor> = Vec::with_capacity(b);
    let mut sets = sets.into_iter().peekable();
    for img in 0..b {
        let zeros = Tensor::zeros((p, c), dt, dev)?;
        match sets.next_if(|(i, _)| *i == img) {
            None => per_image.push(zeros),
            Some((_, set)) => {
                let s = (set.e.matmul(&set.e.t()?)? / cfg.tau)?; // (n, n)
                let wa = masked_softmax(&s, &set.pos)?;
                let wb = masked_softmax(&s, &set.all)?;
                let hh = ((wb - wa)?.matmul(&set.e)? / cfg.tau)?; // (n, C)
                let eh = (&set.e * &hh)?.sum_keepdim(1)?; // (n, 1)
                let ga = (&set.e * hh.broadcast_sub(&eh)?)?.broadcast_mul(&set.valid.unsqueeze(1)?)?; // (n, C)
                per_image.push(zeros.index_add(&set.idx, &ga, 0)?); // (P, C)
            }
        }
    }
    Tensor::stack(&per_image, 0)?.transpose(1, 2)?.reshape((b, c, h, w)) // (B, P, C) → (B, C, H, W)
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use advent_rng::SplitMix64;

    use super::{bucket_by_class, ClassPixels};

    /// The grouping by the definition: an ordered map of label to pixels, image by image.
    fn reference(labels: &[u32], b: usize, p: usize, ignore: Option<u32>) -> Vec<ClassPixels> {
        (0..b)
            .map(|img| {
                let mut m: BTreeMap<u32, Vec<u32>> = BTreeMap::new();
                for (i, &y) in labels[img * p..(img + 1) * p].iter().enumerate() {
                    if Some(y) != ignore {
                        m.entry(y).or_default().push(i as u32);
                    }
                }
                m.into_iter().collect()
            })
            .collect()
    }

    /// Dense and sparse labels, with and without an ignore label, and an image that is all
    /// ignored, against [`reference`].
    #[test]
    fn buckets_match_the_definition() {
        let (b, p) = (4, 300);
        let mut rng = SplitMix64::from_state(7);
        for (range, big) in [(5u64, 0u32), (40, 0), (5, 100_000)] {
            let mut labels: Vec<u32> = (0..b * p)
                .map(|i| {
                    let y = (rng.next_u64() % range) as u32;
                    // A few very large labels in image 2 (the sparse path there only).
                    if big > 0 && i / p == 2 && y == 0 {
                        big
                    } else {
                        y
                    }
                })
                .collect();
            labels[3 * p..].fill(3); // image 3: one label only
            for ignore in [None, Some(3), Some(255)] {
                let got = bucket_by_class(&labels, b, p, ignore);
                assert_eq!(got, reference(&labels, b, p, ignore), "range {range}, big {big}, ignore {ignore:?}");
            }
            assert!(bucket_by_class(&labels, b, p, Some(3))[3].is_empty());
        }
    }
}
