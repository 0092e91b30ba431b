//! The network a config describes: the segmentation model (plain, LSM-CE or LSM-FI, from
//! advent-lsm) and, for `reg.kind = "urs"`, the unfolding on its logits (advent-unfold),
//! with all their variables in one seeded [`SeededVarMap`]. It owns the two things every
//! caller needs: the training loss of a batch, and the output logits of a window at
//! evaluation, label-free unless the oracle is asked for by name.

use advent_lsm::LsmModel;
use std::path::Path;
use std::sync::Arc;

use advent_models::pretrained::{self, Report};
use advent_models::Mode;
use advent_unfold::{RegLabels, Unfolding, VrsConfig};
use candle_core::{Device, Tensor};

use crate::config::{Arch, Config, EvalLabels, RegKind};
use crate::error::Result;
use crate::init::SeededVarMap;

/// The weight of each auxiliary head's loss (mmseg's BiSeNetV2 config: 1).
pub const AUX_WEIGHT: f64 = 1.0;
/// The weight of BASeg's auxiliary loss (its configs' `aux_weight`).
pub const BASEG_AUX_WEIGHT: f64 = 0.4;
/// The weight of BASeg's edge loss: its Cityscapes config's `edge_weight` 8 times the 20 its
/// `JointEdgeSegLoss` applies.
pub const BASEG_EDGE_WEIGHT: f64 = 8.0 * 20.0;
/// The radius of BASeg's boundary ground truth (its `onehot_to_binary_edges(.., 2, ..)`).
pub const BASEG_BOUNDARY_RADIUS: f64 = 2.0;

/// Variables of the unfolding live under this prefix.
pub const UNFOLD_PREFIX: &str = "unfold";

/// Purposes of the per-step seeds, so that dropout, anchors and augmentation never share a
/// stream.
#[derive(Debug, Clone, Copy)]
#[repr(u64)]
pub enum Stream {
    /// Flips and crops of an epoch.
    Augment = 1,
    /// The ASPP dropout of a step.
    Dropout = 2,
    /// Anchor sampling of a step.
    Anchors = 3,
    /// Anchor sampling at evaluation.
    EvalAnchors = 4,
}

/// The seed of `stream` at `counter` (an epoch or a step) for the run seed `seed`.
pub fn seed_of(seed: u64, stream: Stream, counter: u64) -> u64 {
    advent_data::rng::hash(&[seed, stream as u64, counter])
}

/// The model with its regularizer and variables.
pub struct Network {
    /// All variables (model, BatchNorm statistics, regularizer scalars).
    pub vars: SeededVarMap,
    /// The segmentation model.
    pub model: LsmModel,
    /// The unfolding, when `reg.kind = "urs"`.
    pub unfold: Option<Unfolding>,
    /// The vanilla regularizers, when `reg.kind = "vrs"`.
    vrs: Option<VrsConfig>,
    num_classes: usize,
    seed: u64,
    /// Per-class weights of the training loss's cross-entropy (SegNet's median-frequency
    /// weights), `None` for the plain mean.
    class_weights: Option<Tensor>,
    /// The per-pixel loss of the training objective.
    pixel_loss: PixelLoss,
}

/// The per-pixel loss a model trains with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelLoss {
    /// Cross-entropy, the mean over the labelled pixels (weighted by class where the model
    /// has class weights).
    CrossEntropy,
    /// AttaNet's OHEM cross-entropy: the pixels whose true class has a probability below
    /// [`OHEM_THRESH`], or the [`OHEM_MIN_SHARE`] hardest of a batch's label pixels if fewer
    /// are (`advent_nn::loss::ohem_cross_entropy2d`).
    Ohem,
    /// BASeg's cross-entropy with per-image class weights, summed over the images
    /// (`advent_nn::loss::image_weighted_cross_entropy2d`); its auxiliary output takes the
    /// plain mean.
    ImageWeighted,
}

/// BASeg's Canny maps: advent-data's Canny ([`advent_models::BASEG_CANNY`]'s thresholds) on
/// the current frame, de-normalised with the batches' mean and standard deviation.
#[derive(Debug)]
struct CannyEdges {
    mean: [f32; 3],
    std: [f32; 3],
}

impl advent_models::EdgeSource for CannyEdges {
    fn edges(&self, frame: &Tensor) -> candle_core::Result<Tensor> {
        let (low, high) = advent_models::BASEG_CANNY;
        advent_data::edges::canny_normalised(frame, self.mean, self.std, low, high)
    }
}

/// AttaNet's OHEM threshold on the true class's probability.
pub const OHEM_THRESH: f64 = 0.7;
/// AttaNet's OHEM minimum, as a share of one label's H·W (its `n_min = H·W / 2`).
pub const OHEM_MIN_SHARE: f64 = 0.5;

impl Network {
    /// Builds the network of `cfg` for `num_classes` classes on `device`, its initial
    /// weights drawn from `train.seed`.
    pub fn new(cfg: &Config, num_classes: usize, device: &Device) -> Result<Self> {
        let vars = SeededVarMap::new(cfg.train.seed);
        let vb = vars.builder(device);
        let model = match cfg.model.arch {
            Arch::DeepLabV3Plus => LsmModel::new(&cfg.deeplab_config(num_classes), cfg.lsm_config(), vb.clone())?,
            Arch::SegNet => LsmModel::segnet(&cfg.segnet_config(num_classes), cfg.lsm_config(), vb.clone())?,
            Arch::BiSeNetV2 => LsmModel::bisenetv2(&cfg.bisenetv2_config(num_classes), cfg.lsm_config(), vb.clone())?,
            Arch::AttaNet => LsmModel::attanet(&cfg.attanet_config(num_classes), cfg.lsm_config(), vb.clone())?,
            Arch::TopFormer => LsmModel::topformer(&cfg.topformer_config(num_classes), cfg.lsm_config(), vb.clone())?,
            Arch::SeaFormer => LsmModel::seaformer(&cfg.seaformer_config(num_classes), cfg.lsm_config(), vb.clone())?,
            Arch::BaSeg => {
                let bc = cfg.batch_config();
                let edges = Arc::new(CannyEdges { mean: bc.mean, std: bc.std });
                LsmModel::baseg(&cfg.baseg_config(num_classes), edges, cfg.lsm_config(), vb.clone())?
            }
            Arch::Hrda => LsmModel::hrda(&cfg.hrda_config(num_classes), cfg.lsm_config(), vb.clone())?,
        };
        let unfold = match cfg.reg.kind {
            RegKind::Urs => Some(Unfolding::new(&cfg.unfold_config(), vb.pp(UNFOLD_PREFIX))?),
            RegKind::None | RegKind::Vrs => None,
        };
        let vrs = (cfg.reg.kind == RegKind::Vrs).then(|| cfg.vrs_config());
        let pixel_loss = match cfg.model.arch {
            Arch::AttaNet => PixelLoss::Ohem,
            Arch::BaSeg => PixelLoss::ImageWeighted,
            Arch::DeepLabV3Plus | Arch::SegNet | Arch::BiSeNetV2 | Arch::TopFormer | Arch::SeaFormer | Arch::Hrda => {
                PixelLoss::CrossEntropy
            }
        };
        Ok(Network { vars, model, unfold, vrs, num_classes, seed: cfg.train.seed, class_weights: None, pixel_loss })
    }

    /// Weights the training loss's cross-entropy by class (`(C,)`, on the network's device).
    pub fn set_class_weights(&mut self, weights: Option<Tensor>) {
        self.class_weights = weights;
    }

    /// The number of classes of the logits.
    pub fn num_classes(&self) -> usize {
        self.num_classes
    }

    /// The training loss of one batch at global step `step`: cross-entropy on the logits
    /// (none), plus the fixed-weight regularizers (VRs), or on the unfolded logits (URs,
    /// the regularizers seeing the ground truth); plus, for a model with auxiliary heads
    /// (BiSeNetV2, AttaNet), the same per-pixel loss of each, without class weights, at
    /// weight [`AUX_WEIGHT`]. The per-pixel loss is the model's [`PixelLoss`]. BASeg's
    /// auxiliary output takes the plain cross-entropy at [`BASEG_AUX_WEIGHT`], and its edge
    /// logits the class-balanced BCE against the labels' boundaries (advent-data's, radius
    /// [`BASEG_BOUNDARY_RADIUS`]) at [`BASEG_EDGE_WEIGHT`]. HRDA's loss is 0.9 of that (the
    /// regularizers' terms included, where URs or VRs are on) and 0.1 of the cross-entropy of
    /// its detail logits on the crop's labels; its cross-entropy is the project's, the mean over
    /// labelled pixels, where the reference's mmseg 0.16 divides by every pixel.
    pub fn train_loss(&self, frames: &[Tensor], labels: &Tensor, step: u64) -> Result<Tensor> {
        let mode = Mode::Train { dropout_seed: seed_of(self.seed, Stream::Dropout, step) };
        let out = self.model.forward_outputs(frames, mode, true)?;
        let (x0, aux) = (out.logits, out.aux);
        let anchors = seed_of(self.seed, Stream::Anchors, step);
        let loss = match (&self.unfold, &self.vrs) {
            (Some(u), _) => {
                let out = u.forward(&x0, RegLabels::Truth(labels), anchors)?;
                self.pixel(&out, labels, self.class_weights.as_ref())?
            }
            (None, Some(vrs)) => {
                (self.pixel(&x0, labels, self.class_weights.as_ref())?
                    + advent_unfold::vrs_penalty(&x0, labels, vrs, anchors)?)?
            }
            (None, None) => self.pixel(&x0, labels, self.class_weights.as_ref())?,
        };
        // HRDA: (1 − λ_d) of the fused loss and λ_d of the detail crop's, its logits resized to
        // the crop and scored against the crop's labels.
        let loss = match &out.detail {
            Some((detail, crop)) => {
                let labels = crop.crop(labels)?;
                let (_, h, w) = labels.dims3()?;
                let detail = advent_nn::resize::resize_bilinear(detail, (h, w), false)?;
                let hr = ce(&detail, &labels, None)?.affine(advent_models::HRDA_HR_LOSS_WEIGHT, 0.0)?;
                (loss.affine(1.0 - advent_models::HRDA_HR_LOSS_WEIGHT, 0.0)? + hr)?
            }
            None => loss,
        };
        let loss = match &out.edge {
            Some(edge) => {
                let boundary =
                    advent_data::boundary::boundary_targets(labels, self.num_classes, BASEG_BOUNDARY_RADIUS)?;
                let bce = advent_nn::loss::balanced_bce_with_logits(edge, &boundary.to_dtype(edge.dtype())?)?;
                (loss + bce.affine(BASEG_EDGE_WEIGHT, 0.0)?)?
            }
            None => loss,
        };
        aux.iter().try_fold(loss, |sum, a| {
            let term = match self.pixel_loss {
                PixelLoss::ImageWeighted => ce(a, labels, None)?.affine(BASEG_AUX_WEIGHT, 0.0)?,
                PixelLoss::CrossEntropy | PixelLoss::Ohem => self.pixel(a, labels, None)?.affine(AUX_WEIGHT, 0.0)?,
            };
            Ok((sum + term)?)
        })
    }

    /// The model's per-pixel loss of `logits` against `labels`.
    fn pixel(&self, logits: &Tensor, labels: &Tensor, weights: Option<&Tensor>) -> Result<Tensor> {
        match self.pixel_loss {
            PixelLoss::CrossEntropy => ce(logits, labels, weights),
            PixelLoss::Ohem => {
                let (_, h, w) = labels.dims3()?;
                let n_min = ((h * w) as f64 * OHEM_MIN_SHARE) as usize;
                let ignore = advent_data::IGNORE as u32;
                Ok(advent_nn::loss::ohem_cross_entropy2d(logits, labels, ignore, OHEM_THRESH, n_min)?)
            }
            PixelLoss::ImageWeighted => {
                Ok(advent_nn::loss::image_weighted_cross_entropy2d(logits, labels, advent_data::IGNORE as u32)?)
            }
        }
    }

    /// Output logits `(B, C, H, W)` of a window at evaluation. With URs, `labels` selects
    /// what the unfolding sees: `LabelFree` never reads `truth`; `Oracle` needs it. `keys`
    /// names each image (a frame's identity, one per image): the unfolding's anchors of an
    /// image depend on its key alone, so a frame gets the same output in any batch.
    pub fn eval_logits(
        &self,
        frames: &[Tensor],
        labels: EvalLabels,
        truth: Option<&Tensor>,
        keys: &[u64],
    ) -> Result<Tensor> {
        let x0 = self.model.forward(frames, Mode::Eval)?;
        self.finish(&x0, labels, truth, keys)
    }

    /// The output of the model's logits `x0`: `x0` itself, or the unfolding's `x⁽⁰⁾ + x⁽ᴷ⁾`
    /// image by image, with the labels `labels` asks for (see [`Network::eval_logits`]).
    pub fn finish(&self, x0: &Tensor, labels: EvalLabels, truth: Option<&Tensor>, keys: &[u64]) -> Result<Tensor> {
        let Some(u) = &self.unfold else { return Ok(x0.clone()) };
        let b = x0.dim(0)?;
        if keys.len() != b {
            return Err(crate::TrainError::config("eval", format!("{} image keys for a batch of {b}", keys.len())));
        }
        let mut out = Vec::with_capacity(b);
        for (i, &key) in keys.iter().enumerate() {
            // (1, C, H, W)
            let xi = x0.narrow(0, i, 1)?;
            let seed = seed_of(self.seed, Stream::EvalAnchors, key);
            out.push(match (labels, truth) {
                (EvalLabels::LabelFree, _) => u.forward(&xi, RegLabels::Predicted, seed)?,
                (EvalLabels::Oracle, Some(t)) => u.forward(&xi, RegLabels::Truth(&t.narrow(0, i, 1)?), seed)?,
                (EvalLabels::Oracle, None) => {
                    return Err(crate::TrainError::config("reg.eval_labels", "oracle evaluation needs ground truth"))
                }
            });
        }
        Ok(Tensor::cat(&out, 0)?)
    }

    /// The key [`Network::eval_logits`] wants for frame `t` of sequence `seq`.
    pub fn frame_key(seq: usize, t: usize) -> u64 {
        advent_data::rng::hash(&[seq as u64, t as u64])
    }

    /// Whether the output depends on the choice of evaluation labels (only URs do).
    pub fn has_unfolding(&self) -> bool {
        self.unfold.is_some()
    }

    /// Sets the variables from the weight file `path` by name (`model.init`): a torchvision
    /// ResNet or smp file (see `advent_models::pretrained`), or a checkpoint of this project
    /// (a safetensors file whose `format` metadata is `advent-checkpoint/*`: its `model/*`
    /// tensors, never its optimiser state). Returns what was loaded and what was not.
    pub fn init_from(&self, path: &Path) -> Result<Report> {
        let tensors = match checkpoint_bytes(path)? {
            Some(bytes) => {
                let loaded = crate::checkpoint::load_bytes(&bytes, path, &Device::Cpu)?;
                let mut model: Vec<(String, Tensor)> = loaded.model.into_iter().collect();
                model.sort_by(|a, b| a.0.cmp(&b.0));
                model
            }
            None => pretrained::read(path)?,
        };
        Ok(pretrained::apply(self.vars.varmap(), tensors, path)?)
    }

    /// (α, γ, η) of every unfolding layer (empty without URs).
    pub fn reg_scalars(&self) -> Result<Vec<[f64; 3]>> {
        Ok(match &self.unfold {
            Some(u) => u.scalars()?,
            None => Vec::new(),
        })
    }
}

/// The bytes of `path` when it is a checkpoint of this project (a safetensors file whose
/// `format` metadata starts `advent-checkpoint/`), `None` for any other file.
fn checkpoint_bytes(path: &Path) -> Result<Option<Vec<u8>>> {
    if path.extension().is_none_or(|e| e != "safetensors") || !path.is_file() {
        return Ok(None);
    }
    let bytes = std::fs::read(path).map_err(|e| crate::TrainError::io(path, e))?;
    let ours = safetensors::SafeTensors::read_metadata(&bytes).ok().is_some_and(|(_, h)| {
        h.metadata().as_ref().and_then(|m| m.get("format")).is_some_and(|f| f.starts_with("advent-checkpoint/"))
    });
    Ok(ours.then_some(bytes))
}

fn ce(logits: &Tensor, labels: &Tensor, weights: Option<&Tensor>) -> Result<Tensor> {
    Ok(advent_nn::loss::cross_entropy2d(logits, labels, advent_data::IGNORE as u32, weights)?)
}
