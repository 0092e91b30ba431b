//! The few layers the models are built from: a dense conv (optional bias), a depthwise conv,
//! BatchNorm, and the PyTorch weight initialisations the models use. The convs run on
//! `advent_nn::conv` (gemm backward on CPU, no input gradient for the image); BatchNorm is
//! `advent_nn::norm::BatchNorm2d` (PyTorch's training and running-statistics semantics, one
//! fused pass on CPU where candle's takes about ten). Parameter names are PyTorch's (`weight`, `bias`,
//! `running_mean`, `running_var`), so a state_dict loads by name. Nothing here knows which
//! model it belongs to.

use advent_nn::conv::{conv2d, depthwise_conv2d, depthwise_conv2d_multiplier, ConvParams};
use candle_core::{Result, Tensor};
use candle_nn::{Init, VarBuilder};

/// The BatchNorm every block uses: advent-nn's (fused on CPU), PyTorch's semantics.
pub type BatchNorm = advent_nn::norm::BatchNorm2d;

/// How a conv weight is initialised (PyTorch's, per model part).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum WeightInit {
    /// torchvision's ResNet: `kaiming_normal_(mode="fan_out", nonlinearity="relu")`,
    /// N(0, 2 / (Cout·k²)).
    KaimingNormalFanOut,
    /// smp's `initialize_decoder`: `kaiming_uniform_(mode="fan_in", nonlinearity="relu")`,
    /// U(±sqrt(6 / (Cin/groups·k²))).
    KaimingUniformFanIn,
    /// smp's `initialize_head`: `xavier_uniform_`, U(±sqrt(6 / ((Cin/groups + Cout)·k²))).
    XavierUniform,
    /// `normal_(0, std)`: mmseg's decode heads' `conv_seg` (std 0.01).
    Normal(f64),
    /// `kaiming_normal_(a=1)` (fan_in, leaky-ReLU gain 1): N(0, 1 / (Cin/groups·k²)),
    /// AttaNet's convs outside its ResNet.
    NormalFanIn,
    /// PyTorch's own `Conv2d.reset_parameters` (BASeg's heads, which set none):
    /// `kaiming_uniform_(a=√5)`, U(±1/sqrt(Cin/groups·k²)), and the bias U(±1/sqrt(fan_in))
    /// too.
    TorchDefault,
}

impl WeightInit {
    /// The candle initialiser for a weight of shape (Cout, Cin/groups, k, k).
    fn init(self, cout: usize, cin_per_group: usize, k: usize) -> Init {
        let k2 = (k * k) as f64;
        match self {
            WeightInit::KaimingNormalFanOut => Init::Randn { mean: 0.0, stdev: (2.0 / (cout as f64 * k2)).sqrt() },
            WeightInit::KaimingUniformFanIn => {
                let bound = (6.0 / (cin_per_group as f64 * k2)).sqrt();
                Init::Uniform { lo: -bound, up: bound }
            }
            WeightInit::XavierUniform => {
                let bound = (6.0 / ((cin_per_group + cout) as f64 * k2)).sqrt();
                Init::Uniform { lo: -bound, up: bound }
            }
            WeightInit::Normal(stdev) => Init::Randn { mean: 0.0, stdev },
            WeightInit::NormalFanIn => Init::Randn { mean: 0.0, stdev: (1.0 / (cin_per_group as f64 * k2)).sqrt() },
            WeightInit::TorchDefault => {
                let bound = (1.0 / (cin_per_group as f64 * k2)).sqrt();
                Init::Uniform { lo: -bound, up: bound }
            }
        }
    }

    /// The candle initialiser for a conv's bias: 0 (what every model but PyTorch's default
    /// sets), or PyTorch's default U(±1/sqrt(fan_in)).
    fn bias(self, cin_per_group: usize, k: usize) -> Init {
        match self {
            WeightInit::TorchDefault => {
                let bound = (1.0 / (cin_per_group * k * k) as f64).sqrt();
                Init::Uniform { lo: -bound, up: bound }
            }
            _ => Init::Const(0.0),
        }
    }
}

/// `nn.Conv2d(cin, cout, k, stride, padding, dilation, groups=1, bias)`: weight
/// (Cout, Cin, k, k), optional bias (Cout,).
#[derive(Clone, Debug)]
pub(crate) struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    params: ConvParams,
}

impl Conv2d {
    /// A square conv; a bias when `bias` (initialised to 0, as smp does, except under
    /// [`WeightInit::TorchDefault`]).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        cin: usize,
        cout: usize,
        k: usize,
        params: ConvParams,
        bias: bool,
        init: WeightInit,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints((cout, cin, k, k), "weight", init.init(cout, cin, k))?;
        let bias = if bias { Some(vb.get_with_hints(cout, "bias", init.bias(cin, k))?) } else { None };
        Ok(Self { weight, bias, params })
    }

    /// (B, Cin, H, W) → (B, Cout, Ho, Wo).
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, &self.weight)
    }

    /// The conv of `x` with the weight `w` in place of its own, and its own bias.
    fn forward_with(&self, x: &Tensor, w: &Tensor) -> Result<Tensor> {
        let y = conv2d(x, w, self.params)?;
        match &self.bias {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
            None => Ok(y),
        }
    }

    /// The conv of the input `mix · x`, whose channel `i` is `Σ_j mix[i, j] x_j`, run on `x`
    /// itself: the conv is linear in its input, so it takes the folded weight
    /// `W'[o, j] = Σ_i W[o, i] mix[i, j]` (differentiable, so the gradient reaches `W`).
    /// `mix` is (Cin, J) in the weight's dtype and on its device (the caller checks its shape;
    /// another is candle's shape error), `x` (B, J, H, W). Where J is below Cin the conv does
    /// J/Cin of the multiply-adds.
    pub(crate) fn forward_mixed(&self, x: &Tensor, mix: &Tensor) -> Result<Tensor> {
        let (o, i, kh, kw) = self.weight.dims4()?;
        let j = mix.dim(1)?;
        // (O, I, k²) → (O, k², I) · (I, J) → (O, k², J) → (O, J, k, k)
        let w = self.weight.reshape((o, i, kh * kw))?.transpose(1, 2)?.contiguous()?;
        let w = w.broadcast_matmul(mix)?.transpose(1, 2)?.reshape((o, j, kh, kw))?;
        self.forward_with(x, &w)
    }
}

/// `nn.Linear(cin, cout)`: weight (cout, cin), bias (cout,), on tokens or on every pixel of a
/// map.
#[derive(Clone, Debug)]
pub(crate) struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    /// A linear layer with the weight and bias initialisers given (MiT's N(0, 0.02²) and 0).
    pub(crate) fn new(cin: usize, cout: usize, weight: Init, bias: Init, vb: VarBuilder) -> Result<Self> {
        Ok(Linear {
            weight: vb.get_with_hints((cout, cin), "weight", weight)?,
            bias: vb.get_with_hints(cout, "bias", bias)?,
        })
    }

    /// PyTorch's own `nn.Linear` initialisation: weight and bias U(±1/sqrt(cin)).
    pub(crate) fn torch_default(cin: usize, cout: usize, vb: VarBuilder) -> Result<Self> {
        let bound = (1.0 / cin as f64).sqrt();
        let init = Init::Uniform { lo: -bound, up: bound };
        Self::new(cin, cout, init, init, vb)
    }

    /// Tokens (B, N, cin) → (B, N, cout), one matrix product over all of them.
    pub(crate) fn forward_tokens(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let y = x.reshape((b * n, c))?.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?;
        y.reshape((b, n, ()))
    }

    /// A map (B, cin, h, w) → (B, cout, h, w), as SegFormer's `MLP` applies the layer to the
    /// map's flattened tokens.
    pub(crate) fn forward_map(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let y = self.weight.broadcast_matmul(&x.reshape((b, c, h * w))?)?;
        y.broadcast_add(&self.bias.reshape((1, (), 1))?)?.reshape((b, (), h, w))
    }
}

/// `nn.Conv2d(c, m·c, k, stride, padding, dilation, groups=c, bias=False)`: weight
/// (m·C, 1, k, k), output channel `o` reading input channel `o / m` (m = 1: a plain
/// depthwise conv).
#[derive(Clone, Debug)]
pub(crate) struct DepthwiseConv2d {
    weight: Tensor,
    params: ConvParams,
}

impl DepthwiseConv2d {
    /// A square depthwise conv without bias.
    pub(crate) fn new(c: usize, k: usize, params: ConvParams, init: WeightInit, vb: VarBuilder) -> Result<Self> {
        Self::with_multiplier(c, 1, k, params, init, vb)
    }

    /// A square depthwise conv without bias and `m` outputs per input channel.
    pub(crate) fn with_multiplier(
        c: usize,
        m: usize,
        k: usize,
        params: ConvParams,
        init: WeightInit,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get_with_hints((c * m, 1, k, k), "weight", init.init(c * m, 1, k))?;
        Ok(Self { weight, params })
    }

    /// (B, C, H, W) → (B, m·C, Ho, Wo).
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.weight.dim(0)? == x.dim(1)? {
            depthwise_conv2d(x, &self.weight, self.params)
        } else {
            depthwise_conv2d_multiplier(x, &self.weight, self.params)
        }
    }
}

/// `nn.BatchNorm2d(c)` with PyTorch's defaults: eps 1e-5, momentum 0.1, affine; weight 1,
/// bias 0, running mean 0, running variance 1. (PyTorch's `num_batches_tracked` counter is
/// not kept: with a fixed momentum it is never read.)
pub(crate) fn batch_norm(c: usize, vb: VarBuilder) -> Result<BatchNorm> {
    advent_nn::norm::batch_norm2d(c, vb)
}

/// Conv → BatchNorm → ReLU, the unit smp's decoder repeats (`Sequential(conv, bn, relu)`,
/// named `0` and `1` inside its parent). The conv has no bias and is initialised as smp's
/// decoder (`kaiming_uniform_(fan_in, relu)`); BatchNorm weight 1, bias 0.
#[derive(Clone, Debug)]
pub struct ConvBnRelu {
    conv: Conv2d,
    bn: BatchNorm,
}

impl ConvBnRelu {
    /// `Sequential(Conv2d(cin, cout, k, ..., bias=False), BatchNorm2d(cout), ReLU())` with the
    /// conv's `weight` under `conv_vb` and the BatchNorm's `weight`, `bias`, `running_mean`
    /// and `running_var` under `bn_vb` (smp's `{parent}.0` and `{parent}.1`).
    pub fn new(
        cin: usize,
        cout: usize,
        k: usize,
        params: ConvParams,
        conv_vb: VarBuilder,
        bn_vb: VarBuilder,
    ) -> Result<Self> {
        let conv = Conv2d::new(cin, cout, k, params, false, WeightInit::KaimingUniformFanIn, conv_vb)?;
        Ok(Self { conv, bn: batch_norm(cout, bn_vb)? })
    }

    /// (B, Cin, H, W) → (B, Cout, Ho, Wo). `train` selects BatchNorm's batch statistics
    /// (updating the running ones).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.bn.forward_relu_t(&self.conv.forward(x)?, train)
    }
}

/// smp's `SeparableConv2d` without bias: `Sequential(depthwise k×k, pointwise 1×1)`, named
/// `0` and `1`.
#[derive(Clone, Debug)]
pub(crate) struct SeparableConv2d {
    depthwise: DepthwiseConv2d,
    pointwise: Conv2d,
}

impl SeparableConv2d {
    /// Depthwise `k×k` at `dilation` with padding `dilation·(k/2)` (smp passes
    /// `padding=dilation` for its 3×3), then a 1×1 to `cout`, both without bias.
    pub(crate) fn new(cin: usize, cout: usize, k: usize, dilation: usize, vb: VarBuilder) -> Result<Self> {
        let params = ConvParams { stride: 1, padding: dilation * (k / 2), dilation };
        let init = WeightInit::KaimingUniformFanIn;
        let depthwise = DepthwiseConv2d::new(cin, k, params, init, vb.pp("0"))?;
        let pointwise = Conv2d::new(cin, cout, 1, ConvParams::default(), false, init, vb.pp("1"))?;
        Ok(Self { depthwise, pointwise })
    }

    /// (B, Cin, H, W) → (B, Cout, H, W).
    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.pointwise.forward(&self.depthwise.forward(x)?)
    }
}

/// The `(H, W)` of a model's input `x` (B, C, H, W), or an error naming the `model` unless
/// `C` is `in_channels` and `H` and `W` are multiples of `stride`.
pub(crate) fn check_input(model: &str, x: &Tensor, in_channels: usize, stride: usize) -> Result<(usize, usize)> {
    let (_, c, h, w) = x.dims4()?;
    if c != in_channels || h % stride != 0 || w % stride != 0 {
        candle_core::bail!(
            "{model}: input {:?} must have {in_channels} channels and a height and width that are multiples of {stride}",
            x.dims()
        )
    }
    Ok((h, w))
}

/// How a conv is grouped.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Groups {
    /// `groups = 1`.
    Dense,
    /// `groups = cin` with `m` outputs per input channel.
    Depthwise(usize),
}

/// What follows a conv.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum After {
    /// BatchNorm, then ReLU.
    BnRelu,
    /// BatchNorm alone.
    Bn,
    /// Nothing; the conv has a bias (mmcv's `bias="auto"` without a norm).
    Bias,
}

#[derive(Clone, Debug)]
enum Conv {
    Dense(Conv2d),
    Depthwise(DepthwiseConv2d),
}

/// mmcv's `ConvModule` (and AttaNet's `ConvBNReLU`): a square conv (padding `k / 2`), then
/// what `After` says; weight at `{vb}.conv.weight`, BatchNorm at `{vb}.bn.*`.
#[derive(Clone, Debug)]
pub(crate) struct Unit {
    conv: Conv,
    bn: Option<BatchNorm>,
    relu: bool,
}

impl Unit {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        groups: Groups,
        after: After,
        init: WeightInit,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::named(cin, cout, k, stride, groups, after, init, vb.pp("conv"), vb.pp("bn"))
    }

    /// [`Unit::new`] with the conv's weight under `cvb` and the BatchNorm under `bn_vb`
    /// (TopFormer's `Conv2d_BN` names them `c` and `bn`).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn named(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        groups: Groups,
        after: After,
        init: WeightInit,
        cvb: VarBuilder,
        bn_vb: VarBuilder,
    ) -> Result<Self> {
        let p = ConvParams { stride, padding: k / 2, dilation: 1 };
        Self::with_params(cin, cout, k, p, groups, after, init, cvb, bn_vb)
    }

    /// [`Unit::named`] with any stride, padding and dilation (mmcv's dilated `ConvModule`s).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn with_params(
        cin: usize,
        cout: usize,
        k: usize,
        p: ConvParams,
        groups: Groups,
        after: After,
        init: WeightInit,
        cvb: VarBuilder,
        bn_vb: VarBuilder,
    ) -> Result<Self> {
        let conv = match groups {
            Groups::Dense => Conv::Dense(Conv2d::new(cin, cout, k, p, after == After::Bias, init, cvb)?),
            Groups::Depthwise(m) => {
                debug_assert!(after != After::Bias && cout == m * cin);
                Conv::Depthwise(DepthwiseConv2d::with_multiplier(cin, m, k, p, init, cvb)?)
            }
        };
        let bn = if after == After::Bias { None } else { Some(batch_norm(cout, bn_vb)?) };
        Ok(Unit { conv, bn, relu: after == After::BnRelu })
    }

    /// (B, Cin, H, W) → (B, Cout, Ho, Wo); `train` selects BatchNorm's batch statistics.
    pub(crate) fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let y = match &self.conv {
            Conv::Dense(c) => c.forward(x)?,
            Conv::Depthwise(c) => c.forward(x)?,
        };
        match (&self.bn, self.relu) {
            (Some(bn), true) => bn.forward_relu_t(&y, train),
            (Some(bn), false) => bn.forward_t(&y, train),
            (None, _) => Ok(y),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn ramp(shape: (usize, usize, usize, usize), dev: &Device) -> Result<Tensor> {
        let n = shape.0 * shape.1 * shape.2 * shape.3;
        Tensor::arange(0.0f64, n as f64, dev)?.affine(0.1, -1.0)?.reshape(shape)
    }

    /// A 3×3 depthwise conv at dilation 12 (padding 12) on a 4×6 map: every off-centre tap
    /// reads padding, so the output is the input times the centre weight, and the gradient of
    /// its sum is the centre weight everywhere (by hand).
    #[test]
    fn depthwise_dilation_wider_than_map() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&ramp((2, 3, 4, 6), &dev)?)?;
        let weight = Tensor::arange(1.0f64, 28.0, &dev)?.reshape((3, 1, 3, 3))?;
        let centre = weight.narrow(2, 1, 1)?.narrow(3, 1, 1)?.reshape((1, 3, 1, 1))?; // 5, 14, 23
        let conv = DepthwiseConv2d { weight, params: ConvParams { stride: 1, padding: 12, dilation: 12 } };
        let y = conv.forward(x.as_tensor())?;
        assert_eq!(y.dims(), &[2, 3, 4, 6]);
        let want = x.as_tensor().broadcast_mul(&centre)?;
        assert_eq!((y - &want)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()?, 0.0);
        let g = conv.forward(x.as_tensor())?.sum_all()?.backward()?;
        let gx = g.get(x.as_tensor()).expect("input gradient");
        let ones = Tensor::ones((2, 3, 4, 6), DType::F64, &dev)?.broadcast_mul(&centre)?;
        assert_eq!((gx - ones)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()?, 0.0);
        Ok(())
    }

    /// A dense 3×3 conv at dilation 2 (padding 2) on a 3×2 map (layer4's geometry on a tiny
    /// input), ones as input and weight, 2 channels. Columns: only the middle tap column is
    /// inside the 2 wide map. Rows: output row 0 reads rows {0, 2}, row 1 reads {1}, row 2
    /// reads {0, 2}; so the outputs are 2·2, 2·1, 2·2, and the gradient of their sum at input
    /// row r is the number of output rows that read it: 2, 1, 2.
    #[test]
    fn dense_dilation_wider_than_map() -> Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::ones((1, 2, 3, 2), DType::F64, &dev)?)?;
        let weight = Tensor::ones((1, 2, 3, 3), DType::F64, &dev)?;
        let conv = Conv2d { weight, bias: None, params: ConvParams { stride: 1, padding: 2, dilation: 2 } };
        let y = conv.forward(x.as_tensor())?;
        // Row 0 reads rows 0, 2; row 1 reads row 1; row 2 reads rows 0, 2. Two channels.
        assert_eq!(y.flatten_all()?.to_vec1::<f64>()?, vec![4.0, 4.0, 2.0, 2.0, 4.0, 4.0]);
        let g = conv.forward(x.as_tensor())?.sum_all()?.backward()?;
        // d sum / d x[r, c] = number of outputs that read (r, c): rows 0, 2 are read by 2
        // output rows, row 1 by 1; each column only by its own output column.
        let gx = g.get(x.as_tensor()).expect("input gradient").flatten_all()?.to_vec1::<f64>()?;
        assert_eq!(gx, vec![2.0, 2.0, 1.0, 1.0, 2.0, 2.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0]);
        Ok(())
    }
}
