//! HRDA (Hoyer et al., ECCV 2022) trained on labelled data only (its `uda='target-only'`
//! experiment: the multi-resolution wrapper without the domain-adaptation machinery), as
//! lhoyer/HRDA builds it (`hrda_encoder_decoder.py`, `hrda_head.py`, `daformer_head.py` at
//! commit c370b5b), with its state_dict names (`backbone.*`, `decode_head.head.*`,
//! `decode_head.scale_attention.*`):
//! - **encoder** (`backbone`): MiT-B0 by default ([`crate::Mit`], SegFormer's encoder), MiT-B5
//!   (the paper's), or the project's ResNet for comparison (layer1..layer4, output stride 32);
//! - **DAFormer head** (`decode_head.head`): each of the four maps embedded by a linear layer
//!   to 256 channels and resized to the 1/4 map (bilinear, align_corners = false), their
//!   concatenation fused by a depthwise-separable ASPP (dilations 1, 6, 12, 18, no image
//!   pooling, each branch conv-BN-ReLU, a 3×3 bottleneck), channel dropout 0.1 in training and
//!   a 1×1 classifier;
//! - **scale attention** (`decode_head.scale_attention`): the same head with a 1×1
//!   conv-BN-ReLU fusion, one attention logit per class (HRDA's `attention_classwise`);
//! - **training**: the image at half resolution is the context (LR) input, a random crop of
//!   half its height and width at full resolution, corners on multiples of 8, the detail (HR)
//!   input; a = σ(scale attention(LR)), zero outside the crop; fused =
//!   a·insert(HR logits) + up×2((1 − a)·LR logits), on the 1/4 grid of the image; the loss is
//!   0.9·CE(fused) + 0.1·CE(HR logits on the crop's labels) ([`HRDA_HR_LOSS_WEIGHT`]);
//! - **inference**: the detail crops slide over the full-resolution image with half a crop's
//!   stride, their logits averaged where they overlap, fused with the context as in training
//!   without the mask, then resized to the input.
//!
//! The reference's test-time slide over 1024×1024 windows of the whole image is not done: the
//! images here are smaller than one window. Its resizes are mmseg's `resize` with a scale
//! factor; for the even sizes used here they equal resizes to the halved or doubled size.
//!
//! Size, against the reference run by PyTorch (the fixture `data-fixtures/parity/hrda.safetensors`
//! records its counts, `FlopCounterMode` on `encode_decode`): with MiT-B5 and 19 classes
//! 85,685,990 parameters (BASELINES.md: 85.69 M) and 608.59 GMACs of inference at 512×1024 (the
//! context pass, the scale attention and nine detail crops); with MiT-B0 7,300,230 and 298.87
//! GMACs. [`crate::count::hrda`] gives these without building the model. A width multiplier
//! below 1 scales every channel count for tests and the smoke preset.
//!
//! Initialisation: the heads as mmseg initialises them (convs of its `ConvModule`s
//! `kaiming_normal_(fan_out)`, the classifiers N(0, 0.01²), the embeddings' linear layers
//! PyTorch's default), the encoder as its own module says.

use advent_nn::conv::ConvParams;
use advent_nn::dropout::dropout2d;
use advent_nn::resize::resize_bilinear;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::layers::{check_input, After, Conv2d, Groups, Linear, Unit, WeightInit};
use crate::mit::{Mit, MitConfig, MitVariant};
use crate::resnet::{Backbone, ResNet, ResNetConfig};
use crate::{ConfigError, Mode};

/// The input's height and width must be multiples of this (the detail crop is half of each
/// side and its corners lie on multiples of 8; 32 keeps the heads' 1/4 grid of the crop and
/// 1/8 grid of the context whole, so that the crop's logits and mask fall on whole cells).
pub const HRDA_STRIDE: usize = 32;
/// The smallest height and width HRDA takes with a MiT encoder: its context pass at half size
/// must leave the 1/4 map at least MiT's first spatial reduction (8) wide.
pub const HRDA_MIN_SIDE: usize = 64;
/// Channels of the DAFormer head's embeddings and fusion (its `embed_dims`, `channels`) and of
/// the scale attention's (`attention_embed_dim`).
pub const HRDA_EMBED: usize = 256;
/// The depthwise-separable ASPP's dilations.
pub const HRDA_DILATIONS: [usize; 4] = [1, 6, 12, 18];
/// Channel dropout before each head's classifier, in training.
pub const HRDA_HEAD_DROPOUT: f32 = 0.1;
/// The detail loss's weight λ_d; the fused loss has 1 − λ_d.
pub const HRDA_HR_LOSS_WEIGHT: f64 = 0.1;
/// The crop corners' grid (the reference's `crop_coord_divisible`).
pub const HRDA_CROP_DIVISIBLE: usize = 8;
/// The heads' output stride.
const OS: usize = 4;

/// The encoder under HRDA.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HrdaEncoder {
    /// MiT-B0, the default on a CPU.
    MitB0,
    /// MiT-B5, the paper's.
    MitB5,
    /// The project's ResNet (torchvision layout, output stride 32).
    ResNet(Backbone),
}

/// What an HRDA is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct HrdaConfig {
    /// Input channels (3; 9 under LSM-CE).
    pub in_channels: usize,
    /// Output classes.
    pub num_classes: usize,
    /// Width multiplier of every channel count, the encoder's and the heads' (1.0 is the real
    /// network).
    pub width: f64,
    /// The encoder.
    pub encoder: HrdaEncoder,
}

impl HrdaConfig {
    /// An error unless the width is positive and finite and there are input channels and
    /// classes.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        ConfigError::check(self.width, self.in_channels, self.num_classes)
    }

    /// The MiT configuration of a MiT encoder.
    pub fn mit(&self) -> Option<MitConfig> {
        let variant = match self.encoder {
            HrdaEncoder::MitB0 => MitVariant::B0,
            HrdaEncoder::MitB5 => MitVariant::B5,
            HrdaEncoder::ResNet(_) => return None,
        };
        Some(MitConfig { in_channels: self.in_channels, variant, width: self.width })
    }

    /// The ResNet configuration of a ResNet encoder.
    pub fn resnet(&self) -> Option<ResNetConfig> {
        match self.encoder {
            HrdaEncoder::ResNet(b) => {
                Some(ResNetConfig { in_channels: self.in_channels, width: self.width, ..ResNetConfig::new(b) })
            }
            HrdaEncoder::MitB0 | HrdaEncoder::MitB5 => None,
        }
    }

    /// Channels of the encoder's four maps (strides 4, 8, 16, 32).
    pub fn encoder_channels(&self) -> [usize; 4] {
        match (self.mit(), self.resnet()) {
            (Some(m), _) => m.dims(),
            (_, Some(r)) => [0, 1, 2, 3].map(|i| r.stage_channels(i)),
            (None, None) => unreachable!("an encoder is MiT or ResNet"),
        }
    }

    /// `c` at this width.
    pub fn scaled(&self, c: usize) -> usize {
        crate::resnet::scale(c, self.width)
    }
}

/// An mmcv `ConvModule` with BatchNorm and ReLU at `params`, `groups`.
fn conv_module(cin: usize, cout: usize, k: usize, p: ConvParams, groups: Groups, vb: VarBuilder) -> Result<Unit> {
    let init = WeightInit::KaimingNormalFanOut;
    Unit::with_params(cin, cout, k, p, groups, After::BnRelu, init, vb.pp("conv"), vb.pp("bn"))
}

/// How a DAFormer head fuses its embeddings.
#[derive(Clone, Debug)]
enum Fusion {
    /// The depthwise-separable ASPP (`fuse_layer.aspp_modules.{i}`, `fuse_layer.bottleneck`):
    /// a 1×1 branch and, per other dilation, depthwise 3×3 then pointwise 1×1, each
    /// conv-BN-ReLU.
    Aspp { branches: Vec<Vec<Unit>>, bottleneck: Unit },
    /// A 1×1 conv-BN-ReLU (`fuse_layer`), the scale attention's.
    Conv(Unit),
}

impl Fusion {
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        match self {
            Fusion::Conv(u) => u.forward(x, train),
            Fusion::Aspp { branches, bottleneck } => {
                let outs = branches
                    .iter()
                    .map(|units| units.iter().try_fold(x.clone(), |y, u| u.forward(&y, train)))
                    .collect::<Result<Vec<_>>>()?;
                bottleneck.forward(&Tensor::cat(&outs, 1)?, train)
            }
        }
    }
}

/// DAFormer's decode head (`DAFormerHead`), or the scale attention built like it.
#[derive(Clone, Debug)]
struct DaFormerHead {
    embeds: Vec<Linear>,
    fusion: Fusion,
    conv_seg: Conv2d,
}

impl DaFormerHead {
    /// `aspp`: the DAFormer head's fusion, else the scale attention's 1×1 conv.
    fn new(cfg: &HrdaConfig, aspp: bool, vb: VarBuilder) -> Result<Self> {
        let e = cfg.scaled(HRDA_EMBED);
        let embeds = cfg
            .encoder_channels()
            .iter()
            .enumerate()
            .map(|(i, &c)| Linear::torch_default(c, e, vb.pp("embed_layers").pp(i.to_string()).pp("proj")))
            .collect::<Result<_>>()?;
        let f = vb.pp("fuse_layer");
        let fusion = if aspp {
            let branches = HRDA_DILATIONS
                .iter()
                .enumerate()
                .map(|(i, &d)| {
                    let b = f.pp("aspp_modules").pp(i.to_string());
                    if d == 1 {
                        return Ok(vec![conv_module(4 * e, e, 1, ConvParams::default(), Groups::Dense, b)?]);
                    }
                    let p = ConvParams { stride: 1, padding: d, dilation: d };
                    Ok(vec![
                        conv_module(4 * e, 4 * e, 3, p, Groups::Depthwise(1), b.pp("depthwise_conv"))?,
                        conv_module(4 * e, e, 1, ConvParams::default(), Groups::Dense, b.pp("pointwise_conv"))?,
                    ])
                })
                .collect::<Result<_>>()?;
            let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
            let bottleneck = conv_module(HRDA_DILATIONS.len() * e, e, 3, p, Groups::Dense, f.pp("bottleneck"))?;
            Fusion::Aspp { branches, bottleneck }
        } else {
            Fusion::Conv(conv_module(4 * e, e, 1, ConvParams::default(), Groups::Dense, f)?)
        };
        let conv_seg = Conv2d::new(
            e,
            cfg.num_classes,
            1,
            ConvParams::default(),
            true,
            WeightInit::Normal(0.01),
            vb.pp("conv_seg"),
        )?;
        Ok(DaFormerHead { embeds, fusion, conv_seg })
    }

    /// Logits (B, classes, h₀, w₀) at the first map's size from the encoder's four maps.
    fn forward(&self, feats: &[Tensor], mode: Mode, seed: u64) -> Result<Tensor> {
        let (_, _, h, w) = feats[0].dims4()?;
        let embedded = feats
            .iter()
            .zip(&self.embeds)
            .map(|(f, lin)| {
                let e = lin.forward_map(f)?;
                if e.dims()[2..] == [h, w] {
                    Ok(e)
                } else {
                    resize_bilinear(&e, (h, w), false)
                }
            })
            .collect::<Result<Vec<_>>>()?;
        let mut y = self.fusion.forward(&Tensor::cat(&embedded, 1)?, mode.is_train())?;
        if mode.is_train() {
            y = dropout2d(&y, HRDA_HEAD_DROPOUT, seed)?;
        }
        self.conv_seg.forward(&y)
    }
}

/// HRDA's encoder.
#[derive(Clone, Debug)]
enum Encoder {
    Mit(Box<Mit>),
    ResNet(Box<ResNet>),
}

/// A detail crop in full-resolution pixels: rows `y1..y2`, columns `x1..x2`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CropBox {
    /// First row.
    pub y1: usize,
    /// One past the last row.
    pub y2: usize,
    /// First column.
    pub x1: usize,
    /// One past the last column.
    pub x2: usize,
}

impl CropBox {
    /// The box with every coordinate divided by `s` (exact for the boxes HRDA draws).
    fn scaled(self, s: usize) -> CropBox {
        CropBox { y1: self.y1 / s, y2: self.y2 / s, x1: self.x1 / s, x2: self.x2 / s }
    }

    /// `x` (…, H, W) cut to the box.
    pub fn crop(self, x: &Tensor) -> Result<Tensor> {
        let r = x.rank();
        x.narrow(r - 2, self.y1, self.y2 - self.y1)?.narrow(r - 1, self.x1, self.x2 - self.x1)
    }
}

/// The detail crop of a training step on an `(h, w)` image: half of each side, its corner at
/// random multiples of [`HRDA_CROP_DIVISIBLE`] (the reference's `get_crop_bbox`: offsets
/// `randint(0, (margin + 1) // 8) · 8`), drawn from `seed`.
pub fn crop_box((h, w): (usize, usize), seed: u64) -> CropBox {
    let (ch, cw) = (h / 2, w / 2);
    let mut rng = advent_rng::SplitMix64::new(&[seed, 0x4852_4441]);
    let d = HRDA_CROP_DIVISIBLE;
    let y1 = rng.below((h - ch + 1) / d) * d;
    let x1 = rng.below((w - cw + 1) / d) * d;
    CropBox { y1, y2: y1 + ch, x1, x2: x1 + cw }
}

/// The outputs of one training forward pass, on the heads' 1/4 grids.
#[derive(Clone, Debug)]
pub struct HrdaOutputs {
    /// The fused logits (B, classes, H/4, W/4).
    pub fused: Tensor,
    /// The detail logits (B, classes, crop_h/4, crop_w/4) of the crop.
    pub detail: Tensor,
    /// The detail crop, in input pixels.
    pub crop: CropBox,
}

/// HRDA: one encoder and DAFormer head run on a context and a detail input, fused by a learned
/// scale attention (see the module docs).
#[derive(Clone, Debug)]
pub struct Hrda {
    cfg: HrdaConfig,
    encoder: Encoder,
    head: DaFormerHead,
    attention: DaFormerHead,
}

impl Hrda {
    /// Builds the model with its variables under `vb`.
    pub fn new(cfg: &HrdaConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let encoder = match (cfg.mit(), cfg.resnet()) {
            (Some(m), _) => Encoder::Mit(Box::new(Mit::new(&m, vb.pp("backbone"))?)),
            (_, Some(r)) => Encoder::ResNet(Box::new(ResNet::new(&r, vb.pp("backbone"))?)),
            (None, None) => unreachable!("an encoder is MiT or ResNet"),
        };
        let d = vb.pp("decode_head");
        Ok(Hrda {
            cfg: cfg.clone(),
            encoder,
            head: DaFormerHead::new(cfg, true, d.pp("head"))?,
            attention: DaFormerHead::new(cfg, false, d.pp("scale_attention"))?,
        })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &HrdaConfig {
        &self.cfg
    }

    /// The `(H, W)` of `x`, or an error naming HRDA unless it has the input channels, its sides
    /// are multiples of [`HRDA_STRIDE`] and, with a MiT encoder, at least [`HRDA_MIN_SIDE`].
    fn check(&self, x: &Tensor) -> Result<(usize, usize)> {
        let (h, w) = check_input("HRDA", x, self.cfg.in_channels, HRDA_STRIDE)?;
        if matches!(self.encoder, Encoder::Mit(_)) && (h < HRDA_MIN_SIDE || w < HRDA_MIN_SIDE) {
            candle_core::bail!(
                "HRDA with a MiT encoder needs an input of at least {HRDA_MIN_SIDE}×{HRDA_MIN_SIDE}, got {h}×{w}: its context pass at half size must fit MiT's 8× spatial reduction"
            )
        }
        Ok((h, w))
    }

    /// The encoder's four maps (strides 4 to 32) of `x`.
    fn features(&self, x: &Tensor, mode: Mode) -> Result<Vec<Tensor>> {
        match &self.encoder {
            Encoder::Mit(m) => m.forward_features(x, mode),
            Encoder::ResNet(r) => Ok(r.forward_features(x, mode.is_train())?.split_off(2)),
        }
    }

    /// A sub-seed of the step's dropout seed for part `k` of the pass (the two inputs' drop
    /// paths, the three heads' dropouts), so that no two share a mask.
    fn seed(mode: Mode, k: u64) -> (Mode, u64) {
        match mode.dropout_seed() {
            Some(s) => {
                let s = advent_rng::hash(&[s, k]);
                (Mode::Train { dropout_seed: s }, s)
            }
            None => (Mode::Eval, 0),
        }
    }

    /// The context pass: the scale attention σ(·) and the head's logits, both (B, classes, H/8,
    /// W/8), of `x` at half resolution.
    fn context(&self, x: &Tensor, mode: Mode) -> Result<(Tensor, Tensor)> {
        let (_, _, h, w) = x.dims4()?;
        let lr = resize_bilinear(x, (h / 2, w / 2), false)?;
        let feats = self.features(&lr, Self::seed(mode, 1).0)?;
        let att = candle_nn::ops::sigmoid(&self.attention.forward(&feats, mode, Self::seed(mode, 2).1)?)?;
        Ok((att, self.head.forward(&feats, mode, Self::seed(mode, 3).1)?))
    }

    /// fused = up×2(a)·hr + up×2((1 − a)·lr) on the 1/4 grid.
    fn fuse(att: &Tensor, lr: &Tensor, hr: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = lr.dims4()?;
        let up_lr = resize_bilinear(&(lr - lr.mul(att)?)?, (2 * h, 2 * w), false)?;
        resize_bilinear(att, (2 * h, 2 * w), false)?.mul(hr)? + up_lr
    }

    /// The training pass with the detail crop `crop` (see [`crop_box`]), which must be half of
    /// each side with its corner on multiples of [`HRDA_CROP_DIVISIBLE`], inside the image.
    pub fn forward_train(&self, x: &Tensor, crop: CropBox, mode: Mode) -> Result<HrdaOutputs> {
        let (h, w) = self.check(x)?;
        let d = HRDA_CROP_DIVISIBLE;
        let fits = crop.y2 - crop.y1.min(crop.y2) == h / 2 && crop.x2 - crop.x1.min(crop.x2) == w / 2;
        if !fits || crop.y2 > h || crop.x2 > w || !crop.y1.is_multiple_of(d) || !crop.x1.is_multiple_of(d) {
            candle_core::bail!(
                "HRDA: the detail crop {crop:?} must be half of the {h}×{w} input on each side, inside it, its corner on multiples of {d}"
            )
        }
        let (att, lr) = self.context(x, mode)?;
        let feats = self.features(&crop.crop(x)?, Self::seed(mode, 4).0)?;
        let detail = self.head.forward(&feats, mode, Self::seed(mode, 5).1)?;
        // The attention outside the crop is 0, on the context's 1/8 grid.
        let c8 = crop.scaled(2 * OS);
        let (b, _, h8, w8) = att.dims4()?;
        let inside = Tensor::ones((b, 1, c8.y2 - c8.y1, c8.x2 - c8.x1), att.dtype(), att.device())?
            .pad_with_zeros(2, c8.y1, h8 - c8.y2)?
            .pad_with_zeros(3, c8.x1, w8 - c8.x2)?;
        let att = att.broadcast_mul(&inside)?;
        let c4 = crop.scaled(OS);
        let inserted = detail.pad_with_zeros(2, c4.y1, h / OS - c4.y2)?.pad_with_zeros(3, c4.x1, w / OS - c4.x2)?;
        Ok(HrdaOutputs { fused: Self::fuse(&att, &lr, &inserted)?, detail, crop })
    }

    /// Inference: the detail crops slid over `x` at half a crop's stride, their logits averaged
    /// on the 1/4 grid, fused with the context, resized to the input (B, classes, H, W).
    pub fn forward_eval(&self, x: &Tensor) -> Result<Tensor> {
        let (h, w) = self.check(x)?;
        let (att, lr) = self.context(x, Mode::Eval)?;
        let b = x.dim(0)?;
        let boxes = slide_boxes((h, w));
        let crops = boxes.iter().map(|c| c.crop(x)).collect::<Result<Vec<_>>>()?;
        let logits = self.head.forward(&self.features(&Tensor::cat(&crops, 0)?, Mode::Eval)?, Mode::Eval, 0)?;
        let (mut sum, mut count) = (None::<Tensor>, vec![0f32; (h / OS) * (w / OS)]);
        for (i, c) in boxes.iter().enumerate() {
            let c4 = c.scaled(OS);
            let placed = logits.narrow(0, i * b, b)?.pad_with_zeros(2, c4.y1, h / OS - c4.y2)?.pad_with_zeros(
                3,
                c4.x1,
                w / OS - c4.x2,
            )?;
            sum = Some(match sum {
                None => placed,
                Some(s) => (s + placed)?,
            });
            for y in c4.y1..c4.y2 {
                for v in &mut count[y * (w / OS) + c4.x1..y * (w / OS) + c4.x2] {
                    *v += 1.0;
                }
            }
        }
        let Some(sum) = sum else { candle_core::bail!("HRDA: no detail crop") };
        let count = Tensor::from_vec(count, (1, 1, h / OS, w / OS), x.device())?.to_dtype(sum.dtype())?;
        let hr = sum.broadcast_div(&count)?;
        resize_bilinear(&Self::fuse(&att, &lr, &hr)?, (h, w), false)
    }

    /// The logits (B, classes, H, W): in training the fused output of a crop drawn from the
    /// dropout seed, resized to the input; in evaluation [`Hrda::forward_eval`].
    pub fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match mode.dropout_seed() {
            None => self.forward_eval(x),
            Some(seed) => {
                let (_, _, h, w) = x.dims4()?;
                let out = self.forward_train(x, crop_box((h, w), seed), mode)?;
                resize_bilinear(&out.fused, (h, w), false)
            }
        }
    }
}

/// The detail crops of inference on an `(h, w)` image, the reference's `extract_slide_feat`
/// with overlapping crops: half of each side, stride half a crop, the last crop of a row or
/// column moved back inside the image.
pub fn slide_boxes((h, w): (usize, usize)) -> Vec<CropBox> {
    let (ch, cw) = (h / 2, w / 2);
    let (sh, sw) = (ch / 2, cw / 2);
    let grids = |len: usize, c: usize, s: usize| len.saturating_sub(c).div_ceil(s) + 1;
    let mut out = Vec::new();
    for i in 0..grids(h, ch, sh) {
        for j in 0..grids(w, cw, sw) {
            let (y2, x2) = ((i * sh + ch).min(h), (j * sw + cw).min(w));
            out.push(CropBox { y1: y2.saturating_sub(ch), y2, x1: x2.saturating_sub(cw), x2 });
        }
    }
    out
}
