//! The Mix Transformer (MiT, Xie et al., NeurIPS 2021: SegFormer's encoder), HRDA's backbone, as
//! HRDA's code builds it (lhoyer/HRDA at commit c370b5b, `mmseg/models/backbones/mix_transformer.py`,
//! classes `mit_b0` and `mit_b5`), with its state_dict names (the backbone's own; under an mmseg
//! `EncoderDecoder` the caller puts them under `backbone.`):
//! - **four stages** `s = 1..4`, each an overlapping patch embedding (`patch_embed{s}`: a conv
//!   with bias, 7×7/4 padding 3 for stage 1 and 3×3/2 padding 1 after, then a LayerNorm over each
//!   token's channels), transformer blocks on the tokens (B, N, C) (`block{s}.{j}`) and a
//!   LayerNorm (`norm{s}`); each stage's tokens come out as a map (B, C, H, W) at 1/4, 1/8, 1/16
//!   and 1/32 of the input (every conv rounding up), the next stage's input;
//! - **a block**: `x + drop_path(attn(norm1(x)))`, then `x + drop_path(mlp(norm2(x)))`;
//! - **efficient self-attention** (`attn`): queries by `q`, Linear(C, C); keys and values from
//!   the tokens or, where the stage's reduction ratio r (8, 4, 2, 1) is above 1, from the token
//!   map through an r×r/r conv with bias (`sr`, an odd remainder dropped) and a LayerNorm
//!   (`norm`); `kv`, Linear(C, 2C), the first C outputs keys; per head (d = C/heads channels)
//!   softmax(q·kᵀ·d^-½)·v, the reference's `head_dim ** -0.5`; then `proj`, Linear(C, C);
//! - **Mix-FFN** (`mlp`): `fc1` Linear(C, 4C), a depthwise 3×3 conv with bias on the token map
//!   (`dwconv.dwconv`), GELU (erf form), `fc2` Linear(4C, C).
//!
//! LayerNorm eps is 1e-6 in the blocks (`norm1`, `norm2`) and after the stages (`norm1` …
//! `norm4`), the variants' `partial(nn.LayerNorm, eps=1e-6)`, but 1e-5 (PyTorch's default) in
//! the patch embeddings and the spatial reduction, which the reference builds as a plain
//! `nn.LayerNorm(dim)`. Drop path rates rise linearly from 0 to 0.1 over all the blocks of the
//! four stages together (`torch.linspace(0, 0.1, sum(depths))`); dropout and attention dropout
//! are 0, so drop path is the only randomness of training.
//!
//! Initialisation is the reference's `_init_weights`: Linear weights N(0, 0.02²) and biases 0;
//! LayerNorm weight 1, bias 0; conv weights N(0, 2/fan_out) with fan_out = k²·Cout/groups,
//! biases 0. The reference draws the Linear weights by timm's `trunc_normal_(std=.02)`, whose
//! cut-offs `a = -2, b = 2` are absolute: 100 standard deviations, where a plain normal draw
//! falls with a probability below 10⁻²⁰⁰⁰, so the plain normal here is the same distribution.
//!
//! Size, against the reference run by PyTorch (the fixture `data-fixtures/parity/mit.safetensors`
//! records its counts): B0 has 3,319,392 parameters and B5 81,443,008, the encoder alone (the
//! reference has no head; BASELINES.md's 3.32 M and 81.44 M). As `FlopCounterMode` counts them
//! (the Linears, convs and the attention's two products), B0 takes 6.41 GFLOPs at 512×512 and
//! 16.98 G at 512×1024, B5 138.82 G and 318.17 G. [`crate::count::mit`] gives these without
//! building the model. A width multiplier scales the channels per head
//! (32 in B0, 64 in B5; rounded, at least 1), so every stage keeps its heads and its width stays
//! a multiple of them; the input may have any number of channels (9 under LSM-CE).

use advent_nn::act::gelu;
use advent_nn::attention::attention;
use advent_nn::conv::{depthwise_conv2d, ConvParams};
use advent_nn::dropout::drop_path;
use advent_nn::norm::LayerNorm;
use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::layers::{Conv2d, Linear, WeightInit};
use crate::mobile::{depthwise_std, drop_path_rate};
use crate::resnet::scale;
use crate::{ConfigError, Mode};

/// Heads of the four stages' attention (every variant's).
pub const MIT_HEADS: [usize; 4] = [1, 2, 5, 8];
/// Spatial reduction ratios of the four stages' keys and values.
pub const MIT_SR_RATIOS: [usize; 4] = [8, 4, 2, 1];
/// Hidden channels of the Mix-FFN over the token channels.
pub const MIT_MLP_RATIO: usize = 4;
/// Drop path rate of the last block (the first has 0).
pub const MIT_DROP_PATH: f32 = 0.1;
/// LayerNorm eps of the blocks and the stages' closing norms.
pub const MIT_NORM_EPS: f64 = 1e-6;
/// LayerNorm eps of the patch embeddings and the spatial reduction (PyTorch's default).
pub const MIT_EMBED_NORM_EPS: f64 = 1e-5;
/// Standard deviation of the Linear weights' initialisation.
pub const MIT_LINEAR_STD: f64 = 0.02;
/// Strides of the four stage maps.
pub const MIT_STRIDES: [usize; 4] = [4, 8, 16, 32];

/// MiT's size (the reference's `mit_b0`, `mit_b5`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum MitVariant {
    /// MiT-B0: the smallest, channels [32, 64, 160, 256], two blocks a stage.
    #[default]
    B0,
    /// MiT-B5: HRDA's, channels [64, 128, 320, 512], [3, 6, 40, 3] blocks.
    B5,
}

impl MitVariant {
    /// Channels of the four stages at width 1.
    pub fn embed_dims(self) -> [usize; 4] {
        match self {
            MitVariant::B0 => [32, 64, 160, 256],
            MitVariant::B5 => [64, 128, 320, 512],
        }
    }

    /// Blocks of the four stages.
    pub fn depths(self) -> [usize; 4] {
        match self {
            MitVariant::B0 => [2, 2, 2, 2],
            MitVariant::B5 => [3, 6, 40, 3],
        }
    }
}

/// What a MiT is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct MitConfig {
    /// Input channels (3; 9 under LSM-CE).
    pub in_channels: usize,
    /// B0 or B5.
    pub variant: MitVariant,
    /// Width multiplier of the channels per head (1.0 is the reference's).
    pub width: f64,
}

impl MitConfig {
    /// `variant` for `in_channels` at `width`.
    pub fn new(variant: MitVariant, in_channels: usize, width: f64) -> Self {
        MitConfig { in_channels, variant, width }
    }

    /// An error unless the width is positive and finite and there are input channels.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        ConfigError::check(self.width, self.in_channels, 1)
    }

    /// Channels per head of the four stages: the reference's (32 for B0, 64 for B5, in every
    /// stage) scaled by the width, rounded, at least 1.
    pub fn head_dims(&self) -> [usize; 4] {
        let dims = self.variant.embed_dims();
        std::array::from_fn(|i| scale(dims[i] / MIT_HEADS[i], self.width))
    }

    /// Channels of the four stages: heads times [`MitConfig::head_dims`] ([32, 64, 160, 256] for
    /// B0 at width 1; [8, 16, 40, 64] at width 0.25).
    pub fn dims(&self) -> [usize; 4] {
        let d = self.head_dims();
        std::array::from_fn(|i| MIT_HEADS[i] * d[i])
    }

    /// Blocks of the four stages.
    pub fn depths(&self) -> [usize; 4] {
        self.variant.depths()
    }

    /// The drop path rate of every block, stage by stage: `linspace(0, 0.1, blocks)`.
    pub fn drop_path_rates(&self) -> Vec<f32> {
        let n = self.depths().iter().sum();
        (0..n).map(|j| drop_path_rate(j, n, MIT_DROP_PATH)).collect()
    }

    /// Sizes of the four stage maps of an `(h, w)` input: 7×7/4 padding 3, then 3×3/2 padding
    /// 1, each rounding up.
    pub fn stage_sizes(&self, (h, w): (usize, usize)) -> [(usize, usize); 4] {
        let mut cur = (h.div_ceil(4), w.div_ceil(4));
        std::array::from_fn(|i| {
            if i > 0 {
                cur = (cur.0.div_ceil(2), cur.1.div_ceil(2));
            }
            cur
        })
    }

    /// Sizes of the four stages' key grids (the stage map after its spatial reduction, which
    /// rounds down) of an `(h, w)` input; 0 where the map is smaller than the reduction.
    pub fn key_sizes(&self, hw: (usize, usize)) -> [(usize, usize); 4] {
        let s = self.stage_sizes(hw);
        std::array::from_fn(|i| (s[i].0 / MIT_SR_RATIOS[i], s[i].1 / MIT_SR_RATIOS[i]))
    }
}

/// A Linear initialised as the reference's: weight N(0, 0.02²), bias 0.
fn linear(cin: usize, cout: usize, vb: VarBuilder) -> Result<Linear> {
    Linear::new(cin, cout, Init::Randn { mean: 0.0, stdev: MIT_LINEAR_STD }, Init::Const(0.0), vb)
}

/// Tokens (B, H·W, C) as a map (B, C, H, W).
fn to_map(x: &Tensor, (h, w): (usize, usize)) -> Result<Tensor> {
    let (b, _, c) = x.dims3()?;
    x.transpose(1, 2)?.reshape((b, c, h, w))
}

/// A map (B, C, H, W) as tokens (B, H·W, C), row-major over the map.
fn to_tokens(x: &Tensor) -> Result<Tensor> {
    x.flatten_from(2)?.transpose(1, 2)?.contiguous()
}

/// A conv with bias, initialised N(0, 2/(k²·Cout)) with zero bias.
fn conv(cin: usize, cout: usize, k: usize, stride: usize, padding: usize, vb: VarBuilder) -> Result<Conv2d> {
    let p = ConvParams { stride, padding, dilation: 1 };
    Conv2d::new(cin, cout, k, p, true, WeightInit::KaimingNormalFanOut, vb)
}

/// An overlapping patch embedding (`patch_embed{s}`): conv, then LayerNorm over the tokens.
#[derive(Clone, Debug)]
struct PatchEmbed {
    proj: Conv2d,
    norm: LayerNorm,
}

impl PatchEmbed {
    fn new(cin: usize, dim: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        Ok(PatchEmbed {
            proj: conv(cin, dim, k, stride, k / 2, vb.pp("proj"))?,
            norm: LayerNorm::new(dim, MIT_EMBED_NORM_EPS, vb.pp("norm"))?,
        })
    }

    /// A map (B, Cin, H, W) → tokens (B, h·w, C) and their grid (h, w).
    fn forward(&self, x: &Tensor) -> Result<(Tensor, (usize, usize))> {
        let y = self.proj.forward(x)?;
        let (_, _, h, w) = y.dims4()?;
        Ok((self.norm.forward(&to_tokens(&y)?)?, (h, w)))
    }
}

/// Efficient self-attention (`attn`).
#[derive(Clone, Debug)]
struct Attention {
    q: Linear,
    kv: Linear,
    /// The spatial reduction (`sr`, `norm`), where the ratio is above 1.
    sr: Option<(Conv2d, LayerNorm)>,
    proj: Linear,
    heads: usize,
}

impl Attention {
    fn new(dim: usize, heads: usize, sr_ratio: usize, vb: VarBuilder) -> Result<Self> {
        let sr = if sr_ratio > 1 {
            let norm = LayerNorm::new(dim, MIT_EMBED_NORM_EPS, vb.pp("norm"))?;
            Some((conv(dim, dim, sr_ratio, sr_ratio, 0, vb.pp("sr"))?, norm))
        } else {
            None
        };
        Ok(Attention {
            q: linear(dim, dim, vb.pp("q"))?,
            kv: linear(dim, 2 * dim, vb.pp("kv"))?,
            sr,
            proj: linear(dim, dim, vb.pp("proj"))?,
            heads,
        })
    }

    /// Tokens (B, N, C) on an `hw` grid → (B, N, C).
    fn forward(&self, x: &Tensor, hw: (usize, usize)) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let d = c / self.heads;
        let q = self.q.forward_tokens(x)?.reshape((b, n, self.heads, d))?.transpose(1, 2)?; // (B, heads, N, d)
        let src = match &self.sr {
            Some((sr, norm)) => norm.forward(&to_tokens(&sr.forward(&to_map(x, hw)?)?)?)?, // (B, M, C)
            None => x.clone(),
        };
        let m = src.dim(1)?;
        let kv = self.kv.forward_tokens(&src)?.reshape((b, m, 2, self.heads, d))?;
        let part = |i: usize| kv.narrow(2, i, 1)?.squeeze(2)?.transpose(1, 2); // (B, heads, M, d)
        let y = attention(&q, &part(0)?, &part(1)?, (d as f64).powf(-0.5))?; // (B, heads, N, d)
        self.proj.forward_tokens(&y.transpose(1, 2)?.reshape((b, n, c))?)
    }
}

/// The Mix-FFN (`mlp`).
#[derive(Clone, Debug)]
struct MixFfn {
    fc1: Linear,
    /// The depthwise 3×3 conv (`dwconv.dwconv`): (hidden, 1, 3, 3) and its bias.
    dw_weight: Tensor,
    dw_bias: Tensor,
    fc2: Linear,
}

impl MixFfn {
    fn new(dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let dw = vb.pp("dwconv").pp("dwconv");
        let init = Init::Randn { mean: 0.0, stdev: depthwise_std(3) };
        Ok(MixFfn {
            fc1: linear(dim, hidden, vb.pp("fc1"))?,
            dw_weight: dw.get_with_hints((hidden, 1, 3, 3), "weight", init)?,
            dw_bias: dw.get_with_hints(hidden, "bias", Init::Const(0.0))?,
            fc2: linear(hidden, dim, vb.pp("fc2"))?,
        })
    }

    /// Tokens (B, N, C) on an `hw` grid → (B, N, C).
    fn forward(&self, x: &Tensor, hw: (usize, usize)) -> Result<Tensor> {
        let h = to_map(&self.fc1.forward_tokens(x)?, hw)?;
        let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
        let h = depthwise_conv2d(&h, &self.dw_weight, p)?.broadcast_add(&self.dw_bias.reshape((1, (), 1, 1))?)?;
        self.fc2.forward_tokens(&gelu(&to_tokens(&h)?)?)
    }
}

/// One transformer block (`block{s}.{j}`).
#[derive(Clone, Debug)]
struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: MixFfn,
    drop_path: f32,
}

impl Block {
    /// Tokens (B, N, C) → (B, N, C); `seed` and `seed + 1` draw the two drop path masks in
    /// training.
    fn forward(&self, x: &Tensor, hw: (usize, usize), mode: Mode, seed: u64) -> Result<Tensor> {
        let path = |y: Tensor, s: u64| if mode.is_train() { drop_path(&y, self.drop_path, s) } else { Ok(y) };
        let x = (x + path(self.attn.forward(&self.norm1.forward(x)?, hw)?, seed)?)?;
        &x + path(self.mlp.forward(&self.norm2.forward(&x)?, hw)?, seed.wrapping_add(1))?
    }
}

/// One stage: patch embedding, blocks, closing LayerNorm.
#[derive(Clone, Debug)]
struct Stage {
    embed: PatchEmbed,
    blocks: Vec<Block>,
    norm: LayerNorm,
}

/// The Mix Transformer (see the module documentation).
#[derive(Clone, Debug)]
pub struct Mit {
    cfg: MitConfig,
    stages: Vec<Stage>,
}

impl Mit {
    /// Builds the encoder with its variables under `vb` (`patch_embed1.*`, `block1.0.*`, …,
    /// `norm4.*`).
    pub fn new(cfg: &MitConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let (dims, depths) = (cfg.dims(), cfg.depths());
        let rates = cfg.drop_path_rates();
        let mut first = 0;
        let mut stages = Vec::with_capacity(4);
        for s in 0..4 {
            let (cin, dim) = (if s == 0 { cfg.in_channels } else { dims[s - 1] }, dims[s]);
            let (k, stride) = if s == 0 { (7, 4) } else { (3, 2) };
            let embed = PatchEmbed::new(cin, dim, k, stride, vb.pp(format!("patch_embed{}", s + 1)))?;
            let bvb = vb.pp(format!("block{}", s + 1));
            let blocks = (0..depths[s])
                .map(|j| {
                    let vb = bvb.pp(j);
                    Ok(Block {
                        norm1: LayerNorm::new(dim, MIT_NORM_EPS, vb.pp("norm1"))?,
                        attn: Attention::new(dim, MIT_HEADS[s], MIT_SR_RATIOS[s], vb.pp("attn"))?,
                        norm2: LayerNorm::new(dim, MIT_NORM_EPS, vb.pp("norm2"))?,
                        mlp: MixFfn::new(dim, MIT_MLP_RATIO * dim, vb.pp("mlp"))?,
                        drop_path: rates[first + j],
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            first += depths[s];
            let norm = LayerNorm::new(dim, MIT_NORM_EPS, vb.pp(format!("norm{}", s + 1)))?;
            stages.push(Stage { embed, blocks, norm });
        }
        Ok(Mit { cfg: cfg.clone(), stages })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &MitConfig {
        &self.cfg
    }

    /// The four stage maps (B, C_s, ⌈H/4⌉, …) of images (B, in_channels, H, W), as the
    /// reference's `forward` returns them. Any size will do whose stage maps are at least as
    /// large as their spatial reductions (8, 4, 2 pixels; H and W from 29 up). Block j, counted
    /// over all the stages from 0, draws its drop path masks in training from the mode's seed
    /// plus `2j` and `2j + 1`.
    pub fn forward_features(&self, x: &Tensor, mode: Mode) -> Result<Vec<Tensor>> {
        let (_, c, h, w) = x.dims4()?;
        if c != self.cfg.in_channels {
            candle_core::bail!("MiT: input {:?} must have {} channels", x.dims(), self.cfg.in_channels)
        }
        let sizes = self.cfg.stage_sizes((h, w));
        if let Some(s) = (0..4).find(|&s| sizes[s].0 < MIT_SR_RATIOS[s] || sizes[s].1 < MIT_SR_RATIOS[s]) {
            candle_core::bail!(
                "MiT: input {:?} is too small: stage {} is {:?}, smaller than its spatial reduction {}",
                x.dims(),
                s + 1,
                sizes[s],
                MIT_SR_RATIOS[s]
            )
        }
        let seed = mode.dropout_seed().unwrap_or(0);
        let mut block = 0u64;
        let mut cur = x.clone();
        let mut outs = Vec::with_capacity(4);
        for stage in &self.stages {
            let (mut t, hw) = stage.embed.forward(&cur)?;
            for b in &stage.blocks {
                t = b.forward(&t, hw, mode, seed.wrapping_add(2 * block))?;
                block += 1;
            }
            cur = to_map(&stage.norm.forward(&t)?, hw)?; // (B, C, h, w), contiguous
            outs.push(cur.clone());
        }
        Ok(outs)
    }
}
