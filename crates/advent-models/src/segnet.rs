//! SegNet (Badrinarayanan, Kendall and Cipolla, TPAMI 2017), as the authors' Caffe model
//! `Models/segnet_train.prototxt` of alexgkendall/SegNet-Tutorial builds it:
//! - **encoder**: the 13 convs of VGG-16 in five stages (64, 64 | 128, 128 | 256 × 3 |
//!   512 × 3 | 512 × 3), each 3×3 with bias → BatchNorm → ReLU; every stage ends in a 2×2/2
//!   max-pool that keeps its argmax indices;
//! - **decoder**: the mirror image, each stage a max-unpool with its encoder stage's indices
//!   (to that stage's size, so odd sizes come back exactly), then conv-BN-ReLU, its last
//!   conv halving the channels (512 → 256, 256 → 128, 128 → 64); the first stage ends in a
//!   plain 3×3 conv 64 → classes (the classifier, no BatchNorm or ReLU).
//!
//! Variables: `encoder.stage{1..5}.{i}.conv.{weight,bias}` and `...{i}.bn.*`, the same under
//! `decoder.` (stage 5 is the deepest; the decoder runs 5 → 1), and `classifier.{weight,bias}`.
//! Convs are initialised as torchvision's VGG (`kaiming_normal_(fan_out, relu)`, bias 0).
//!
//! Size, against BASELINES.md's figures (computed there from the prototxt) and the paper's:
//! 29,449,355 parameters for CamVid's 11 classes, 29,453,971 for Cityscapes' 19 (BASELINES:
//! 29.45 M; the SegNet paper: 29.5 M); 325.5 GMACs at 512×1024 with 19 classes (BASELINES:
//! 325 G) and 106.3 G at 360×480 with 11 (BASELINES: 105 G, from Caffe's pooling, which
//! rounds odd sizes up where PyTorch's and ours round down). [`crate::count::segnet`] gives
//! these without building the model; the tests pin them. A width multiplier below 1 scales every channel
//! count (`max(1, round(c · width))`) for tests and the smoke preset.

use advent_nn::conv::ConvParams;
use advent_nn::pool::{max_pool2d_with_indices, max_unpool2d};
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::layers::{batch_norm, BatchNorm, Conv2d, WeightInit};
use crate::resnet::scale;
use crate::{ConfigError, Mode};

/// The five stages' conv counts and channels (VGG-16's), encoder order.
pub const STAGES: [(usize, usize); 5] = [(2, 64), (2, 128), (3, 256), (3, 512), (3, 512)];

/// The input's height and width must be multiples of this (five 2×2 pools).
pub const SEGNET_STRIDE: usize = 32;

/// What a SegNet is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct SegNetConfig {
    /// Input channels (3; 9 under LSM-CE).
    pub in_channels: usize,
    /// Output classes.
    pub num_classes: usize,
    /// Width multiplier of every channel count (1.0 is the paper's network).
    pub width: f64,
}

impl SegNetConfig {
    /// An error unless the width is positive and finite and there are input channels and
    /// classes.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        ConfigError::check(self.width, self.in_channels, self.num_classes)
    }

    /// Channels of encoder stage `s` (0-based) at this width.
    pub fn channels(&self, s: usize) -> usize {
        scale(STAGES[s].1, self.width)
    }

    /// The convs of encoder stage `s` as (cin, cout), in order.
    pub fn encoder_convs(&self, s: usize) -> Vec<(usize, usize)> {
        let c = self.channels(s);
        let cin = if s == 0 { self.in_channels } else { self.channels(s - 1) };
        (0..STAGES[s].0).map(|i| (if i == 0 { cin } else { c }, c)).collect()
    }

    /// The conv-BN-ReLU convs of decoder stage `s` (0-based, run from 4 down to 0) as
    /// (cin, cout): all at the stage's width but the last, which goes to the next stage's
    /// (stage 0 keeps 64: its classifier follows).
    pub fn decoder_convs(&self, s: usize) -> Vec<(usize, usize)> {
        let c = self.channels(s);
        let out = if s == 0 { c } else { self.channels(s - 1) };
        let n = if s == 0 { 1 } else { STAGES[s].0 };
        (0..n).map(|i| (c, if i + 1 == n { out } else { c })).collect()
    }
}

/// Conv (with bias) → BatchNorm → ReLU.
#[derive(Clone, Debug)]
struct Unit {
    conv: Conv2d,
    bn: BatchNorm,
}

impl Unit {
    fn new(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
        let conv = Conv2d::new(cin, cout, 3, p, true, WeightInit::KaimingNormalFanOut, vb.pp("conv"))?;
        Ok(Unit { conv, bn: batch_norm(cout, vb.pp("bn"))? })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&self.conv.forward(x)?, train)
    }
}

/// SegNet (see the module documentation).
#[derive(Clone, Debug)]
pub struct SegNet {
    cfg: SegNetConfig,
    encoder: Vec<Vec<Unit>>,
    /// Decoder stages in encoder order (index 0 is the shallowest); run from 4 to 0.
    decoder: Vec<Vec<Unit>>,
    classifier: Conv2d,
}

impl SegNet {
    /// Builds the network with its variables under `vb`.
    pub fn new(cfg: &SegNetConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let stage = |root: &str, s: usize, convs: Vec<(usize, usize)>| -> Result<Vec<Unit>> {
            let vb = vb.pp(root).pp(format!("stage{}", s + 1));
            convs.into_iter().enumerate().map(|(i, (cin, cout))| Unit::new(cin, cout, vb.pp(i.to_string()))).collect()
        };
        let encoder = (0..5).map(|s| stage("encoder", s, cfg.encoder_convs(s))).collect::<Result<_>>()?;
        let decoder = (0..5).map(|s| stage("decoder", s, cfg.decoder_convs(s))).collect::<Result<_>>()?;
        let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
        let c0 = cfg.channels(0);
        let classifier =
            Conv2d::new(c0, cfg.num_classes, 3, p, true, WeightInit::KaimingNormalFanOut, vb.pp("classifier"))?;
        Ok(SegNet { cfg: cfg.clone(), encoder, decoder, classifier })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &SegNetConfig {
        &self.cfg
    }

    /// Logits (B, classes, H, W) of images (B, in_channels, H, W), H and W multiples of 32.
    /// `mode` selects BatchNorm's batch statistics (training) or running ones; SegNet has no
    /// dropout.
    pub fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        crate::layers::check_input("SegNet", x, self.cfg.in_channels, SEGNET_STRIDE)?;
        let train = mode.is_train();
        let mut y = x.clone();
        // (indices, the size before the pool) of every stage.
        let mut pools = Vec::with_capacity(5);
        for units in &self.encoder {
            for u in units {
                y = u.forward(&y, train)?;
            }
            let (_, _, hs, ws) = y.dims4()?;
            let (pooled, idx) = max_pool2d_with_indices(&y, 2, 2, 0)?;
            pools.push((idx, (hs, ws)));
            y = pooled;
        }
        for (units, (idx, size)) in self.decoder.iter().zip(&pools).rev() {
            y = max_unpool2d(&y, idx, *size)?;
            for u in units {
                y = u.forward(&y, train)?;
            }
        }
        self.classifier.forward(&y)
    }
}
