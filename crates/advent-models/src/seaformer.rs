//! SeaFormer (Wan et al., ICLR 2023), Base and Small, as its authors' code builds them
//! (fudan-zvg/SeaFormer at commit 9718d05, `seaformer-seg/mmseg/models/backbones/seaformer.py`
//! and `decode_heads/light_head.py`, configured as `local_configs/seaformer/seaformer_{base,
//! small}.py`), with the state_dict names of its mmseg `EncoderDecoder` (`backbone.*`,
//! `decode_head.*`). Channels below are Base's; [`SeaFormerVariant`] holds both.
//! - **stages** (`backbone.smb1` … `smb5`): a 3×3/2 conv-BN-ReLU stem (`smb1.stem_block`) and
//!   the inverted residual blocks of TopFormer's token pyramid ([`crate::mobile`]), ending at
//!   1/4 (32 ch), 1/8 (64, the head's detail input), 1/16 (128), 1/32 (192) and 1/64 (256);
//! - **transformer stages** (`backbone.trans1` after `smb4`, `trans2` after `smb5`): four
//!   blocks each, `x + drop_path(attention(x))`, `x + drop_path(mlp(x))`, the MLP ratio 2 then
//!   4, drop path rates rising from 0 to 0.1 within each stage;
//! - **squeeze-enhanced axial attention** (`attn`): q and k by 1×1 conv-BN to 8 heads of 16
//!   (then 24) channels, v to 8 heads of twice that. A detail branch, ReLU6(depthwise 3×3
//!   conv-BN(concat(q, k, v))) then 1×1 conv-BN back to the stage's width. A row branch: q and k
//!   averaged over W plus learned positional embeddings of length 16 resized linearly
//!   (align_corners = false) to H, v averaged over W, softmax(q·kᵀ/√d)·v along H per head, then
//!   ReLU6 and 1×1 conv-BN (`proj_encode_row`); a column branch the same over H along W. Then
//!   v + row + column (broadcast over the other axis), ReLU6 and 1×1 conv-BN to the stage's
//!   width (`proj`), and the output h_sigmoid(that) · detail. The three projections'
//!   BatchNorm weights start at 0;
//! - **light head** (`decode_head`): the 1/8 map through two fusions, `BN(1×1(local)) ·
//!   up(h_sigmoid(BN(1×1(global))))` with the 1/32 stage (→ 128 ch) and then the 1/64 stage
//!   (→ 160), `up` bilinear (align_corners = false); a depthwise 1×1 conv-BN-ReLU
//!   (`linear_fuse`, the config's `is_dw`), channel dropout 0.1 in training, 1×1 conv with
//!   bias (`conv_seg`), then bilinear (align_corners = false) to the input.
//!
//! Initialisation is the reference's `init_weights` for the backbone (every conv
//! N(0, 2/(k²·Cout/groups)), zero biases, the positional embeddings N(0, 1)), mmcv's
//! `kaiming_init` for the head's `ConvModule`s (N(0, 2/(Cout·k²))), `conv_seg` N(0, 0.01²);
//! BatchNorm weight 1 (0 in the attention's three projections) and bias 0.
//! Training follows the project's one recipe for every model (`advent-train`'s Adam with weight
//! decay on every weight of rank above 1), so the positional embeddings are decayed too, where
//! the reference's configs exempt them (`pos_emb`, decay_mult 0).
//!
//! Size, against the reference code run by PyTorch (the fixture
//! `data-fixtures/parity/seaformer.safetensors` records its counts) and BASELINES.md: Base
//! has 8,605,654 parameters with the ADE20K head of 150 classes (BASELINES: 8.61 M; the
//! README's 8.6 M) and 8,584,563 with 19 classes, 1.76 GMACs at 512×512 and 3.34 G at
//! 512×1024 (6.67 GFLOPs as `FlopCounterMode` counts them, the attention's products included;
//! the paper's table: 13.77 GFLOPs); Small 3,990,118 (3.99 M; the README's 4.0 M).
//! [`crate::count::seaformer`] gives these without building the model. A width multiplier
//! below 1 scales every channel count (the heads and the embeddings' length stay).

use advent_nn::act::{hard_sigmoid, relu6};
use advent_nn::attention::attention;
use advent_nn::conv::ConvParams;
use advent_nn::dropout::dropout2d;
use advent_nn::resize::{resize_bilinear, resize_linear};
use candle_core::{Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::layers::{After, Conv2d, Groups, Unit, WeightInit};
use crate::mobile::{
    conv_bn, conv_bn_init, drop_path_rate, mb_blocks, Block, GatedFusion, InvertedResidual, MbBlock, Mixer, Mlp,
};
use crate::resnet::scale;
use crate::{ConfigError, Mode};

/// Length of the learned axial positional embeddings before resizing.
pub const SEAFORMER_POS_LEN: usize = 16;
/// Value channels per head over key channels (`attn_ratio`).
pub const SEAFORMER_ATTN_RATIO: usize = 2;
/// Drop path rate of the last block of each transformer stage (the first has 0).
pub const SEAFORMER_DROP_PATH: f32 = 0.1;
/// Channel dropout before the classifier, in training.
pub const SEAFORMER_HEAD_DROPOUT: f32 = 0.1;
/// The input's height and width must be multiples of this (the 1/64 stage rounds up).
pub const SEAFORMER_STRIDE: usize = 32;

/// SeaFormer's size (the reference's `seaformer_base.py` and `seaformer_small.py`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum SeaFormerVariant {
    /// SeaFormer-Base (the paper's).
    #[default]
    Base,
    /// SeaFormer-Small.
    Small,
}

/// One variant's numbers at width 1.
struct Spec {
    /// The five stages' inverted residual blocks, [kernel, expansion, channels, stride].
    stages: [&'static [[usize; 4]]; 5],
    stem: usize,
    /// Blocks, key channels per head and MLP ratio of the two transformer stages.
    depths: [usize; 2],
    key_dims: [usize; 2],
    mlp_ratios: [usize; 2],
    heads: usize,
    /// The head's fusion widths and its width.
    embed_dims: [usize; 2],
    head_channels: usize,
}

const BASE: Spec = Spec {
    stages: [
        &[[3, 1, 16, 1], [3, 4, 32, 2], [3, 3, 32, 1]],
        &[[5, 3, 64, 2], [5, 3, 64, 1]],
        &[[3, 3, 128, 2], [3, 3, 128, 1]],
        &[[5, 4, 192, 2]],
        &[[3, 6, 256, 2]],
    ],
    stem: 16,
    depths: [4, 4],
    key_dims: [16, 24],
    mlp_ratios: [2, 4],
    heads: 8,
    embed_dims: [128, 160],
    head_channels: 160,
};

const SMALL: Spec = Spec {
    stages: [
        &[[3, 1, 16, 1], [3, 4, 24, 2], [3, 3, 24, 1]],
        &[[5, 3, 48, 2], [5, 3, 48, 1]],
        &[[3, 3, 96, 2], [3, 3, 96, 1]],
        &[[5, 4, 160, 2]],
        &[[3, 6, 192, 2]],
    ],
    stem: 16,
    depths: [3, 3],
    key_dims: [16, 24],
    mlp_ratios: [2, 4],
    heads: 6,
    embed_dims: [96, 128],
    head_channels: 128,
};

impl SeaFormerVariant {
    fn spec(self) -> &'static Spec {
        match self {
            SeaFormerVariant::Base => &BASE,
            SeaFormerVariant::Small => &SMALL,
        }
    }

    /// Heads of every attention block (8 for Base, 6 for Small).
    pub fn heads(self) -> usize {
        self.spec().heads
    }

    /// Blocks of the two transformer stages.
    pub fn depths(self) -> [usize; 2] {
        self.spec().depths
    }

    /// MLP ratios of the two transformer stages.
    pub fn mlp_ratios(self) -> [usize; 2] {
        self.spec().mlp_ratios
    }
}

/// What a SeaFormer is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct SeaFormerConfig {
    /// Input channels (3; 9 under LSM-CE).
    pub in_channels: usize,
    /// Output classes.
    pub num_classes: usize,
    /// Base or Small.
    pub variant: SeaFormerVariant,
    /// Width multiplier of every channel count (1.0 is the reference's).
    pub width: f64,
}

impl SeaFormerConfig {
    /// An error unless the width is positive and finite and there are input channels and
    /// classes.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        ConfigError::check(self.width, self.in_channels, self.num_classes)
    }

    /// `c` at this width.
    pub fn scaled(&self, c: usize) -> usize {
        scale(c, self.width)
    }

    /// Channels of the stem.
    pub fn stem_channels(&self) -> usize {
        self.scaled(self.variant.spec().stem)
    }

    /// The five stages' inverted residual blocks at this width, the hidden width
    /// `round(input · expansion)` as the reference's.
    pub fn stages(&self) -> Vec<Vec<MbBlock>> {
        let mut cin = self.stem_channels();
        (self.variant.spec().stages.iter()).map(|stage| mb_blocks(&mut cin, stage, self.width)).collect()
    }

    /// Channels at the end of each stage (32, 64, 128, 192, 256 for Base at width 1).
    pub fn stage_channels(&self) -> [usize; 5] {
        let stages = self.stages();
        std::array::from_fn(|i| stages[i].last().map_or(0, |b| b.2))
    }

    /// Key channels per head of the two transformer stages.
    pub fn key_dims(&self) -> [usize; 2] {
        self.variant.spec().key_dims.map(|k| self.scaled(k))
    }

    /// The head's two fusion widths and its width.
    pub fn head_widths(&self) -> ([usize; 2], usize) {
        let s = self.variant.spec();
        (s.embed_dims.map(|c| self.scaled(c)), self.scaled(s.head_channels))
    }

    /// Sizes of the five stages' outputs on an `(h, w)` input (every stride-2 conv rounds up).
    pub fn stage_sizes(&self, (h, w): (usize, usize)) -> [(usize, usize); 5] {
        let mut cur = (h.div_ceil(2), w.div_ceil(2));
        let stages = self.variant.spec().stages;
        std::array::from_fn(|i| {
            for b in stages[i] {
                if b[3] == 2 {
                    cur = (cur.0.div_ceil(2), cur.1.div_ceil(2));
                }
            }
            cur
        })
    }
}

/// The squeeze-enhanced axial attention of one block (`attn`).
#[derive(Clone, Debug)]
struct SeaAttention {
    to_q: Unit,
    to_k: Unit,
    to_v: Unit,
    proj: Unit,
    proj_encode_row: Unit,
    proj_encode_column: Unit,
    /// `pos_emb_{rowq,rowk,columnq,columnk}.pos_embed`, each (1, heads·key, 16).
    pos: [Tensor; 4],
    dwconv: Unit,
    pwconv: Unit,
    heads: usize,
    key_dim: usize,
    value_dim: usize,
}

impl SeaAttention {
    fn new(dim: usize, key_dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        let (nh_kd, value_dim) = (heads * key_dim, SEAFORMER_ATTN_RATIO * key_dim);
        let dh = heads * value_dim;
        let one = |cin, cout, name: &str| conv_bn(cin, cout, 1, 1, Groups::Dense, After::Bn, vb.pp(name));
        let pos = |name: &str| {
            let init = Init::Randn { mean: 0.0, stdev: 1.0 };
            vb.pp(name).get_with_hints((1, nh_kd, SEAFORMER_POS_LEN), "pos_embed", init)
        };
        Ok(SeaAttention {
            to_q: one(dim, nh_kd, "to_q")?,
            to_k: one(dim, nh_kd, "to_k")?,
            to_v: one(dim, dh, "to_v")?,
            proj: conv_bn_init(dh, dim, 0.0, vb.pp("proj").pp("1"))?,
            proj_encode_row: conv_bn_init(dh, dh, 0.0, vb.pp("proj_encode_row").pp("1"))?,
            proj_encode_column: conv_bn_init(dh, dh, 0.0, vb.pp("proj_encode_column").pp("1"))?,
            pos: [pos("pos_emb_rowq")?, pos("pos_emb_rowk")?, pos("pos_emb_columnq")?, pos("pos_emb_columnk")?],
            dwconv: conv_bn(2 * nh_kd + dh, 2 * nh_kd + dh, 3, 1, Groups::Depthwise(1), After::Bn, vb.pp("dwconv"))?,
            pwconv: one(2 * nh_kd + dh, dim, "pwconv")?,
            heads,
            key_dim,
            value_dim,
        })
    }

    /// Attention along one axis of length `n` from the squeezed q, k (B, heads·key, n) and v
    /// (B, heads·dv, n), with the positional embeddings `pq`, `pk`: (B, heads·dv, n).
    fn axial(&self, q: &Tensor, k: &Tensor, v: &Tensor, pq: &Tensor, pk: &Tensor) -> Result<Tensor> {
        let (b, _, n) = q.dims3()?;
        let embed = |x: &Tensor, p: &Tensor| -> Result<Tensor> {
            let p = resize_linear(p, n, false)?;
            x.broadcast_add(&p)?.reshape((b, self.heads, self.key_dim, n))?.transpose(2, 3)
        };
        let v = v.reshape((b, self.heads, self.value_dim, n))?.transpose(2, 3)?;
        let scale = 1.0 / (self.key_dim as f64).sqrt();
        let y = attention(&embed(q, pq)?, &embed(k, pk)?, &v, scale)?; // (B, heads, n, dv)
        y.transpose(2, 3)?.reshape((b, self.heads * self.value_dim, n))
    }
}

impl Mixer for SeaAttention {
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        let q = self.to_q.forward(x, train)?;
        let k = self.to_k.forward(x, train)?;
        let v = self.to_v.forward(x, train)?;
        let detail = self.dwconv.forward(&Tensor::cat(&[&q, &k, &v], 1)?, train)?;
        let detail = self.pwconv.forward(&relu6(&detail)?, train)?;
        let dh = self.heads * self.value_dim;
        // Rows: squeezed over W, attention along H; columns: over H, along W.
        let row =
            self.axial(&q.mean(D::Minus1)?, &k.mean(D::Minus1)?, &v.mean(D::Minus1)?, &self.pos[0], &self.pos[1])?;
        let row = self.proj_encode_row.forward(&relu6(&row.reshape((b, dh, h, 1))?)?, train)?;
        let col = self.axial(&q.mean(2)?, &k.mean(2)?, &v.mean(2)?, &self.pos[2], &self.pos[3])?;
        let col = self.proj_encode_column.forward(&relu6(&col.reshape((b, dh, 1, w))?)?, train)?;
        let mixed = v.broadcast_add(&row.broadcast_add(&col)?)?;
        hard_sigmoid(&self.proj.forward(&relu6(&mixed)?, train)?)? * detail
    }
}

/// SeaFormer (see the module documentation).
#[derive(Clone, Debug)]
pub struct SeaFormer {
    cfg: SeaFormerConfig,
    stem: Unit,
    /// `smb1` … `smb5`.
    stages: Vec<Vec<InvertedResidual>>,
    /// `trans1`, `trans2`.
    trans: [Vec<Block<SeaAttention>>; 2],
    /// The light head's `fuse1`, `fuse2`.
    fuse: [GatedFusion; 2],
    linear_fuse: Unit,
    conv_seg: Conv2d,
}

impl SeaFormer {
    /// Builds the network with its variables under `vb` (`backbone.*`, `decode_head.*`).
    pub fn new(cfg: &SeaFormerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let bb = vb.pp("backbone");
        let stem_vb = bb.pp("smb1").pp("stem_block").pp("0");
        let stem = conv_bn(cfg.in_channels, cfg.stem_channels(), 3, 2, Groups::Dense, After::BnRelu, stem_vb)?;
        let stages = (cfg.stages().into_iter().enumerate())
            .map(|(i, blocks)| {
                let svb = bb.pp(format!("smb{}", i + 1));
                (blocks.into_iter().enumerate())
                    .map(|(j, b)| InvertedResidual::new(b, svb.pp(format!("layer{}", j + 1))))
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<Vec<_>>>()?;
        let ch = cfg.stage_channels();
        let (v, keys) = (cfg.variant, cfg.key_dims());
        let stage = |t: usize| -> Result<Vec<Block<SeaAttention>>> {
            let (dim, depth) = (ch[3 + t], v.depths()[t]);
            let tvb = bb.pp(format!("trans{}", t + 1)).pp("transformer_blocks");
            (0..depth)
                .map(|i| {
                    let vb = tvb.pp(i);
                    Ok(Block {
                        attn: SeaAttention::new(dim, keys[t], v.heads(), vb.pp("attn"))?,
                        mlp: Mlp::new(dim, v.mlp_ratios()[t] * dim, vb.pp("mlp"))?,
                        drop_path: drop_path_rate(i, depth, SEAFORMER_DROP_PATH),
                    })
                })
                .collect()
        };
        let trans = [stage(0)?, stage(1)?];
        let dh = vb.pp("decode_head");
        let (embed, head) = cfg.head_widths();
        let fusion = |i: usize, local: usize, global: usize| {
            GatedFusion::new(local, global, embed[i], dh.pp(format!("fuse{}", i + 1)))
        };
        let init = WeightInit::KaimingNormalFanOut;
        Ok(SeaFormer {
            cfg: cfg.clone(),
            stem,
            stages,
            trans,
            fuse: [fusion(0, ch[1], ch[3])?, fusion(1, embed[0], ch[4])?],
            linear_fuse: Unit::new(head, head, 1, 1, Groups::Depthwise(1), After::BnRelu, init, dh.pp("linear_fuse"))?,
            conv_seg: Conv2d::new(
                head,
                cfg.num_classes,
                1,
                ConvParams::default(),
                true,
                WeightInit::Normal(0.01),
                dh.pp("conv_seg"),
            )?,
        })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &SeaFormerConfig {
        &self.cfg
    }

    /// The backbone's three outputs: the 1/8 map, and the 1/32 and 1/64 maps after their
    /// transformer stages; block i of stage t draws its drop path masks in training from the
    /// mode's seed plus `2·(8t + i)` and one more.
    pub fn features(&self, x: &Tensor, mode: Mode) -> Result<[Tensor; 3]> {
        let train = mode.is_train();
        let seed = mode.dropout_seed().unwrap_or(0);
        let mut cur = self.stem.forward(x, train)?;
        let mut outs = Vec::with_capacity(3);
        for (i, stage) in self.stages.iter().enumerate() {
            for block in stage {
                cur = block.forward(&cur, train)?;
            }
            if i == 1 {
                outs.push(cur.clone());
            }
            if i >= 3 {
                for (j, block) in self.trans[i - 3].iter().enumerate() {
                    cur = block.forward(&cur, mode, seed.wrapping_add(2 * (8 * (i - 3) + j) as u64))?;
                }
                outs.push(cur.clone());
            }
        }
        let [a, b, c]: [Tensor; 3] = outs.try_into().map_err(|_| candle_core::Error::Msg("three outputs".into()))?;
        Ok([a, b, c])
    }

    /// The logits (B, classes, H, W) of images (B, in_channels, H, W) with H and W multiples
    /// of 32. Training draws the drop path masks from the mode's seed and the head's channel
    /// dropout from the seed plus 32.
    pub fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let (h, w) = crate::layers::check_input("SeaFormer", x, self.cfg.in_channels, SEAFORMER_STRIDE)?;
        let train = mode.is_train();
        let [detail, s32, s64] = self.features(x, mode)?;
        let fused = self.fuse[0].forward(&detail, &s32, train)?;
        let fused = self.fuse[1].forward(&fused, &s64, train)?;
        let mut y = self.linear_fuse.forward(&fused, train)?;
        if let Some(seed) = mode.dropout_seed() {
            y = dropout2d(&y, SEAFORMER_HEAD_DROPOUT, seed.wrapping_add(32))?;
        }
        resize_bilinear(&self.conv_seg.forward(&y)?, (h, w), false)
    }
}
