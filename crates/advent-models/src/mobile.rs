//! The blocks TopFormer and SeaFormer share, as their reference code writes them (the two
//! repositories carry the same `Conv2d_BN`, `InvertedResidual`, `Mlp` and `Block`):
//! - [`conv_bn`]: a conv without bias named `c`, then a BatchNorm `bn` (`Conv2d_BN`), with
//!   the references' `init_weights`, N(0, 2/(k²·Cout/groups));
//! - [`InvertedResidual`]: MobileNetV2's block with ReLU;
//! - [`Mlp`]: 1×1 conv-BN, depthwise 3×3 conv with bias, ReLU6, 1×1 conv-BN;
//! - [`Block`]: `x + drop_path(mixer(x))`, then `x + drop_path(mlp(x))`, over any token mixer
//!   (TopFormer's attention, SeaFormer's squeeze-enhanced axial attention);
//! - [`GatedFusion`]: `BN(1×1(local)) · up(h_sigmoid(BN(1×1(global))))`, SeaFormer's
//!   `Fusion_block` and the gated half of TopFormer's `InjectionMultiSum`.

use advent_nn::act::{hard_sigmoid, relu6};
use advent_nn::conv::{depthwise_conv2d, ConvParams};
use advent_nn::dropout::drop_path;
use advent_nn::resize::resize_bilinear;
use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::layers::{After, Groups, Unit, WeightInit};
use crate::resnet::scale;
use crate::Mode;

/// One inverted residual block at a width: (input, hidden, output channels, kernel, stride).
pub type MbBlock = (usize, usize, usize, usize, usize);

/// The blocks of `spec` ([kernel, expansion, output channels, stride] each) at `width`, from
/// `*cin` input channels (left at the last block's output): the hidden width is
/// `round(input · expansion)`, as the references compute it.
pub(crate) fn mb_blocks(cin: &mut usize, spec: &[[usize; 4]], width: f64) -> Vec<MbBlock> {
    spec.iter()
        .map(|&[k, t, c, s]| {
            let cout = scale(c, width);
            let block = (*cin, *cin * t, cout, k, s);
            *cin = cout;
            block
        })
        .collect()
}

/// The standard deviation of a depthwise k×k conv's initialisation, √(2/k²) (the reference
/// divides the fan-out by the groups).
pub(crate) fn depthwise_std(k: usize) -> f64 {
    (2.0 / (k * k) as f64).sqrt()
}

/// The reference's `Conv2d_BN` (conv without bias named `c`, BatchNorm `bn`), then what `after`
/// says.
pub(crate) fn conv_bn(
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    groups: Groups,
    after: After,
    vb: VarBuilder,
) -> Result<Unit> {
    let init =
        if groups == Groups::Dense { WeightInit::KaimingNormalFanOut } else { WeightInit::Normal(depthwise_std(k)) };
    Unit::named(cin, cout, k, stride, groups, after, init, vb.pp("c"), vb.pp("bn"))
}

/// A 1×1 mmcv `ConvModule` with BatchNorm (weight at `conv`, BatchNorm at `bn`).
pub(crate) fn conv_module(cin: usize, cout: usize, after: After, vb: VarBuilder) -> Result<Unit> {
    Unit::new(cin, cout, 1, 1, Groups::Dense, after, WeightInit::KaimingNormalFanOut, vb)
}

/// An inverted residual block (`tpm.layer{i}`).
#[derive(Clone, Debug)]
pub(crate) struct InvertedResidual {
    /// The 1×1 expansion (absent at expansion 1), the depthwise conv, the 1×1 projection.
    expand: Option<Unit>,
    depthwise: Unit,
    project: Unit,
    residual: bool,
}

impl InvertedResidual {
    pub(crate) fn new(
        (cin, hidden, cout, k, stride): (usize, usize, usize, usize, usize),
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv = vb.pp("conv");
        let (expand, at) = if hidden != cin {
            (Some(conv_bn(cin, hidden, 1, 1, Groups::Dense, After::BnRelu, conv.pp("0"))?), 2)
        } else {
            (None, 0)
        };
        Ok(InvertedResidual {
            expand,
            depthwise: conv_bn(hidden, hidden, k, stride, Groups::Depthwise(1), After::BnRelu, conv.pp(at))?,
            project: conv_bn(hidden, cout, 1, 1, Groups::Dense, After::Bn, conv.pp(at + 2))?,
            residual: stride == 1 && cin == cout,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = match &self.expand {
            Some(e) => e.forward(x, train)?,
            None => x.clone(),
        };
        let y = self.project.forward(&self.depthwise.forward(&h, train)?, train)?;
        if self.residual {
            x + y
        } else {
            Ok(y)
        }
    }
}

/// A 1×1 conv-BN whose BatchNorm weight starts at `bn_weight` (the reference's
/// `Conv2d_BN(bn_weight_init=…)`).
pub(crate) fn conv_bn_init(cin: usize, cout: usize, bn_weight: f64, vb: VarBuilder) -> Result<Unit> {
    // Creating the weight first makes the BatchNorm built below find it (a VarMap hands out
    // an existing variable); a loading VarBuilder reads it either way.
    vb.pp("bn").get_with_hints(cout, "weight", Init::Const(bn_weight))?;
    conv_bn(cin, cout, 1, 1, Groups::Dense, After::Bn, vb)
}

/// The MLP of a block (`mlp`).
#[derive(Clone, Debug)]
pub(crate) struct Mlp {
    fc1: Unit,
    dw_weight: Tensor,
    dw_bias: Tensor,
    fc2: Unit,
}

impl Mlp {
    pub(crate) fn new(dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let dw = vb.pp("dwconv");
        let std = depthwise_std(3);
        Ok(Mlp {
            fc1: conv_bn(dim, hidden, 1, 1, Groups::Dense, After::Bn, vb.pp("fc1"))?,
            dw_weight: dw.get_with_hints((hidden, 1, 3, 3), "weight", Init::Randn { mean: 0.0, stdev: std })?,
            dw_bias: dw.get_with_hints(hidden, "bias", Init::Const(0.0))?,
            fc2: conv_bn(hidden, dim, 1, 1, Groups::Dense, After::Bn, vb.pp("fc2"))?,
        })
    }

    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.fc1.forward(x, train)?;
        let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
        let h = depthwise_conv2d(&h, &self.dw_weight, p)?.broadcast_add(&self.dw_bias.reshape((1, (), 1, 1))?)?;
        self.fc2.forward(&relu6(&h)?, train)
    }
}

/// What mixes the tokens of a [`Block`] (its `attn`).
pub(crate) trait Mixer {
    /// (B, C, H, W) → (B, C, H, W).
    fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor>;
}

/// One transformer block (`transformer_blocks.{i}`).
#[derive(Clone, Debug)]
pub(crate) struct Block<M> {
    pub(crate) attn: M,
    pub(crate) mlp: Mlp,
    pub(crate) drop_path: f32,
}

impl<M: Mixer> Block<M> {
    /// `seed` draws the two drop path masks (`seed` and `seed + 1`) in training.
    pub(crate) fn forward(&self, x: &Tensor, mode: Mode, seed: u64) -> Result<Tensor> {
        let train = mode.is_train();
        let path = |y: Tensor, s: u64| if train { drop_path(&y, self.drop_path, s) } else { Ok(y) };
        let x = (x + path(self.attn.forward(x, train)?, seed)?)?;
        &x + path(self.mlp.forward(&x, train)?, seed.wrapping_add(1))?
    }
}

/// A local map gated by a global one (`local_embedding`, `global_act`, both 1×1 conv-BN):
/// `BN(1×1(local)) · up(h_sigmoid(BN(1×1(global))))`, `up` bilinear (align_corners = false)
/// to the local map's size.
#[derive(Clone, Debug)]
pub(crate) struct GatedFusion {
    local_embedding: Unit,
    global_act: Unit,
}

impl GatedFusion {
    /// `local` and `global` input channels to `out`, variables under `vb`.
    pub(crate) fn new(local: usize, global: usize, out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(GatedFusion {
            local_embedding: conv_module(local, out, After::Bn, vb.pp("local_embedding"))?,
            global_act: conv_module(global, out, After::Bn, vb.pp("global_act"))?,
        })
    }

    /// (B, local, H, W) and (B, global, h, w) → (B, out, H, W).
    pub(crate) fn forward(&self, local: &Tensor, global: &Tensor, train: bool) -> Result<Tensor> {
        let (_, _, h, w) = local.dims4()?;
        let gate = resize_bilinear(&hard_sigmoid(&self.global_act.forward(global, train)?)?, (h, w), false)?;
        self.local_embedding.forward(local, train)? * gate
    }
}

/// The drop path rate of block `i` of `depth`: `linspace(0, max, depth)[i]`, the references'
/// stochastic depth rule.
pub fn drop_path_rate(i: usize, depth: usize, max: f32) -> f32 {
    if depth < 2 {
        return 0.0;
    }
    max * i as f32 / (depth - 1) as f32
}
