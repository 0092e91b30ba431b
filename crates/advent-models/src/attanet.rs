//! AttaNet (Song et al., AAAI 2021) as the authors' code builds it (songqi-github/AttaNet,
//! `AttaNet.py` and `backbone.py` at commit 7ccb67b), with its state_dict names:
//! - **encoder** (`head.resnet`): torchvision's ResNet-18 at output stride 32 (our
//!   [`ResNet`]); layer2, layer3 and layer4 give `feat8` (128 ch), `feat16` (256) and `feat32`
//!   (512). The reference's ResNet keeps an unused `fc` (513,000 parameters) that this model
//!   does not build;
//! - **Attention Fusion Module** (`head.afm`, `head.conv_head16`, `head.conv_head32`):
//!   f16 = 3×3-BN-ReLU(feat16 → 128); α = sigmoid(BN(1×1 without bias(global average pool(
//!   1×1-BN-ReLU(concat(f16, nearest-up(feat32)))))), one weight a channel; the fused map
//!   f16·(1 − α) + nearest-up(3×3-BN-ReLU(feat32 → 128)·α), then 3×3-BN-ReLU (`conv_head1`);
//! - **Strip Attention Module** (`head.sam`): q = 1×1-BN-ReLU(x → 64) averaged over H
//!   (B × W × 64); k = 1×1-BN-ReLU(x → 64) flattened (B × 64 × HW); the attention
//!   softmax over W of q·k (B × W × HW); v = 1×1-BN-ReLU(x → 128) averaged over H
//!   (B × 128 × W); out = x + v·attention;
//! - **outputs**: nearest-up to 1/8, 3×3-BN-ReLU (`conv_head2`), then `conv_out`
//!   (3×3-BN-ReLU 128 → 128, channel dropout 0.1 in training, 1×1 without bias → classes),
//!   bilinear with align_corners = true to the input. The two auxiliary outputs (training
//!   only; `conv_out1` on the fused 1/16 map, `conv_out2` on feat8, each 3×3 128 → 64) are the
//!   same kind of head; [`AttaNet::forward_with_aux`] gives them.
//!
//! Initialisation is the reference's: the ResNet as torchvision's, every other conv
//! `kaiming_normal_(a = 1)` (N(0, 1/fan_in)), BatchNorm weight 1 and bias 0.
//!
//! Size, against the reference code run by PyTorch (the fixture
//! `data-fixtures/parity/attanet.safetensors` records its counts) and BASELINES.md:
//! 12,639,424 parameters at inference for 19 classes without the unused `fc` (BASELINES:
//! 12.64 M computed; the paper's table does not list parameters), 150,144 more in the
//! auxiliary outputs; 22.85 GMACs at 512×1024 for the inference network, the strip
//! attention's two batched products included (BASELINES: 22.9 G; the paper's table: 23.91
//! GFLOPs). [`crate::count::attanet`] gives these without building the model. A width
//! multiplier below 1 scales every channel count for tests and the smoke preset.

use advent_nn::dropout::dropout2d;
use advent_nn::pool::global_avg_pool2d;
use advent_nn::resize::{resize_bilinear, upsample_nearest};
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::layers::{batch_norm, After, BatchNorm, Conv2d, Groups, Unit, WeightInit};
use crate::resnet::{scale, Backbone, ResNet, ResNetConfig};
use crate::{ConfigError, Mode};

/// Channels of the fused maps.
pub const ATTANET_CHANNELS: usize = 128;
/// Channels of the strip attention's queries and keys.
pub const STRIP_KEY_CHANNELS: usize = 64;
/// Middle channels of the auxiliary outputs.
pub const AUX_OUT_CHANNELS: usize = 64;
/// Channel dropout before every output's classifier, in training.
pub const OUT_DROPOUT: f32 = 0.1;
/// The input's height and width must be multiples of this (the encoder's stride).
pub const ATTANET_STRIDE: usize = 32;

/// Every conv outside the encoder: `kaiming_normal_(a = 1)`.
const INIT: WeightInit = WeightInit::NormalFanIn;

/// What an AttaNet is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct AttaNetConfig {
    /// Input channels (3; 9 under LSM-CE).
    pub in_channels: usize,
    /// Output classes.
    pub num_classes: usize,
    /// Width multiplier of every channel count, the encoder's included (1.0 is the paper's).
    pub width: f64,
}

impl AttaNetConfig {
    /// An error unless the width is positive and finite and there are input channels and
    /// classes.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        self.encoder().validate()?;
        if self.num_classes == 0 {
            return Err(ConfigError::NumClasses);
        }
        Ok(())
    }

    /// The ResNet-18 encoder's configuration (output stride 32).
    pub fn encoder(&self) -> ResNetConfig {
        ResNetConfig { in_channels: self.in_channels, width: self.width, ..ResNetConfig::new(Backbone::ResNet18) }
    }

    /// `c` at this width.
    pub fn scaled(&self, c: usize) -> usize {
        scale(c, self.width)
    }
}

/// A conv-BN-ReLU with the reference's initialisation (its `ConvBNReLU`, named `conv`/`bn`).
fn cbr(cin: usize, cout: usize, k: usize, vb: VarBuilder) -> Result<Unit> {
    Unit::new(cin, cout, k, 1, Groups::Dense, After::BnRelu, INIT, vb)
}

/// The reference's `AttaNetOutput`: 3×3-BN-ReLU, channel dropout in training, 1×1 without
/// bias.
#[derive(Clone, Debug)]
struct Output {
    conv: Unit,
    conv_out: Conv2d,
}

impl Output {
    fn new(cin: usize, mid: usize, classes: usize, vb: VarBuilder) -> Result<Self> {
        let one = advent_nn::conv::ConvParams::default();
        Ok(Output {
            conv: cbr(cin, mid, 3, vb.pp("conv"))?,
            conv_out: Conv2d::new(mid, classes, 1, one, false, INIT, vb.pp("conv_out"))?,
        })
    }

    fn forward(&self, x: &Tensor, mode: Mode, seed: u64) -> Result<Tensor> {
        let mut y = self.conv.forward(x, mode.is_train())?;
        if mode.is_train() {
            y = dropout2d(&y, OUT_DROPOUT, seed)?;
        }
        self.conv_out.forward(&y)
    }
}

/// The strip attention module (`head.sam`).
#[derive(Clone, Debug)]
struct StripAttention {
    query: Unit,
    key: Unit,
    value: Unit,
}

impl StripAttention {
    fn new(c: usize, key: usize, vb: VarBuilder) -> Result<Self> {
        Ok(StripAttention {
            query: cbr(c, key, 1, vb.pp("conv1"))?,
            key: cbr(c, key, 1, vb.pp("conv2"))?,
            value: cbr(c, c, 1, vb.pp("conv3"))?,
        })
    }

    /// (B, C, H, W) → (B, C, H, W).
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        // (B, K, H, W) → mean over H → (B, W, K)
        let q = self.query.forward(x, train)?.mean(2)?.transpose(1, 2)?.contiguous()?;
        let k = self.key.forward(x, train)?.flatten_from(2)?; // (B, K, HW)
        let v = self.value.forward(x, train)?.mean(2)?; // (B, C, W)
        strip_attention(x, &q, &k, &v)
    }
}

/// The attention fusion module's gate (`head.afm`).
#[derive(Clone, Debug)]
struct FusionGate {
    conv: Unit,
    conv_atten: Conv2d,
    bn_atten: BatchNorm,
}

impl FusionGate {
    fn new(cin: usize, c: usize, vb: VarBuilder) -> Result<Self> {
        let one = advent_nn::conv::ConvParams::default();
        Ok(FusionGate {
            conv: cbr(cin, c, 1, vb.pp("conv"))?,
            conv_atten: Conv2d::new(c, c, 1, one, false, INIT, vb.pp("conv_atten"))?,
            bn_atten: batch_norm(c, vb.pp("bn_atten"))?,
        })
    }

    /// α (B, C, 1, 1) of f16 (B, C, H, W) and feat32 (B, C32, H/2, W/2).
    fn forward(&self, f16: &Tensor, feat32: &Tensor, train: bool) -> Result<Tensor> {
        let up = upsample_nearest(feat32, 2, 2)?;
        let feat = self.conv.forward(&Tensor::cat(&[f16, &up], 1)?, train)?;
        let a = self.conv_atten.forward(&global_avg_pool2d(&feat)?)?;
        candle_nn::ops::sigmoid(&self.bn_atten.forward_t(&a, train)?)
    }
}

/// AttaNet (see the module documentation).
#[derive(Clone, Debug)]
pub struct AttaNet {
    cfg: AttaNetConfig,
    resnet: ResNet,
    afm: FusionGate,
    conv_head16: Unit,
    conv_head32: Unit,
    conv_head1: Unit,
    sam: StripAttention,
    conv_head2: Unit,
    conv_out: Output,
    /// `conv_out1` (on the fused 1/16 map) and `conv_out2` (on feat8).
    aux: [Output; 2],
}

impl AttaNet {
    /// Builds the network with its variables under `vb` (the reference's `head.*`,
    /// `conv_out*`).
    pub fn new(cfg: &AttaNetConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let head = vb.pp("head");
        let enc = cfg.encoder();
        let ch = enc.out_channels();
        let c = cfg.scaled(ATTANET_CHANNELS);
        let k = cfg.num_classes;
        let aux = cfg.scaled(AUX_OUT_CHANNELS);
        Ok(AttaNet {
            cfg: cfg.clone(),
            resnet: ResNet::new(&enc, head.pp("resnet"))?,
            afm: FusionGate::new(c + ch[5], c, head.pp("afm"))?,
            conv_head16: cbr(ch[4], c, 3, head.pp("conv_head16"))?,
            conv_head32: cbr(ch[5], c, 3, head.pp("conv_head32"))?,
            conv_head1: cbr(c, c, 3, head.pp("conv_head1"))?,
            sam: StripAttention::new(c, cfg.scaled(STRIP_KEY_CHANNELS), head.pp("sam"))?,
            conv_head2: cbr(c, c, 3, head.pp("conv_head2"))?,
            conv_out: Output::new(c, c, k, vb.pp("conv_out"))?,
            aux: [Output::new(c, aux, k, vb.pp("conv_out1"))?, Output::new(ch[3], aux, k, vb.pp("conv_out2"))?],
        })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &AttaNetConfig {
        &self.cfg
    }

    /// The three maps the outputs read, from the encoder's feature maps (its
    /// [`ResNet::forward_features`]): the 1/8 map after the strip attention, the fused 1/32
    /// map upsampled to 1/16, and feat8.
    pub fn decode(&self, feats: &[Tensor], train: bool) -> Result<[Tensor; 3]> {
        let (feat8, feat16, feat32) = (&feats[3], &feats[4], &feats[5]);
        let f16 = self.conv_head16.forward(feat16, train)?;
        let alpha = self.afm.forward(&f16, feat32, train)?; // (B, C, 1, 1)
        let f32_up = upsample_nearest(&self.conv_head32.forward(feat32, train)?.broadcast_mul(&alpha)?, 2, 2)?;
        let fused = (f16.broadcast_mul(&alpha.affine(-1.0, 1.0)?)? + &f32_up)?;
        let fused = self.sam.forward(&self.conv_head1.forward(&fused, train)?, train)?;
        let up = self.conv_head2.forward(&upsample_nearest(&fused, 2, 2)?, train)?;
        Ok([up, f32_up, feat8.clone()])
    }

    /// The encoder (`head.resnet`).
    pub fn encoder(&self) -> &ResNet {
        &self.resnet
    }

    /// The logits of the decoded maps ([`AttaNet::decode`]) at the input size `hw`, and with
    /// `aux` the two auxiliary logits; the outputs' channel dropout in training is drawn from
    /// the mode's seed (the main output) and the seed plus 1 and 2.
    pub fn outputs(
        &self,
        maps: &[Tensor; 3],
        hw: (usize, usize),
        mode: Mode,
        aux: bool,
    ) -> Result<(Tensor, Vec<Tensor>)> {
        // Unused in evaluation, which has no dropout.
        let seed = mode.dropout_seed().unwrap_or(0);
        let up = |t: Tensor| resize_bilinear(&t, hw, true);
        let main = up(self.conv_out.forward(&maps[0], mode, seed)?)?;
        let mut extra = Vec::new();
        if aux {
            for (i, (head, map)) in self.aux.iter().zip(&maps[1..]).enumerate() {
                extra.push(up(head.forward(map, mode, seed.wrapping_add(1 + i as u64))?)?);
            }
        }
        Ok((main, extra))
    }

    /// The logits (B, classes, H, W) and, with `aux`, the two auxiliary logits at the input
    /// size, of images (B, in_channels, H, W) with H and W multiples of 32.
    pub fn forward_with_aux(&self, x: &Tensor, mode: Mode, aux: bool) -> Result<(Tensor, Vec<Tensor>)> {
        let (h, w) = crate::layers::check_input("AttaNet", x, self.cfg.in_channels, ATTANET_STRIDE)?;
        let feats = self.resnet.forward_features(x, mode.is_train())?;
        let maps = self.decode(&feats, mode.is_train())?;
        self.outputs(&maps, (h, w), mode, aux)
    }

    /// The logits (B, classes, H, W) of images (B, in_channels, H, W).
    pub fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        Ok(self.forward_with_aux(x, mode, false)?.0)
    }
}

/// The strip attention of `x` (B, C, H, W) once its convs have given the queries q
/// (B, W, K, averaged over H), the keys k (B, K, H·W) and the values v (B, C, W, averaged
/// over H): `x + v · softmax_W(q · k)`, the softmax over the W queries of each key position,
/// as the reference's `nn.Softmax(dim=1)` takes it.
pub fn strip_attention(x: &Tensor, q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let attention = candle_nn::ops::softmax(&q.matmul(k)?, 1)?; // (B, W, H·W)
    x + v.matmul(&attention)?.reshape(x.dims())?
}
