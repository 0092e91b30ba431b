//! The K-layer unfolding of SPEC §3.3 (paper Algorithm 1, eq. 4) and the vanilla
//! regularizers (VRs) of the ablation.
//!
//! `x⁽ᵏ⁾ = x⁽ᵏ⁻¹⁾ − η_k (α_k G_BD(x⁽ᵏ⁻¹⁾, ŷ) + γ_k G_con(x⁽ᵏ⁻¹⁾, ŷ))`, output `x⁽⁰⁾ + x⁽ᴷ⁾`.
//! Each layer computes exactly the `G_BD` of [`crate::bd_grad`] and the `G_con` of
//! [`crate::info_nce_grad`] (the tests hold it to them), but fused for speed: `P_Y` and the
//! class buckets of the labels computed once per call, the anchors of the whole batch
//! gathered in one pass over the raw logits (the softmax is taken at the anchors only), and
//! `G_con` added straight into the layer's output. On CPU tensors in f32 or f64 all K layers
//! are one op (`crate::cpu::op`) with a hand-written backward that runs the upstream gradient
//! back through the layers in one buffer: the kernels of `crate::cpu::bd` for
//! `x − ηα G_BD(x)`, the block kernel of `crate::cpu::nce` for the InfoNCE attention (the
//! small products of `crate::cpu::mm` for the similarities, one host pass for both masked
//! softmaxes), and host loops for the anchors' softmax and `G_con`. One op matters because
//! candle's backward makes a zeroed tensor and an addition for every full-size node. Elsewhere
//! ([`Unfolding::forward_portable`]) everything is candle ops, layer by layer: one softmax
//! per layer for `G_BD`, the anchors gathered with `index_select` and scattered with
//! `index_add`, and the `U_a` softmaxes done per class block rather than on the full
//! anchor-by-anchor matrix.
//!
//! Invariants: the labels ŷ (ground truth, or `argmax_C x⁽⁰⁾` in label-free mode) are fixed
//! for the whole call; the anchors of layer k depend only on ŷ, the configuration and
//! `(seed, k)` — never on the logits beyond ŷ. Everything from the logits and the learnable
//! scalars to the output is differentiable (tensor ops, or kernels with their own backward).
//! This module reads no ground truth in [`RegLabels::Predicted`] mode, and knows nothing of
//! models or training.

use std::sync::Arc;

use candle_core::{DType, Result, Tensor, Var};
use candle_nn::{Init, VarBuilder};

use advent_rng::splitmix64;

use crate::contrast::{bucket_by_class, draw_anchors, ClassPixels, ImageAnchors};
use crate::cpu::bd::BdLabels;
use crate::cpu::fast;
use crate::cpu::nce::ImageRuns;
use crate::cpu::op::{Buffers, LayerAnchors, UnfoldOp};
use crate::{bd_loss, check_inputs, check_logits, info_nce_loss, softmax_dim1, softmax_rows, spread_c, ContrastConfig};
use crate::{BC_FLOOR, NEG_BIG, PX_FLOOR};

/// Settings of the unfolding (SPEC §3.3): the number of layers and the initial values of
/// the learnable scalars, shared by every layer, plus the InfoNCE settings.
#[derive(Debug, Clone, PartialEq)]
pub struct UnfoldConfig {
    /// K, the number of unfolded layers (≥ 1; the paper uses 2 and 5).
    pub layers: usize,
    /// Initial α_k, the weight of `G_BD` (SPEC default 1).
    pub alpha: f64,
    /// Initial γ_k, the weight of `G_con` (SPEC default 1).
    pub gamma: f64,
    /// Initial η_k, the step size (SPEC default 0.1).
    pub eta: f64,
    /// τ, M, the ignore index (also the one `G_BD` uses in [`RegLabels::Truth`] mode) and a
    /// base seed that [`layer_seed`] mixes with the per-call seed.
    pub contrast: ContrastConfig,
}

impl Default for UnfoldConfig {
    fn default() -> Self {
        Self { layers: 5, alpha: 1.0, gamma: 1.0, eta: 0.1, contrast: ContrastConfig::default() }
    }
}

/// Checks τ (positive, finite) and that the named initial values are finite.
fn check_values(what: &str, values: &[(&str, f64)], contrast: &ContrastConfig) -> Result<()> {
    for &(name, v) in values {
        if !v.is_finite() {
            candle_core::bail!("{what}: {name} must be finite, got {v}");
        }
    }
    if contrast.tau <= 0.0 || !contrast.tau.is_finite() {
        candle_core::bail!("{what}: contrast.tau must be positive and finite, got {}", contrast.tau);
    }
    Ok(())
}

/// The labels ŷ the regularizers see inside the unfolding (SPEC §3.3).
#[derive(Debug, Clone, Copy)]
pub enum RegLabels<'a> {
    /// The ground truth, (B, H, W) u32, with `contrast.ignore_index` marking pixels that
    /// take no part. Training, and the explicit "oracle" evaluation.
    Truth(&'a Tensor),
    /// Label-free: `ŷ = argmax_C x⁽⁰⁾`, computed once from the input logits and reused at
    /// every layer, with every pixel valid. The default at evaluation and prediction.
    Predicted,
}

/// The seed of the anchor sampling of layer `layer` (0-based) for a call with `seed` and a
/// configuration whose `contrast.seed` is `base`: a SplitMix64 chain over the three, so
/// different layers, calls and bases draw independent anchors. [`vrs_penalty`] uses
/// `layer_seed(base, seed, 0)`.
pub fn layer_seed(base: u64, seed: u64, layer: usize) -> u64 {
    splitmix64(splitmix64(splitmix64(base) ^ seed) ^ layer as u64)
}

/// The K-layer unfolding of SPEC §3.3 with its learnable scalars.
///
/// The scalars are rank-0 tensors (shape `()`), three per layer, named `"{k}.alpha"`,
/// `"{k}.gamma"` and `"{k}.eta"` for `k in 0..K` under the caller's prefix (e.g.
/// `vb.pp("unfold")`), initialised to the config's values (`Init::Const`). They are used in
/// the dtype of the logits (converted, differentiably, when the VarBuilder's dtype differs).
#[derive(Debug, Clone)]
pub struct Unfolding {
    cfg: UnfoldConfig,
    /// `[α_k, γ_k, η_k]` per layer, each of shape `()`.
    params: Vec<[Tensor; 3]>,
    /// The full names of the scalars, `"{prefix}.{k}.alpha"` and so on, in the same order.
    names: Vec<[String; 3]>,
    /// Buffers of the CPU op's layer outputs, from one call to the next (shared by clones).
    buffers: Arc<Buffers>,
}

/// Names of the three scalars of a layer, in the order of [`Unfolding::scalars`].
const SCALAR_NAMES: [&str; 3] = ["alpha", "gamma", "eta"];

impl Unfolding {
    /// Creates (or loads) the `3 · K` scalars through `vb`. Fails on `layers == 0`, on a
    /// non-finite initial value and on a non-positive τ.
    pub fn new(cfg: &UnfoldConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.layers == 0 {
            candle_core::bail!("Unfolding::new: layers must be at least 1, got 0");
        }
        check_values("Unfolding::new", &[("alpha", cfg.alpha), ("gamma", cfg.gamma), ("eta", cfg.eta)], &cfg.contrast)?;
        let init = [cfg.alpha, cfg.gamma, cfg.eta];
        let mut params = Vec::with_capacity(cfg.layers);
        let mut names = Vec::with_capacity(cfg.layers);
        for k in 0..cfg.layers {
            let vk = vb.pp(k);
            let get = |i: usize| vk.get_with_hints((), SCALAR_NAMES[i], Init::Const(init[i]));
            params.push([get(0)?, get(1)?, get(2)?]);
            let full = |i: usize| {
                let prefix = vk.prefix();
                if prefix.is_empty() {
                    SCALAR_NAMES[i].to_string()
                } else {
                    format!("{prefix}.{}", SCALAR_NAMES[i])
                }
            };
            names.push([full(0), full(1), full(2)]);
        }
        Ok(Self { cfg: cfg.clone(), params, names, buffers: Arc::default() })
    }

    /// The configuration the unfolding was built with.
    pub fn config(&self) -> &UnfoldConfig {
        &self.cfg
    }

    /// K, the number of layers.
    pub fn layers(&self) -> usize {
        self.params.len()
    }

    /// The unfolded output `x⁽⁰⁾ + x⁽ᴷ⁾` for `logits` (B, C, H, W) f32 or f64, of the same
    /// shape and dtype; differentiable with respect to the logits and the scalars.
    ///
    /// `labels` chooses ŷ ([`RegLabels`]); in `Truth` mode the target must be (B, H, W) u32.
    /// `seed` keys the anchor sampling: layer k draws with
    /// [`layer_seed`]`(cfg.contrast.seed, seed, k)`, so the same seed, labels and config give
    /// the same output, and a trainer passes a fresh seed per step.
    ///
    /// CPU logits in f32 or f64 run all layers as the one op of the module documentation
    /// (the kernels of [`crate::bd_grad_fused`] and the InfoNCE block kernel inside); every
    /// other device runs [`Unfolding::forward_portable`]'s composition of candle ops.
    pub fn forward(&self, logits: &Tensor, labels: RegLabels<'_>, seed: u64) -> Result<Tensor> {
        self.run(logits, labels, seed, !fast(logits), "Unfolding::forward")
    }

    /// [`Unfolding::forward`] with `G_BD` as a composition of candle ops on every device
    /// (what non-CPU devices run); the same values up to rounding. For tests and comparisons.
    pub fn forward_portable(&self, logits: &Tensor, labels: RegLabels<'_>, seed: u64) -> Result<Tensor> {
        self.run(logits, labels, seed, true, "Unfolding::forward_portable")
    }

    fn run(&self, logits: &Tensor, labels: RegLabels<'_>, seed: u64, portable: bool, what: &str) -> Result<Tensor> {
        let (b, c, h, w) = check_logits(logits, what)?;
        let dt = logits.dtype();
        let prep = Prepared::new(logits, labels, &self.cfg.contrast, portable, what)?;
        let x0 = logits.reshape((b, c, h * w))?; // (B, C, P)
        if let BdPath::Fused(bd_labels) = &prep.bd {
            return self.run_fused(&x0, &prep, bd_labels, seed)?.reshape(logits.shape());
        }
        let mut x = x0.clone();
        for (k, [alpha, gamma, eta]) in self.params.iter().enumerate() {
            let eta = eta.to_dtype(dt)?;
            let step_bd = (&eta * alpha.to_dtype(dt)?)?; // η_k α_k, ()
            let step_con = (&eta * gamma.to_dtype(dt)?)?; // η_k γ_k, ()
            let seed_k = layer_seed(self.cfg.contrast.seed, seed, k);
            x = layer(&x, &prep, &step_bd, &step_con, &self.cfg.contrast, seed_k)?;
        }
        (x0 + x)?.reshape(logits.shape())
    }

    /// All K layers as the one CPU op of `crate::cpu::op`, on `x0` (B, C, P).
    fn run_fused(&self, x0: &Tensor, prep: &Prepared, bd_labels: &Arc<BdLabels>, seed: u64) -> Result<Tensor> {
        let (b, c, p) = x0.dims3()?;
        let dt = x0.dtype();
        let mut steps = Vec::with_capacity(self.params.len());
        let mut layers = Vec::with_capacity(self.params.len());
        for (k, [alpha, gamma, eta]) in self.params.iter().enumerate() {
            let eta = eta.to_dtype(dt)?;
            let pair = [(&eta * alpha.to_dtype(dt)?)?, (&eta * gamma.to_dtype(dt)?)?]; // η_k α_k, η_k γ_k
            steps.push(Tensor::stack(&pair, 0)?);
            let seed_k = layer_seed(self.cfg.contrast.seed, seed, k);
            let anchors = draw_anchors(&prep.buckets, self.cfg.contrast.anchors_per_class, seed_k);
            layers.push(AnchorPlan::new(&anchors, b, c, p)?.map(|plan| LayerAnchors {
                idx: plan.idx,
                n: plan.n,
                valid: plan.valid.iter().map(|&v| v > 0.0).collect(),
                runs: plan.runs,
            }));
        }
        let steps = Tensor::stack(&steps, 0)?; // (K, 2)
        let op = UnfoldOp::new(bd_labels.clone(), layers, self.cfg.contrast.tau, self.buffers.clone());
        x0.contiguous()?.apply_op2(&steps, op)
    }

    /// The current `(α_k, γ_k, η_k)` of every layer, for the per-epoch log.
    pub fn scalars(&self) -> Result<Vec<[f64; 3]>> {
        self.params
            .iter()
            .map(|p| {
                let v = |t: &Tensor| t.to_dtype(DType::F64)?.to_scalar::<f64>();
                Ok([v(&p[0])?, v(&p[1])?, v(&p[2])?])
            })
            .collect()
    }

    /// The scalars as `(full name, Var)`, e.g. `("unfold.0.alpha", α_0)`, in the order
    /// α, γ, η per layer. Only tensors that are variables are listed (all of them when the
    /// VarBuilder is backed by a `VarMap`; none when it loads frozen weights).
    pub fn vars(&self) -> Vec<(String, Var)> {
        let mut out = Vec::with_capacity(3 * self.params.len());
        for (p, n) in self.params.iter().zip(&self.names) {
            for (t, name) in p.iter().zip(n) {
                if t.is_variable() {
                    if let Ok(v) = Var::from_tensor(t) {
                        out.push((name.clone(), v));
                    }
                }
            }
        }
        out
    }
}

/// What one call derives from its labels once and shares between its layers.
struct Prepared {
    /// How the layers compute `G_BD`.
    bd: BdPath,
    /// The valid pixels of each image by class, for the anchor sampling.
    buckets: Vec<ClassPixels>,
}

/// The label-derived inputs of `G_BD` for one of its two paths.
enum BdPath {
    /// The fused CPU kernel, with the labels on the host.
    Fused(Arc<BdLabels>),
    /// The composition of candle ops.
    Portable {
        /// `m_p` (B, 1, P) in the logits' dtype; `None` when no pixel is ignored.
        mask: Option<Tensor>,
        /// `max(N_b, 1)`, (B, 1, 1).
        n_safe: Tensor,
        /// `sqrt(P_Y^b(c))`, (B, C, 1); labels ≥ C count in `N_b` but in no class, as in §3.1.
        sqrt_py: Tensor,
    },
}

impl Prepared {
    fn new(logits: &Tensor, labels: RegLabels<'_>, ccfg: &ContrastConfig, portable: bool, what: &str) -> Result<Self> {
        let (b, c, h, w) = logits.dims4()?;
        let (p, dev, dt) = (h * w, logits.device(), logits.dtype());
        let (host, ignore, target) = match labels {
            RegLabels::Truth(t) => {
                check_inputs(logits, t, what)?;
                (t.flatten_all()?.to_vec1::<u32>()?, Some(ccfg.ignore_index), Some(t))
            }
            // ŷ = argmax_C x⁽⁰⁾: no gradient flows through an argmax; every pixel valid.
            RegLabels::Predicted if fast(logits) => (crate::cpu::predicted_labels(logits)?, None, None),
            RegLabels::Predicted => (logits.detach().argmax(1)?.flatten_all()?.to_vec1::<u32>()?, None, None),
        };
        let buckets = bucket_by_class(&host, b, p, ignore);
        if !portable {
            let bd = BdPath::Fused(Arc::new(BdLabels::new(&host, ignore, b, c, p)?));
            return Ok(Self { bd, buckets });
        }
        let mut n_safe = Vec::with_capacity(b);
        let mut sqrt_py = vec![0f64; b * c];
        let mut any_ignored = false;
        for (img, classes) in buckets.iter().enumerate() {
            let n: usize = classes.iter().map(|(_, pix)| pix.len()).sum();
            any_ignored |= n < p;
            for (class, pix) in classes {
                if (*class as usize) < c {
                    sqrt_py[img * c + *class as usize] = (pix.len() as f64 / n as f64).sqrt();
                }
            }
            n_safe.push(n.max(1) as f64);
        }
        let mask = match target {
            Some(t) if any_ignored => Some(t.ne(ccfg.ignore_index)?.to_dtype(dt)?.reshape((b, 1, p))?),
            _ => None,
        };
        let bd = BdPath::Portable {
            mask,
            n_safe: Tensor::from_vec(n_safe, (b, 1, 1), dev)?.to_dtype(dt)?,
            sqrt_py: Tensor::from_vec(sqrt_py, (b, c, 1), dev)?.to_dtype(dt)?,
        };
        Ok(Self { bd, buckets })
    }
}

/// One unfolded layer on `x` (B, C, P): `x − step_bd · G_BD(x) − step_con · G_con(x)` with
/// `step_bd = η α`, `step_con = η γ` (rank-0 tensors).
fn layer(
    x: &Tensor,
    prep: &Prepared,
    step_bd: &Tensor,
    step_con: &Tensor,
    ccfg: &ContrastConfig,
    seed: u64,
) -> Result<Tensor> {
    let (b, c, p) = x.dims3()?;
    let BdPath::Portable { mask, n_safe, sqrt_py } = &prep.bd else {
        candle_core::bail!("Unfolding: the fused path runs as one op (crate::cpu::op), not layer by layer")
    };
    let anchors = draw_anchors(&prep.buckets, ccfg.anchors_per_class, seed);
    let plan = AnchorPlan::new(&anchors, b, c, p)?;
    let x_bd = {
        // s (B, C, P); G_BD = m ⊙ s ⊙ (g − Σ_c s g) = sm ⊙ (g − Σ_c sm g) with sm = m ⊙ s,
        // m ∈ {0, 1}.
        let s = softmax_dim1(x)?;
        let sm = match mask {
            Some(m) => s.broadcast_mul(m)?,
            None => s,
        };
        let px = sm.sum_keepdim(2)?.broadcast_div(n_safe)?; // (B, C, 1)
        let sqrt_px = px.maximum(PX_FLOOR)?.sqrt()?;
        // BC (B, 1, 1); g divided in two steps so that no divisor squared in the backward
        // underflows in f32.
        let bc = (&sqrt_px * sqrt_py)?.sum_keepdim(1)?.maximum(BC_FLOOR)?;
        let g = (sqrt_py / &sqrt_px)?.broadcast_div(&(bc * 2.0)?)?.neg()?; // (B, C, 1)
        let g = g.broadcast_mul(step_bd)?; // η α g, (B, C, 1)
        let sg = g.reshape((b, 1, c))?.matmul(&sm)?; // Σ_c sm g, (B, 1, P)
        (x - (&sm * g.broadcast_sub(&spread_c(&sg, c)?)?)?)?
    };
    match plan {
        None => Ok(x_bd),
        Some(plan) => {
            let g_con = plan.g_con(x, ccfg.tau)?; // (N, C)
            let src = g_con.broadcast_mul(&step_con.neg()?)?.flatten_all()?;
            let idx = Tensor::from_slice(&plan.idx, plan.idx.len(), x.device())?;
            x_bd.flatten_all()?.index_add(&idx, &src, 0)?.reshape((b, c, p))
        }
    }
}

/// The host-side index arrays of one layer's anchors across the batch: anchor `i` is global,
/// images in order, classes ascending within an image. The candle-op path lays them out in
/// two [`Padded`] layouts derived from `runs`: each image's row (for the `U_a ∪ V_a`
/// softmax) and each class group's row (for the `U_a` softmax, which is block diagonal
/// because `U_a` lies within the class).
struct AnchorPlan {
    /// Number of anchors N.
    n: usize,
    /// `b·C·P + c·P + p_i` for anchor i and channel c, anchor-major: (N·C,).
    idx: Arc<Vec<u32>>,
    /// `[U_a ≠ ∅ and V_a ≠ ∅]` per anchor.
    valid: Vec<f64>,
    /// The images' anchor rows and class groups.
    runs: Vec<ImageRuns>,
}

/// One padded layout of the anchors: `rows` rows of `width` slots.
struct Padded {
    rows: usize,
    width: usize,
    /// The anchor held by each slot (padding slots hold anchor 0, masked out), (rows·width,).
    src: Vec<u32>,
    /// 0 for a held slot, `NEG_BIG` for padding, (rows·width,).
    bias: Vec<f64>,
    /// Each anchor's slot, (N,).
    slot: Vec<u32>,
}

impl Padded {
    /// Lays out `runs` (start, len) of consecutive anchors as rows.
    fn new(runs: &[(usize, usize)], n: usize) -> Self {
        let width = runs.iter().map(|r| r.1).max().unwrap_or(0);
        let rows = runs.len();
        let mut src = vec![0u32; rows * width];
        let mut bias = vec![NEG_BIG; rows * width];
        let mut slot = vec![0u32; n];
        for (r, &(start, len)) in runs.iter().enumerate() {
            for j in 0..len {
                src[r * width + j] = (start + j) as u32;
                bias[r * width + j] = 0.0;
                slot[start + j] = (r * width + j) as u32;
            }
        }
        Self { rows, width, src, bias, slot }
    }

    /// For each anchor, `Σ_k w_k e_k` with `w` the softmax of `e_a · e_k / τ` over the other
    /// anchors of its row (log-sum-exp: the row max is subtracted, padding and self get
    /// `NEG_BIG`). `e` (N, C); returns (N, C).
    ///
    /// The padding bias rides in the similarity matmul as one extra coordinate (queries
    /// `[e_a/τ, 1]`, keys `[e_k, bias_k]`), which saves a pass over the (R, S, S) matrix.
    fn attend(&self, e: &Tensor, tau: f64) -> Result<Tensor> {
        let (dev, dt) = (e.device(), e.dtype());
        let (rows, width, c) = (self.rows, self.width, e.dim(1)?);
        let src = Tensor::from_slice(&self.src, self.src.len(), dev)?;
        let ep = e.index_select(&src, 0)?.reshape((rows, width, c))?; // (R, S, C)
        let pad = Tensor::from_slice(&self.bias, (rows, width, 1), dev)?.to_dtype(dt)?;
        let q = Tensor::cat(&[(&ep / tau)?, Tensor::ones((rows, width, 1), dt, dev)?], 2)?; // (R, S, C+1)
        let k = Tensor::cat(&[ep.clone(), pad], 2)?; // (R, S, C+1)
        let own = (Tensor::eye(width, dt, dev)? * NEG_BIG)?.unsqueeze(0)?; // (1, S, S)
        let sim = q.matmul(&k.t()?)?.broadcast_add(&own)?; // (R, S, S)
        let m = sim.max_keepdim(2)?.detach(); // (R, S, 1)
        let ex = sim.broadcast_sub(&m)?.exp()?; // exactly 0 at padding and self
        let z = ex.sum_keepdim(2)?; // ≥ 1 (the max term)
        let out = ex.matmul(&ep)?.broadcast_div(&z)?; // (R, S, C)
        let slot = Tensor::from_slice(&self.slot, self.slot.len(), dev)?;
        out.reshape((self.rows * self.width, c))?.index_select(&slot, 0)
    }
}

impl AnchorPlan {
    /// `None` when no anchor has a loss (then `G_con` is 0 everywhere).
    fn new(anchors: &[ImageAnchors], b: usize, c: usize, p: usize) -> Result<Option<Self>> {
        if b * c * p > u32::MAX as usize {
            candle_core::bail!("Unfolding::forward: {b}·{c}·{p} logits exceed the u32 index range");
        }
        let n: usize = anchors.iter().map(|a| a.pixels.len()).sum();
        let mut idx = Vec::with_capacity(n * c);
        let mut valid = Vec::with_capacity(n);
        let mut start = 0;
        let mut runs = Vec::with_capacity(b);
        for (img, a) in anchors.iter().enumerate() {
            let n_img = a.pixels.len();
            let mut local = Vec::new();
            for &px in &a.pixels {
                let base = img * c * p + px as usize;
                idx.extend((0..c).map(|ch| (base + ch * p) as u32));
            }
            let mut i = 0;
            while i < n_img {
                let len = a.classes[i..].iter().take_while(|&&k| k == a.classes[i]).count();
                let ok = if len > 1 && len < n_img { 1.0 } else { 0.0 };
                valid.extend(std::iter::repeat_n(ok, len));
                local.push((i, len));
                i += len;
            }
            let valid_img = valid[start..].iter().map(|&v| v > 0.0).collect();
            runs.push(ImageRuns { start, n: n_img, groups: local, valid: valid_img });
            start += n_img;
        }
        if !valid.iter().any(|&v| v > 0.0) {
            return Ok(None);
        }
        Ok(Some(Self { n, idx: Arc::new(idx), valid, runs }))
    }

    /// `G_con` at the anchors, (N, C) in the anchor-major order of `idx`, from the logits `x`
    /// (B, C, P), in candle ops: the softmax is taken only at the anchors, after gathering
    /// their logits.
    fn g_con(&self, x: &Tensor, tau: f64) -> Result<Tensor> {
        let (dev, dt) = (x.device(), x.dtype());
        let c = x.dim(1)?;
        let logits = x.flatten_all()?.index_select(&Tensor::from_slice(&self.idx, self.idx.len(), dev)?, 0)?;
        let e = softmax_rows(&logits.reshape((self.n, c))?)?; // e_a, (N, C)
        let images: Vec<(usize, usize)> = self.runs.iter().map(|r| (r.start, r.n)).collect();
        let groups: Vec<(usize, usize)> =
            self.runs.iter().flat_map(|r| r.groups.iter().map(move |&(g0, len)| (r.start + g0, len))).collect();
        let hb = Padded::new(&images, self.n).attend(&e, tau)?; // Σ_k w^B_k e_k
        let ha = Padded::new(&groups, self.n).attend(&e, tau)?; // Σ_u w^A_u e_u
        let diff = (hb - ha)?;
        let h = (diff / tau)?; // h_a, (N, C)
        let eh = (&e * &h)?.sum_keepdim(1)?; // (N, 1)
        let valid = Tensor::from_slice(&self.valid, (self.n, 1), dev)?.to_dtype(dt)?;
        (&e * h.broadcast_sub(&eh)?)?.broadcast_mul(&valid)
    }
}

/// Settings of the vanilla regularizers (the VRs ablation row): fixed weights, no unfolding.
#[derive(Debug, Clone, PartialEq)]
pub struct VrsConfig {
    /// Weight of `bd_loss` (SPEC default 1).
    pub alpha: f64,
    /// Weight of `info_nce_loss` (SPEC default 1).
    pub gamma: f64,
    /// τ, M, the ignore index (used by both losses) and the base seed.
    pub contrast: ContrastConfig,
}

impl Default for VrsConfig {
    fn default() -> Self {
        Self { alpha: 1.0, gamma: 1.0, contrast: ContrastConfig::default() }
    }
}

/// The VRs penalty, a scalar: `α · bd_loss + γ · info_nce_loss` on `logits` (B, C, H, W)
/// f32 or f64 and `target` (B, H, W) u32, both with `cfg.contrast.ignore_index`, the anchors
/// drawn with [`layer_seed`]`(cfg.contrast.seed, seed, 0)`. The trainer adds the
/// cross-entropy of the logits itself. Differentiable with respect to the logits.
pub fn vrs_penalty(logits: &Tensor, target: &Tensor, cfg: &VrsConfig, seed: u64) -> Result<Tensor> {
    let what = "vrs_penalty";
    check_values(what, &[("alpha", cfg.alpha), ("gamma", cfg.gamma)], &cfg.contrast)?;
    check_inputs(logits, target, what)?;
    let ccfg = ContrastConfig { seed: layer_seed(cfg.contrast.seed, seed, 0), ..cfg.contrast.clone() };
    let bd = bd_loss(logits, target, cfg.contrast.ignore_index)?;
    let con = info_nce_loss(logits, target, &ccfg)?;
    (bd * cfg.alpha)? + (con * cfg.gamma)?
}
