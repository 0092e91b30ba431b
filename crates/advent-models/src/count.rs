//! Parameter and FLOP counts of a model configuration, computed from its structure (the
//! same block geometry the constructors build from, [`ResNetConfig::blocks`]) without
//! building or running a model, so they are instant at any size.
//!
//! Conventions, those of PyTorch: parameters are what `model.parameters()` yields (conv
//! weights and biases, BatchNorm weights and biases; not the running statistics, which are
//! buffers). FLOPs follow `torch.utils.flop_counter.FlopCounterMode`, which counts only
//! matrix products and convolutions, at 2 FLOPs per multiply-add: a conv costs
//! `2 · (Cin/groups) · k² · Cout · Ho · Wo` per image (its bias is not counted), and
//! BatchNorm, ReLU, pooling, concatenation, dropout and interpolation cost nothing. Counts are
//! for one image; multiply by the batch size.

use advent_nn::conv::ConvParams;

use crate::deeplab::{DeepLabV3PlusConfig, ATROUS_RATES};
use crate::resnet::ResNetConfig;
use crate::segnet::SegNetConfig;

/// Parameters and FLOPs of a model on one image of a given size.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counts {
    /// Trainable parameters.
    pub params: u64,
    /// FLOPs of one forward pass on one image (2 per multiply-add).
    pub flops: u64,
}

impl std::ops::Add for Counts {
    type Output = Counts;

    /// The counts of two parts together.
    fn add(self, other: Counts) -> Counts {
        Counts { params: self.params + other.params, flops: self.flops + other.flops }
    }
}

impl std::ops::AddAssign for Counts {
    fn add_assign(&mut self, other: Counts) {
        *self = *self + other;
    }
}

impl Counts {
    /// Adds a conv of `cin → cout` channels, square kernel `k`, `groups`, optional bias, on a
    /// `(h, w)` input, and returns its output size.
    #[allow(clippy::too_many_arguments)]
    fn conv(
        &mut self,
        cin: usize,
        cout: usize,
        k: usize,
        groups: usize,
        bias: bool,
        p: ConvParams,
        (h, w): (usize, usize),
    ) -> (usize, usize) {
        let (ho, wo) = (out_len(h, k, p), out_len(w, k, p));
        let weights = (cin / groups * k * k * cout) as u64;
        self.params += weights + if bias { cout as u64 } else { 0 };
        self.flops += 2 * weights * (ho * wo) as u64;
        (ho, wo)
    }

    /// Adds a BatchNorm over `c` channels: 2·c parameters, no FLOPs.
    fn bn(&mut self, c: usize) {
        self.params += 2 * c as u64;
    }

    /// Adds a `conv` without bias followed by a BatchNorm.
    fn conv_bn(&mut self, cin: usize, cout: usize, k: usize, p: ConvParams, hw: (usize, usize)) -> (usize, usize) {
        let out = self.conv(cin, cout, k, 1, false, p, hw);
        self.bn(cout);
        out
    }

    /// Adds smp's `SeparableConv2d` (depthwise 3×3 at `dilation`, pointwise 1×1, no bias)
    /// followed by a BatchNorm.
    fn separable_bn(&mut self, cin: usize, cout: usize, dilation: usize, hw: (usize, usize)) -> (usize, usize) {
        let dw = ConvParams { stride: 1, padding: dilation, dilation };
        let hw = self.conv(cin, cin, 3, cin, false, dw, hw);
        self.conv_bn(cin, cout, 1, ConvParams::default(), hw)
    }
}

/// PyTorch's conv output length `floor((len + 2p − d·(k−1) − 1) / s) + 1` (0 where the kernel
/// does not fit).
fn out_len(len: usize, k: usize, p: ConvParams) -> usize {
    let span = p.dilation * (k - 1) + 1;
    (len + 2 * p.padding).checked_sub(span).map_or(0, |n| n / p.stride + 1)
}

/// The encoder's counts and the sizes of its six feature maps on an `(h, w)` input.
fn resnet_walk(cfg: &ResNetConfig, hw: (usize, usize)) -> (Counts, [(usize, usize); 6]) {
    let mut c = Counts::default();
    let mut sizes = [hw; 6];
    let stem = cfg.stem_channels();
    let mut cur = c.conv_bn(cfg.in_channels, stem, 7, ConvParams { stride: 2, padding: 3, dilation: 1 }, hw);
    sizes[1] = cur;
    // The 3×3/s2/p1 max pool: no FLOPs.
    let pool = ConvParams { stride: 2, padding: 1, dilation: 1 };
    cur = (out_len(cur.0, 3, pool), out_len(cur.1, 3, pool));
    for block in cfg.blocks() {
        let input = cur;
        for (name, cin, cout, k, p) in block.convs() {
            if name == "downsample.0" {
                c.conv_bn(cin, cout, k, p, input);
            } else {
                cur = c.conv_bn(cin, cout, k, p, cur);
            }
        }
        sizes[block.stage + 2] = cur;
    }
    (c, sizes)
}

/// The `(height, width)` of the six feature maps [`crate::ResNet::forward_features`] returns on
/// an `(h, w)` input (input, stem, layer1..layer4).
pub fn resnet_feature_sizes(cfg: &ResNetConfig, hw: (usize, usize)) -> [(usize, usize); 6] {
    resnet_walk(cfg, hw).1
}

/// Counts of a [`crate::ConvBnRelu`]: a `k×k` conv `cin → cout` without bias with `params`,
/// then BatchNorm (ReLU costs nothing), on a `(h, w)` input.
pub fn conv_bn(cin: usize, cout: usize, k: usize, params: ConvParams, hw: (usize, usize)) -> Counts {
    let mut c = Counts::default();
    c.conv_bn(cin, cout, k, params, hw);
    c
}

/// Counts of the ResNet encoder alone (no `fc`) on one `(h, w)` image.
pub fn resnet(cfg: &ResNetConfig, hw: (usize, usize)) -> Counts {
    resnet_walk(cfg, hw).0
}

/// Counts of SegNet on one `(h, w)` image: every conv 3×3 with bias (BatchNorm after all
/// but the classifier), the 2×2/2 pools halving the size (rounding down, as PyTorch does;
/// the unpools give each stage its size back).
pub fn segnet(cfg: &SegNetConfig, hw: (usize, usize)) -> Counts {
    let mut c = Counts::default();
    let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
    let mut sizes = Vec::with_capacity(5);
    let mut cur = hw;
    for s in 0..5 {
        for (cin, cout) in cfg.encoder_convs(s) {
            cur = c.conv(cin, cout, 3, 1, true, p, cur);
            c.bn(cout);
        }
        sizes.push(cur);
        cur = (cur.0 / 2, cur.1 / 2);
    }
    for s in (0..5).rev() {
        for (cin, cout) in cfg.decoder_convs(s) {
            c.conv(cin, cout, 3, 1, true, p, sizes[s]);
            c.bn(cout);
        }
    }
    c.conv(cfg.channels(0), cfg.num_classes, 3, 1, true, p, sizes[0]);
    c
}

/// Counts of DeepLabv3+ on one `(h, w)` image (`h`, `w` multiples of 16).
pub fn deeplab_v3_plus(cfg: &DeepLabV3PlusConfig, hw: (usize, usize)) -> Counts {
    let enc = cfg.encoder();
    let (mut c, sizes) = resnet_walk(&enc, hw);
    let ch = enc.out_channels();
    let (dc, hc) = (cfg.decoder_channels(), cfg.highres_channels());
    let one = ConvParams::default();
    let deep = sizes[5];
    // ASPP: 1×1 branch, three separable branches, the pooling branch on a 1×1 map, projection.
    c.conv_bn(ch[5], dc, 1, one, deep);
    for rate in ATROUS_RATES {
        c.separable_bn(ch[5], dc, rate, deep);
    }
    c.conv_bn(ch[5], dc, 1, one, (1, 1));
    c.conv_bn(5 * dc, dc, 1, one, deep);
    // decoder.aspp.1/2, then ×4 to the skip's size.
    c.separable_bn(dc, dc, 1, deep);
    let skip = sizes[2];
    c.conv_bn(ch[2], hc, 1, one, skip);
    let fused = c.separable_bn(hc + dc, dc, 1, (4 * deep.0, 4 * deep.1));
    c.conv(dc, cfg.num_classes, 1, 1, true, one, fused);
    c
}

impl ResNetConfig {
    /// [`resnet`] of this configuration.
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        resnet(self, hw)
    }
}

impl DeepLabV3PlusConfig {
    /// [`deeplab_v3_plus`] of this configuration.
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        deeplab_v3_plus(self, hw)
    }
}
