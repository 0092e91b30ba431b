//! The segmentation model with or without the LSM (`shared/design/SPEC.md` §1, §4):
//! - **off**: a plain `DeepLabV3Plus` on `I_t`, with smp's variable names;
//! - **CE**: one `DeepLabV3Plus` on the 9-channel `concat(I_t, Ī_t, Δ_t)`, names unchanged
//!   (only `encoder.conv1.weight` is (w, 9, 7, 7)). With `Δ = I_t − Ī_t` (the default) the
//!   input is linear in `(I_t, Ī_t)`, so the stem runs on those 6 channels with its weight
//!   folded (`ResNet::forward_features_mixed`): the same network, two thirds of the stem's work;
//! - **FI**: three ResNet encoders, `encoder.*` (InsU, the DeepLabV3Plus's own, so smp's names
//!   stay), `encoder_integral.*` (IntU) and `encoder_derivative.*` (DU); at layer1 and layer4
//!   the three maps are concatenated and fused back to one encoder's width by
//!   `fusion.layer{1,4}.{0,1}` (1×1 conv without bias, BatchNorm, ReLU), then the one
//!   DeepLabv3+ decoder and head (`DeepLabV3Plus::decode`).
//!
//! AttaNet (`LsmModel::attanet`) has the same split, a ResNet-18 encoder and a decoder: under
//! FI the three encoders' maps are fused at each map its decoder reads, layer2, layer3 and
//! layer4 (`fusion.layer{2,3,4}`). SegNet (`LsmModel::segnet`), BiSeNetV2
//! (`LsmModel::bisenetv2`), TopFormer (`LsmModel::topformer`) and SeaFormer
//! (`LsmModel::seaformer`) take the LSM off or CE's 9-channel input; FI needs an encoder and
//! decoder split with a ResNet to triple, which none of them has (the mobile transformers'
//! stages feed their attention and their heads alike), so it is refused there by name. BASeg
//! (`LsmModel::baseg`) takes the LSM off or CE too (its edge map drawn from the current frame, the
//! first three channels); FI is not built for it, because its heads read every stage of an
//! encoder with its own deep stem. A model with auxiliary heads (BiSeNetV2, AttaNet, BASeg)
//! gives their logits to training through [`LsmModel::forward_with_aux`], and BASeg its edge
//! logits through [`LsmModel::forward_outputs`]; every other forward is the main head's alone.
//!
//! Invariant: every forward takes an `advent_models::Mode`, so training's dropout is seeded;
//! this module builds and runs networks and knows nothing of data or the training loop.

use advent_models::count::{self, Counts};
use advent_models::{
    AttaNet, AttaNetConfig, BaSeg, BaSegConfig, BiSeNetV2, BiSeNetV2Config, ConvBnRelu, CropBox, DeepLabV3Plus,
    DeepLabV3PlusConfig, EdgeSource, Hrda, HrdaConfig, Mode, ResNet, ResNetConfig, SeaFormer, SeaFormerConfig, SegNet,
    SegNetConfig, TopFormer, TopFormerConfig, ATTANET_STRIDE, BASEG_STRIDE, BISENET_STRIDE, HRDA_STRIDE, OUTPUT_STRIDE,
    SEAFORMER_STRIDE, SEGNET_STRIDE, TOPFORMER_STRIDE,
};
use advent_nn::conv::ConvParams;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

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

/// FI's parts beyond the single-encoder model: the IntU and DU encoders and one fusion for
/// each encoder map the decoder reads.
#[derive(Clone, Debug)]
struct Fi {
    encoder_integral: ResNet,
    encoder_derivative: ResNet,
    /// (index into `forward_features`, `fusion.layer{index − 1}`: 3·c → c).
    fusions: Vec<(usize, ConvBnRelu)>,
}

impl Fi {
    /// The two extra encoders of configuration `enc` and the fusions at the feature maps
    /// `maps` (indices into [`ResNet::forward_features`]: 2..=5 are layer1..layer4).
    fn new(enc: &ResNetConfig, maps: &[usize], vb: &VarBuilder) -> Result<Self> {
        let ch = enc.out_channels();
        let one = ConvParams::default();
        let fusion = vb.pp("fusion");
        let fusions = maps
            .iter()
            .map(|&i| {
                let l = fusion.pp(format!("layer{}", i - 1));
                Ok((i, ConvBnRelu::new(3 * ch[i], ch[i], 1, one, l.pp("0"), l.pp("1"))?))
            })
            .collect::<Result<_>>()?;
        Ok(Fi {
            encoder_integral: ResNet::new(enc, vb.pp("encoder_integral"))?,
            encoder_derivative: ResNet::new(enc, vb.pp("encoder_derivative"))?,
            fusions,
        })
    }

    /// The instant encoder's maps `ins` with each fused map replaced by the fusion of the
    /// three encoders' maps there, (B, 3·c, h, w) → (B, c, h, w).
    fn fuse(&self, mut ins: Vec<Tensor>, u: &Units, train: bool) -> Result<Vec<Tensor>> {
        let int = self.encoder_integral.forward_features(&u.integral, train)?;
        let der = self.encoder_derivative.forward_features(&u.derivative, train)?;
        for (i, f) in &self.fusions {
            ins[*i] = f.forward_t(&Tensor::cat(&[&ins[*i], &int[*i], &der[*i]], 1)?, train)?;
        }
        Ok(ins)
    }

    /// Counts of the two extra encoders and the fusions on an `(h, w)` image.
    fn counts(&self, enc: &ResNetConfig, hw: (usize, usize)) -> Counts {
        let ch = enc.out_channels();
        let sizes = count::resnet_feature_sizes(enc, hw);
        let one = ConvParams::default();
        self.fusions.iter().fold(enc.counts(hw) + enc.counts(hw), |c, (i, _)| {
            c + count::conv_bn(3 * ch[*i], ch[*i], 1, one, sizes[*i])
        })
    }
}

/// The maps of the ResNet encoder DeepLabv3+'s decoder reads (layer1, layer4).
const DEEPLAB_MAPS: [usize; 2] = [2, 5];
/// The maps AttaNet's decoder reads (layer2, layer3, layer4).
const ATTANET_MAPS: [usize; 3] = [3, 4, 5];

/// The network the LSM feeds.
#[derive(Clone, Debug)]
enum Head {
    /// DeepLabv3+ (9 input channels under CE); its 3-channel configuration.
    DeepLab(Box<(DeepLabV3Plus, DeepLabV3PlusConfig)>),
    /// SegNet (9 input channels under CE).
    SegNet(SegNet),
    /// BiSeNetV2 (9 input channels under CE).
    BiSeNet(Box<BiSeNetV2>),
    /// AttaNet (9 input channels under CE).
    AttaNet(Box<AttaNet>),
    /// TopFormer (9 input channels under CE).
    TopFormer(Box<TopFormer>),
    /// SeaFormer (9 input channels under CE).
    SeaFormer(Box<SeaFormer>),
    /// BASeg (9 input channels under CE; its edge map from the first three, the current frame).
    BaSeg(Box<BaSeg>),
    /// HRDA (9 input channels under CE).
    Hrda(Box<Hrda>),
}

/// What one forward pass gives training: the logits, the auxiliary heads' logits (at the
/// input's size; when asked for) and, for BASeg, the edge logits (B, 1, H, W).
#[derive(Clone, Debug)]
pub struct Outputs {
    /// The main head's logits (B, classes, H, W).
    pub logits: Tensor,
    /// The auxiliary heads' logits (B, classes, H, W), empty unless asked for.
    pub aux: Vec<Tensor>,
    /// BASeg's edge logits (B, 1, H, W); `None` for every other network.
    pub edge: Option<Tensor>,
    /// HRDA's detail logits in training (B, classes, crop_h/4, crop_w/4) and their crop of the
    /// input; `None` for every other network and in evaluation.
    pub detail: Option<(Tensor, CropBox)>,
}

impl Outputs {
    fn plain((logits, aux): (Tensor, Vec<Tensor>)) -> Self {
        Outputs { logits, aux, edge: None, detail: None }
    }
}

impl Head {
    /// The logits and, with `aux`, the auxiliary heads' logits (at the input's size).
    fn forward_mode(&self, x: &Tensor, mode: Mode, aux: bool) -> Result<Outputs> {
        let alone = |logits| Outputs { logits, aux: Vec::new(), edge: None, detail: None };
        Ok(match self {
            Head::DeepLab(d) => alone(d.0.forward_mode(x, mode)?),
            Head::SegNet(m) => alone(m.forward_mode(x, mode)?),
            Head::BiSeNet(m) => Outputs::plain(m.forward_with_aux(x, mode, aux)?),
            Head::AttaNet(m) => Outputs::plain(m.forward_with_aux(x, mode, aux)?),
            Head::TopFormer(m) => alone(m.forward_mode(x, mode)?),
            Head::SeaFormer(m) => alone(m.forward_mode(x, mode)?),
            Head::BaSeg(m) => {
                let o = m.forward_outputs(x, mode, aux)?;
                Outputs { logits: o.logits, aux: o.aux.into_iter().collect(), edge: Some(o.edge), detail: None }
            }
            Head::Hrda(m) => match mode.dropout_seed() {
                None => alone(m.forward_eval(x)?),
                Some(seed) => {
                    let (_, _, h, w) = x.dims4()?;
                    let o = m.forward_train(x, advent_models::crop_box((h, w), seed), mode)?;
                    let logits = advent_nn::resize::resize_bilinear(&o.fused, (h, w), false)?;
                    Outputs { logits, aux: Vec::new(), edge: None, detail: Some((o.detail, o.crop)) }
                }
            },
        })
    }

    /// The multiple a frame's height and width must be.
    fn stride(&self) -> usize {
        match self {
            Head::DeepLab(..) => OUTPUT_STRIDE,
            Head::SegNet(_) => SEGNET_STRIDE,
            Head::BiSeNet(_) => BISENET_STRIDE,
            Head::AttaNet(_) => ATTANET_STRIDE,
            Head::TopFormer(_) => TOPFORMER_STRIDE,
            Head::SeaFormer(_) => SEAFORMER_STRIDE,
            Head::BaSeg(_) => BASEG_STRIDE,
            Head::Hrda(_) => HRDA_STRIDE,
        }
    }
}

/// A DeepLabv3+ (or SegNet, BiSeNetV2, AttaNet, TopFormer, SeaFormer, BASeg, HRDA) segmentation model with the LSM off, CE or FI.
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
        let in_channels = network_input(head.in_channels, lsm, None)?;
        let deeplab = DeepLabV3Plus::new(&DeepLabV3PlusConfig { in_channels, ..head.clone() }, vb.clone())?;
        let fi = match lsm.map(|l| l.policy) {
            Some(Policy::Fi) => Some(Fi::new(&head.encoder(), &DEEPLAB_MAPS, &vb)?),
            _ => None,
        };
        Ok(Self { lsm, head: Head::DeepLab(Box::new((deeplab, head.clone()))), fi })
    }

    /// SegNet with the LSM off or CE (`cfg` with 3 input channels; CE makes them 9). FI is
    /// [`LsmError::FiUnsupported`].
    pub fn segnet(cfg: &SegNetConfig, lsm: Option<LsmConfig>, vb: VarBuilder) -> Result<Self> {
        let in_channels = network_input(cfg.in_channels, lsm, Some(LsmError::FiUnsupported("SegNet")))?;
        let net = SegNet::new(&SegNetConfig { in_channels, ..cfg.clone() }, vb)?;
        Ok(Self { lsm, head: Head::SegNet(net), fi: None })
    }

    /// BiSeNetV2 with the LSM off or CE (`cfg` with 3 input channels; CE makes them 9). FI is
    /// [`LsmError::FiUnsupported`].
    pub fn bisenetv2(cfg: &BiSeNetV2Config, lsm: Option<LsmConfig>, vb: VarBuilder) -> Result<Self> {
        let in_channels = network_input(cfg.in_channels, lsm, Some(LsmError::FiUnsupported("BiSeNetV2")))?;
        let net = BiSeNetV2::new(&BiSeNetV2Config { in_channels, ..cfg.clone() }, vb)?;
        Ok(Self { lsm, head: Head::BiSeNet(Box::new(net)), fi: None })
    }

    /// TopFormer with the LSM off or CE (`cfg` with 3 input channels; CE makes them 9). FI is
    /// [`LsmError::FiUnsupported`].
    pub fn topformer(cfg: &TopFormerConfig, lsm: Option<LsmConfig>, vb: VarBuilder) -> Result<Self> {
        let in_channels = network_input(cfg.in_channels, lsm, Some(LsmError::FiUnsupported("TopFormer")))?;
        let net = TopFormer::new(&TopFormerConfig { in_channels, ..cfg.clone() }, vb)?;
        Ok(Self { lsm, head: Head::TopFormer(Box::new(net)), fi: None })
    }

    /// SeaFormer with the LSM off or CE (`cfg` with 3 input channels; CE makes them 9). FI is
    /// [`LsmError::FiUnsupported`].
    pub fn seaformer(cfg: &SeaFormerConfig, lsm: Option<LsmConfig>, vb: VarBuilder) -> Result<Self> {
        let in_channels = network_input(cfg.in_channels, lsm, Some(LsmError::FiUnsupported("SeaFormer")))?;
        let net = SeaFormer::new(&SeaFormerConfig { in_channels, ..cfg.clone() }, vb)?;
        Ok(Self { lsm, head: Head::SeaFormer(Box::new(net)), fi: None })
    }

    /// BASeg with the LSM off or CE (`cfg` with 3 input channels; CE makes them 9), its edge
    /// maps from `edges` (given the current frame). FI is [`LsmError::FiNotBuilt`]: BASeg's
    /// heads read all four stages of an encoder with its own deep stem, which FI's fusion of
    /// three torchvision-stem encoders does not build.
    pub fn baseg(
        cfg: &BaSegConfig,
        edges: Arc<dyn EdgeSource>,
        lsm: Option<LsmConfig>,
        vb: VarBuilder,
    ) -> Result<Self> {
        let in_channels = network_input(cfg.in_channels, lsm, Some(LsmError::FiNotBuilt("BASeg")))?;
        let net = BaSeg::new(&BaSegConfig { in_channels, ..cfg.clone() }, edges, vb)?;
        Ok(Self { lsm, head: Head::BaSeg(Box::new(net)), fi: None })
    }

    /// HRDA with the LSM off or CE (`cfg` with 3 input channels; CE makes them 9). FI is
    /// [`LsmError::FiNotBuilt`]: HRDA runs its encoder on two inputs of other sizes, which FI's
    /// fusion of three encoders is not built for.
    pub fn hrda(cfg: &HrdaConfig, lsm: Option<LsmConfig>, vb: VarBuilder) -> Result<Self> {
        let in_channels = network_input(cfg.in_channels, lsm, Some(LsmError::FiNotBuilt("HRDA")))?;
        let net = Hrda::new(&HrdaConfig { in_channels, ..cfg.clone() }, vb)?;
        Ok(Self { lsm, head: Head::Hrda(Box::new(net)), fi: None })
    }

    /// AttaNet with the LSM off, CE (`cfg` with 3 input channels; CE makes them 9) or FI
    /// (three ResNet-18 encoders fused at layer2, layer3 and layer4, then the one decoder).
    pub fn attanet(cfg: &AttaNetConfig, lsm: Option<LsmConfig>, vb: VarBuilder) -> Result<Self> {
        let in_channels = network_input(cfg.in_channels, lsm, None)?;
        let net = AttaNet::new(&AttaNetConfig { in_channels, ..cfg.clone() }, vb.clone())?;
        let fi = match lsm.map(|l| l.policy) {
            Some(Policy::Fi) => Some(Fi::new(&cfg.encoder(), &ATTANET_MAPS, &vb)?),
            _ => None,
        };
        Ok(Self { lsm, head: Head::AttaNet(Box::new(net)), fi })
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
    /// the other networks).
    pub fn config(&self) -> Option<&DeepLabV3PlusConfig> {
        match &self.head {
            Head::DeepLab(d) => Some(&d.1),
            Head::SegNet(_)
            | Head::BiSeNet(_)
            | Head::AttaNet(_)
            | Head::TopFormer(_)
            | Head::SeaFormer(_)
            | Head::BaSeg(_)
            | Head::Hrda(_) => None,
        }
    }

    /// Logits (B, classes, H, W) of a window `I_{t-D} .. I_t` of frames (B, 3, H, W), oldest
    /// first, `D + 1` frames ([`LsmModel::depth`]` + 1`; one frame when the LSM is off), H and W
    /// multiples of 16.
    pub fn forward(&self, window: &[Tensor], mode: Mode) -> Result<Tensor> {
        Ok(self.forward_with_aux(window, mode, false)?.0)
    }

    /// [`LsmModel::forward`] and, with `aux`, the auxiliary heads' logits (B, classes, H, W)
    /// of a model that has them (BiSeNetV2's four, AttaNet's two, BASeg's one): what training's
    /// loss needs.
    pub fn forward_with_aux(&self, window: &[Tensor], mode: Mode, aux: bool) -> Result<(Tensor, Vec<Tensor>)> {
        let o = self.forward_outputs(window, mode, aux)?;
        Ok((o.logits, o.aux))
    }

    /// [`LsmModel::forward_with_aux`] with BASeg's edge logits as well ([`Outputs`]).
    pub fn forward_outputs(&self, window: &[Tensor], mode: Mode, aux: bool) -> Result<Outputs> {
        let want = self.depth() + 1;
        if window.len() != want {
            return Err(wrap(LsmError::WindowLength { want, got: window.len() }));
        }
        match self.lsm {
            None => {
                check_frame(&window[0], self.head.stride())?;
                self.head.forward_mode(&window[0], mode, aux)
            }
            Some(l) => self.forward_units_aux(&units(window, l.derivative)?, mode, aux),
        }
    }

    /// Logits of given units (from [`crate::Stream::push`] when predicting on a stream). An
    /// error when the LSM is off. A DeepLabv3+ under CE with the vs-integral derivative reads
    /// `instant` and `integral` only: its stem takes `Δ = I − Ī` as their difference (6 input
    /// channels' work in place of 9, the same network up to rounding), so the units must be
    /// those of the model's own derivative form, as [`crate::units`] and [`crate::Stream`]
    /// make them.
    pub fn forward_units(&self, u: &Units, mode: Mode) -> Result<Tensor> {
        Ok(self.forward_units_aux(u, mode, false)?.logits)
    }

    fn forward_units_aux(&self, u: &Units, mode: Mode, aux: bool) -> Result<Outputs> {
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
        // `fi` is built exactly when the policy is FI (and the head has an encoder).
        let Some(fi) = &self.fi else {
            debug_assert_eq!(lsm.policy, Policy::Ce);
            if let (Head::DeepLab(d), Derivative::VsIntegral) = (&self.head, lsm.derivative) {
                // `(I, Ī, I − Ī)` is linear in `(I, Ī)`: the stem folds it and takes 6 channels.
                let x = Tensor::cat(&[&u.instant, &u.integral], 1)?;
                let f = d.0.encoder().forward_features_mixed(&x, &ce_mix(u.instant.dim(1)?), mode.is_train())?;
                let logits = d.0.decode(&f[2], &f[5], mode)?;
                return Ok(Outputs { logits, aux: Vec::new(), edge: None, detail: None });
            }
            return self.head.forward_mode(&u.concat()?, mode, aux);
        };
        let train = mode.is_train();
        match &self.head {
            Head::DeepLab(d) => {
                let f = fi.fuse(d.0.encoder().forward_features(&u.instant, train)?, u, train)?;
                Ok(Outputs { logits: d.0.decode(&f[2], &f[5], mode)?, aux: Vec::new(), edge: None, detail: None })
            }
            Head::AttaNet(net) => {
                let f = fi.fuse(net.encoder().forward_features(&u.instant, train)?, u, train)?;
                let (_, _, h, w) = u.instant.dims4()?;
                Ok(Outputs::plain(net.outputs(&net.decode(&f, train)?, (h, w), mode, aux)?))
            }
            Head::SegNet(_)
            | Head::BiSeNet(_)
            | Head::TopFormer(_)
            | Head::SeaFormer(_)
            | Head::BaSeg(_)
            | Head::Hrda(_) => {
                unreachable!("FI is refused for networks without an encoder")
            }
        }
    }

    /// Logits (B, classes, H, W) of one frame (B, 3, H, W). The LSM must be off.
    pub fn forward_frame(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        if self.lsm.is_some() {
            return Err(wrap(LsmError::On(self.depth())));
        }
        check_frame(x, self.head.stride())?;
        Ok(self.head.forward_mode(x, mode, false)?.logits)
    }

    /// Parameters and FLOPs of the whole model on one `(h, w)` image (see
    /// `advent_models::count` for the conventions): the plain model; under CE the plain model
    /// with a 9-channel `conv1`; under FI the plain model, two more encoders and the two
    /// fusion convs, about three backbones.
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        // The network as built (9 input channels under CE), then FI's extra encoders.
        let (net, enc) = match &self.head {
            Head::SegNet(net) => (count::segnet(net.config(), hw), None),
            Head::BiSeNet(net) => (count::bisenetv2(net.config(), hw), None),
            Head::TopFormer(net) => (count::topformer(net.config(), hw), None),
            Head::SeaFormer(net) => (count::seaformer(net.config(), hw), None),
            Head::BaSeg(net) => (count::baseg(net.config(), hw), None),
            Head::Hrda(net) => (count::hrda(net.config(), hw), None),
            Head::DeepLab(d) => (d.0.config().counts(hw), Some(d.0.config().encoder())),
            Head::AttaNet(net) => (count::attanet(net.config(), hw), Some(net.config().encoder())),
        };
        match (&self.fi, enc) {
            (Some(fi), Some(enc)) => net + fi.counts(&enc, hw),
            _ => net,
        }
    }
}

/// CE's input `(I, Ī, I − Ī)` as a mix of `(I, Ī)` with `c` channels each (see
/// `ResNet::forward_features_mixed`): 3c rows of 2c.
fn ce_mix(c: usize) -> Vec<Vec<f64>> {
    (0..3 * c)
        .map(|i| {
            let mut row = vec![0.0; 2 * c];
            let (unit, ch) = (i / c, i % c);
            match unit {
                0 => row[ch] = 1.0,
                1 => row[c + ch] = 1.0,
                _ => (row[ch], row[c + ch]) = (1.0, -1.0),
            }
            row
        })
        .collect()
}

/// The input channels of the network under `lsm`, given the plain model's `in_channels`
/// (which must be 3): 9 under CE, 3 off or under FI (each encoder takes one unit). A network
/// FI is not built for gives the error that refuses it in `refuse_fi`.
fn network_input(in_channels: usize, lsm: Option<LsmConfig>, refuse_fi: Option<LsmError>) -> Result<usize> {
    if in_channels != 3 {
        return Err(wrap(LsmError::InChannels(in_channels)));
    }
    let Some(l) = lsm else { return Ok(3) };
    l.validate().map_err(wrap)?;
    match (l.policy, refuse_fi) {
        (Policy::Fi, Some(e)) => Err(wrap(e)),
        (Policy::Fi, None) => Ok(3),
        (Policy::Ce, _) => Ok(9),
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
