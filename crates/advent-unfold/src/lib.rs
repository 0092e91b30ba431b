//! The two unfolded regularizers of SPEC §3 written on the logits — the image-level
//! Bhattacharyya distance (§3.1) and the inter-class InfoNCE (§3.2) — with their closed-form
//! per-pixel gradients `G_BD` and `G_con`. Every formula is a composition of candle's
//! differentiable tensor ops, so training can back-propagate *through* the gradients; the
//! only host work is InfoNCE's anchor sampling, which is index selection from the labels.
//!
//! The K-layer unfolding and the vanilla regularizers come later. This crate knows nothing
//! of data, models or training: it takes logits `(B, C, H, W)` (f32 or f64) and labels
//! `(B, H, W)` (u32) and returns tensors.

use candle_core::{DType, Device, Result, Tensor};

/// Floor under `BC` before the logarithm and the division of §3.1.
const BC_FLOOR: f64 = 1e-12;
/// Floor under `P_X(c)` before its square root. With a softmax `P_X(c) > 0` mathematically,
/// but `exp` underflows to exactly 0 for logits far apart (×1000), and `1/sqrt(0)` would
/// turn `0 · ∞` into NaN. Representable in f32 (normal minimum ≈ 1.2e-38).
const PX_FLOOR: f64 = 1e-30;
/// The "minus infinity" that masked-out similarities are replaced by before a log-sum-exp.
const NEG_BIG: f64 = -1e30;
/// Floor under a masked softmax denominator (0 only for an empty mask, whose row is zero).
const DEN_FLOOR: f64 = 1e-30;

/// Softmax over dim 1, `exp(x − max) / Σ exp(x − max)`. The max is detached: the softmax
/// does not depend on it, and leaving it out of the graph avoids candle's tie-splitting
/// gradient of `max`.
fn softmax_dim1(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(1)?.detach();
    let e = x.broadcast_sub(&m)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(1)?)
}

/// Checks the shapes and dtypes of `logits` (B, C, H, W) and `target` (B, H, W).
fn check_inputs(logits: &Tensor, target: &Tensor, what: &str) -> Result<(usize, usize, usize, usize)> {
    let (b, c, h, w) = logits.dims4()?;
    if !matches!(logits.dtype(), DType::F32 | DType::F64) {
        candle_core::bail!("{what}: logits must be f32 or f64, got {:?}", logits.dtype());
    }
    if target.dtype() != DType::U32 {
        candle_core::bail!("{what}: target must be u32, got {:?}", target.dtype());
    }
    if target.dims() != [b, h, w] {
        candle_core::bail!(
            "{what}: target shape {:?}, want {:?} for logits {:?}",
            target.dims(),
            [b, h, w],
            logits.dims()
        );
    }
    Ok((b, c, h, w))
}

/// The quantities of §3.1 shared by the loss and the gradient, all of dtype of the logits.
struct BdParts {
    /// `s`, (B, C, P).
    s: Tensor,
    /// `m_p`, (B, 1, P).
    mask: Tensor,
    /// `sqrt(max(P_X, PX_FLOOR))`, (B, C).
    sqrt_px: Tensor,
    /// `sqrt(P_Y)`, (B, C).
    sqrt_py: Tensor,
    /// `BC`, (B,).
    bc: Tensor,
    /// `[N_b > 0]`, (B,).
    valid: Tensor,
}

fn bd_parts(logits: &Tensor, target: &Tensor, ignore_index: u32, what: &str) -> Result<BdParts> {
    let (b, c, h, w) = check_inputs(logits, target, what)?;
    let dt = logits.dtype();
    let dev = logits.device();
    let p = h * w;
    let x = logits.reshape((b, c, p))?; // (B, C, P)
    let s = softmax_dim1(&x)?;
    let t = target.reshape((b, 1, p))?; // (B, 1, P)
    let mask = t.ne(ignore_index)?.to_dtype(dt)?; // (B, 1, P)
                                                  // [y_p = c], (B, C, P); labels ≥ C that are not ignored count in N_b but in no class.
    let classes = Tensor::arange(0u32, c as u32, dev)?.reshape((1, c, 1))?;
    let onehot = t.broadcast_eq(&classes)?.to_dtype(dt)?;
    let n = mask.sum(2)?; // (B, 1)
    let valid = n.gt(0.0)?.to_dtype(dt)?.squeeze(1)?; // (B,)
    let n_safe = n.maximum(1.0)?;
    let px = s.broadcast_mul(&mask)?.sum(2)?.broadcast_div(&n_safe)?; // (B, C)
    let py = onehot.broadcast_mul(&mask)?.sum(2)?.broadcast_div(&n_safe)?; // (B, C)
    let sqrt_px = px.maximum(PX_FLOOR)?.sqrt()?;
    let sqrt_py = py.sqrt()?; // P_Y is data, no gradient flows into it
    let bc = (&sqrt_px * &sqrt_py)?.sum(1)?; // (B,)
    Ok(BdParts { s, mask, sqrt_px, sqrt_py, bc, valid })
}

/// The Bhattacharyya loss of SPEC §3.1, a scalar: `mean_b −ln(max(BC^b, 1e-12))` over the
/// images with at least one valid pixel (`target != ignore_index`); 0 when there is none.
///
/// `logits` (B, C, H, W) f32 or f64, `target` (B, H, W) u32 with labels in `0..C` or
/// `ignore_index`. Differentiable with respect to `logits`.
pub fn bd_loss(logits: &Tensor, target: &Tensor, ignore_index: u32) -> Result<Tensor> {
    let parts = bd_parts(logits, target, ignore_index, "bd_loss")?;
    let per_image = parts.bc.maximum(BC_FLOOR)?.log()?.neg()?; // (B,)
    let count = parts.valid.sum_all()?.maximum(1.0)?;
    (per_image * &parts.valid)?.sum_all()?.div(&count)
}

/// The per-pixel Bhattacharyya gradient `G_BD` of SPEC §3.1, of the shape of `logits`:
/// `G_BD[b,c,p] = m_p · s_{p,c} · (g_c − Σ_{c'} s_{p,c'} g_{c'})` with
/// `g_c = −sqrt(P_Y(c)) / (2 · BC · sqrt(P_X(c)))`.
///
/// It equals `B′ · N_b · ∂bd_loss/∂x` on every image with `N_b > 0` (`B′` the number of such
/// images) and is 0 on ignored pixels and on images with no valid pixel. `BC` is floored at
/// 1e-12 and `P_X(c)` at 1e-30 (reached only when `exp` underflows). Built from
/// differentiable ops.
pub fn bd_grad(logits: &Tensor, target: &Tensor, ignore_index: u32) -> Result<Tensor> {
    let parts = bd_parts(logits, target, ignore_index, "bd_grad")?;
    let bc = parts.bc.maximum(BC_FLOOR)?.unsqueeze(1)?; // (B, 1)
    let g = (parts.sqrt_py.broadcast_div(&(parts.sqrt_px.broadcast_mul(&bc)? * 2.0)?)?).neg()?; // (B, C)
    let g = g.unsqueeze(2)?; // (B, C, 1)
    let sg = parts.s.broadcast_mul(&g)?.sum_keepdim(1)?; // (B, 1, P)
    let inner = g.broadcast_sub(&sg)?; // (B, C, P)
    let out = (&parts.s * inner)?.broadcast_mul(&parts.mask)?;
    out.reshape(logits.shape())
}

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

/// One SplitMix64 step.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The RNG state for one (seed, image, class) stream.
fn stream(seed: u64, image: usize, class: u32) -> u64 {
    let mut s = seed;
    let mut s = splitmix64(&mut s) ^ image as u64;
    splitmix64(&mut s) ^ u64::from(class)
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
    let p = h * w;
    let mut out = Vec::with_capacity(b);
    for img in 0..b {
        let lab = &labels[img * p..(img + 1) * p];
        let mut by_class: std::collections::BTreeMap<u32, Vec<u32>> = std::collections::BTreeMap::new();
        for (i, &y) in lab.iter().enumerate() {
            if y != cfg.ignore_index {
                by_class.entry(y).or_default().push(i as u32);
            }
        }
        let mut anchors = ImageAnchors::default();
        for (class, mut pix) in by_class {
            let m = cfg.anchors_per_class.min(pix.len());
            if m < pix.len() {
                let mut state = stream(cfg.seed, img, class);
                for i in 0..m {
                    let j = i + (splitmix64(&mut state) % (pix.len() - i) as u64) as usize;
                    pix.swap(i, j);
                }
                pix.truncate(m);
                pix.sort_unstable();
            }
            anchors.classes.extend(std::iter::repeat_n(class, pix.len()));
            anchors.pixels.extend(pix);
        }
        out.push(anchors);
    }
    Ok(out)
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

/// Embeddings (B, P, C) and the per-image anchor sets with at least one anchor.
fn contrast_sets(logits: &Tensor, target: &Tensor, cfg: &ContrastConfig, what: &str) -> Result<Vec<(usize, ImageSet)>> {
    let (b, c, h, w) = check_inputs(logits, target, what)?;
    if cfg.tau <= 0.0 || !cfg.tau.is_finite() {
        candle_core::bail!("{what}: tau must be positive and finite, got {}", cfg.tau);
    }
    let dev = logits.device();
    let dt = logits.dtype();
    let p = h * w;
    let emb = softmax_dim1(&logits.reshape((b, c, p))?)?.transpose(1, 2)?.contiguous()?; // (B, P, C)
    let anchors = sample_anchors(target, cfg)?;
    let mut sets = Vec::new();
    for (img, a) in anchors.iter().enumerate() {
        let n = a.pixels.len();
        if n == 0 {
            continue;
        }
        let idx = Tensor::from_vec(a.pixels.clone(), n, dev)?;
        let e = emb.get(img)?.index_select(&idx, 0)?; // (n, C)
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
