//! The networks: ResNet-18/34/50/101 backbones with torchvision's layout and parameter names, and
//! DeepLabv3+ exactly as segmentation_models.pytorch (smp 0.6.0) builds `DeepLabV3Plus`, with
//! its state_dict names, so that a state_dict exported from smp to safetensors loads as it is
//! (`shared/design/SPEC.md` §4); and the paper's seven baselines, each with its reference's
//! state_dict names, its parameter and FLOP counts equal to the reference's, and (where the
//! reference runs) its logits checked against it: SegNet (VGG-16 with index unpooling),
//! BiSeNetV2 (mmsegmentation's, with its four auxiliary heads), AttaNet (the authors',
//! ResNet-18 with attention fusion and strip attention, two auxiliary outputs), TopFormer-Base
//! (the authors', token pyramid and unscaled attention on the 1/64 grid), SeaFormer Base and
//! Small (the authors', squeeze-enhanced axial attention), BASeg (the authors', ResNet-101 at
//! output stride 8 with Canny-gated edge detection and context aggregation, its Canny map given
//! by an [`EdgeSource`]) and HRDA (the authors', a context pass and a detail crop through one
//! encoder and DAFormer head fused by a learned scale attention, sliding detail crops at
//! inference), on the Mix Transformer ([`Mit`], SegFormer's encoder, B0 or B5) or a ResNet. All take a
//! width multiplier and any number of input channels; [`count`] gives parameters and FLOPs
//! of any configuration without building it.
//! Training ops come from `advent-nn` (max pool, bilinear resize, gemm-backward convs,
//! depthwise conv, BatchNorm, seeded dropout, attention). Trainers call
//! [`DeepLabV3Plus::forward_mode`], whose dropout is reproducible; [`ConvBnRelu`] is public
//! for models that fuse feature maps. This crate knows nothing of data,
//! LSM fusion or the training loop.
//!
//! ```
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//!
//! # fn main() -> candle_core::Result<()> {
//! let dev = Device::Cpu;
//! let varmap = VarMap::new();
//! let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
//! let cfg = advent_models::DeepLabV3PlusConfig {
//!     backbone: advent_models::Backbone::ResNet18,
//!     in_channels: 3,
//!     num_classes: 23,
//!     width: 0.125, // 1.0 is smp's network
//! };
//! let model = advent_models::DeepLabV3Plus::new(&cfg, vb)?;
//! let x = Tensor::zeros((2, 3, 64, 64), DType::F32, &dev)?; // (B, C, H, W)
//! let logits = model.forward_t(&x, /*train=*/ false)?; // (B, classes, H, W)
//! assert_eq!(logits.dims(), &[2, 23, 64, 64]);
//!
//! // Training: the ASPP dropout mask is drawn from the seed, so the step is reproducible.
//! let mode = advent_models::Mode::Train { dropout_seed: 7 };
//! let a = model.forward_mode(&x, mode)?;
//! let b = model.forward_mode(&x, mode)?;
//! assert_eq!((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?, 0.0);
//!
//! // The decoder and head alone, on layer1 (stride 4) and layer4 (stride 16) maps.
//! let feats = model.encoder().forward_features(&x, false)?;
//! let same = model.decode(&feats[2], &feats[5], advent_models::Mode::Eval)?;
//! assert_eq!(same.dims(), logits.dims());
//!
//! // The backbone alone: six feature maps, strides 1, 2, 4, 8, 16, 32.
//! let enc_cfg = advent_models::ResNetConfig::new(advent_models::Backbone::ResNet18);
//! let enc = advent_models::ResNet::new(&enc_cfg, VarBuilder::zeros(DType::F32, &dev))?;
//! let feats = enc.forward_features(&x, false)?;
//! assert_eq!(feats[5].dims(), &[2, 512, 2, 2]);
//!
//! // Counting, analytic (smp's DeepLabV3Plus ResNet-18 at 128×256, 23 classes):
//! let full = advent_models::DeepLabV3PlusConfig { width: 1.0, ..cfg };
//! let c = full.counts((128, 256));
//! assert_eq!(c.params, 12_334_951);
//! # Ok(())
//! # }
//! ```

mod attanet;
mod baseg;
mod bisenetv2;
pub mod count;
mod deeplab;
mod hrda;
mod layers;
mod mit;
mod mobile;
pub mod pretrained;
mod resnet;
mod seaformer;
mod segnet;
mod topformer;

pub use attanet::{
    strip_attention, AttaNet, AttaNetConfig, ATTANET_CHANNELS, ATTANET_STRIDE, AUX_OUT_CHANNELS, OUT_DROPOUT,
    STRIP_KEY_CHANNELS,
};
pub use baseg::{
    BaSeg, BaSegConfig, BaSegOutputs, EdgeSource, BASEG_CANNY, BASEG_EMBED, BASEG_FUSE_DROPOUT, BASEG_HEAD_CHANNELS,
    BASEG_STEM, BASEG_STRIDE,
};
pub use bisenetv2::{
    BiSeNetV2, BiSeNetV2Config, HeadOutputs, AUX_CHANNELS, BISENET_STRIDE, DETAIL_CHANNELS, EXPANSION, HEAD_CHANNELS,
    HEAD_DROPOUT, SEMANTIC_CHANNELS,
};
pub use count::Counts;
pub use deeplab::{
    DeepLabV3Plus, DeepLabV3PlusConfig, Mode, ASPP_DROPOUT, ATROUS_RATES, DECODER_CHANNELS, HIGHRES_CHANNELS,
    OUTPUT_STRIDE,
};
pub use hrda::{
    crop_box, slide_boxes, CropBox, Hrda, HrdaConfig, HrdaEncoder, HrdaOutputs, HRDA_CROP_DIVISIBLE, HRDA_DILATIONS,
    HRDA_EMBED, HRDA_HEAD_DROPOUT, HRDA_HR_LOSS_WEIGHT, HRDA_MIN_SIDE, HRDA_STRIDE,
};
pub use layers::ConvBnRelu;
pub use mit::{
    Mit, MitConfig, MitVariant, MIT_DROP_PATH, MIT_EMBED_NORM_EPS, MIT_HEADS, MIT_LINEAR_STD, MIT_MLP_RATIO,
    MIT_NORM_EPS, MIT_SR_RATIOS, MIT_STRIDES,
};
pub use mobile::{drop_path_rate, MbBlock};
pub use resnet::{Backbone, BlockSpec, ResNet, ResNetConfig};
pub use seaformer::{
    SeaFormer, SeaFormerConfig, SeaFormerVariant, SEAFORMER_ATTN_RATIO, SEAFORMER_DROP_PATH, SEAFORMER_HEAD_DROPOUT,
    SEAFORMER_POS_LEN, SEAFORMER_STRIDE,
};
pub use segnet::{SegNet, SegNetConfig, SEGNET_STRIDE};
pub use topformer::{
    TopFormer, TopFormerConfig, TOPFORMER_ATTN_RATIO, TOPFORMER_BLOCKS, TOPFORMER_DEPTH, TOPFORMER_DROP_PATH,
    TOPFORMER_HEADS, TOPFORMER_HEAD_CHANNELS, TOPFORMER_HEAD_DROPOUT, TOPFORMER_KEY_DIM, TOPFORMER_MLP_RATIO,
    TOPFORMER_STEM, TOPFORMER_STRIDE, TOPFORMER_TAPS,
};

/// A model configuration that cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The width multiplier is not a positive finite number.
    #[error("width multiplier must be positive and finite, is {0}")]
    Width(f64),
    /// No input channels.
    #[error("in_channels must be at least 1")]
    InChannels,
    /// No classes.
    #[error("num_classes must be at least 1")]
    NumClasses,
    /// No head channels.
    #[error("head_channels must be at least 1")]
    HeadChannels,
    /// An output stride other than 8, 16 or 32.
    #[error("output_stride must be 8, 16 or 32, is {0}")]
    OutputStride(usize),
}

impl ConfigError {
    /// An error unless `width` is positive and finite and there are input channels and
    /// classes.
    pub fn check(width: f64, in_channels: usize, num_classes: usize) -> Result<(), ConfigError> {
        if !(width.is_finite() && width > 0.0) {
            return Err(ConfigError::Width(width));
        }
        if in_channels == 0 {
            return Err(ConfigError::InChannels);
        }
        if num_classes == 0 {
            return Err(ConfigError::NumClasses);
        }
        Ok(())
    }
}
