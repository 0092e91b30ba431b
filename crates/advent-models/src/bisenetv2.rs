//! BiSeNetV2 (Yu et al., IJCV 2021) as mmsegmentation 1.2.2 builds its default
//! (`configs/_base_/models/bisenetv2.py`: backbone `BiSeNetV2`, decode head `FCNHead`, four
//! auxiliary `FCNHead`s), with mmseg's `EncoderDecoder` state_dict names, so that its weights
//! load by name:
//! - **detail branch** (`backbone.detail.detail_branch.{0,1,2}`): three stages of 3×3
//!   conv-BN-ReLU, [64 s2, 64], [64 s2, 64, 64], [128 s2, 128, 128], to 128 channels at 1/8;
//! - **semantic branch** (`backbone.semantic`): the stem (3×3 s2 → 16; then 1×1 → 8 and
//!   3×3 s2 → 16 beside a 3×3/2/1 max-pool, concatenated, 3×3 → 16) at 1/4;
//!   gather-and-expansion layers (expansion 6: 3×3 conv, a depthwise conv with 6 outputs
//!   per channel, 1×1 back; the stride-2 layers take a second depthwise conv and a
//!   depthwise-separable shortcut), stages GE(16→32, s2)+1, GE(32→64, s2)+1, GE(64→128, s2)+3;
//!   the context embedding (global average pool → BN → 1×1-BN-ReLU → broadcast add →
//!   3×3-BN-ReLU);
//! - **bilateral guided aggregation** (`backbone.bga`, 128 channels): the detail map through a
//!   depthwise-separable conv gated by the sigmoid of the semantic map (3×3-BN, bilinearly
//!   up ×4), plus the detail map down to 1/32 (3×3 s2-BN, 3×3/2/1 average pool counting the
//!   padding) gated by the sigmoid of the semantic map's depthwise-separable conv, up ×4;
//!   the sum through 3×3-BN-ReLU;
//! - **head** (`decode_head`): 3×3 128 → 1024-BN-ReLU, channel dropout 0.1 in training,
//!   1×1 → classes at 1/8, then bilinear (align_corners = false) to the input size;
//! - **auxiliary heads** (`auxiliary_head.{0..3}`, training only): FCN heads of two 3×3
//!   conv-BN-ReLU and the same dropout and classifier on the stem (16 → 16), stage 2 (32 → 64),
//!   stage 3 (64 → 256) and stage 4 (128 → 1024). [`BiSeNetV2::forward_heads`] gives them;
//!   evaluation, prediction, counts and timing use the main head alone.
//!
//! Initialisation is mmseg's: every conv `kaiming_normal_(fan_out, relu)` with bias 0, the
//! classifiers `normal_(0, 0.01)`, BatchNorm weight 1 and bias 0.
//!
//! Size, against mmseg's model (the fixture `data-fixtures/parity/bisenetv2.safetensors`
//! records mmseg's own counts) and BASELINES.md: 3,358,883 parameters at inference for 19
//! classes (BASELINES: 3.36 M) and 11,445,372 in the auxiliary heads (11.45 M); 24.60 GMACs
//! (49.21 GFLOPs) at 512×1024 (BASELINES: 24.6 G; the paper's table: 36.46 GFLOPs, from a
//! counter it does not name). [`crate::count::bisenetv2`] gives these without building the
//! model. A width multiplier below 1 scales every channel count (`max(1, round(c · width))`;
//! the stem's 1×1 halves its width, at least 1) for tests and the smoke preset.

use advent_nn::act::add_relu;
use advent_nn::conv::ConvParams;
use advent_nn::dropout::dropout2d;
use advent_nn::pool::{avg_pool2d, global_avg_pool2d, max_pool2d};
use advent_nn::resize::resize_bilinear;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::layers::{batch_norm, After, BatchNorm, Conv2d, Groups, Unit, WeightInit};
use crate::resnet::scale;
use crate::{ConfigError, Mode};

/// Channels of the detail branch's three stages.
pub const DETAIL_CHANNELS: [usize; 3] = [64, 64, 128];
/// Channels of the semantic branch's four stages (the last is the aggregation's too).
pub const SEMANTIC_CHANNELS: [usize; 4] = [16, 32, 64, 128];
/// Middle channels of a gather-and-expansion layer over its input channels.
pub const EXPANSION: usize = 6;
/// Middle channels of the decode head.
pub const HEAD_CHANNELS: usize = 1024;
/// Middle channels of the four auxiliary heads (on semantic stages 1..4).
pub const AUX_CHANNELS: [usize; 4] = [16, 64, 256, 1024];
/// Channel dropout before every head's classifier, in training.
pub const HEAD_DROPOUT: f32 = 0.1;
/// The input's height and width must be multiples of this (the semantic branch's stride).
pub const BISENET_STRIDE: usize = 32;

/// What a BiSeNetV2 is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct BiSeNetV2Config {
    /// Input channels (3; 9 under LSM-CE).
    pub in_channels: usize,
    /// Output classes.
    pub num_classes: usize,
    /// Width multiplier of every channel count (1.0 is mmseg's network).
    pub width: f64,
}

impl BiSeNetV2Config {
    /// An error unless the width is positive and finite and there are input channels and
    /// classes.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        ConfigError::check(self.width, self.in_channels, self.num_classes)
    }

    /// `c` at this width.
    pub fn scaled(&self, c: usize) -> usize {
        scale(c, self.width)
    }

    /// Channels of the detail stages.
    pub fn detail(&self) -> [usize; 3] {
        DETAIL_CHANNELS.map(|c| self.scaled(c))
    }

    /// Channels of the semantic stages.
    pub fn semantic(&self) -> [usize; 4] {
        SEMANTIC_CHANNELS.map(|c| self.scaled(c))
    }

    /// The stem's narrow width (mmseg's `out_channels // 2`, at least 1).
    pub fn stem_mid(&self) -> usize {
        (self.semantic()[0] / 2).max(1)
    }

    /// The stages of gather-and-expansion layers, as (cin, cout, stride) of each layer.
    pub fn ge_layers(&self) -> [Vec<(usize, usize, usize)>; 3] {
        let s = self.semantic();
        let stage = |i: usize, repeats: usize| {
            let mut v = vec![(s[i - 1], s[i], 2)];
            v.extend(std::iter::repeat_n((s[i], s[i], 1), repeats));
            v
        };
        [stage(1, 1), stage(2, 1), stage(3, 3)]
    }
}

/// Every conv of the network is initialised as mmseg's `Kaiming` init_cfg says.
const INIT: WeightInit = WeightInit::KaimingNormalFanOut;

/// Conv-BN-ReLU, dense.
fn cbr(cin: usize, cout: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Unit> {
    Unit::new(cin, cout, k, stride, Groups::Dense, After::BnRelu, INIT, vb)
}

/// Conv-BN, dense.
fn cb(cin: usize, cout: usize, k: usize, stride: usize, vb: VarBuilder) -> Result<Unit> {
    Unit::new(cin, cout, k, stride, Groups::Dense, After::Bn, INIT, vb)
}

/// A depthwise conv (`m` outputs a channel) with BatchNorm, and ReLU when `relu`.
fn depthwise(c: usize, m: usize, stride: usize, relu: bool, vb: VarBuilder) -> Result<Unit> {
    let after = if relu { After::BnRelu } else { After::Bn };
    Unit::new(c, m * c, 3, stride, Groups::Depthwise(m), after, INIT, vb)
}

/// mmcv's `DepthwiseSeparableConvModule` as BiSeNetV2 uses it: a 3×3 depthwise conv with
/// BatchNorm (no activation) at `{vb}.depthwise_conv`, then a 1×1 conv at
/// `{vb}.pointwise_conv`, with BatchNorm or, where `pointwise_bn` is false, a bias.
#[derive(Clone, Debug)]
struct Separable {
    depthwise: Unit,
    pointwise: Unit,
}

impl Separable {
    fn new(cin: usize, cout: usize, stride: usize, pointwise_bn: bool, vb: VarBuilder) -> Result<Self> {
        let depthwise = depthwise(cin, 1, stride, false, vb.pp("depthwise_conv"))?;
        let after = if pointwise_bn { After::Bn } else { After::Bias };
        let pointwise = Unit::new(cin, cout, 1, 1, Groups::Dense, after, INIT, vb.pp("pointwise_conv"))?;
        Ok(Separable { depthwise, pointwise })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.pointwise.forward(&self.depthwise.forward(x, train)?, train)
    }
}

/// The stem of the semantic branch (`stage1`).
#[derive(Clone, Debug)]
struct Stem {
    conv_first: Unit,
    convs: [Unit; 2],
    fuse_last: Unit,
}

impl Stem {
    fn new(cfg: &BiSeNetV2Config, vb: VarBuilder) -> Result<Self> {
        let (c, mid) = (cfg.semantic()[0], cfg.stem_mid());
        Ok(Stem {
            conv_first: cbr(cfg.in_channels, c, 3, 2, vb.pp("conv_first"))?,
            convs: [cbr(c, mid, 1, 1, vb.pp("convs.0"))?, cbr(mid, c, 3, 2, vb.pp("convs.1"))?],
            fuse_last: cbr(2 * c, c, 3, 1, vb.pp("fuse_last"))?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let x = self.conv_first.forward(x, train)?;
        let left = self.convs[1].forward(&self.convs[0].forward(&x, train)?, train)?;
        let right = max_pool2d(&x, 3, 2, 1)?;
        self.fuse_last.forward(&Tensor::cat(&[&left, &right], 1)?, train)
    }
}

/// A gather-and-expansion layer (mmseg's `GELayer`).
#[derive(Clone, Debug)]
struct GeLayer {
    conv1: Unit,
    /// One depthwise conv (stride 1) or two (stride 2: the strided expansion without
    /// activation, then a plain depthwise conv with ReLU).
    dwconv: Vec<Unit>,
    conv2: Unit,
    /// The depthwise-separable shortcut of a stride-2 layer.
    shortcut: Option<Separable>,
}

impl GeLayer {
    fn new(cin: usize, cout: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let mid = cin * EXPANSION;
        let dw = vb.pp("dwconv");
        let (dwconv, shortcut) = if stride == 1 {
            (vec![depthwise(cin, EXPANSION, 1, true, dw.pp("0"))?], None)
        } else {
            let units =
                vec![depthwise(cin, EXPANSION, stride, false, dw.pp("0"))?, depthwise(mid, 1, 1, true, dw.pp("1"))?];
            (units, Some(Separable::new(cin, cout, stride, true, vb.pp("shortcut.0"))?))
        };
        Ok(GeLayer {
            conv1: cbr(cin, cin, 3, 1, vb.pp("conv1"))?,
            dwconv,
            conv2: cb(mid, cout, 1, 1, vb.pp("conv2.0"))?,
            shortcut,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut y = self.conv1.forward(x, train)?;
        for u in &self.dwconv {
            y = u.forward(&y, train)?;
        }
        let y = self.conv2.forward(&y, train)?;
        match &self.shortcut {
            Some(s) => add_relu(&y, &s.forward(x, train)?),
            None => add_relu(&y, x),
        }
    }
}

/// The context embedding block (`stage4_CEBlock`).
#[derive(Clone, Debug)]
struct ContextEmbedding {
    /// `gap.1`: the BatchNorm of the pooled (B, C, 1, 1) map.
    gap_bn: BatchNorm,
    conv_gap: Unit,
    conv_last: Unit,
}

impl ContextEmbedding {
    fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(ContextEmbedding {
            gap_bn: batch_norm(c, vb.pp("gap.1"))?,
            conv_gap: cbr(c, c, 1, 1, vb.pp("conv_gap"))?,
            conv_last: cbr(c, c, 3, 1, vb.pp("conv_last"))?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let g = self.gap_bn.forward_t(&global_avg_pool2d(x)?, train)?;
        let g = self.conv_gap.forward(&g, train)?; // (B, C, 1, 1)
        self.conv_last.forward(&x.broadcast_add(&g)?, train)
    }
}

/// The bilateral guided aggregation layer (`bga`).
#[derive(Clone, Debug)]
struct Aggregation {
    detail_dwconv: Separable,
    detail_down: Unit,
    semantic_conv: Unit,
    semantic_dwconv: Separable,
    conv: Unit,
}

impl Aggregation {
    fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Aggregation {
            detail_dwconv: Separable::new(c, c, 1, false, vb.pp("detail_dwconv.0"))?,
            detail_down: cb(c, c, 3, 2, vb.pp("detail_down.0"))?,
            semantic_conv: cb(c, c, 3, 1, vb.pp("semantic_conv.0"))?,
            semantic_dwconv: Separable::new(c, c, 1, false, vb.pp("semantic_dwconv.0"))?,
            conv: cbr(c, c, 3, 1, vb.pp("conv"))?,
        })
    }

    /// The detail map (B, C, H/8, W/8) and the semantic one (B, C, H/32, W/32) → (B, C, H/8, W/8).
    fn forward(&self, detail: &Tensor, semantic: &Tensor, train: bool) -> Result<Tensor> {
        let d = self.detail_dwconv.forward(detail, train)?;
        let (_, _, h, w) = d.dims4()?;
        let down = avg_pool2d(&self.detail_down.forward(detail, train)?, 3, 2, 1)?;
        let s = resize_bilinear(&self.semantic_conv.forward(semantic, train)?, (h, w), false)?;
        let sd = self.semantic_dwconv.forward(semantic, train)?;
        let fuse1 = d.mul(&candle_nn::ops::sigmoid(&s)?)?;
        let fuse2 = resize_bilinear(&down.mul(&candle_nn::ops::sigmoid(&sd)?)?, (h, w), false)?;
        self.conv.forward(&(fuse1 + fuse2)?, train)
    }
}

/// mmseg's `FCNHead` (`concat_input = False`): 3×3 conv-BN-ReLU units, channel dropout in
/// training, a 1×1 classifier with bias (`conv_seg`).
#[derive(Clone, Debug)]
struct FcnHead {
    convs: Vec<Unit>,
    conv_seg: Conv2d,
}

impl FcnHead {
    fn new(cin: usize, mid: usize, n: usize, classes: usize, vb: VarBuilder) -> Result<Self> {
        let convs = (0..n)
            .map(|i| cbr(if i == 0 { cin } else { mid }, mid, 3, 1, vb.pp("convs").pp(i.to_string())))
            .collect::<Result<_>>()?;
        let one = ConvParams::default();
        let conv_seg = Conv2d::new(mid, classes, 1, one, true, WeightInit::Normal(0.01), vb.pp("conv_seg"))?;
        Ok(FcnHead { convs, conv_seg })
    }

    /// Logits at the input's resolution; `dropout_seed` draws the channel dropout in training.
    fn forward(&self, x: &Tensor, mode: Mode, dropout_seed: u64) -> Result<Tensor> {
        let train = mode.is_train();
        let mut y = x.clone();
        for u in &self.convs {
            y = u.forward(&y, train)?;
        }
        if train {
            y = dropout2d(&y, HEAD_DROPOUT, dropout_seed)?;
        }
        self.conv_seg.forward(&y)
    }
}

/// What [`BiSeNetV2::forward_heads`] returns.
#[derive(Clone, Debug)]
pub struct HeadOutputs {
    /// The main head's logits at 1/8 of the input (B, classes, H/8, W/8).
    pub logits: Tensor,
    /// The four auxiliary heads' logits at strides 4, 8, 16 and 32, when asked for.
    pub aux: Vec<Tensor>,
}

/// BiSeNetV2 (see the module documentation).
#[derive(Clone, Debug)]
pub struct BiSeNetV2 {
    cfg: BiSeNetV2Config,
    detail: Vec<Vec<Unit>>,
    stem: Stem,
    stages: Vec<Vec<GeLayer>>,
    context: ContextEmbedding,
    bga: Aggregation,
    head: FcnHead,
    aux: Vec<FcnHead>,
}

impl BiSeNetV2 {
    /// Builds the network with its variables under `vb` (mmseg's `backbone.*`,
    /// `decode_head.*` and `auxiliary_head.{i}.*`).
    pub fn new(cfg: &BiSeNetV2Config, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let backbone = vb.pp("backbone");
        let dvb = backbone.pp("detail.detail_branch");
        let d = cfg.detail();
        let mut cin = cfg.in_channels;
        let mut detail = Vec::with_capacity(3);
        for (i, &c) in d.iter().enumerate() {
            let n = if i == 0 { 2 } else { 3 };
            let svb = dvb.pp(i.to_string());
            let stage = (0..n)
                .map(|j| cbr(if j == 0 { cin } else { c }, c, 3, if j == 0 { 2 } else { 1 }, svb.pp(j.to_string())))
                .collect::<Result<Vec<_>>>()?;
            detail.push(stage);
            cin = c;
        }
        let svb = backbone.pp("semantic");
        let stem = Stem::new(cfg, svb.pp("stage1"))?;
        let stages = cfg
            .ge_layers()
            .iter()
            .enumerate()
            .map(|(i, layers)| {
                let vb = svb.pp(format!("stage{}", i + 2));
                layers
                    .iter()
                    .enumerate()
                    .map(|(j, &(cin, cout, s))| GeLayer::new(cin, cout, s, vb.pp(j.to_string())))
                    .collect::<Result<Vec<_>>>()
            })
            .collect::<Result<Vec<_>>>()?;
        let s = cfg.semantic();
        let context = ContextEmbedding::new(s[3], svb.pp("stage4_CEBlock"))?;
        let bga = Aggregation::new(s[3], backbone.pp("bga"))?;
        let k = cfg.num_classes;
        let head = FcnHead::new(s[3], cfg.scaled(HEAD_CHANNELS), 1, k, vb.pp("decode_head"))?;
        let aux = (0..4)
            .map(|i| FcnHead::new(s[i], cfg.scaled(AUX_CHANNELS[i]), 2, k, vb.pp("auxiliary_head").pp(i.to_string())))
            .collect::<Result<_>>()?;
        Ok(BiSeNetV2 { cfg: cfg.clone(), detail, stem, stages, context, bga, head, aux })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &BiSeNetV2Config {
        &self.cfg
    }

    /// The main logits at 1/8 and, with `aux`, the auxiliary heads' at their strides, of
    /// images (B, in_channels, H, W) with H and W multiples of 32. In training the heads'
    /// channel dropout is drawn from the mode's seed (the main head's) and the seed plus
    /// 1..=4 (the auxiliary heads').
    pub fn forward_heads(&self, x: &Tensor, mode: Mode, aux: bool) -> Result<HeadOutputs> {
        crate::layers::check_input("BiSeNetV2", x, self.cfg.in_channels, BISENET_STRIDE)?;
        let train = mode.is_train();
        let mut d = x.clone();
        for u in self.detail.iter().flatten() {
            d = u.forward(&d, train)?;
        }
        let mut taps = Vec::with_capacity(4);
        let mut s = self.stem.forward(x, train)?;
        taps.push(s.clone());
        for stage in &self.stages {
            for layer in stage {
                s = layer.forward(&s, train)?;
            }
            taps.push(s.clone());
        }
        let s = self.context.forward(&s, train)?;
        let fused = self.bga.forward(&d, &s, train)?;
        // Unused in evaluation, which has no dropout.
        let seed = mode.dropout_seed().unwrap_or(0);
        let logits = self.head.forward(&fused, mode, seed)?;
        let aux = if aux {
            self.aux
                .iter()
                .zip(&taps)
                .enumerate()
                .map(|(i, (head, tap))| head.forward(tap, mode, seed.wrapping_add(1 + i as u64)))
                .collect::<Result<_>>()?
        } else {
            Vec::new()
        };
        Ok(HeadOutputs { logits, aux })
    }

    /// Logits (B, classes, H, W) of images (B, in_channels, H, W): the main head's, resized
    /// bilinearly (align_corners = false) to the input, as mmseg's segmentor does.
    pub fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        Ok(self.forward_with_aux(x, mode, false)?.0)
    }

    /// The main logits and (with `aux`) the four auxiliary logits, all resized to the input
    /// (as mmseg's losses resize them to the label).
    pub fn forward_with_aux(&self, x: &Tensor, mode: Mode, aux: bool) -> Result<(Tensor, Vec<Tensor>)> {
        let (_, _, h, w) = x.dims4()?;
        let out = self.forward_heads(x, mode, aux)?;
        let up = |t: &Tensor| resize_bilinear(t, (h, w), false);
        Ok((up(&out.logits)?, out.aux.iter().map(up).collect::<Result<_>>()?))
    }
}
