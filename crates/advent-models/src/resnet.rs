//! ResNet-18/34/50 as torchvision builds them (`torchvision/models/resnet.py`: `BasicBlock`,
//! `Bottleneck` v1.5 with the stride on the 3×3, `_make_layer`) and as
//! segmentation_models.pytorch wraps them as an encoder (`encoders/resnet.py`,
//! `ResNetEncoder`, smp 0.6.0): no `avgpool`, no `fc`, and a forward that returns the six
//! feature maps of strides 1, 2, 4, 8, 16, 32. Parameter names are torchvision's (`conv1`,
//! `bn1`, `layer1.0.conv1`, `layer2.0.downsample.0`, ...).
//!
//! Two additions: a width multiplier and a configurable number of input channels. An output
//! stride of 16 or 8 dilates the last stage(s) the way smp does (`EncoderMixin.make_dilated`
//! in `encoders/_base.py` and `replace_strides_with_dilation` in `encoders/_utils.py`): every
//! conv of a dilated stage gets stride 1, dilation `d` and padding `d·(k/2)`, the first
//! block's strided 3×3 and its 1×1 downsample included. This differs from torchvision's own
//! `replace_stride_with_dilation`, where the first block of a dilated stage keeps the previous
//! dilation on its 3×3. This module knows nothing of segmentation heads.

use advent_nn::conv::ConvParams;
use candle_core::{Result, Tensor};
use candle_nn::{ModuleT, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::layers::{batch_norm, BatchNorm, Conv2d, WeightInit};
use crate::ConfigError;

/// Which ResNet.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backbone {
    /// `BasicBlock`, layers [2, 2, 2, 2].
    ResNet18,
    /// `BasicBlock`, layers [3, 4, 6, 3].
    ResNet34,
    /// `Bottleneck` (expansion 4), layers [3, 4, 6, 3].
    ResNet50,
    /// `Bottleneck` (expansion 4), layers [3, 4, 23, 3] (BASeg's).
    ResNet101,
}

impl Backbone {
    /// Blocks per stage (`layer1..layer4`).
    pub fn layers(self) -> [usize; 4] {
        match self {
            Backbone::ResNet18 => [2, 2, 2, 2],
            Backbone::ResNet34 | Backbone::ResNet50 => [3, 4, 6, 3],
            Backbone::ResNet101 => [3, 4, 23, 3],
        }
    }

    /// Whether the blocks are bottlenecks (1×1, 3×3, 1×1) rather than two 3×3.
    pub fn bottleneck(self) -> bool {
        matches!(self, Backbone::ResNet50 | Backbone::ResNet101)
    }

    /// Output channels of a block over its `planes` (torchvision's `expansion`).
    pub fn expansion(self) -> usize {
        if self.bottleneck() {
            4
        } else {
            1
        }
    }

    /// smp's encoder name (`"resnet18"`, ...).
    pub fn smp_name(self) -> &'static str {
        match self {
            Backbone::ResNet18 => "resnet18",
            Backbone::ResNet34 => "resnet34",
            Backbone::ResNet50 => "resnet50",
            Backbone::ResNet101 => "resnet101",
        }
    }
}

/// A ResNet encoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResNetConfig {
    /// ResNet-18, -34, -50 or -101.
    pub backbone: Backbone,
    /// Channels of the input image (3 for RGB, 9 for three stacked frames).
    pub in_channels: usize,
    /// Width multiplier: every channel count `c` of the network becomes
    /// `max(1, round(c · width))`, rounding halves away from zero (`f64::round`). The
    /// bottleneck expansion is applied after rounding (`planes · 4`). 1.0 is the real network.
    pub width: f64,
    /// Stride of the last feature map: 32 (plain), 16 (`layer4` dilated by 2, DeepLabv3+'s)
    /// or 8 (`layer3` by 2 and `layer4` by 4).
    pub output_stride: usize,
}

impl ResNetConfig {
    /// The plain network: 3 input channels, width 1, output stride 32.
    pub fn new(backbone: Backbone) -> Self {
        Self { backbone, in_channels: 3, width: 1.0, output_stride: 32 }
    }

    /// An error unless the width is positive and finite, there is an input channel and the
    /// output stride is 8, 16 or 32.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        if !(self.width.is_finite() && self.width > 0.0) {
            return Err(ConfigError::Width(self.width));
        }
        if self.in_channels == 0 {
            return Err(ConfigError::InChannels);
        }
        if ![8, 16, 32].contains(&self.output_stride) {
            return Err(ConfigError::OutputStride(self.output_stride));
        }
        Ok(())
    }

    /// `c` scaled by the width multiplier: `max(1, round(c · width))`.
    pub fn scaled(&self, c: usize) -> usize {
        scale(c, self.width)
    }

    /// Channels of the stem (`conv1`, `bn1`): 64 scaled.
    pub fn stem_channels(&self) -> usize {
        self.scaled(64)
    }

    /// `planes` of stage `i` (0-based, `layer{i+1}`): 64·2ⁱ scaled.
    pub fn planes(&self, stage: usize) -> usize {
        self.scaled(64 << stage)
    }

    /// Output channels of stage `i`: `planes(i) · expansion`.
    pub fn stage_channels(&self, stage: usize) -> usize {
        self.planes(stage) * self.backbone.expansion()
    }

    /// Channels of the six feature maps [`ResNet::forward_features`] returns (smp's
    /// `out_channels`): input, stem, layer1..layer4.
    pub fn out_channels(&self) -> [usize; 6] {
        [
            self.in_channels,
            self.stem_channels(),
            self.stage_channels(0),
            self.stage_channels(1),
            self.stage_channels(2),
            self.stage_channels(3),
        ]
    }

    /// Dilation of the convs of each stage: 1 where it keeps its stride, smp's
    /// `stage_stride / output_stride` where the stride is replaced.
    pub fn dilations(&self) -> [usize; 4] {
        // The stride each stage would reach undilated: 4, 8, 16, 32.
        let mut d = [1; 4];
        for (s, dil) in d.iter_mut().enumerate() {
            let stage_stride = 4 << s;
            if stage_stride > self.output_stride {
                *dil = stage_stride / self.output_stride;
            }
        }
        d
    }

    /// The blocks in order, with their geometry (what [`ResNet::new`] builds and
    /// [`crate::count`] counts).
    pub fn blocks(&self) -> Vec<BlockSpec> {
        self.blocks_from(self.stem_channels())
    }

    /// [`ResNetConfig::blocks`] after a stem of `cin` channels (BASeg's deep stem ends in 128).
    pub fn blocks_from(&self, mut cin: usize) -> Vec<BlockSpec> {
        let mut out = Vec::new();
        let dil = self.dilations();
        for (stage, &n) in self.backbone.layers().iter().enumerate() {
            let planes = self.planes(stage);
            let cout = self.stage_channels(stage);
            // torchvision: stride 2 in the first block of layer2..4; smp then replaces it
            // with a dilation where the stage is dilated.
            let orig_stride = if stage == 0 { 1 } else { 2 };
            let dilated = dil[stage] > 1;
            for index in 0..n {
                let first = index == 0;
                out.push(BlockSpec {
                    stage,
                    index,
                    cin,
                    planes,
                    cout,
                    stride: if first && !dilated { orig_stride } else { 1 },
                    dilation: dil[stage],
                    // torchvision's test, made when the layer is built (before smp's patch).
                    downsample: first && (orig_stride != 1 || cin != cout),
                    bottleneck: self.backbone.bottleneck(),
                });
                cin = cout;
            }
        }
        out
    }
}

/// `max(1, round(c · width))`.
pub(crate) fn scale(c: usize, width: f64) -> usize {
    ((c as f64 * width).round() as usize).max(1)
}

/// The geometry of one residual block.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockSpec {
    /// Stage, 0-based (`layer{stage+1}`).
    pub stage: usize,
    /// Index of the block in its stage.
    pub index: usize,
    /// Input channels.
    pub cin: usize,
    /// torchvision's `planes` (the bottleneck's inner width; BasicBlock's output).
    pub planes: usize,
    /// Output channels (`planes · expansion`).
    pub cout: usize,
    /// Stride of the strided conv (BasicBlock's `conv1`, Bottleneck's `conv2`, and the
    /// downsample).
    pub stride: usize,
    /// Dilation of every 3×3 of the block (padding = dilation).
    pub dilation: usize,
    /// Whether the shortcut is `downsample = Sequential(conv1x1, BatchNorm2d)`.
    pub downsample: bool,
    /// Bottleneck rather than BasicBlock.
    pub bottleneck: bool,
}

impl BlockSpec {
    /// The block's convs as (name, cin, cout, kernel, params), in state_dict order.
    pub fn convs(&self) -> Vec<(&'static str, usize, usize, usize, ConvParams)> {
        let (s, d) = (self.stride, self.dilation);
        let one = ConvParams::default();
        let three = |stride| ConvParams { stride, padding: d, dilation: d };
        let mut v = if self.bottleneck {
            vec![
                ("conv1", self.cin, self.planes, 1, one),
                ("conv2", self.planes, self.planes, 3, three(s)),
                ("conv3", self.planes, self.cout, 1, one),
            ]
        } else {
            vec![("conv1", self.cin, self.planes, 3, three(s)), ("conv2", self.planes, self.cout, 3, three(1))]
        };
        if self.downsample {
            // smp also sets dilation d on the 1×1 downsample; a 1×1 kernel has one tap, so it
            // is the same conv (padding (1/2)·d = 0).
            v.push(("downsample.0", self.cin, self.cout, 1, ConvParams { stride: s, padding: 0, dilation: 1 }));
        }
        v
    }
}

/// One residual block: BasicBlock (`conv1, bn1, conv2, bn2`) or Bottleneck
/// (`conv1..3, bn1..3`), plus an optional `downsample.0` (1×1 conv) and `downsample.1` (BN).
#[derive(Clone, Debug)]
struct Block {
    convs: Vec<Conv2d>,
    bns: Vec<BatchNorm>,
    downsample: Option<(Conv2d, BatchNorm)>,
}

impl Block {
    fn new(spec: &BlockSpec, vb: VarBuilder) -> Result<Self> {
        let init = WeightInit::KaimingNormalFanOut;
        let (mut convs, mut bns, mut downsample) = (Vec::new(), Vec::new(), None);
        for (i, (name, cin, cout, k, p)) in spec.convs().into_iter().enumerate() {
            if name == "downsample.0" {
                let conv = Conv2d::new(cin, cout, k, p, false, init, vb.pp("downsample").pp("0"))?;
                downsample = Some((conv, batch_norm(cout, vb.pp("downsample").pp("1"))?));
            } else {
                convs.push(Conv2d::new(cin, cout, k, p, false, init, vb.pp(name))?);
                bns.push(batch_norm(cout, vb.pp(format!("bn{}", i + 1)))?);
            }
        }
        Ok(Self { convs, bns, downsample })
    }

    /// (B, Cin, H, W) → (B, Cout, H/stride, W/stride).
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let last = self.convs.len() - 1;
        let mut y = x.clone();
        for (i, (conv, bn)) in self.convs.iter().zip(&self.bns).enumerate() {
            let z = conv.forward(&y)?;
            y = if i < last { bn.forward_relu_t(&z, train)? } else { bn.forward_t(&z, train)? };
        }
        let shortcut = match &self.downsample {
            Some((conv, bn)) => bn.forward_t(&conv.forward(x)?, train)?,
            None => x.clone(),
        };
        advent_nn::act::add_relu(&y, &shortcut)
    }
}

/// The four stages `layer1..layer4` of a ResNet, after any stem.
#[derive(Clone, Debug)]
pub(crate) struct Stages {
    layers: [Vec<Block>; 4],
}

impl Stages {
    /// The stages of `cfg` after a stem of `cin` channels, variables `layer{1..4}.{i}.*` under
    /// `vb`.
    pub(crate) fn new(cfg: &ResNetConfig, cin: usize, vb: &VarBuilder) -> Result<Self> {
        let mut layers: [Vec<Block>; 4] = Default::default();
        for spec in cfg.blocks_from(cin) {
            let block_vb = vb.pp(format!("layer{}", spec.stage + 1)).pp(spec.index.to_string());
            layers[spec.stage].push(Block::new(&spec, block_vb)?);
        }
        Ok(Self { layers })
    }

    /// Runs the stages on `y`, pushing each stage's output onto `feats`.
    pub(crate) fn forward(&self, mut y: Tensor, train: bool, feats: &mut Vec<Tensor>) -> Result<()> {
        for layer in &self.layers {
            for block in layer {
                y = block.forward_t(&y, train)?;
            }
            feats.push(y.clone());
        }
        Ok(())
    }
}

/// A ResNet encoder (torchvision layout, smp's forward). Usable alone (fusion and the
/// baselines build several) or as DeepLabv3+'s `encoder`.
#[derive(Clone, Debug)]
pub struct ResNet {
    cfg: ResNetConfig,
    conv1: Conv2d,
    bn1: BatchNorm,
    stages: Stages,
}

impl ResNet {
    /// Builds the encoder with its variables under `vb` (`conv1.weight`, `bn1.*`,
    /// `layer1.0.conv1.weight`, ...). New variables are initialised as torchvision does:
    /// convs `kaiming_normal_(fan_out, relu)`, BatchNorm weight 1 and bias 0.
    pub fn new(cfg: &ResNetConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let stem = cfg.stem_channels();
        let p = ConvParams { stride: 2, padding: 3, dilation: 1 };
        let conv1 = Conv2d::new(cfg.in_channels, stem, 7, p, false, WeightInit::KaimingNormalFanOut, vb.pp("conv1"))?;
        let bn1 = batch_norm(stem, vb.pp("bn1"))?;
        let stages = Stages::new(cfg, stem, &vb)?;
        Ok(Self { cfg: cfg.clone(), conv1, bn1, stages })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &ResNetConfig {
        &self.cfg
    }

    /// The six feature maps smp's `ResNetEncoder.forward` returns (depth 5): the input
    /// itself, then after the stem (conv1, bn1, relu), after max pool + layer1, layer2,
    /// layer3 and layer4. With input (B, Cin, H, W) their shapes are
    /// (B, c_i, H/s_i, W/s_i) with c = [`ResNetConfig::out_channels`] and
    /// s = 1, 2, 4, 8, min(16, os), min(32, os) for output stride os. `train` selects
    /// BatchNorm's batch statistics (and updates its running ones).
    pub fn forward_features(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        self.features(x, self.conv1.forward(x)?, train)
    }

    /// [`ResNet::forward_features`] of the input `mix · x`, whose channel `i` is
    /// `Σ_j mix[i][j] x_j`, without building it: the stem's conv is linear in its input, so it
    /// runs on `x` with its weight folded through `mix` (see `Conv2d::forward_mixed`).
    /// `mix` has one row per input channel of the network, each with one entry per channel
    /// of `x` (B, J, H, W); feature map 0 is `x` itself. CE's `(I, Ī, I − Ī)` is the mix
    /// of `(I, Ī)` that makes the stem take 6 channels in place of 9. Equal to the forward of
    /// the mixed input up to rounding.
    pub fn forward_features_mixed(&self, x: &Tensor, mix: &[Vec<f64>], train: bool) -> Result<Vec<Tensor>> {
        let j = x.dim(1)?;
        if mix.len() != self.cfg.in_channels || mix.iter().any(|r| r.len() != j) {
            candle_core::bail!(
                "ResNet::forward_features_mixed: the mix must have {} rows of {j} (the input's channels)",
                self.cfg.in_channels
            );
        }
        let flat: Vec<f64> = mix.concat();
        let m = Tensor::from_vec(flat, (mix.len(), j), x.device())?.to_dtype(x.dtype())?;
        self.features(x, self.conv1.forward_mixed(x, &m)?, train)
    }

    /// The feature maps from the input `x` and the stem conv's output `stem`.
    fn features(&self, x: &Tensor, stem: Tensor, train: bool) -> Result<Vec<Tensor>> {
        let mut feats = Vec::with_capacity(6);
        feats.push(x.clone());
        // (B, stem, H/2, W/2)
        let mut y = self.bn1.forward_relu_t(&stem, train)?;
        feats.push(y.clone());
        // (B, stem, H/4, W/4): nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        y = advent_nn::pool::max_pool2d(&y, 3, 2, 1)?;
        self.stages.forward(y, train, &mut feats)?;
        Ok(feats)
    }
}

impl ModuleT for ResNet {
    /// The last feature map (layer4's output).
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut f = self.forward_features(x, train)?;
        Ok(f.pop().expect("six feature maps"))
    }
}
