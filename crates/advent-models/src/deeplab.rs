//! DeepLabv3+ as segmentation_models.pytorch builds `smp.DeepLabV3Plus(encoder_name,
//! encoder_weights=None, in_channels, classes)` with its defaults (smp 0.6.0:
//! `decoders/deeplabv3/model.py`, `decoders/deeplabv3/decoder.py`, `base/heads.py`): a ResNet
//! encoder at output stride 16, decoder channels 256, atrous rates (12, 24, 36), separable
//! ASPP, ASPP dropout 0.5, head upsampling 4. The module tree and so the state_dict names:
//!
//! ```text
//! encoder.*                       ResNet (module resnet), layer4 dilated by 2
//! decoder.aspp.0                  ASPP
//!   .convs.0.{0,1}                  Sequential(Conv2d 1×1, BN, ReLU)
//!   .convs.{1,2,3}.0.{0,1}          ASPPSeparableConv: SeparableConv2d(depthwise 3×3 at
//!   .convs.{1,2,3}.1                  rate 12/24/36, pointwise 1×1), BN, ReLU
//!   .convs.4.{1,2}                  ASPPPooling: AdaptiveAvgPool2d(1), Conv2d 1×1, BN, ReLU,
//!                                   then F.interpolate(align_corners=False) back to H×W
//!   .project.{0,1}                  Conv2d 1×1 (5·256 → 256), BN, ReLU, Dropout(0.5)
//! decoder.aspp.1.{0,1}            SeparableConv2d(256, 256, 3, padding=1)
//! decoder.aspp.2                  BN (then ReLU)
//! decoder.up                      nn.Upsample(bilinear, scale_factor=4, align_corners=True)
//! decoder.block1.{0,1}            Conv2d 1×1 (layer1's channels → 48), BN, ReLU
//! decoder.block2.0.{0,1}          SeparableConv2d(48 + 256 → 256, 3, padding=1)
//! decoder.block2.1                BN (then ReLU)
//! segmentation_head.0             Conv2d 1×1 (256 → classes) with bias
//! segmentation_head.1             nn.Upsample(bilinear, scale_factor=4, align_corners=True)
//! ```
//!
//! (smp 0.6.0 writes `nn.Upsample(mode="bilinear", align_corners=True)`; earlier releases wrote
//! `nn.UpsamplingBilinear2d`, the same op.) Every conv but the head's has no bias. The decoder takes smp's `features[-1]` (layer4) and
//! `features[2]` (layer1, stride 4). A width multiplier below 1 scales the decoder's 256 and
//! 48 channels like the encoder's (`max(1, round(c · width))`); at width 1 the model is smp's.
//!
//! Two ways to run it in training: `forward_t(x, train)` (and `ModuleT`) with candle's
//! unseeded dropout, and `forward_mode(x, Mode::Train { dropout_seed })`, whose ASPP dropout
//! mask is drawn from the seed (`advent_nn::dropout`), so that a step is reproducible; both
//! compute the same network. `decode` runs the decoder and head alone on given layer1 and
//! layer4 maps, for models that fuse several encoders. This module knows nothing of data, LSM
//! fusion or training.

use advent_nn::conv::ConvParams;
use advent_nn::resize::resize_bilinear;
use candle_core::{bail, Result, Tensor};
use candle_nn::{Dropout, ModuleT, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::layers::{batch_norm, BatchNorm, Conv2d, ConvBnRelu, SeparableConv2d, WeightInit};
use crate::resnet::{scale, Backbone, ResNet, ResNetConfig};
use crate::ConfigError;

/// smp's `decoder_channels` default.
pub const DECODER_CHANNELS: usize = 256;
/// smp's `highres_out_channels` ("proposed by authors of paper").
pub const HIGHRES_CHANNELS: usize = 48;
/// smp's `decoder_atrous_rates` default.
pub const ATROUS_RATES: [usize; 3] = [12, 24, 36];
/// smp's `decoder_aspp_dropout` default.
pub const ASPP_DROPOUT: f32 = 0.5;
/// smp's `encoder_output_stride` default for DeepLabV3Plus.
pub const OUTPUT_STRIDE: usize = 16;

/// A DeepLabv3+ model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeepLabV3PlusConfig {
    /// The encoder.
    pub backbone: Backbone,
    /// Channels of the input (3, or 9 for three stacked frames).
    pub in_channels: usize,
    /// Classes, the channels of the logits.
    pub num_classes: usize,
    /// Width multiplier of the whole model (encoder and decoder), 1.0 for smp's.
    pub width: f64,
}

impl DeepLabV3PlusConfig {
    /// An error unless the width is positive and finite and there are input channels and
    /// classes.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        self.encoder().validate()?;
        if self.num_classes == 0 {
            return Err(ConfigError::NumClasses);
        }
        Ok(())
    }

    /// The encoder's configuration (output stride 16).
    pub fn encoder(&self) -> ResNetConfig {
        ResNetConfig {
            backbone: self.backbone,
            in_channels: self.in_channels,
            width: self.width,
            output_stride: OUTPUT_STRIDE,
        }
    }

    /// ASPP and decoder channels: 256 scaled.
    pub fn decoder_channels(&self) -> usize {
        scale(DECODER_CHANNELS, self.width)
    }

    /// Channels of the layer1 skip after `block1`: 48 scaled.
    pub fn highres_channels(&self) -> usize {
        scale(HIGHRES_CHANNELS, self.width)
    }
}

/// smp's `ASPP` (`decoder.aspp.0`): five parallel branches, concatenated and projected.
#[derive(Clone, Debug)]
struct Aspp {
    branch0: ConvBnRelu,
    separable: Vec<(SeparableConv2d, BatchNorm)>,
    pooling: ConvBnRelu,
    project: ConvBnRelu,
    dropout: Dropout,
}

impl Aspp {
    fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        let convs = vb.pp("convs");
        let one = ConvParams::default();
        let branch0 = ConvBnRelu::new(cin, cout, 1, one, convs.pp("0").pp("0"), convs.pp("0").pp("1"))?;
        let mut separable = Vec::with_capacity(3);
        for (i, &rate) in ATROUS_RATES.iter().enumerate() {
            let b = convs.pp((i + 1).to_string());
            separable.push((SeparableConv2d::new(cin, cout, 3, rate, b.pp("0"))?, batch_norm(cout, b.pp("1"))?));
        }
        // ASPPPooling: index 0 is the AdaptiveAvgPool2d (no parameters).
        let pooling = ConvBnRelu::new(cin, cout, 1, one, convs.pp("4").pp("1"), convs.pp("4").pp("2"))?;
        let p = vb.pp("project");
        let project = ConvBnRelu::new(5 * cout, cout, 1, one, p.pp("0"), p.pp("1"))?;
        Ok(Self { branch0, separable, pooling, project, dropout: Dropout::new(ASPP_DROPOUT) })
    }

    /// (B, Cin, h, w) → (B, Cout, h, w), the dropout as `dropout` says.
    fn forward(&self, x: &Tensor, train: bool, dropout: AsppDropout) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let mut branches = Vec::with_capacity(5);
        branches.push(self.branch0.forward_t(x, train)?);
        for (conv, bn) in &self.separable {
            branches.push(bn.forward_relu_t(&conv.forward(x)?, train)?);
        }
        // (B, Cin, 1, 1): AdaptiveAvgPool2d(1)
        let pooled = x.mean_keepdim(3)?.mean_keepdim(2)?;
        let pooled = self.pooling.forward_t(&pooled, train)?;
        // F.interpolate(size=(h, w), mode="bilinear", align_corners=False) of a 1×1 map: every
        // output reads the one input cell.
        branches.push(resize_bilinear(&pooled, (h, w), false)?);
        // (B, 5·Cout, h, w)
        let cat = Tensor::cat(&branches, 1)?;
        let y = self.project.forward_t(&cat, train)?;
        match dropout {
            AsppDropout::Off => Ok(y),
            AsppDropout::Unseeded => self.dropout.forward_t(&y, true),
            AsppDropout::Seeded(seed) => advent_nn::dropout::dropout(&y, ASPP_DROPOUT, seed),
        }
    }
}

/// Which dropout the ASPP projection applies.
#[derive(Clone, Copy, Debug)]
enum AsppDropout {
    /// None (evaluation).
    Off,
    /// candle's `Dropout`, from its unseeded generator ([`DeepLabV3Plus::forward_t`]).
    Unseeded,
    /// `advent_nn::dropout` from this seed ([`DeepLabV3Plus::forward_mode`]).
    Seeded(u64),
}

/// How a forward pass runs: evaluation, or training with a seeded dropout.
///
/// `Train` selects BatchNorm's batch statistics (updating the running ones) and applies the
/// ASPP dropout with a mask drawn from `dropout_seed` (`advent_nn::dropout`), so that a
/// training step is reproducible: a trainer derives one seed per step and saves it with its
/// checkpoint. `Eval` uses the running statistics and no dropout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Evaluation and prediction.
    Eval,
    /// Training, with the seed of the step's dropout masks.
    Train {
        /// Seed of the ASPP dropout mask.
        dropout_seed: u64,
    },
}

impl Mode {
    /// Whether this is `Train`.
    pub fn is_train(self) -> bool {
        matches!(self, Mode::Train { .. })
    }

    /// The dropout seed of `Train`, `None` in evaluation.
    pub fn dropout_seed(self) -> Option<u64> {
        match self {
            Mode::Eval => None,
            Mode::Train { dropout_seed } => Some(dropout_seed),
        }
    }

    fn aspp_dropout(self) -> AsppDropout {
        match self {
            Mode::Eval => AsppDropout::Off,
            Mode::Train { dropout_seed } => AsppDropout::Seeded(dropout_seed),
        }
    }
}

/// DeepLabv3+ with a ResNet encoder: `encoder`, `decoder`, `segmentation_head`, named as in
/// smp's state_dict so that its weights, exported to safetensors, load unchanged (PyTorch's
/// `num_batches_tracked` entries are not read).
#[derive(Clone, Debug)]
pub struct DeepLabV3Plus {
    cfg: DeepLabV3PlusConfig,
    encoder: ResNet,
    aspp: Aspp,
    aspp_sep: SeparableConv2d,
    aspp_bn: BatchNorm,
    block1: ConvBnRelu,
    block2_sep: SeparableConv2d,
    block2_bn: BatchNorm,
    head: Conv2d,
}

impl DeepLabV3Plus {
    /// Builds the model with its variables under `vb`. New variables are initialised as smp
    /// does: the encoder as torchvision, the decoder `kaiming_uniform_(fan_in, relu)`, the
    /// head `xavier_uniform_` with bias 0, BatchNorm weight 1 and bias 0.
    pub fn new(cfg: &DeepLabV3PlusConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let enc_cfg = cfg.encoder();
        let encoder = ResNet::new(&enc_cfg, vb.pp("encoder"))?;
        let enc_ch = enc_cfg.out_channels();
        let (dc, hc) = (cfg.decoder_channels(), cfg.highres_channels());
        let dec = vb.pp("decoder");
        let aspp_vb = dec.pp("aspp");
        let aspp = Aspp::new(enc_ch[5], dc, aspp_vb.pp("0"))?;
        let aspp_sep = SeparableConv2d::new(dc, dc, 3, 1, aspp_vb.pp("1"))?;
        let aspp_bn = batch_norm(dc, aspp_vb.pp("2"))?;
        let b1 = dec.pp("block1");
        let block1 = ConvBnRelu::new(enc_ch[2], hc, 1, ConvParams::default(), b1.pp("0"), b1.pp("1"))?;
        let b2 = dec.pp("block2");
        let block2_sep = SeparableConv2d::new(hc + dc, dc, 3, 1, b2.pp("0"))?;
        let block2_bn = batch_norm(dc, b2.pp("1"))?;
        let head = Conv2d::new(
            dc,
            cfg.num_classes,
            1,
            ConvParams::default(),
            true,
            WeightInit::XavierUniform,
            vb.pp("segmentation_head").pp("0"),
        )?;
        Ok(Self { cfg: cfg.clone(), encoder, aspp, aspp_sep, aspp_bn, block1, block2_sep, block2_bn, head })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &DeepLabV3PlusConfig {
        &self.cfg
    }

    /// The encoder, for its feature maps alone.
    pub fn encoder(&self) -> &ResNet {
        &self.encoder
    }

    /// Logits (B, classes, H, W) of images (B, in_channels, H, W), H and W multiples of 16
    /// (smp's `check_input_shape` asks the same). `train` selects BatchNorm's batch
    /// statistics (updating the running ones) and the ASPP dropout; BatchNorm in training
    /// needs more than one value per channel, so the ASPP pooling branch needs B > 1 then.
    ///
    /// In training the dropout mask comes from candle's unseeded generator, so two runs
    /// differ: trainers use [`DeepLabV3Plus::forward_mode`], whose dropout is seeded. This
    /// (and the [`ModuleT`] impl) is kept for evaluation and for code generic over `ModuleT`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let dropout = if train { AsppDropout::Unseeded } else { AsppDropout::Off };
        let feats = self.encode(x, train)?;
        self.decode_with(&feats[2], &feats[5], train, dropout)
    }

    /// Logits (B, classes, H, W) of images (B, in_channels, H, W), H and W multiples of 16:
    /// the encoder's features, then [`DeepLabV3Plus::decode`]. The same network as
    /// [`DeepLabV3Plus::forward_t`], but `Mode::Train` draws the ASPP dropout mask from its
    /// seed, so a training step is reproducible; what trainers call.
    pub fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let feats = self.encode(x, mode.is_train())?;
        self.decode(&feats[2], &feats[5], mode)
    }

    /// The decoder and the segmentation head alone, on the encoder's layer1 map
    /// (B, c₁, h, w) at stride 4 and its layer4 map (B, c₄, h/4, w/4) at stride 16 (`feats[2]`
    /// and `feats[5]` of [`ResNet::forward_features`], c₁ and c₄ the encoder's
    /// `out_channels()[2]` and `[5]`): logits (B, classes, 4h, 4w). A model that makes these
    /// two maps otherwise (the LSM's feature fusion of three encoders) shares the head this
    /// way.
    pub fn decode(&self, layer1: &Tensor, layer4: &Tensor, mode: Mode) -> Result<Tensor> {
        let ch = self.cfg.encoder().out_channels();
        let (b1, c1, h1, w1) = layer1.dims4()?;
        let (b4, c4, h4, w4) = layer4.dims4()?;
        if c1 != ch[2] || c4 != ch[5] {
            bail!(
                "DeepLabV3Plus::decode: wants layer1 with {} and layer4 with {} channels, got {c1} and {c4}",
                ch[2],
                ch[5]
            )
        }
        if b1 != b4 || h1 != 4 * h4 || w1 != 4 * w4 {
            bail!(
                "DeepLabV3Plus::decode: layer1 {:?} must be the batch of layer4 {:?} at 4× its height and width",
                layer1.dims(),
                layer4.dims()
            )
        }
        self.decode_with(layer1, layer4, mode.is_train(), mode.aspp_dropout())
    }

    /// The six feature maps of the encoder, after the input size check.
    fn encode(&self, x: &Tensor, train: bool) -> Result<Vec<Tensor>> {
        let (_, _, h, w) = x.dims4()?;
        if h % OUTPUT_STRIDE != 0 || w % OUTPUT_STRIDE != 0 {
            bail!("DeepLabV3Plus: input {h}×{w} is not a multiple of the output stride {OUTPUT_STRIDE}")
        }
        self.encoder.forward_features(x, train)
    }

    /// Decoder and head on layer1 (B, c₁, h, w) and layer4 (B, c₄, h/4, w/4).
    fn decode_with(&self, layer1: &Tensor, layer4: &Tensor, train: bool, dropout: AsppDropout) -> Result<Tensor> {
        // (B, 256, H/16, W/16)
        let y = self.aspp.forward(layer4, train, dropout)?;
        let y = self.aspp_bn.forward_relu_t(&self.aspp_sep.forward(&y)?, train)?;
        // decoder.up: (B, 256, H/4, W/4)
        let (_, _, yh, yw) = y.dims4()?;
        let y = resize_bilinear(&y, (4 * yh, 4 * yw), true)?;
        // (B, 48, H/4, W/4)
        let skip = self.block1.forward_t(layer1, train)?;
        let y = Tensor::cat(&[&y, &skip], 1)?;
        let y = self.block2_bn.forward_relu_t(&self.block2_sep.forward(&y)?, train)?;
        // (B, classes, H/4, W/4) → ×4 (segmentation_head.1) → (B, classes, H, W)
        let y = self.head.forward(&y)?;
        let (_, _, yh, yw) = y.dims4()?;
        resize_bilinear(&y, (4 * yh, 4 * yw), true)
    }
}

impl ModuleT for DeepLabV3Plus {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        DeepLabV3Plus::forward_t(self, x, train)
    }
}
