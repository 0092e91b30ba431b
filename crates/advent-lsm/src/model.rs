//! The segmentation model with or without the LSM (`shared/design/SPEC.md` §1, §4):
//! - **off**: a plain `DeepLabV3Plus` on `I_t`, with smp's variable names;
//! - **CE**: one `DeepLabV3Plus` on the 9-channel `concat(I_t, Ī_t, Δ_t)`, names unchanged
//!   (only `encoder.conv1.weight` is (w, 9, 7, 7));
//! - **FI**: three ResNet encoders, `encoder.*` (InsU, the DeepLabV3Plus's own, so smp's names
//!   stay), `encoder_integral.*` (IntU) and `encoder_derivative.*` (DU); at layer1 and layer4
//!   the three maps are concatenated and fused back to one encoder's width by
//!   `fusion.layer{1,4}.{0,1}` (1×1 conv without bias, BatchNorm, ReLU), then the one
//!   DeepLabv3+ decoder and head (`DeepLabV3Plus::decode`).
//!
//! The same holds for SegNet (`LsmModel::segnet`): off, or CE's 9-channel input; FI needs
//! DeepLabv3+'s ResNet encoder and decoder split, so it is refused there by name.
//!
//! Invariant: every forward takes an `advent_models::Mode`, so training's dropout is seeded;
//! this module builds and runs networks and knows nothing of data or the training loop.

use advent_models::count::{self, Counts};
use advent_models::{
    ConvBnRelu, DeepLabV3Plus, DeepLabV3PlusConfig, Mode, ResNet, SegNet, SegNetConfig, OUTPUT_STRIDE, SEGNET_STRIDE,
};
use advent_nn::conv::ConvParams;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::units::{units, Derivative, Units};
use crate::LsmError;

/// How the three LSM units are fused ("either-or aggregation": one or the other).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Policy {
    /// Channel enhancement: the units stacked into a 9-channel input to one backbone
    /// (`"ce"`).
    #[default]
    Ce,
    /// Feature interaction: one backbone per unit, fused at layer1 and layer4 (`"fi"`).
    Fi,
}

/// The LSM of a model: depth D (≥ 1), fusion policy and derivative form.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LsmConfig {
    /// D: the window holds D past frames and the current one.
    pub depth: usize,
    /// CE or FI.
    pub policy: Policy,
    /// How DU is taken.
    pub derivative: Derivative,
}

impl Default for LsmConfig {
    /// SPEC §1's default: depth 3, CE, `Δ = I_t − Ī_t`.
    fn default() -> Self {
        LsmConfig { depth: 3, policy: Policy::Ce, derivative: Derivative::VsIntegral }
    }
}

impl LsmConfig {
    /// An error unless the depth is at least 1.
    pub fn validate(&self) -> std::result::Result<(), LsmError> {
        if self.depth == 0 {
            return Err(LsmError::Depth);
        }
        Ok(())
    }
}

/// FI's parts beyond the DeepLabV3Plus: the IntU and DU encoders and the two fusions.
#[derive(Clone, Debug)]
struct Fi {
    encoder_integral: ResNet,
    encoder_derivative: ResNet,
    /// `fusion.layer1`: 3·c₁ → c₁.
    fuse1: ConvBnRelu,
    /// `fusion.layer4`: 3·c₄ → c₄.
    fuse4: ConvBnRelu,
}

/// The network the LSM feeds.
#[derive(Clone, Debug)]
enum Head {
    /// DeepLabv3+ (9 input channels under CE); its 3-channel configuration.
    DeepLab(Box<(DeepLabV3Plus, DeepLabV3PlusConfig)>),
    /// SegNet (9 input channels under CE).
    SegNet(SegNet),
}

impl Head {
    fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        match self {
            Head::DeepLab(d) => d.0.forward_mode(x, mode),
            Head::SegNet(m) => m.forward_mode(x, mode),
        }
    }

    /// The multiple a frame's height and width must be.
    fn stride(&self) -> usize {
        match self {
            Head::DeepLab(..) => OUTPUT_STRIDE,
            Head::SegNet(_) => SEGNET_STRIDE,
        }
    }
}

/// A DeepLabv3+ (or SegNet) segmentation model with the LSM off, CE or FI.
#[derive(Clone, Debug)]
pub struct LsmModel {
    lsm: Option<LsmConfig>,
    head: Head,
    fi: Option<Fi>,
}

fn wrap(e: LsmError) -> candle_core::Error {
    candle_core::Error::wrap(e)
}

impl LsmModel {
    /// Builds the model with its variables under `vb`. `head` is the plain model's
    /// configuration and must have 3 input channels (CE makes them 9 itself); `lsm` is `None`
    /// for the plain single-frame model.
    pub fn new(head: &DeepLabV3PlusConfig, lsm: Option<LsmConfig>, vb: VarBuilder) -> Result<Self> {
        if head.in_channels != 3 {
            return Err(wrap(LsmError::InChannels(head.in_channels)));
        }
        if let Some(l) = &lsm {
            l.validate().map_err(wrap)?;
        }
        let policy = lsm.map(|l| l.policy);
        let deeplab_cfg = match policy {
            Some(Policy::Ce) => DeepLabV3PlusConfig { in_channels: 9, ..head.clone() },
            _ => head.clone(),
        };
        let deeplab = DeepLabV3Plus::new(&deeplab_cfg, vb.clone())?;
        let fi = match policy {
            Some(Policy::Fi) => {
                let enc = head.encoder();
                let ch = enc.out_channels();
                let one = ConvParams::default();
                let fusion = vb.pp("fusion");
                let (l1, l4) = (fusion.pp("layer1"), fusion.pp("layer4"));
                Some(Fi {
                    encoder_integral: ResNet::new(&enc, vb.pp("encoder_integral"))?,
                    encoder_derivative: ResNet::new(&enc, vb.pp("encoder_derivative"))?,
                    fuse1: ConvBnRelu::new(3 * ch[2], ch[2], 1, one, l1.pp("0"), l1.pp("1"))?,
                    fuse4: ConvBnRelu::new(3 * ch[5], ch[5], 1, one, l4.pp("0"), l4.pp("1"))?,
                })
            }
            _ => None,
        };
        Ok(Self { lsm, head: Head::DeepLab(Box::new((deeplab, head.clone()))), fi })
    }

    /// SegNet with the LSM off or CE (`cfg` with 3 input channels; CE makes them 9). FI is
    /// [`LsmError::FiUnsupported`].
    pub fn segnet(cfg: &SegNetConfig, lsm: Option<LsmConfig>, vb: VarBuilder) -> Result<Self> {
        if cfg.in_channels != 3 {
            return Err(wrap(LsmError::InChannels(cfg.in_channels)));
        }
        if let Some(l) = &lsm {
            l.validate().map_err(wrap)?;
            if l.policy == Policy::Fi {
                return Err(wrap(LsmError::FiUnsupported("SegNet")));
            }
        }
        let in_channels = if lsm.is_some() { 9 } else { 3 };
        let net = SegNet::new(&SegNetConfig { in_channels, ..cfg.clone() }, vb)?;
        Ok(Self { lsm, head: Head::SegNet(net), fi: None })
    }

    /// The LSM depth D, 0 when the LSM is off.
    pub fn depth(&self) -> usize {
        self.lsm.map_or(0, |l| l.depth)
    }

    /// The LSM configuration, `None` when it is off.
    pub fn lsm(&self) -> Option<LsmConfig> {
        self.lsm
    }

    /// The plain (3-channel) DeepLabv3+ configuration the model was built from (`None` for
    /// SegNet).
    pub fn config(&self) -> Option<&DeepLabV3PlusConfig> {
        match &self.head {
            Head::DeepLab(d) => Some(&d.1),
            Head::SegNet(_) => None,
        }
    }

    /// Logits (B, classes, H, W) of a window `I_{t-D} .. I_t` of frames (B, 3, H, W), oldest
    /// first, `D + 1` frames ([`LsmModel::depth`]` + 1`; one frame when the LSM is off), H and W
    /// multiples of 16.
    pub fn forward(&self, window: &[Tensor], mode: Mode) -> Result<Tensor> {
        let want = self.depth() + 1;
        if window.len() != want {
            return Err(wrap(LsmError::WindowLength { want, got: window.len() }));
        }
        match self.lsm {
            None => self.forward_frame(&window[0], mode),
            Some(l) => self.forward_units(&units(window, l.derivative)?, mode),
        }
    }

    /// Logits of given units (from [`crate::Stream::push`] when predicting on a stream). An
    /// error when the LSM is off.
    pub fn forward_units(&self, u: &Units, mode: Mode) -> Result<Tensor> {
        let Some(lsm) = self.lsm else {
            return Err(wrap(LsmError::Off));
        };
        let shape = u.instant.dims4()?;
        check_frame(&u.instant, self.head.stride())?;
        if u.integral.dims4()? != shape || u.derivative.dims4()? != shape {
            return Err(wrap(LsmError::UnitShapes {
                instant: u.instant.dims().to_vec(),
                integral: u.integral.dims().to_vec(),
                derivative: u.derivative.dims().to_vec(),
            }));
        }
        // `fi` is built exactly when the policy is FI (and the head is DeepLabv3+).
        let (Some(fi), Head::DeepLab(d)) = (&self.fi, &self.head) else {
            debug_assert_eq!(lsm.policy, Policy::Ce);
            return self.head.forward_mode(&u.concat()?, mode);
        };
        let train = mode.is_train();
        let head = &d.0;
        let ins = head.encoder().forward_features(&u.instant, train)?;
        let int = fi.encoder_integral.forward_features(&u.integral, train)?;
        let der = fi.encoder_derivative.forward_features(&u.derivative, train)?;
        // (B, 3·c₁, H/4, W/4) → (B, c₁, H/4, W/4)
        let layer1 = fi.fuse1.forward_t(&Tensor::cat(&[&ins[2], &int[2], &der[2]], 1)?, train)?;
        // (B, 3·c₄, H/16, W/16) → (B, c₄, H/16, W/16)
        let layer4 = fi.fuse4.forward_t(&Tensor::cat(&[&ins[5], &int[5], &der[5]], 1)?, train)?;
        head.decode(&layer1, &layer4, mode)
    }

    /// Logits (B, classes, H, W) of one frame (B, 3, H, W). The LSM must be off.
    pub fn forward_frame(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        if self.lsm.is_some() {
            return Err(wrap(LsmError::On(self.depth())));
        }
        check_frame(x, self.head.stride())?;
        self.head.forward_mode(x, mode)
    }

    /// Parameters and FLOPs of the whole model on one `(h, w)` image (see
    /// `advent_models::count` for the conventions): the plain model; under CE the plain model
    /// with a 9-channel `conv1`; under FI the plain model, two more encoders and the two
    /// fusion convs, about three backbones.
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        let (deeplab, cfg) = match &self.head {
            Head::SegNet(net) => return count::segnet(net.config(), hw),
            Head::DeepLab(d) => (&d.0, &d.1),
        };
        match self.lsm.map(|l| l.policy) {
            None => cfg.counts(hw),
            Some(Policy::Ce) => deeplab.config().counts(hw),
            Some(Policy::Fi) => {
                let enc = cfg.encoder();
                let ch = enc.out_channels();
                let sizes = count::resnet_feature_sizes(&enc, hw);
                let one = ConvParams::default();
                cfg.counts(hw)
                    + enc.counts(hw)
                    + enc.counts(hw)
                    + count::conv_bn(3 * ch[2], ch[2], 1, one, sizes[2])
                    + count::conv_bn(3 * ch[5], ch[5], 1, one, sizes[5])
            }
        }
    }
}

/// A frame is (B, 3, H, W) with H and W multiples of the model's stride.
fn check_frame(x: &Tensor, stride: usize) -> Result<()> {
    let (_, c, h, w) = x.dims4()?;
    if c != 3 || h % stride != 0 || w % stride != 0 {
        return Err(wrap(LsmError::Frame { shape: x.dims().to_vec(), stride }));
    }
    Ok(())
}
