//! The typed experiment config: sections `data`, `model`, `lsm`, `gsm`, `reg`, `train`,
//! `eval`, every struct `deny_unknown_fields`, every field with a default, so a TOML file
//! names only what it changes and a typo is an error naming the key.
//!
//! A config is built in layers (mmsegmentation's ergonomics, without its indirection): a
//! preset ([`Preset`]), then a TOML file merged over it table by table, then `--set
//! key=value` overrides, then [`Config::validate`] checks the values serde cannot (depth 0, a
//! size not divisible by 32, ...). The merged result is what a run folder saves and what
//! `advent-cli config` prints; [`Config::computation_diff`] is what `--resume` compares.

use std::path::{Path, PathBuf};

use advent_data::synth::SynthConfig;
use advent_lsm::{Derivative, LsmConfig, Policy};
use advent_metrics::Absent;
use advent_models::Backbone;
use advent_unfold::{ContrastConfig, UnfoldConfig, VrsConfig};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// The whole experiment.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Where the frames come from and how they become tensors.
    pub data: DataConfig,
    /// The segmentation network.
    pub model: ModelConfig,
    /// The Locally Sequential Mechanism (SPEC §1).
    pub lsm: LsmSection,
    /// The Globally Shuffled Mechanism (SPEC §2).
    pub gsm: GsmSection,
    /// The regularizers on the logits (SPEC §3).
    pub reg: RegSection,
    /// The optimisation.
    pub train: TrainSection,
    /// Evaluation during and after training.
    pub eval: EvalSection,
}

/// Which data set layout `data.root` holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DataKind {
    /// The built-in weather world; generated at `data.root` on first use (`data.synth`).
    #[default]
    WeatherWorld,
    /// A CARLA recording (`ROOT/<sequence>/rgb`, `semantic`).
    Carla,
    /// ApolloScape scene parsing.
    Apollo,
    /// Cityscapes with `leftImg8bit_sequence`.
    Cityscapes,
}

impl DataKind {
    /// The layout the loader must detect at the root.
    pub fn expected_layout(self) -> advent_data::Layout {
        match self {
            DataKind::WeatherWorld | DataKind::Carla => advent_data::Layout::Carla,
            DataKind::Apollo => advent_data::Layout::Apollo,
            DataKind::Cityscapes => advent_data::Layout::Cityscapes,
        }
    }
}

/// `data.*`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// The layout of `root`.
    pub kind: DataKind,
    /// The data set's root folder (relative paths are relative to the working directory).
    pub root: PathBuf,
    /// Training size `[height, width]`, multiples of 32.
    #[serde(deserialize_with = "height_width")]
    pub size: [usize; 2],
    /// `"resize"` (bilinear) or `"crop"` (random in training, centred in evaluation).
    pub fit: advent_data::batch::Fit,
    /// Random horizontal flips in training.
    pub hflip: bool,
    /// Skip bad frames (counted and reported) instead of stopping at the first.
    pub skip_bad: bool,
    /// How the weather world is generated when `kind = "weather-world"` and `root` does not
    /// hold it yet (frames are rendered at `data.size`).
    pub synth: SynthSection,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            kind: DataKind::WeatherWorld,
            root: PathBuf::from("data/weather-world"),
            size: [128, 256],
            fit: advent_data::batch::Fit::Resize,
            hflip: true,
            skip_bad: false,
            synth: SynthSection::default(),
        }
    }
}

/// `data.synth.*`: the weather world to generate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SynthSection {
    /// Number of sequences.
    pub sequences: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Generator seed.
    pub seed: u64,
}

impl Default for SynthSection {
    /// advent-data's defaults ([`SynthConfig::default`]).
    fn default() -> Self {
        let d = SynthConfig::default();
        SynthSection { sequences: d.sequences, frames: d.frames, seed: d.seed }
    }
}

/// `model.arch` (serde lists the valid names when a value is not one of them).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// DeepLabv3+ as segmentation_models.pytorch builds it (SPEC §4).
    #[default]
    DeepLabV3Plus,
    /// SegNet (VGG-16 encoder with BatchNorm, unpooling by the pools' indices), trained with
    /// median-frequency class weights from the training split (`class-weights.json` in the
    /// run folder). LSM off or CE; `model.backbone` must stay at its default.
    SegNet,
    /// BiSeNetV2 as mmsegmentation builds its default (detail and semantic branches,
    /// bilateral guided aggregation, FCN head), its four auxiliary heads in the training
    /// loss at weight 1 each. LSM off or CE; `model.backbone` must stay at its default.
    #[serde(rename = "bisenetv2")]
    BiSeNetV2,
    /// AttaNet (ResNet-18 with the attention fusion and strip attention modules), trained
    /// with OHEM cross-entropy (threshold 0.7, at least half a label's pixels) on its main
    /// and two auxiliary outputs, weight 1 each. LSM off, CE or FI (fused at layer2, layer3
    /// and layer4); `model.backbone` must stay at its default.
    #[serde(rename = "attanet")]
    AttaNet,
    /// TopFormer-Base as its authors' code builds it (token pyramid, four attention blocks on
    /// the 1/64 grid, semantic injection, the Cityscapes config's 128-channel head), trained
    /// with plain cross-entropy. LSM off or CE; `model.backbone` must stay at its default.
    #[serde(rename = "topformer")]
    TopFormer,
    /// SeaFormer (Base by default, Small with `model.variant = "small"`) as its authors' code
    /// builds it (squeeze-enhanced axial attention at 1/32 and 1/64, the light head), trained
    /// with plain cross-entropy. LSM off or CE; `model.backbone` must stay at its default.
    #[serde(rename = "seaformer")]
    SeaFormer,
    /// BASeg as its authors' code builds it (ResNet-101 with a deep stem at output stride 8,
    /// edge detection gated by Canny edges of the current frame, context aggregation), trained
    /// with its reference loss: cross-entropy with per-image class weights summed over the
    /// batch's images, its auxiliary output's cross-entropy at weight 0.4, and a class-balanced
    /// edge BCE against the label's boundaries (radius 2) at weight 8 · 20. LSM off or CE;
    /// `model.backbone` must stay at its default.
    #[serde(rename = "baseg")]
    BaSeg,
    /// HRDA trained on labelled data alone (its `target-only` experiment): a context pass at
    /// half resolution and a detail crop at full resolution through one encoder and DAFormer
    /// head, fused by a learned class-wise scale attention; loss 0.9 · CE(fused) + 0.1 ·
    /// CE(detail); sliding detail crops at inference. Its encoder is `model.encoder`: MiT-B0 by
    /// default, `"mit-b5"` (the paper's), or `"resnet"` (`model.backbone`). LSM off or CE.
    #[serde(rename = "hrda")]
    Hrda,
}

impl Arch {
    /// The `model.arch` name.
    pub fn as_str(self) -> &'static str {
        match self {
            Arch::DeepLabV3Plus => "deeplabv3plus",
            Arch::SegNet => "segnet",
            Arch::BiSeNetV2 => "bisenetv2",
            Arch::AttaNet => "attanet",
            Arch::TopFormer => "topformer",
            Arch::SeaFormer => "seaformer",
            Arch::BaSeg => "baseg",
            Arch::Hrda => "hrda",
        }
    }

    /// Why `lsm.policy = "fi"` is refused for this model, `None` where FI is built (DeepLabv3+,
    /// AttaNet).
    pub fn fi_refusal(self) -> Option<String> {
        let arch = self.as_str();
        match self {
            Arch::DeepLabV3Plus | Arch::AttaNet => None,
            Arch::BaSeg => Some(format!(
                "\"fi\" is not built for {arch}, whose heads read every stage of an encoder with its own stem: use \"ce\""
            )),
            Arch::Hrda => Some(format!(
                "\"fi\" is not built for {arch}, which runs its encoder on two inputs of other sizes: use \"ce\""
            )),
            Arch::SegNet | Arch::BiSeNetV2 | Arch::TopFormer | Arch::SeaFormer => Some(format!(
                "\"fi\" fuses three ResNet encoders at layer1 and layer4, which {arch} does not have: use \"ce\""
            )),
        }
    }
}

/// `model.variant`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// The paper's size of every model.
    #[default]
    Base,
    /// SeaFormer-Small.
    Small,
}

/// `model.encoder`: which encoder a model with a choice runs (HRDA alone has one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EncoderChoice {
    /// The model's own (HRDA: MiT-B0).
    #[default]
    Default,
    /// MiT-B0, SegFormer's smallest encoder.
    MitB0,
    /// MiT-B5, the encoder of the paper's HRDA.
    MitB5,
    /// The project's ResNet, `model.backbone`.
    Resnet,
}

/// `model.*`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// The architecture: `"deeplabv3plus"`, `"segnet"`, `"bisenetv2"`, `"attanet"`,
    /// `"topformer"`, `"seaformer"`, `"baseg"` or `"hrda"`.
    pub arch: Arch,
    /// The size of a model that comes in several: `"base"` (the default, the paper's) or
    /// `"small"` (SeaFormer-Small; no other model has it).
    pub variant: Variant,
    /// `"resnet18"`, `"resnet34"`, `"resnet50"` or `"resnet101"`: DeepLabv3+'s encoder, and
    /// HRDA's with `model.encoder = "resnet"`.
    pub backbone: Backbone,
    /// The encoder of a model that offers several (HRDA): `"default"` (its own, MiT-B0),
    /// `"mit-b0"`, `"mit-b5"` or `"resnet"` (`model.backbone`). Every other model refuses
    /// anything but `"default"`.
    pub encoder: EncoderChoice,
    /// Width multiplier of the whole network (1.0 is the real one).
    pub width: f64,
    /// Initial weights, read by name before the first step (not on resume): a torchvision
    /// ResNet `.pth`, a SegFormer MiT `.pth` (HRDA), an smp model's `state_dict` (`.pth` or
    /// `.safetensors`) or a checkpoint
    /// of this project (its weights only); see `advent_models::pretrained`. A relative path
    /// is taken from the working directory. `""` (the default): the seeded initialisation
    /// alone.
    #[serde(with = "empty_is_none")]
    pub init: Option<PathBuf>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            arch: Arch::DeepLabV3Plus,
            variant: Variant::Base,
            backbone: Backbone::ResNet18,
            encoder: EncoderChoice::Default,
            width: 1.0,
            init: None,
        }
    }
}

/// `lsm.*`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LsmSection {
    /// LSM on (a window of `depth + 1` frames) or off (the current frame alone).
    pub enabled: bool,
    /// D, the number of past frames (1–4 in the paper).
    pub depth: usize,
    /// `"ce"` (9-channel input, one backbone) or `"fi"` (three backbones, fused features).
    pub policy: Policy,
    /// `"vs-integral"` (Δ = I_t − Ī_t) or `"backward-difference"` (Δ = I_t − I_{t−1}).
    pub derivative: Derivative,
}

impl Default for LsmSection {
    /// On, with advent-lsm's defaults ([`LsmConfig::default`]).
    fn default() -> Self {
        let d = LsmConfig::default();
        LsmSection { enabled: true, depth: d.depth, policy: d.policy, derivative: d.derivative }
    }
}

/// `gsm.*`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GsmSection {
    /// Globally shuffled mini-batches (on) or temporal order (off, "GSM-free").
    pub enabled: bool,
}

impl Default for GsmSection {
    fn default() -> Self {
        GsmSection { enabled: true }
    }
}

/// `reg.kind`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RegKind {
    /// Cross-entropy alone.
    #[default]
    None,
    /// Vanilla regularizers: CE + α·BD + γ·InfoNCE with fixed weights.
    Vrs,
    /// Unfolded regularizers: K layers of learnable gradient steps on the logits.
    Urs,
}

/// `reg.eval_labels`: what the regularizers see at evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvalLabels {
    /// ŷ = argmax of the logits; the ground truth never reaches the network (the default).
    #[default]
    LabelFree,
    /// ŷ = the ground truth (label leakage; every number made so says "oracle").
    Oracle,
}

keywords!(EvalLabels {
    LabelFree => "label-free",
    Oracle => "oracle",
});

/// `reg.*`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RegSection {
    /// `"none"`, `"vrs"` or `"urs"`.
    pub kind: RegKind,
    /// K, the unfolding's layers (URs).
    pub layers: usize,
    /// InfoNCE temperature τ.
    pub tau: f64,
    /// M, anchors per class and image.
    pub anchors_per_class: usize,
    /// Initial α (URs, learnable) or the fixed BD weight (VRs).
    pub alpha: f64,
    /// Initial γ (URs, learnable) or the fixed InfoNCE weight (VRs).
    pub gamma: f64,
    /// Initial step size η of every unfolding layer (URs).
    pub eta: f64,
    /// Labels the unfolding sees in the per-epoch validation and in `advent-cli eval` without
    /// `--ur-labels`: `"label-free"` (default) or `"oracle"`. The final test evaluation of a
    /// URs run is written both ways.
    pub eval_labels: EvalLabels,
}

impl Default for RegSection {
    /// Off, with advent-unfold's defaults ([`UnfoldConfig::default`]) for when it is on.
    fn default() -> Self {
        let d = UnfoldConfig::default();
        RegSection {
            kind: RegKind::None,
            layers: d.layers,
            tau: d.contrast.tau,
            anchors_per_class: d.contrast.anchors_per_class,
            alpha: d.alpha,
            gamma: d.gamma,
            eta: d.eta,
            eval_labels: EvalLabels::LabelFree,
        }
    }
}

/// `train.optimizer`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OptimizerKind {
    /// Adam with L2 weight decay (`torch.optim.Adam`), the paper's.
    #[default]
    Adam,
    /// AdamW, decoupled weight decay.
    Adamw,
}

/// `train.schedule`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScheduleKind {
    /// The same rate throughout (the paper states no schedule).
    #[default]
    Constant,
    /// `lr · (1 − step/steps)^0.9`.
    Poly,
}

/// `train.device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceKind {
    /// CUDA device 0 when built with `--features cuda` and one is present, else the CPU.
    #[default]
    Auto,
    /// The CPU.
    Cpu,
    /// CUDA device 0 (an error when there is none).
    Cuda,
}

/// `train.*`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSection {
    /// Passes over the training segments.
    pub epochs: u64,
    /// Segments per mini-batch.
    pub batch_size: usize,
    /// Learning rate.
    pub lr: f64,
    /// Weight decay (not on BatchNorm parameters, biases and the regularizer scalars).
    pub weight_decay: f64,
    /// `"adam"` (L2 decay, the paper's) or `"adamw"`.
    pub optimizer: OptimizerKind,
    /// `"constant"` or `"poly"`.
    pub schedule: ScheduleKind,
    /// Seed of every random choice: initial weights, shuffling, augmentation, dropout,
    /// anchors.
    pub seed: u64,
    /// Write a checkpoint every this many steps as well as after every epoch (0: only after
    /// epochs).
    pub checkpoint_every: u64,
    /// `"auto"`, `"cpu"` or `"cuda"`.
    pub device: DeviceKind,
}

impl Default for TrainSection {
    fn default() -> Self {
        TrainSection {
            epochs: 200,
            batch_size: 8,
            lr: 3e-4,
            weight_decay: 1e-4,
            optimizer: OptimizerKind::Adam,
            schedule: ScheduleKind::Constant,
            seed: 0,
            checkpoint_every: 50,
            device: DeviceKind::Auto,
        }
    }
}

/// `eval.*`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSection {
    /// Evaluate on the val split every this many epochs (0: never during training).
    pub every: u64,
    /// Frames per inference batch.
    pub batch_size: usize,
    /// `"skip"` (undefined class scores left out of the means) or `"zero"`.
    pub absent: Absent,
}

impl Default for EvalSection {
    fn default() -> Self {
        EvalSection { every: 1, batch_size: 8, absent: Absent::Skip }
    }
}

/// The built-in starting points of a config.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// Seconds on two cores (a release build): a tiny world and a tiny model; checks that
    /// everything runs end to end, not that it learns much.
    Smoke,
    /// The default: Advent (LSM-CE depth 3, GSM, URs with 2 layers and 16 anchors a class)
    /// at width 0.25 for 9 epochs on the default weather world: 6 minutes on two AVX-512
    /// cores, about 12 on two AVX2-only ones.
    Quick,
    /// The paper's setting: ResNet-18 at full width, 200 epochs, batch 8, Adam lr 3e-4,
    /// weight decay 1e-4, URs with 5 layers (a GPU job).
    Paper,
}

impl Preset {
    /// Every preset, in order of cost.
    pub const ALL: [Preset; 3] = [Preset::Smoke, Preset::Quick, Preset::Paper];

    /// Its name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Smoke => "smoke",
            Preset::Quick => "quick",
            Preset::Paper => "paper",
        }
    }

    /// The preset's config.
    pub fn config(self) -> Config {
        let mut c = Config::default();
        match self {
            Preset::Smoke => {
                c.data.root = PathBuf::from("data/weather-world-smoke");
                c.data.size = [64, 128];
                c.data.synth = SynthSection { sequences: 8, frames: 14, seed: 0 };
                c.model.width = 0.125;
                c.reg.kind = RegKind::None;
                c.reg.layers = 2;
                c.train.epochs = 2;
                c.train.lr = 1e-3;
                c.train.checkpoint_every = 10;
                c.eval.batch_size = 8;
            }
            Preset::Quick => {
                c.model.width = 0.25;
                c.reg.kind = RegKind::Urs;
                c.reg.layers = 2;
                // 16 anchors a class keep InfoNCE's anchor×anchor matrices small enough for a
                // CPU (64, the paper preset's, costs about 0.5 s more a step here).
                c.reg.anchors_per_class = 16;
                c.train.epochs = 9;
                c.train.lr = 1e-3;
            }
            Preset::Paper => {
                c.reg.kind = RegKind::Urs;
                c.reg.layers = 5;
            }
        }
        c
    }
}

impl std::str::FromStr for Preset {
    type Err = TrainError;
    fn from_str(s: &str) -> Result<Self> {
        Preset::ALL.into_iter().find(|p| p.name() == s).ok_or_else(|| {
            let names: Vec<_> = Preset::ALL.iter().map(|p| p.name()).collect();
            TrainError::config("preset", format!("`{s}` is not one of {}", names.join(", ")))
        })
    }
}

/// Keys that change only how a run is reported or scheduled, never its weights: `--resume`
/// accepts a config that differs in these.
pub const NON_COMPUTATION_KEYS: &[&str] =
    &["train.checkpoint_every", "train.device", "eval.every", "eval.batch_size", "eval.absent", "reg.eval_labels"];

/// The allowed range of a numeric key.
#[derive(Debug, Clone, Copy)]
pub struct Bound {
    /// The dotted key (`data.size` checks each element).
    pub key: &'static str,
    /// The smallest allowed value.
    pub min: f64,
    /// Whether `min` itself is allowed.
    pub min_inclusive: bool,
    /// The largest allowed value.
    pub max: f64,
    /// Why the range is what it is, for the error message.
    pub why: &'static str,
}

impl Bound {
    const fn new(key: &'static str, min: f64, max: f64, why: &'static str) -> Bound {
        Bound { key, min, min_inclusive: true, max, why }
    }

    const fn above(key: &'static str, min: f64, max: f64, why: &'static str) -> Bound {
        Bound { key, min, min_inclusive: false, max, why }
    }

    /// The range as a reader writes it: `1 ≤ x ≤ 16`, `0 < x ≤ 4`.
    pub fn range(&self) -> String {
        let open = if self.min_inclusive { "≤" } else { "<" };
        let max = if self.max == f64::MAX { String::new() } else { format!(" ≤ {}", self.max) };
        format!("{} {open} {}{max}", self.min, self.key)
    }

    fn check(&self, v: &toml::Value) -> Result<()> {
        let values: Vec<f64> = match v {
            toml::Value::Integer(i) => vec![*i as f64],
            toml::Value::Float(f) => vec![*f],
            toml::Value::Array(a) => a.iter().filter_map(|x| x.as_integer().map(|i| i as f64)).collect(),
            _ => return Ok(()),
        };
        for x in values {
            let low = if self.min_inclusive { x >= self.min } else { x > self.min };
            if !(x.is_finite() && low && x <= self.max) {
                return Err(TrainError::config(
                    self.key,
                    format!("{v} is out of range: {} ({})", self.range(), self.why),
                ));
            }
        }
        Ok(())
    }
}

/// The range of every numeric key that has one; [`Config::validate`] checks each before any
/// work. Keys where every value works (`train.seed`, `train.checkpoint_every`,
/// `eval.every`, `data.synth.seed`) are not listed.
pub const BOUNDS: &[Bound] = &[
    Bound::new("data.size", 32.0, 4096.0, "height and width, multiples of 32"),
    Bound::new("data.synth.sequences", 3.0, 10_000.0, "train, val and test need one each"),
    Bound::new("data.synth.frames", 1.0, 100_000.0, "frames a sequence"),
    Bound::new("model.width", 0.0625, 4.0, "below 1/16 the stem has fewer than 4 channels"),
    Bound::new("lsm.depth", 1.0, 16.0, "past frames; the paper uses 1–4"),
    Bound::new("reg.layers", 1.0, 32.0, "unfolded layers; the paper uses up to 5"),
    Bound::above("reg.tau", 0.0, 100.0, "the InfoNCE temperature"),
    Bound::new("reg.anchors_per_class", 1.0, 1024.0, "InfoNCE's matrices grow with the square of the anchors"),
    Bound::new("reg.alpha", 0.0, 1e6, "a regularizer weight; negative would reward the divergence"),
    Bound::new("reg.gamma", 0.0, 1e6, "a regularizer weight; negative would reward the divergence"),
    Bound::new("reg.eta", 0.0, 1e6, "the unfolding's step size"),
    Bound::new("train.epochs", 1.0, 1e6, "passes over the training segments"),
    Bound::new("train.batch_size", 2.0, 4096.0, "BatchNorm needs at least 2 images a batch"),
    Bound::above("train.lr", 0.0, f64::MAX, "the learning rate"),
    Bound::new("train.weight_decay", 0.0, f64::MAX, "the weight decay"),
    Bound::new("eval.batch_size", 1.0, 4096.0, "frames an inference batch"),
];

/// Where each key of a config was last given: a file line or a `--set` argument.
#[derive(Debug, Default)]
struct Origins(std::collections::BTreeMap<String, String>);

impl Origins {
    /// Records the line of every key of the file `path` (text `text`).
    fn file(&mut self, path: &Path, text: &str) {
        fn walk(prefix: &str, t: &dyn toml_edit::TableLike, text: &str, path: &Path, out: &mut Origins) {
            for (k, item) in t.iter() {
                let key = if prefix.is_empty() { k.to_string() } else { format!("{prefix}.{k}") };
                match item.as_table_like() {
                    Some(sub) => walk(&key, sub, text, path, out),
                    None => {
                        if let Some(span) = t.key(k).and_then(|k| k.span()) {
                            let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
                            out.0.insert(key, format!("{}, line {line}", path.display()));
                        }
                    }
                }
            }
        }
        if let Ok(doc) = toml_edit::ImDocument::parse(text.to_string()) {
            walk("", doc.as_table(), text, path, self);
        }
    }

    fn set(&mut self, key: &str, arg: &str) {
        self.0.insert(key.to_string(), format!("--set {arg}"));
    }

    /// Adds to a key's error where the user gave that key.
    fn locate(&self, e: TrainError) -> TrainError {
        match e {
            TrainError::Config { key, message } => match self.0.get(&key) {
                Some(origin) => TrainError::Config { message: format!("{message} (given at {origin})"), key },
                None => TrainError::Config { key, message },
            },
            other => other,
        }
    }
}

impl Config {
    /// Builds a config: `preset` (or the defaults of [`Preset::Quick`] when `None`), then
    /// the TOML file `file` merged over it, then each `key=value` of `sets` in order, then
    /// [`Config::validate`]. Every error points at the user's text: a parse error or an
    /// unknown key at the file's own line, a bad `--set` by its argument, a value out of
    /// range at the file line or `--set` that gave it.
    pub fn load(preset: Option<Preset>, file: Option<&Path>, sets: &[String]) -> Result<Config> {
        let text = match file {
            Some(path) => Some(std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?),
            None => None,
        };
        Config::load_text(preset, file.zip(text.as_deref()), sets)
    }

    /// [`Config::load`] with the config file already read: `file` is its path (for
    /// messages) and its text.
    pub fn load_text(preset: Option<Preset>, file: Option<(&Path, &str)>, sets: &[String]) -> Result<Config> {
        let base = preset.unwrap_or(Preset::Quick).config();
        let mut tree = to_tree(&base)?;
        let mut origins = Origins::default();
        if let Some((path, text)) = file {
            let parse_err = |e: toml::de::Error| TrainError::ConfigParse {
                source_name: path.display().to_string(),
                message: e.to_string(),
            };
            let layer: toml::Table = toml::from_str(text).map_err(parse_err)?;
            // The file alone, every key it omits at its default: unknown keys and wrong types
            // are reported at the file's own lines.
            toml::from_str::<Config>(text).map_err(parse_err)?;
            origins.file(path, text);
            merge(&mut tree, layer);
        }
        for set in sets {
            let key = apply_set(&mut tree, set)?;
            origins.set(&key, set);
        }
        let cfg = from_tree(tree, "the merged config")?;
        cfg.validate().map_err(|e| origins.locate(e))?;
        Ok(cfg)
    }

    /// Parses a complete config file (a run folder's `config.toml`) and validates it.
    pub fn from_file(path: &Path) -> Result<Config> {
        let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
        let cfg: Config = toml::from_str(&text)
            .map_err(|e| TrainError::ConfigParse { source_name: path.display().to_string(), message: e.to_string() })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The config as TOML, every key written out.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a Config always serialises")
    }

    /// Checks what serde cannot: every numeric key against its range ([`BOUNDS`]) and the
    /// values that cannot work together, each named by its key. (A batch larger than the
    /// data, and epochs × batches past a step counter, are checked once the data is open.)
    pub fn validate(&self) -> Result<()> {
        let bad = |key: &str, msg: String| Err(TrainError::config(key, msg));
        let keys = self.flatten();
        for b in BOUNDS {
            if let Some(v) = keys.get(b.key) {
                b.check(v)?;
            }
        }
        if self.model.variant == Variant::Small && self.model.arch != Arch::SeaFormer {
            let arch = self.model.arch.as_str();
            return bad(
                "model.variant",
                format!("only seaformer comes in \"small\"; {arch} has one size: leave it at \"base\""),
            );
        }
        if self.model.encoder != EncoderChoice::Default && self.model.arch != Arch::Hrda {
            let arch = self.model.arch.as_str();
            return bad(
                "model.encoder",
                format!("only hrda offers a choice of encoder; {arch} has its own: leave it at \"default\""),
            );
        }
        if self.lsm.enabled && self.lsm.policy == Policy::Fi {
            if let Some(why) = self.model.arch.fi_refusal() {
                return bad("lsm.policy", why);
            }
        }
        let resnet_hrda = self.model.arch == Arch::Hrda && self.model.encoder == EncoderChoice::Resnet;
        if self.model.arch != Arch::DeepLabV3Plus && !resnet_hrda {
            let arch = self.model.arch.as_str();
            if self.model.backbone != ModelConfig::default().backbone {
                return bad(
                    "model.backbone",
                    format!("{arch} has its own encoder; leave model.backbone at its default"),
                );
            }
        }
        let [side_h, side_w] = self.data.size;
        let min = advent_models::HRDA_MIN_SIDE;
        if self.model.arch == Arch::Hrda && !resnet_hrda && (side_h < min || side_w < min) {
            return bad(
                "data.size",
                format!(
                    "[{side_h}, {side_w}] is too small for hrda with a MiT encoder: at least {min} a side (its context pass at half size must fit MiT's 8× spatial reduction)"
                ),
            );
        }
        let [h, w] = self.data.size;
        if h % 32 != 0 || w % 32 != 0 {
            return bad("data.size", format!("[{h}, {w}] must be positive multiples of 32 (the backbone's stride)"));
        }
        if self.data.kind == DataKind::WeatherWorld {
            self.synth_config().validate().map_err(|e| match e {
                advent_data::DataError::Invalid { key, message } if key == "size" => {
                    TrainError::config("data.size", message)
                }
                advent_data::DataError::Invalid { key, message } => {
                    TrainError::config(format!("data.synth.{key}"), message)
                }
                other => TrainError::config("data.synth", other.to_string()),
            })?;
            let need = self.lsm_depth() + 1;
            if self.data.synth.frames < need {
                return bad(
                    "data.synth.frames",
                    format!("{} frames cannot hold a window of {need}", self.data.synth.frames),
                );
            }
        }
        Ok(())
    }

    /// The first key (in sorted order) whose value differs between `self` and `saved` and
    /// changes the computation (not in [`NON_COMPUTATION_KEYS`]), with both values.
    pub fn computation_diff(&self, saved: &Config) -> Option<(String, String, String)> {
        let (a, b) = (self.flatten(), saved.flatten());
        let keys: std::collections::BTreeSet<String> = a.keys().chain(b.keys()).cloned().collect();
        // With a constant rate, more epochs only continue the same run.
        let epochs_free =
            self.train.schedule == ScheduleKind::Constant && saved.train.schedule == ScheduleKind::Constant;
        keys.into_iter()
            .filter(|k| !(NON_COMPUTATION_KEYS.contains(&k.as_str()) || epochs_free && k == "train.epochs"))
            .find_map(|k| {
                let (x, y) = (a.get(&k), b.get(&k));
                (x != y).then(|| (k.clone(), show(x), show(y)))
            })
    }

    /// Every key with its value, by its dotted name (`lsm.depth`), in sorted order.
    pub fn flatten(&self) -> std::collections::BTreeMap<String, toml::Value> {
        fn walk(prefix: &str, t: &toml::Table, out: &mut std::collections::BTreeMap<String, toml::Value>) {
            for (k, v) in t {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                match v {
                    toml::Value::Table(sub) => walk(&key, sub, out),
                    other => {
                        out.insert(key, other.clone());
                    }
                }
            }
        }
        let mut out = std::collections::BTreeMap::new();
        walk("", &to_tree(self).expect("a Config always serialises"), &mut out);
        out
    }

    /// The AttaNet config of `model.*`, for `num_classes` classes.
    pub fn attanet_config(&self, num_classes: usize) -> advent_models::AttaNetConfig {
        advent_models::AttaNetConfig { in_channels: 3, num_classes, width: self.model.width }
    }

    /// The TopFormer-Base config of `model.*` (the Cityscapes head), for `num_classes`
    /// classes.
    pub fn topformer_config(&self, num_classes: usize) -> advent_models::TopFormerConfig {
        advent_models::TopFormerConfig::base(3, num_classes, self.model.width)
    }

    /// The SeaFormer config of `model.*` (its variant), for `num_classes` classes.
    pub fn seaformer_config(&self, num_classes: usize) -> advent_models::SeaFormerConfig {
        let variant = match self.model.variant {
            Variant::Base => advent_models::SeaFormerVariant::Base,
            Variant::Small => advent_models::SeaFormerVariant::Small,
        };
        advent_models::SeaFormerConfig { in_channels: 3, num_classes, variant, width: self.model.width }
    }

    /// The HRDA config of `model.*` (its encoder), for `num_classes` classes.
    pub fn hrda_config(&self, num_classes: usize) -> advent_models::HrdaConfig {
        let encoder = match self.model.encoder {
            EncoderChoice::Default | EncoderChoice::MitB0 => advent_models::HrdaEncoder::MitB0,
            EncoderChoice::MitB5 => advent_models::HrdaEncoder::MitB5,
            EncoderChoice::Resnet => advent_models::HrdaEncoder::ResNet(self.model.backbone),
        };
        advent_models::HrdaConfig { in_channels: 3, num_classes, width: self.model.width, encoder }
    }

    /// The BASeg config of `model.*`, for `num_classes` classes.
    pub fn baseg_config(&self, num_classes: usize) -> advent_models::BaSegConfig {
        advent_models::BaSegConfig { in_channels: 3, num_classes, width: self.model.width }
    }

    /// The BiSeNetV2 config of `model.*`, for `num_classes` classes.
    pub fn bisenetv2_config(&self, num_classes: usize) -> advent_models::BiSeNetV2Config {
        advent_models::BiSeNetV2Config { in_channels: 3, num_classes, width: self.model.width }
    }

    /// The SegNet config of `model.*`, for `num_classes` classes.
    pub fn segnet_config(&self, num_classes: usize) -> advent_models::SegNetConfig {
        advent_models::SegNetConfig { in_channels: 3, num_classes, width: self.model.width }
    }

    /// The DeepLabv3+ config of `model.*`, for `num_classes` classes.
    pub fn deeplab_config(&self, num_classes: usize) -> advent_models::DeepLabV3PlusConfig {
        advent_models::DeepLabV3PlusConfig {
            backbone: self.model.backbone,
            in_channels: 3,
            num_classes,
            width: self.model.width,
        }
    }

    /// The advent-lsm config of `lsm.*`, `None` when LSM is off: the one conversion.
    pub fn lsm_config(&self) -> Option<LsmConfig> {
        self.lsm.enabled.then_some(LsmConfig {
            depth: self.lsm.depth,
            policy: self.lsm.policy,
            derivative: self.lsm.derivative,
        })
    }

    /// The LSM depth D that the data windows, the model, the evaluation and the stream all
    /// use: `lsm.depth` when LSM is on, 0 when it is off. The one accessor of the depth.
    pub fn lsm_depth(&self) -> usize {
        self.lsm_config().map_or(0, |l| l.depth)
    }

    /// The InfoNCE config of `reg.*` (τ, M; the labels' ignore index; base seed 0).
    pub fn contrast_config(&self) -> ContrastConfig {
        ContrastConfig {
            tau: self.reg.tau,
            anchors_per_class: self.reg.anchors_per_class,
            ignore_index: advent_data::IGNORE as u32,
            seed: 0,
        }
    }

    /// The advent-unfold config of the unfolding (`reg.kind = "urs"`).
    pub fn unfold_config(&self) -> UnfoldConfig {
        let r = &self.reg;
        UnfoldConfig { layers: r.layers, alpha: r.alpha, gamma: r.gamma, eta: r.eta, contrast: self.contrast_config() }
    }

    /// The advent-unfold config of the vanilla regularizers (`reg.kind = "vrs"`).
    pub fn vrs_config(&self) -> VrsConfig {
        VrsConfig { alpha: self.reg.alpha, gamma: self.reg.gamma, contrast: self.contrast_config() }
    }

    /// The advent-data config of the weather world `data.synth.*` and `data.size` describe.
    pub fn synth_config(&self) -> SynthConfig {
        SynthConfig {
            sequences: self.data.synth.sequences,
            frames: self.data.synth.frames,
            height: self.data.size[0] as u32,
            width: self.data.size[1] as u32,
            seed: self.data.synth.seed,
            ..SynthConfig::default()
        }
    }

    /// The batching config of the data section.
    pub fn batch_config(&self) -> advent_data::batch::BatchConfig {
        advent_data::batch::BatchConfig {
            height: self.data.size[0],
            width: self.data.size[1],
            fit: self.data.fit,
            hflip: self.data.hflip,
            ..Default::default()
        }
    }
}

fn to_tree(cfg: &Config) -> Result<toml::Table> {
    toml::Table::try_from(cfg).map_err(|e| TrainError::config("config", e.to_string()))
}

fn from_tree(tree: toml::Table, source: &str) -> Result<Config> {
    // Through text, so that serde's messages carry the key path the way a file's do.
    let text = toml::to_string(&tree).map_err(|e| TrainError::config("config", e.to_string()))?;
    toml::from_str(&text)
        .map_err(|e| TrainError::ConfigParse { source_name: source.to_string(), message: e.to_string() })
}

/// Merges `layer` into `base`: tables recursively, every other value replaced.
fn merge(base: &mut toml::Table, layer: toml::Table) {
    for (k, v) in layer {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(l)) => merge(b, l),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Applies one `key=value`: the value is read as a TOML value (`3`, `true`, `"ce"`, `[64,
/// 128]`) and, failing that, as a bare string (`ce`). The key must exist in the tree, so a
/// typo is an error here rather than a silently added table, and the value must have the
/// key's type; both errors quote the `--set` argument. Returns the key.
fn apply_set(tree: &mut toml::Table, set: &str) -> Result<String> {
    let parse_err = |m: String| TrainError::ConfigParse { source_name: format!("--set {set}"), message: m };
    let (key, raw) = set.split_once('=').ok_or_else(|| parse_err("expected key=value".to_string()))?;
    let (key, raw) = (key.trim(), raw.trim());
    if key.is_empty() {
        return Err(parse_err("empty key".to_string()));
    }
    let value: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").expect("the key parsed"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let parts: Vec<&str> = key.split('.').collect();
    let mut table = tree;
    for (i, part) in parts.iter().enumerate() {
        let here = parts[..=i].join(".");
        if i + 1 == parts.len() {
            if !table.contains_key(*part) || table.get(*part).is_some_and(toml::Value::is_table) {
                let what = if table.contains_key(*part) { "a section, not a value" } else { "an unknown key" };
                return Err(TrainError::config(key, format!("`{here}` is {what}")));
            }
            // The value alone at its key, every other key at its default: a wrong type is
            // reported against this argument.
            Config::deserialize(single_key(&parts, value.clone())).map_err(|e| parse_err(e.message().to_string()))?;
            table.insert(part.to_string(), value);
            return Ok(key.to_string());
        }
        table = match table.get_mut(*part) {
            Some(toml::Value::Table(t)) => t,
            Some(_) => return Err(TrainError::config(key, format!("`{here}` is a value, not a section"))),
            None => return Err(TrainError::config(key, format!("unknown key `{here}`"))),
        };
    }
    unreachable!("the loop returns at the last part")
}

/// A config tree holding only `value` at the dotted key `parts`.
fn single_key(parts: &[&str], value: toml::Value) -> toml::Value {
    parts.iter().rev().fold(value, |v, part| toml::Value::Table(toml::Table::from_iter([(part.to_string(), v)])))
}

/// An optional path as a TOML string, `""` for none (TOML has no null, and `--set` only
/// sets keys the tree has).
mod empty_is_none {
    use std::path::PathBuf;

    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(p: &Option<PathBuf>, s: S) -> std::result::Result<S::Ok, S::Error> {
        match p {
            Some(p) => s.serialize_str(&p.to_string_lossy()),
            None => s.serialize_str(""),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<Option<PathBuf>, D::Error> {
        let s = String::deserialize(d)?;
        Ok((!s.is_empty()).then(|| PathBuf::from(s)))
    }
}

/// `data.size`: exactly two values (serde's arrays ignore extra ones).
fn height_width<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<[usize; 2], D::Error> {
    let v: Vec<usize> = Vec::deserialize(d)?;
    <[usize; 2]>::try_from(v.as_slice())
        .map_err(|_| serde::de::Error::custom(format!("expected [height, width], found {} values", v.len())))
}

fn show(v: Option<&toml::Value>) -> String {
    v.map_or_else(|| "absent".to_string(), |v| v.to_string())
}
