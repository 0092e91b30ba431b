//! TopFormer-Base (Zhang et al., CVPR 2022) as its authors' code builds it (hustvl/TopFormer at
//! commit cc0f436, `mmseg/models/backbones/topformer.py` and `decode_heads/simple_head.py`,
//! configured as `local_configs/topformer/topformer_base_1024x512_80k_2x8city.py`), with the
//! state_dict names of its mmseg `EncoderDecoder` (`backbone.*`, `decode_head.*`):
//! - **token pyramid** (`backbone.tpm`): a 3×3/2 conv-BN-ReLU stem (3 → 16) and ten inverted
//!   residual blocks (`layer1` … `layer10`; [kernel, expansion, channels, stride] in
//!   [`TOPFORMER_BLOCKS`]): 1×1 conv-BN-ReLU to `expansion·in` channels (absent when the
//!   expansion is 1), depthwise k×k conv-BN-ReLU at the block's stride, 1×1 conv-BN, and the
//!   input added back when the stride is 1 and the channels agree. Blocks 3, 5, 7 and 10 are
//!   the taps: 32, 64, 128 and 160 channels at 1/4, 1/8, 1/16 and 1/32;
//! - **pyramid pooling**: every tap adaptive-average-pooled (PyTorch's window rule) to the
//!   1/64 grid, `((H/32 − 1) // 2 + 1) × ((W/32 − 1) // 2 + 1)` of the 1/32 tap's size, and
//!   concatenated: 384 channels of tokens;
//! - **four attention blocks** (`backbone.trans.transformer_blocks.{i}`), each
//!   `x + drop_path(attention(x))` then `x + drop_path(mlp(x))`. Attention: q and k by 1×1
//!   conv-BN to 8 heads of 16 channels, v to 8 heads of 32; softmax(q·kᵀ)·v **without the
//!   1/√d scaling** (the reference computes a `scale` and never applies it; so does this
//!   model); then ReLU6 and a 1×1 conv-BN back to 384 channels whose BatchNorm weight starts
//!   at 0. MLP: 1×1 conv-BN to 768, depthwise 3×3 conv with bias, ReLU6, 1×1 conv-BN back.
//!   Drop path rates rise linearly from 0 to 0.1 over the blocks;
//! - **semantic injection** (`backbone.SIM.{1,2,3}`) at 1/8, 1/16 and 1/32: the tokens split
//!   back into the taps' channel groups; for tap i, `BN(1×1(local)) · up(h_sigmoid(BN(1×1(
//!   global)))) + up(BN(1×1(global)))`, 128 channels, `up` bilinear (align_corners = false)
//!   to the tap's size;
//! - **head** (`decode_head`, the reference's `SimpleHead`): the three injected maps resized to
//!   1/8 and summed, 1×1 conv-BN-ReLU (`linear_fuse`), channel dropout 0.1 in training, 1×1
//!   conv with bias (`conv_seg`), then bilinear (align_corners = false) to the input.
//!
//! Initialisation is the reference's `init_weights`: every conv N(0, 2/(k²·Cout/groups)) with
//! zero bias, BatchNorm weight 1 and bias 0 (0 for the attention's output BatchNorm, which the
//! reference's SyncBN config keeps), `conv_seg` N(0, 0.01²) as mmseg's decode heads.
//!
//! Size, against the reference code run by PyTorch (the fixture
//! `data-fixtures/parity/topformer.safetensors` records its counts) and BASELINES.md:
//! 4,839,667 parameters for 19 classes with the Cityscapes head of 128 channels (BASELINES:
//! 4.84 M), 5,062,646 with the ADE20K head of 256 channels and 150 classes (5.06 M; the
//! README's 5.1 M); 2.70 GMACs at 512×1024 (5.39 GFLOPs as `FlopCounterMode` counts them,
//! the attention's products included; BASELINES: 2.70 G; the paper's table: 3.56 GFLOPs) and
//! 1.75 GMACs at 512×512 with the ADE20K head (the README's 1.8 G). [`crate::count::topformer`]
//! gives these without building the model. A width multiplier below 1 scales every channel
//! count, the attention's key width included (8 heads always), for tests and the smoke preset.

use advent_nn::act::relu6;
use advent_nn::attention::attention;
use advent_nn::conv::ConvParams;
use advent_nn::dropout::dropout2d;
use advent_nn::pool::adaptive_avg_pool2d;
use advent_nn::resize::resize_bilinear;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::layers::{After, Conv2d, Groups, Unit, WeightInit};
use crate::mobile::drop_path_rate;
use crate::mobile::{
    conv_bn, conv_bn_init, conv_module, mb_blocks, Block, GatedFusion, InvertedResidual, MbBlock, Mixer, Mlp,
};
use crate::resnet::scale;
use crate::{ConfigError, Mode};

/// The token pyramid's inverted residual blocks: [kernel, expansion, output channels, stride].
pub const TOPFORMER_BLOCKS: [[usize; 4]; 10] = [
    [3, 1, 16, 1],
    [3, 4, 32, 2],
    [3, 3, 32, 1],
    [5, 3, 64, 2],
    [5, 3, 64, 1],
    [3, 3, 128, 2],
    [3, 3, 128, 1],
    [5, 6, 160, 2],
    [5, 6, 160, 1],
    [3, 6, 160, 1],
];
/// The blocks (0-based) whose outputs are the pyramid's taps (1/4, 1/8, 1/16, 1/32).
pub const TOPFORMER_TAPS: [usize; 4] = [2, 4, 6, 9];
/// Channels of the stem.
pub const TOPFORMER_STEM: usize = 16;
/// Attention blocks.
pub const TOPFORMER_DEPTH: usize = 4;
/// Heads of every attention block.
pub const TOPFORMER_HEADS: usize = 8;
/// Channels of each head's queries and keys.
pub const TOPFORMER_KEY_DIM: usize = 16;
/// Value channels per head over key channels (`attn_ratio`).
pub const TOPFORMER_ATTN_RATIO: usize = 2;
/// Hidden channels of the blocks' MLP over the token channels.
pub const TOPFORMER_MLP_RATIO: usize = 2;
/// Drop path rate of the last attention block (the first has 0).
pub const TOPFORMER_DROP_PATH: f32 = 0.1;
/// Channels of the injected maps and the head in the Cityscapes config (ADE20K's: 256).
pub const TOPFORMER_HEAD_CHANNELS: usize = 128;
/// Channel dropout before the classifier, in training.
pub const TOPFORMER_HEAD_DROPOUT: f32 = 0.1;
/// The input's height and width must be multiples of this (the token pyramid's stride).
pub const TOPFORMER_STRIDE: usize = 32;

/// What a TopFormer is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct TopFormerConfig {
    /// Input channels (3; 9 under LSM-CE).
    pub in_channels: usize,
    /// Output classes.
    pub num_classes: usize,
    /// Channels of the injected maps and the head, before the width multiplier:
    /// [`TOPFORMER_HEAD_CHANNELS`] (Cityscapes), or 256 (the reference's ADE20K config).
    pub head_channels: usize,
    /// Width multiplier of every channel count (1.0 is the reference's).
    pub width: f64,
}

impl TopFormerConfig {
    /// TopFormer-Base with the Cityscapes head for `in_channels` and `num_classes` at `width`.
    pub fn base(in_channels: usize, num_classes: usize, width: f64) -> Self {
        TopFormerConfig { in_channels, num_classes, head_channels: TOPFORMER_HEAD_CHANNELS, width }
    }

    /// An error unless the width is positive and finite and there are input channels, classes
    /// and head channels.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        ConfigError::check(self.width, self.in_channels, self.num_classes)?;
        if self.head_channels == 0 {
            return Err(ConfigError::HeadChannels);
        }
        Ok(())
    }

    /// `c` at this width.
    pub fn scaled(&self, c: usize) -> usize {
        scale(c, self.width)
    }

    /// The inverted residual blocks as (input, hidden, output channels, kernel, stride) at
    /// this width, the hidden width `round(input · expansion)` as the reference's.
    pub fn blocks(&self) -> Vec<MbBlock> {
        mb_blocks(&mut self.scaled(TOPFORMER_STEM), &TOPFORMER_BLOCKS, self.width)
    }

    /// Channels of the four taps (32, 64, 128, 160 at width 1).
    pub fn tap_channels(&self) -> [usize; 4] {
        let b = self.blocks();
        TOPFORMER_TAPS.map(|i| b[i].2)
    }

    /// Channels of the tokens: the taps' together (384 at width 1).
    pub fn token_channels(&self) -> usize {
        self.tap_channels().iter().sum()
    }

    /// Channels of each head's queries and keys (16 at width 1).
    pub fn key_dim(&self) -> usize {
        self.scaled(TOPFORMER_KEY_DIM)
    }

    /// The 1/64 token grid of an `(h, w)` input: the 1/32 tap's size halved, rounded up.
    pub fn token_grid(&self, hw: (usize, usize)) -> (usize, usize) {
        let s32 = self.tap_sizes(hw)[3];
        grid_of(s32)
    }

    /// Sizes of the four taps of an `(h, w)` input (each stride-2 conv rounds up, as PyTorch's
    /// with padding k/2).
    pub fn tap_sizes(&self, (h, w): (usize, usize)) -> [(usize, usize); 4] {
        let mut cur = (h.div_ceil(2), w.div_ceil(2));
        let mut taps = [(0, 0); 4];
        for (i, &[_, _, _, s]) in TOPFORMER_BLOCKS.iter().enumerate() {
            if s == 2 {
                cur = (cur.0.div_ceil(2), cur.1.div_ceil(2));
            }
            if let Some(j) = TOPFORMER_TAPS.iter().position(|&t| t == i) {
                taps[j] = cur;
            }
        }
        taps
    }
}
/// The attention of one block (`attn`).
#[derive(Clone, Debug)]
struct Attention {
    to_q: Unit,
    to_k: Unit,
    to_v: Unit,
    proj: Unit,
    heads: usize,
    key_dim: usize,
    value_dim: usize,
}

impl Attention {
    fn new(dim: usize, key_dim: usize, vb: VarBuilder) -> Result<Self> {
        let (heads, value_dim) = (TOPFORMER_HEADS, TOPFORMER_ATTN_RATIO * key_dim);
        let qk = |name: &str| conv_bn(dim, heads * key_dim, 1, 1, Groups::Dense, After::Bn, vb.pp(name));
        Ok(Attention {
            to_q: qk("to_q")?,
            to_k: qk("to_k")?,
            to_v: conv_bn(dim, heads * value_dim, 1, 1, Groups::Dense, After::Bn, vb.pp("to_v"))?,
            proj: conv_bn_init(heads * value_dim, dim, 0.0, vb.pp("proj").pp("1"))?,
            heads,
            key_dim,
            value_dim,
        })
    }
}

impl Mixer for Attention {
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        let heads = |t: Tensor, d: usize| t.reshape((b, self.heads, d, h * w))?.transpose(2, 3); // (B, heads, HW, d)
        let q = heads(self.to_q.forward(x, train)?, self.key_dim)?;
        let k = heads(self.to_k.forward(x, train)?, self.key_dim)?;
        let v = heads(self.to_v.forward(x, train)?, self.value_dim)?;
        let y = attention(&q, &k, &v, 1.0)?; // (B, heads, HW, dv)
        let y = y.transpose(2, 3)?.reshape((b, self.heads * self.value_dim, h, w))?;
        self.proj.forward(&relu6(&y)?, train)
    }
}

/// The semantic injection of one tap (`SIM.{i}`, the reference's `InjectionMultiSum`): the
/// gated fusion SeaFormer's head also uses, plus the upsampled global embedding.
#[derive(Clone, Debug)]
struct Injection {
    gated: GatedFusion,
    global_embedding: Unit,
}

impl Injection {
    fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Injection {
            gated: GatedFusion::new(cin, cin, cout, vb.clone())?,
            global_embedding: conv_module(cin, cout, After::Bn, vb.pp("global_embedding"))?,
        })
    }

    fn forward(&self, local: &Tensor, global: &Tensor, train: bool) -> Result<Tensor> {
        let (_, _, h, w) = local.dims4()?;
        let feat = resize_bilinear(&self.global_embedding.forward(global, train)?, (h, w), false)?;
        self.gated.forward(local, global, train)? + feat
    }
}

/// TopFormer (see the module documentation).
#[derive(Clone, Debug)]
pub struct TopFormer {
    cfg: TopFormerConfig,
    stem: Unit,
    layers: Vec<InvertedResidual>,
    blocks: Vec<Block<Attention>>,
    /// Taps 1, 2 and 3 (1/8, 1/16, 1/32).
    injections: Vec<Injection>,
    linear_fuse: Unit,
    conv_seg: Conv2d,
}

impl TopFormer {
    /// Builds the network with its variables under `vb` (`backbone.*`, `decode_head.*`).
    pub fn new(cfg: &TopFormerConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let bb = vb.pp("backbone");
        let tpm = bb.pp("tpm");
        let stem_c = cfg.scaled(TOPFORMER_STEM);
        let stem = conv_bn(cfg.in_channels, stem_c, 3, 2, Groups::Dense, After::BnRelu, tpm.pp("stem").pp("0"))?;
        let layers = (cfg.blocks().into_iter().enumerate())
            .map(|(i, b)| InvertedResidual::new(b, tpm.pp(format!("layer{}", i + 1))))
            .collect::<Result<Vec<_>>>()?;
        let (dim, key_dim) = (cfg.token_channels(), cfg.key_dim());
        let trans = bb.pp("trans").pp("transformer_blocks");
        let blocks = (0..TOPFORMER_DEPTH)
            .map(|i| {
                let vb = trans.pp(i);
                Ok(Block {
                    attn: Attention::new(dim, key_dim, vb.pp("attn"))?,
                    mlp: Mlp::new(dim, TOPFORMER_MLP_RATIO * dim, vb.pp("mlp"))?,
                    drop_path: drop_path_rate(i, TOPFORMER_DEPTH, TOPFORMER_DROP_PATH),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let head = cfg.scaled(cfg.head_channels);
        let taps = cfg.tap_channels();
        let injections =
            (1..4).map(|i| Injection::new(taps[i], head, bb.pp("SIM").pp(i))).collect::<Result<Vec<_>>>()?;
        let dh = vb.pp("decode_head");
        let one = ConvParams::default();
        Ok(TopFormer {
            cfg: cfg.clone(),
            stem,
            layers,
            blocks,
            injections,
            linear_fuse: conv_module(head, head, After::BnRelu, dh.pp("linear_fuse"))?,
            conv_seg: Conv2d::new(head, cfg.num_classes, 1, one, true, WeightInit::Normal(0.01), dh.pp("conv_seg"))?,
        })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &TopFormerConfig {
        &self.cfg
    }

    /// The four taps of the token pyramid (1/4, 1/8, 1/16, 1/32).
    pub fn pyramid(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let mut cur = self.stem.forward(x, train)?;
        let mut taps = Vec::with_capacity(4);
        for (i, layer) in self.layers.iter().enumerate() {
            cur = layer.forward(&cur, train)?;
            if TOPFORMER_TAPS.contains(&i) {
                taps.push(cur.clone());
            }
        }
        Ok(taps)
    }

    /// The tokens (B, 384, h/64, w/64) after the attention blocks, from the taps; the blocks'
    /// drop path masks in training come from the mode's seed (`seed + 2i` and `seed + 2i + 1`
    /// for block i).
    pub fn tokens(&self, taps: &[Tensor], mode: Mode) -> Result<Tensor> {
        let (_, _, h32, w32) = taps[3].dims4()?;
        let grid = grid_of((h32, w32));
        let pooled = taps.iter().map(|t| adaptive_avg_pool2d(t, grid)).collect::<Result<Vec<_>>>()?;
        let mut x = Tensor::cat(&pooled, 1)?;
        let seed = mode.dropout_seed().unwrap_or(0);
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(&x, mode, seed.wrapping_add(2 * i as u64))?;
        }
        Ok(x)
    }

    /// The logits (B, classes, H, W) of images (B, in_channels, H, W) with H and W multiples
    /// of 32. Training draws the drop path masks from the mode's seed and the head's channel
    /// dropout from the seed plus 8.
    pub fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let (h, w) = crate::layers::check_input("TopFormer", x, self.cfg.in_channels, TOPFORMER_STRIDE)?;
        let train = mode.is_train();
        let taps = self.pyramid(x, train)?;
        let tokens = self.tokens(&taps, mode)?;
        let mut sum: Option<Tensor> = None;
        let mut offset = self.cfg.tap_channels()[0];
        for (inj, tap) in self.injections.iter().zip(&taps[1..]) {
            let c = tap.dim(1)?;
            let y = inj.forward(tap, &tokens.narrow(1, offset, c)?, train)?;
            offset += c;
            sum = Some(match sum {
                None => y,
                Some(s) => {
                    let (_, _, h8, w8) = s.dims4()?;
                    (s + resize_bilinear(&y, (h8, w8), false)?)?
                }
            });
        }
        let Some(sum) = sum else { unreachable!("three injections") };
        let mut y = self.linear_fuse.forward(&sum, train)?;
        if let Some(seed) = mode.dropout_seed() {
            y = dropout2d(&y, TOPFORMER_HEAD_DROPOUT, seed.wrapping_add(2 * TOPFORMER_DEPTH as u64))?;
        }
        resize_bilinear(&self.conv_seg.forward(&y)?, (h, w), false)
    }

    /// [`TopFormer::forward_mode`] in evaluation (`train = false`) or training with seed 0.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_mode(x, if train { Mode::Train { dropout_seed: 0 } } else { Mode::Eval })
    }
}

/// The 1/64 token grid of a 1/32 map of `(h, w)`: each side halved, rounded up (the
/// reference's `(H − 1) // 2 + 1`).
fn grid_of((h, w): (usize, usize)) -> (usize, usize) {
    ((h - 1) / 2 + 1, (w - 1) / 2 + 1)
}
