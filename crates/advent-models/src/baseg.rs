//! BASeg (Xiao et al., Neural Networks 157, 2023) as the authors' code builds it
//! (YangParky/BASeg at commit c7734f2, `model/baseg.py` and `model/resnet.py`; the newest commit
//! does not run), with its state_dict names:
//! - **encoder** (`layer0`..`layer4`): OCNet's ResNet-101 with a deep stem, three 3×3
//!   conv-BN-ReLU (64, 64, 128; the first of stride 2), then a 3×3/s2/p1 max pool in *ceil*
//!   mode, so a 64-pixel side gives 33; layer3 and layer4 keep stride 1 at dilation 2 and 4
//!   (output stride 8, every 3×3 of a stage dilated, as [`ResNetConfig::blocks`] builds them);
//! - **edge detection** (`edge_detect`): each of layer1..layer3 projected to one channel
//!   (1×1 conv-BN-ReLU; layer1 first resized to layer2's size) and gated by the Canny map
//!   of the input (resized to layer2's size): the edge map runs through `cann_conv1..3`
//!   (3×3 1 → c → 1, BN-ReLU after each), and each `Edge_Fusion` returns
//!   σ(BN(1×1(ReLU(BN(1×1 e) + BN(1×1 c))))) · BN(1×1 c); layer4 projected to the classes; the
//!   three gated maps interleaved with each class channel (e1, e2, e3, class i, ...), then
//!   1×1 conv-BN-ReLU and dropout 0.1 to the classes (`edge_`);
//! - **edge output** (`edge_sege`): 3×3 classes → 1 without bias, BN, ReLU, 1×1 with bias,
//!   bilinear (align_corners = true) to the input;
//! - **context aggregation** (`cont_aggreg`): a = σ(1×1 layer4 → 1); k = the softmax over the
//!   h·w positions of 1×1 `edge_` → 1; y = 1×1 (512 → 2048) of V·k with V = 1×1 layer4 → 512;
//!   out = layer4 + y·a;
//! - **segmentation output** (`conv_sege`): 3×3 2048 → 256 without bias, BN, ReLU, 1×1 with
//!   bias to the classes, bilinear (align_corners = true) to the input;
//! - **auxiliary output** (`aux`, training only): the same on layer3 (1024 → 256).
//!
//! The Canny map is the model's second input. In the reference `BASeg.canny` runs
//! `cv2.Canny(img, 10, 100)` inside `forward` on the *normalised* input cast to uint8 (negative
//! values wrap); here an [`EdgeSource`] gives it, and advent-train's runs the data crate's
//! Canny on the current frame's RGB values (`advent_data::edges`), thresholds
//! [`BASEG_CANNY`], values 0 and 255 as in the reference. Under LSM-CE the source sees the
//! first three channels of the input, the current frame.
//!
//! Initialisation: the reference sets none and starts from ImageNet weights; from scratch the
//! encoder is initialised as torchvision initialises a ResNet (`kaiming_normal_(fan_out)`) and
//! every other conv as PyTorch's `Conv2d` default ([`WeightInit`]'s `TorchDefault`), BatchNorm
//! weight 1 and bias 0.
//!
//! Size, against the reference code run by PyTorch (the fixture
//! `data-fixtures/parity/baseg.safetensors` records its counts) and BASELINES.md: 49,529,818
//! parameters at inference for 19 classes (BASELINES: 49.5 M), 2,364,691 more in the auxiliary
//! output; 425.94 GMACs at 512×1024, the context aggregation's product included.
//! [`crate::count::baseg`] gives these without building the model. A width multiplier below 1
//! scales every channel count for tests and the smoke preset.

use std::sync::Arc;

use advent_nn::conv::ConvParams;
use advent_nn::dropout::dropout;
use advent_nn::resize::resize_bilinear;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::layers::{batch_norm, check_input, BatchNorm, Conv2d, WeightInit};
use crate::resnet::{scale, Backbone, ResNetConfig, Stages};
use crate::{ConfigError, Mode};

/// The input's height and width must be multiples of this (the encoder's output stride).
pub const BASEG_STRIDE: usize = 8;
/// Channels of the deep stem's three convs.
pub const BASEG_STEM: [usize; 3] = [64, 64, 128];
/// Middle channels of the context aggregation (the reference's `embed_dim`).
pub const BASEG_EMBED: usize = 512;
/// Middle channels of the segmentation and auxiliary outputs.
pub const BASEG_HEAD_CHANNELS: usize = 256;
/// Dropout after the edge fusion, in training.
pub const BASEG_FUSE_DROPOUT: f32 = 0.1;
/// Canny's low and high thresholds (the reference's `cv2.Canny(img, 10, 100)`).
pub const BASEG_CANNY: (f64, f64) = (10.0, 100.0);

/// Every conv outside the encoder: PyTorch's default.
const INIT: WeightInit = WeightInit::TorchDefault;

/// Where BASeg's edge map comes from.
pub trait EdgeSource: Send + Sync + std::fmt::Debug {
    /// The `(B, 1, H, W)` edge map (0 or 255 per pixel, as the reference's Canny) of the current
    /// frame `(B, 3, H, W)` as the model receives it, on its device.
    fn edges(&self, frame: &Tensor) -> Result<Tensor>;
}

/// What a BASeg is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct BaSegConfig {
    /// Input channels (3; 9 under LSM-CE, of which the first three are the current frame).
    pub in_channels: usize,
    /// Output classes.
    pub num_classes: usize,
    /// Width multiplier of every channel count, the encoder's included (1.0 is the paper's).
    pub width: f64,
}

impl BaSegConfig {
    /// An error unless the width is positive and finite and there are input channels and
    /// classes.
    pub fn validate(&self) -> std::result::Result<(), ConfigError> {
        ConfigError::check(self.width, self.in_channels, self.num_classes)
    }

    /// The ResNet-101 stages' configuration (output stride 8; its own stem is not built).
    pub fn encoder(&self) -> ResNetConfig {
        ResNetConfig {
            in_channels: self.in_channels,
            width: self.width,
            output_stride: 8,
            ..ResNetConfig::new(Backbone::ResNet101)
        }
    }

    /// `c` at this width.
    pub fn scaled(&self, c: usize) -> usize {
        scale(c, self.width)
    }

    /// The deep stem's three output channel counts at this width.
    pub fn stem(&self) -> [usize; 3] {
        BASEG_STEM.map(|c| self.scaled(c))
    }
}

/// Conv → BatchNorm (→ ReLU), the reference's `Sequential(conv, bn, relu)` at `{i}` and `{i+1}`.
#[derive(Clone, Debug)]
struct ConvBn {
    conv: Conv2d,
    bn: BatchNorm,
}

impl ConvBn {
    #[allow(clippy::too_many_arguments)]
    fn new(
        cin: usize,
        cout: usize,
        k: usize,
        bias: bool,
        init: WeightInit,
        vb: &VarBuilder,
        at: usize,
        stride: usize,
    ) -> Result<Self> {
        let p = ConvParams { stride, padding: k / 2, dilation: 1 };
        Ok(ConvBn {
            conv: Conv2d::new(cin, cout, k, p, bias, init, vb.pp(at.to_string()))?,
            bn: batch_norm(cout, vb.pp((at + 1).to_string()))?,
        })
    }

    fn relu(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&self.conv.forward(x)?, train)
    }

    fn plain(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_t(&self.conv.forward(x)?, train)
    }
}

/// A head: 3×3 conv-BN-ReLU without bias, then a 1×1 with bias (`conv_sege`, `aux` at `.0`,
/// `.1` and `.{last}`; `edge_sege` too).
#[derive(Clone, Debug)]
struct Head {
    conv: ConvBn,
    out: Conv2d,
}

impl Head {
    fn new(cin: usize, mid: usize, cout: usize, last: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Head {
            conv: ConvBn::new(cin, mid, 3, false, INIT, &vb, 0, 1)?,
            out: Conv2d::new(mid, cout, 1, ConvParams::default(), true, INIT, vb.pp(last.to_string()))?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.out.forward(&self.conv.relu(x, train)?)
    }
}

/// The reference's `Edge_Fusion(1)`: an attention gate of the edge projection `e` on the
/// Canny features `c`.
#[derive(Clone, Debug)]
struct EdgeFusion {
    edge: ConvBn,
    canny: ConvBn,
    psi: ConvBn,
}

impl EdgeFusion {
    fn new(vb: VarBuilder) -> Result<Self> {
        Ok(EdgeFusion {
            edge: ConvBn::new(1, 1, 1, false, INIT, &vb.pp("conv_1"), 0, 1)?,
            canny: ConvBn::new(1, 1, 1, false, INIT, &vb.pp("conv_2"), 0, 1)?,
            psi: ConvBn::new(1, 1, 1, false, INIT, &vb.pp("psi"), 0, 1)?,
        })
    }

    /// σ(BN(1×1(ReLU(BN(1×1 e) + c')))) · c' with c' = BN(1×1 c); all (B, 1, h, w).
    fn forward(&self, e: &Tensor, c: &Tensor, train: bool) -> Result<Tensor> {
        let e = self.edge.plain(e, train)?;
        let c = self.canny.plain(c, train)?;
        let gate = candle_nn::ops::sigmoid(&self.psi.plain(&advent_nn::act::add_relu(&e, &c)?, train)?)?;
        gate.mul(&c)
    }
}

/// The reference's `cann_conv`: 3×3 1 → c (bias, BN, ReLU), 3×3 c → 1 (bias, BN, ReLU).
#[derive(Clone, Debug)]
struct CannyConv {
    up: ConvBn,
    down: ConvBn,
}

impl CannyConv {
    fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        Ok(CannyConv {
            up: ConvBn::new(1, c, 3, true, INIT, &vb, 0, 1)?,
            down: ConvBn::new(c, 1, 3, true, INIT, &vb, 3, 1)?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.down.relu(&self.up.relu(x, train)?, train)
    }
}

/// The reference's `Edge_Detect` (`edge_detect`).
#[derive(Clone, Debug)]
struct EdgeDetect {
    /// `edge_conv1..4`: 1×1 conv (bias) → BN → ReLU, layer1..3 → 1, layer4 → classes.
    edge_convs: Vec<ConvBn>,
    /// `cann_conv1..3`.
    canny_convs: Vec<CannyConv>,
    /// `edge_fuse1..3`.
    fusions: Vec<EdgeFusion>,
    /// `fuse`: 1×1 conv (bias) 4·classes → classes, BN, ReLU (dropout after, in training).
    fuse: ConvBn,
}

impl EdgeDetect {
    fn new(stages: [usize; 4], classes: usize, vb: VarBuilder) -> Result<Self> {
        let edge_convs = (0..4)
            .map(|i| {
                let cout = if i == 3 { classes } else { 1 };
                ConvBn::new(stages[i], cout, 1, true, INIT, &vb.pp(format!("edge_conv{}", i + 1)), 0, 1)
            })
            .collect::<Result<_>>()?;
        let canny_convs =
            (0..3).map(|i| CannyConv::new(stages[i], vb.pp(format!("cann_conv{}", i + 1)))).collect::<Result<_>>()?;
        let fusions = (0..3).map(|i| EdgeFusion::new(vb.pp(format!("edge_fuse{}", i + 1)))).collect::<Result<_>>()?;
        let fuse = ConvBn::new(4 * classes, classes, 1, true, INIT, &vb.pp("fuse"), 0, 1)?;
        Ok(EdgeDetect { edge_convs, canny_convs, fusions, fuse })
    }

    /// `edge_` (B, classes, h, w) at layer2's size from layer1..layer4 and the Canny map.
    fn forward(&self, f: &[Tensor; 4], canny: &Tensor, mode: Mode) -> Result<Tensor> {
        let train = mode.is_train();
        let (_, _, h, w) = f[1].dims4()?;
        let mut canny = resize_bilinear(canny, (h, w), true)?;
        let mut gated = Vec::with_capacity(3);
        for i in 0..3 {
            let x = if i == 0 { resize_bilinear(&f[0], (h, w), true)? } else { f[i].clone() };
            let e = self.edge_convs[i].relu(&x, train)?;
            canny = self.canny_convs[i].forward(&canny, train)?;
            gated.push(self.fusions[i].forward(&e, &canny, train)?);
        }
        let e4 = self.edge_convs[3].relu(&f[3], train)?;
        let (b, k, _, _) = e4.dims4()?;
        // (B, K, 4, h, w): for each class i the three gated maps, then class channel i.
        let shared = Tensor::cat(&gated, 1)?.unsqueeze(1)?.broadcast_as((b, k, 3, h, w))?;
        let stacked = Tensor::cat(&[&shared.contiguous()?, &e4.unsqueeze(2)?], 2)?.reshape((b, 4 * k, h, w))?;
        let y = self.fuse.relu(&stacked, train)?;
        match mode.dropout_seed() {
            Some(seed) => dropout(&y, BASEG_FUSE_DROPOUT, seed),
            None => Ok(y),
        }
    }
}

/// The reference's `Context_Aggregation` (`cont_aggreg`).
#[derive(Clone, Debug)]
struct ContextAggregation {
    a: Conv2d,
    k: Conv2d,
    v: Conv2d,
    m: Conv2d,
}

impl ContextAggregation {
    fn new(c: usize, edge: usize, mid: usize, vb: VarBuilder) -> Result<Self> {
        let one = ConvParams::default();
        let conv = |cin, cout, name: &str| Conv2d::new(cin, cout, 1, one, true, INIT, vb.pp(name));
        Ok(ContextAggregation {
            a: conv(c, 1, "a")?,
            k: conv(edge, 1, "k")?,
            v: conv(c, mid, "v")?,
            m: conv(mid, c, "m")?,
        })
    }

    /// x + m(V·softmax_hw(k(edge))) · σ(a(x)); x (B, C, h, w), edge (B, K, h, w).
    fn forward(&self, x: &Tensor, edge: &Tensor) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        let a = candle_nn::ops::sigmoid(&self.a.forward(x)?)?;
        // (B, h·w, 1)
        let k = advent_nn::attention::softmax(&self.k.forward(edge)?.reshape((b, h * w))?)?.reshape((b, h * w, 1))?;
        let v = self.v.forward(x)?.flatten_from(2)?; // (B, mid, h·w)
        let y = v.matmul(&k)?.unsqueeze(3)?; // (B, mid, 1, 1)
        x + self.m.forward(&y)?.broadcast_mul(&a)?
    }
}

/// The outputs of one forward pass, each at the input's size.
#[derive(Clone, Debug)]
pub struct BaSegOutputs {
    /// Segmentation logits (B, classes, H, W).
    pub logits: Tensor,
    /// Edge logits (B, 1, H, W), the boundary loss's input.
    pub edge: Tensor,
    /// The auxiliary output on layer3 (B, classes, H, W), when asked for.
    pub aux: Option<Tensor>,
}

/// BASeg: a ResNet-101 at output stride 8, its edge detection fed by a Canny map, the context
/// aggregation and the segmentation, edge and auxiliary outputs (see the module docs).
#[derive(Clone, Debug)]
pub struct BaSeg {
    cfg: BaSegConfig,
    edges: Arc<dyn EdgeSource>,
    /// `layer0.{0,1}`, `{3,4}`, `{6,7}`.
    stem: [ConvBn; 3],
    stages: Stages,
    edge_detect: EdgeDetect,
    edge_sege: Head,
    cont_aggreg: ContextAggregation,
    conv_sege: Head,
    aux: Head,
}

impl BaSeg {
    /// Builds the model with its variables under `vb`, its Canny maps from `edges`.
    pub fn new(cfg: &BaSegConfig, edges: Arc<dyn EdgeSource>, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let enc = cfg.encoder();
        let [s1, s2, s3] = cfg.stem();
        let init = WeightInit::KaimingNormalFanOut;
        let l0 = vb.pp("layer0");
        let stem = [
            ConvBn::new(cfg.in_channels, s1, 3, false, init, &l0, 0, 2)?,
            ConvBn::new(s1, s2, 3, false, init, &l0, 3, 1)?,
            ConvBn::new(s2, s3, 3, false, init, &l0, 6, 1)?,
        ];
        let stages = Stages::new(&enc, s3, &vb)?;
        let ch = [0, 1, 2, 3].map(|i| enc.stage_channels(i));
        let k = cfg.num_classes;
        let head = cfg.scaled(BASEG_HEAD_CHANNELS);
        Ok(BaSeg {
            cfg: cfg.clone(),
            edges,
            stem,
            stages,
            edge_detect: EdgeDetect::new(ch, k, vb.pp("edge_detect"))?,
            edge_sege: Head::new(k, 1, 1, 3, vb.pp("edge_sege"))?,
            cont_aggreg: ContextAggregation::new(ch[3], k, cfg.scaled(BASEG_EMBED), vb.pp("cont_aggreg"))?,
            conv_sege: Head::new(ch[3], head, k, 3, vb.pp("conv_sege"))?,
            aux: Head::new(ch[2], head, k, 4, vb.pp("aux"))?,
        })
    }

    /// The configuration it was built from.
    pub fn config(&self) -> &BaSegConfig {
        &self.cfg
    }

    /// The outputs on `x` (B, in_channels, H, W), H and W multiples of [`BASEG_STRIDE`]; the
    /// auxiliary output only with `aux`.
    pub fn forward_outputs(&self, x: &Tensor, mode: Mode, aux: bool) -> Result<BaSegOutputs> {
        check_input("BASeg", x, self.cfg.in_channels, BASEG_STRIDE)?;
        let canny = self.edges.edges(&x.narrow(1, 0, 3)?)?;
        self.forward_with_edges(x, &canny, mode, aux)
    }

    /// [`BaSeg::forward_outputs`] with the Canny map (B, 1, H, W) given.
    pub fn forward_with_edges(&self, x: &Tensor, canny: &Tensor, mode: Mode, aux: bool) -> Result<BaSegOutputs> {
        let train = mode.is_train();
        let (_, _, h, w) = x.dims4()?;
        let mut y = x.clone();
        for conv in &self.stem {
            y = conv.relu(&y, train)?;
        }
        y = advent_nn::pool::max_pool2d_ceil(&y, 3, 2, 1)?;
        let mut f = Vec::with_capacity(4);
        self.stages.forward(y, train, &mut f)?;
        let f: [Tensor; 4] = f.try_into().map_err(|_| candle_core::Error::Msg("BASeg: four stages".into()))?;
        let edge_ = self.edge_detect.forward(&f, canny, mode)?;
        let edge = resize_bilinear(&self.edge_sege.forward(&edge_, train)?, (h, w), true)?;
        let context = self.cont_aggreg.forward(&f[3], &edge_)?;
        let logits = resize_bilinear(&self.conv_sege.forward(&context, train)?, (h, w), true)?;
        let aux = if aux { Some(resize_bilinear(&self.aux.forward(&f[2], train)?, (h, w), true)?) } else { None };
        Ok(BaSegOutputs { logits, edge, aux })
    }

    /// The segmentation logits alone.
    pub fn forward_mode(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        Ok(self.forward_outputs(x, mode, false)?.logits)
    }
}
