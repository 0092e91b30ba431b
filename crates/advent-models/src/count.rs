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

use crate::attanet::{AttaNetConfig, ATTANET_CHANNELS, AUX_OUT_CHANNELS, STRIP_KEY_CHANNELS};
use crate::baseg::{BaSegConfig, BASEG_EMBED, BASEG_HEAD_CHANNELS};
use crate::bisenetv2::{BiSeNetV2Config, AUX_CHANNELS, EXPANSION, HEAD_CHANNELS};
use crate::deeplab::{DeepLabV3PlusConfig, ATROUS_RATES};
use crate::hrda::{slide_boxes, HrdaConfig, HRDA_DILATIONS, HRDA_EMBED};
use crate::mit::{MitConfig, MIT_HEADS, MIT_MLP_RATIO, MIT_SR_RATIOS};
use crate::resnet::ResNetConfig;
use crate::seaformer::{SeaFormerConfig, SEAFORMER_ATTN_RATIO, SEAFORMER_POS_LEN};
use crate::segnet::SegNetConfig;
use crate::topformer::{TopFormerConfig, TOPFORMER_ATTN_RATIO, TOPFORMER_DEPTH, TOPFORMER_HEADS, TOPFORMER_MLP_RATIO};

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

    /// Adds TopFormer's and SeaFormer's inverted residual blocks (input, hidden, output
    /// channels, kernel, stride) from an `(h, w)` input; returns the output size.
    fn inverted_residuals(&mut self, blocks: &[crate::MbBlock], mut cur: (usize, usize)) -> (usize, usize) {
        let one = ConvParams::default();
        for &(cin, hidden, cout, k, stride) in blocks {
            if hidden != cin {
                self.conv_bn(cin, hidden, 1, one, cur);
            }
            cur = self.conv(hidden, hidden, k, hidden, false, ConvParams { stride, padding: k / 2, dilation: 1 }, cur);
            self.bn(hidden);
            self.conv_bn(hidden, cout, 1, one, cur);
        }
        cur
    }

    /// Adds a transformer block's MLP (1×1 conv-BN, depthwise 3×3 with bias, 1×1 conv-BN) on
    /// an `(h, w)` map.
    fn mlp(&mut self, dim: usize, hidden: usize, hw: (usize, usize)) {
        let one = ConvParams::default();
        self.conv_bn(dim, hidden, 1, one, hw);
        self.conv(hidden, hidden, 3, hidden, true, ConvParams { stride: 1, padding: 1, dilation: 1 }, hw);
        self.conv_bn(hidden, dim, 1, one, hw);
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
    stages_walk(&mut c, cfg, stem, cur, &mut sizes);
    (c, sizes)
}

/// Adds the stages `layer1..layer4` of `cfg` after a stem of `cin` channels whose pooled output
/// is `cur`, writing their output sizes into `sizes[2..6]`.
fn stages_walk(
    c: &mut Counts,
    cfg: &ResNetConfig,
    cin: usize,
    mut cur: (usize, usize),
    sizes: &mut [(usize, usize); 6],
) {
    for block in cfg.blocks_from(cin) {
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
}

/// The encoder's counts and the sizes of BASeg's feature maps (input, stem, layer1..layer4)
/// on an `(h, w)` input: the deep stem and the ceil-mode pool, then ResNet-101's stages.
fn baseg_encoder(cfg: &BaSegConfig, hw: (usize, usize)) -> (Counts, [(usize, usize); 6]) {
    let (mut c, mut sizes) = (Counts::default(), [hw; 6]);
    let [s1, s2, s3] = cfg.stem();
    let k3 = |stride| ConvParams { stride, padding: 1, dilation: 1 };
    let mut cur = c.conv_bn(cfg.in_channels, s1, 3, k3(2), hw);
    cur = c.conv_bn(s1, s2, 3, k3(1), cur);
    cur = c.conv_bn(s2, s3, 3, k3(1), cur);
    sizes[1] = cur;
    // The 3×3/s2/p1 max pool in ceil mode (0 where it does not fit).
    let pooled = |n| advent_nn::pool::ceil_out_len(n, 3, 2, 1).unwrap_or(0);
    stages_walk(&mut c, &cfg.encoder(), s3, (pooled(cur.0), pooled(cur.1)), &mut sizes);
    (c, sizes)
}

/// Counts of BASeg's inference network (encoder, edge detection, edge and segmentation
/// outputs, context aggregation with its product; not the auxiliary output) on one `(h, w)`
/// image. Resizing, the sigmoids and the softmax cost nothing here, as in FlopCounterMode.
pub fn baseg(cfg: &BaSegConfig, hw: (usize, usize)) -> Counts {
    let (mut c, sizes) = baseg_encoder(cfg, hw);
    let enc = cfg.encoder();
    let ch = [0, 1, 2, 3].map(|i| enc.stage_channels(i));
    let k = cfg.num_classes;
    let (one, k3) = (ConvParams::default(), ConvParams { stride: 1, padding: 1, dilation: 1 });
    let s8 = sizes[3];
    // edge_detect: edge_conv1..4, cann_conv1..3, edge_fuse1..3, fuse.
    for (i, &cin) in ch.iter().enumerate() {
        c.conv(cin, if i == 3 { k } else { 1 }, 1, 1, true, one, s8);
        c.bn(if i == 3 { k } else { 1 });
    }
    for &mid in &ch[..3] {
        c.conv(1, mid, 3, 1, true, k3, s8);
        c.bn(mid);
        c.conv(mid, 1, 3, 1, true, k3, s8);
        c.bn(1);
        for _ in 0..3 {
            c.conv_bn(1, 1, 1, one, s8);
        }
    }
    c.conv(4 * k, k, 1, 1, true, one, s8);
    c.bn(k);
    // edge_sege
    c.conv_bn(k, 1, 3, k3, s8);
    c.conv(1, 1, 1, 1, true, one, s8);
    // cont_aggreg: a, k, v on the map, m on the pooled vector, and V·k.
    let mid = cfg.scaled(BASEG_EMBED);
    c.conv(ch[3], 1, 1, 1, true, one, s8);
    c.conv(k, 1, 1, 1, true, one, s8);
    c.conv(ch[3], mid, 1, 1, true, one, s8);
    c.conv(mid, ch[3], 1, 1, true, one, (1, 1));
    c.flops += 2 * (mid * s8.0 * s8.1) as u64;
    // conv_sege
    c += baseg_head(ch[3], cfg.scaled(BASEG_HEAD_CHANNELS), k, sizes[5]);
    c
}

/// Counts of BASeg's auxiliary output on layer3 (training only) on one `(h, w)` image.
pub fn baseg_aux(cfg: &BaSegConfig, hw: (usize, usize)) -> Counts {
    let (_, sizes) = baseg_encoder(cfg, hw);
    baseg_head(cfg.encoder().stage_channels(2), cfg.scaled(BASEG_HEAD_CHANNELS), cfg.num_classes, sizes[4])
}

/// BASeg's output head: 3×3 conv-BN `cin → mid`, 1×1 with bias to the classes.
fn baseg_head(cin: usize, mid: usize, classes: usize, hw: (usize, usize)) -> Counts {
    let mut c = Counts::default();
    c.conv_bn(cin, mid, 3, ConvParams { stride: 1, padding: 1, dilation: 1 }, hw);
    c.conv(mid, classes, 1, 1, true, ConvParams::default(), hw);
    c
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

/// Counts of BiSeNetV2's inference network (backbone and main head, not the auxiliary heads)
/// on one `(h, w)` image (`h`, `w` multiples of 32). The stride-2 convs (padding 1) and the
/// 3×3/2/1 pools round odd sizes up, as PyTorch's do.
pub fn bisenetv2(cfg: &BiSeNetV2Config, hw: (usize, usize)) -> Counts {
    let mut c = Counts::default();
    let k3 = |stride| ConvParams { stride, padding: 1, dilation: 1 };
    let one = ConvParams::default();
    // The detail branch.
    let (mut cur, mut cin) = (hw, cfg.in_channels);
    for (i, &ch) in cfg.detail().iter().enumerate() {
        for j in 0..if i == 0 { 2 } else { 3 } {
            cur = c.conv_bn(if j == 0 { cin } else { ch }, ch, 3, k3(if j == 0 { 2 } else { 1 }), cur);
        }
        cin = ch;
    }
    let detail = cur;
    // The stem.
    let (s, mid) = (cfg.semantic(), cfg.stem_mid());
    let first = c.conv_bn(cfg.in_channels, s[0], 3, k3(2), hw);
    c.conv_bn(s[0], mid, 1, one, first);
    let mut cur = c.conv_bn(mid, s[0], 3, k3(2), first);
    cur = c.conv_bn(2 * s[0], s[0], 3, k3(1), cur);
    // Gather-and-expansion layers.
    for (cin, cout, stride) in cfg.ge_layers().into_iter().flatten() {
        let input = cur;
        let m = cin * EXPANSION;
        cur = c.conv_bn(cin, cin, 3, k3(1), cur);
        cur = c.conv(cin, m, 3, cin, false, k3(stride), cur);
        c.bn(m);
        if stride != 1 {
            cur = c.conv(m, m, 3, m, false, k3(1), cur);
            c.bn(m);
            let down = c.conv(cin, cin, 3, cin, false, k3(stride), input);
            c.bn(cin);
            c.conv_bn(cin, cout, 1, one, down);
        }
        cur = c.conv_bn(m, cout, 1, one, cur);
    }
    // The context embedding: BatchNorm and a 1×1 on the pooled map, then a 3×3.
    let ch = s[3];
    c.bn(ch);
    c.conv_bn(ch, ch, 1, one, (1, 1));
    let semantic = c.conv_bn(ch, ch, 3, k3(1), cur);
    // The aggregation: two depthwise-separable convs (pointwise with bias), three 3×3.
    for at in [detail, semantic] {
        let hw = c.conv(ch, ch, 3, ch, false, k3(1), at);
        c.bn(ch);
        c.conv(ch, ch, 1, 1, true, one, hw);
    }
    c.conv_bn(ch, ch, 3, k3(2), detail);
    c.conv_bn(ch, ch, 3, k3(1), semantic);
    c.conv_bn(ch, ch, 3, k3(1), detail);
    c += fcn_head(ch, cfg.scaled(HEAD_CHANNELS), 1, cfg.num_classes, detail);
    c
}

/// Counts of TopFormer on one `(h, w)` image: the token pyramid, the four attention blocks on
/// the 1/64 grid with their two products each as `FlopCounterMode` counts them (2·heads·n²·d
/// for q·kᵀ and 2·heads·n²·dv for attention·v, n the grid's cells), the injections and the
/// head. Pooling,
/// ReLU6, h_sigmoid and resizing cost nothing.
pub fn topformer(cfg: &TopFormerConfig, hw: (usize, usize)) -> Counts {
    let mut c = Counts::default();
    let one = ConvParams::default();
    let stem = c.conv_bn(
        cfg.in_channels,
        cfg.scaled(crate::TOPFORMER_STEM),
        3,
        ConvParams { stride: 2, padding: 1, dilation: 1 },
        hw,
    );
    c.inverted_residuals(&cfg.blocks(), stem);
    let (dim, kd) = (cfg.token_channels(), cfg.key_dim());
    let (heads, dv) = (TOPFORMER_HEADS, TOPFORMER_ATTN_RATIO * kd);
    let grid = cfg.token_grid(hw);
    let n = (grid.0 * grid.1) as u64;
    for _ in 0..TOPFORMER_DEPTH {
        c.conv_bn(dim, heads * kd, 1, one, grid);
        c.conv_bn(dim, heads * kd, 1, one, grid);
        c.conv_bn(dim, heads * dv, 1, one, grid);
        c.flops += 2 * heads as u64 * n * n * (kd + dv) as u64;
        c.conv_bn(heads * dv, dim, 1, one, grid);
        c.mlp(dim, TOPFORMER_MLP_RATIO * dim, grid);
    }
    let head = cfg.scaled(cfg.head_channels);
    let (taps, sizes) = (cfg.tap_channels(), cfg.tap_sizes(hw));
    for i in 1..4 {
        // The local embedding on the tap; the two global ones on the tokens' grid.
        c.conv_bn(taps[i], head, 1, one, sizes[i]);
        c.conv_bn(taps[i], head, 1, one, grid);
        c.conv_bn(taps[i], head, 1, one, grid);
    }
    c.conv_bn(head, head, 1, one, sizes[1]);
    c.conv(head, cfg.num_classes, 1, 1, true, one, sizes[1]);
    c
}

/// Counts of SeaFormer on one `(h, w)` image: the stages, the two transformer stages (the
/// squeeze-enhanced axial attention's products as `FlopCounterMode` counts them,
/// 2·heads·n²·(key + dv) along each axis of length n, its positional embeddings as
/// parameters) and the light head. Means, pooling, resizing and the gates cost nothing.
pub fn seaformer(cfg: &SeaFormerConfig, hw: (usize, usize)) -> Counts {
    let mut c = Counts::default();
    let one = ConvParams::default();
    let mut cur =
        c.conv_bn(cfg.in_channels, cfg.stem_channels(), 3, ConvParams { stride: 2, padding: 1, dilation: 1 }, hw);
    let (ch, sizes) = (cfg.stage_channels(), cfg.stage_sizes(hw));
    let (v, keys) = (cfg.variant, cfg.key_dims());
    for (i, stage) in cfg.stages().iter().enumerate() {
        cur = c.inverted_residuals(stage, cur);
        if i < 3 {
            continue;
        }
        let t = i - 3;
        let (dim, kd, heads) = (ch[i], keys[t], v.heads());
        let (nh_kd, dv) = (heads * kd, SEAFORMER_ATTN_RATIO * kd);
        let dh = heads * dv;
        let (h, w) = sizes[i];
        for _ in 0..v.depths()[t] {
            c.conv_bn(dim, nh_kd, 1, one, cur);
            c.conv_bn(dim, nh_kd, 1, one, cur);
            c.conv_bn(dim, dh, 1, one, cur);
            let qkv = 2 * nh_kd + dh;
            c.conv(qkv, qkv, 3, qkv, false, ConvParams { stride: 1, padding: 1, dilation: 1 }, cur);
            c.bn(qkv);
            c.conv_bn(qkv, dim, 1, one, cur);
            c.params += 4 * (nh_kd * SEAFORMER_POS_LEN) as u64;
            for n in [h, w] {
                c.flops += 2 * (heads * n * n * (kd + dv)) as u64;
            }
            c.conv_bn(dh, dh, 1, one, (h, 1));
            c.conv_bn(dh, dh, 1, one, (1, w));
            c.conv_bn(dh, dim, 1, one, cur);
            c.mlp(dim, v.mlp_ratios()[t] * dim, cur);
        }
    }
    let (embed, head) = cfg.head_widths();
    let s8 = sizes[1];
    c.conv_bn(ch[1], embed[0], 1, one, s8);
    c.conv_bn(ch[3], embed[0], 1, one, sizes[3]);
    c.conv_bn(embed[0], embed[1], 1, one, s8);
    c.conv_bn(ch[4], embed[1], 1, one, sizes[4]);
    c.conv(head, head, 1, head, false, one, s8);
    c.bn(head);
    c.conv(head, cfg.num_classes, 1, 1, true, one, s8);
    c
}

/// Counts of the Mix Transformer on one `(h, w)` image: the patch embeddings' convs, every
/// Linear as `FlopCounterMode` counts it (2·N·Cin·Cout on N tokens; written here as a 1×1 conv
/// on a 1×N map, which counts the same), the spatial reductions, the depthwise convs, and the
/// attention's two products, 2·heads·N·M·d each for N queries and M keys; LayerNorms have 2·C
/// parameters and, like GELU and the softmax, no FLOPs.
pub fn mit(cfg: &MitConfig, hw: (usize, usize)) -> Counts {
    let mut c = Counts::default();
    let one = ConvParams::default();
    let (dims, sizes, keys) = (cfg.dims(), cfg.stage_sizes(hw), cfg.key_sizes(hw));
    let mut cin = cfg.in_channels;
    for s in 0..4 {
        let (dim, (h, w)) = (dims[s], sizes[s]);
        let (k, stride) = if s == 0 { (7, 4) } else { (3, 2) };
        let input = if s == 0 { hw } else { sizes[s - 1] };
        c.conv(cin, dim, k, 1, true, ConvParams { stride, padding: k / 2, dilation: 1 }, input);
        c.params += 2 * dim as u64;
        let (n, m) = (h * w, keys[s].0 * keys[s].1);
        let (r, hidden) = (MIT_SR_RATIOS[s], MIT_MLP_RATIO * dim);
        for _ in 0..cfg.depths()[s] {
            c.params += 4 * dim as u64; // norm1, norm2
            c.conv(dim, dim, 1, 1, true, one, (1, n)); // q
            if r > 1 {
                c.conv(dim, dim, r, 1, true, ConvParams { stride: r, padding: 0, dilation: 1 }, (h, w));
                c.params += 2 * dim as u64;
            }
            c.conv(dim, 2 * dim, 1, 1, true, one, (1, m)); // kv
            let d = dim / MIT_HEADS[s];
            c.flops += 2 * 2 * (MIT_HEADS[s] * n * m * d) as u64;
            c.conv(dim, dim, 1, 1, true, one, (1, n)); // proj
            c.conv(dim, hidden, 1, 1, true, one, (1, n)); // fc1
            c.conv(hidden, hidden, 3, hidden, true, ConvParams { stride: 1, padding: 1, dilation: 1 }, (h, w));
            c.conv(hidden, dim, 1, 1, true, one, (1, n)); // fc2
        }
        c.params += 2 * dim as u64; // norm{s}
        cin = dim;
    }
    c
}

/// Counts of HRDA's inference on one `(h, w)` image, as [`crate::Hrda::forward_eval`] runs it:
/// the encoder, the DAFormer head and the scale attention on the image at half size, then the
/// encoder and head on each sliding detail crop (half of each side, [`slide_boxes`]); the
/// parameters once. Resizes and the averaging cost nothing here, as in FlopCounterMode.
pub fn hrda(cfg: &HrdaConfig, (h, w): (usize, usize)) -> Counts {
    let half = (h / 2, w / 2);
    let (encoder, sizes) = match (cfg.mit(), cfg.resnet()) {
        (Some(m), _) => (mit(&m, half), m.stage_sizes(half)),
        (_, Some(r)) => {
            let s = resnet_feature_sizes(&r, half);
            (resnet(&r, half), [s[2], s[3], s[4], s[5]])
        }
        (None, None) => unreachable!("an encoder is MiT or ResNet"),
    };
    let head = daformer_head(cfg, true, &sizes);
    let crops = slide_boxes((h, w)).len() as u64;
    let params = encoder.params + head.params + daformer_head(cfg, false, &sizes).params;
    let flops = (encoder.flops + head.flops) * (1 + crops) + daformer_head(cfg, false, &sizes).flops;
    Counts { params, flops }
}

/// Counts of a DAFormer head on the four maps of `sizes`: with `aspp` its depthwise-separable
/// ASPP fusion, else the scale attention's 1×1 conv.
fn daformer_head(cfg: &HrdaConfig, aspp: bool, sizes: &[(usize, usize); 4]) -> Counts {
    let mut c = Counts::default();
    let e = cfg.scaled(HRDA_EMBED);
    let one = ConvParams::default();
    for (&cin, &(hh, ww)) in cfg.encoder_channels().iter().zip(sizes) {
        c.conv(cin, e, 1, 1, true, one, (1, hh * ww));
    }
    let s0 = sizes[0];
    if aspp {
        for &d in &HRDA_DILATIONS {
            if d == 1 {
                c.conv_bn(4 * e, e, 1, one, s0);
            } else {
                c.conv(4 * e, 4 * e, 3, 4 * e, false, ConvParams { stride: 1, padding: d, dilation: d }, s0);
                c.bn(4 * e);
                c.conv_bn(4 * e, e, 1, one, s0);
            }
        }
        c.conv_bn(HRDA_DILATIONS.len() * e, e, 3, ConvParams { stride: 1, padding: 1, dilation: 1 }, s0);
    } else {
        c.conv_bn(4 * e, e, 1, one, s0);
    }
    c.conv(e, cfg.num_classes, 1, 1, true, one, s0);
    c
}

/// Counts of AttaNet's inference network (encoder, fusion, strip attention and the main
/// output) on one `(h, w)` image (`h`, `w` multiples of 32). The strip attention's two batched
/// products count as `FlopCounterMode` counts them: 2·W·K·HW for q·k and 2·C·W·HW for
/// v·attention at the 1/16 map.
pub fn attanet(cfg: &AttaNetConfig, hw: (usize, usize)) -> Counts {
    let enc = cfg.encoder();
    let (mut c, sizes) = resnet_walk(&enc, hw);
    let ch = enc.out_channels();
    let (m, key) = (cfg.scaled(ATTANET_CHANNELS), cfg.scaled(STRIP_KEY_CHANNELS));
    let (s16, s32) = (sizes[4], sizes[5]);
    let k3 = ConvParams { stride: 1, padding: 1, dilation: 1 };
    let one = ConvParams::default();
    c.conv_bn(ch[4], m, 3, k3, s16); // conv_head16
    c.conv_bn(m + ch[5], m, 1, one, s16); // afm.conv
    c.conv_bn(m, m, 1, one, (1, 1)); // afm.conv_atten, bn_atten
    c.conv_bn(ch[5], m, 3, k3, s32); // conv_head32
    c.conv_bn(m, m, 3, k3, s16); // conv_head1
    c.conv_bn(m, key, 1, one, s16);
    c.conv_bn(m, key, 1, one, s16);
    c.conv_bn(m, m, 1, one, s16);
    let (w, hw16) = (s16.1 as u64, (s16.0 * s16.1) as u64);
    c.flops += 2 * w * key as u64 * hw16 + 2 * m as u64 * w * hw16;
    let s8 = sizes[3];
    c.conv_bn(m, m, 3, k3, s8); // conv_head2
    c += attanet_output(m, m, cfg.num_classes, s8);
    c
}

/// Counts of AttaNet's two auxiliary outputs (training only) on one `(h, w)` image.
pub fn attanet_aux(cfg: &AttaNetConfig, hw: (usize, usize)) -> Counts {
    let enc = cfg.encoder();
    let sizes = resnet_feature_sizes(&enc, hw);
    let (m, aux) = (cfg.scaled(ATTANET_CHANNELS), cfg.scaled(AUX_OUT_CHANNELS));
    attanet_output(m, aux, cfg.num_classes, sizes[4])
        + attanet_output(enc.out_channels()[3], aux, cfg.num_classes, sizes[3])
}

/// AttaNet's `AttaNetOutput`: 3×3 conv-BN(-ReLU) `cin → mid`, 1×1 without bias to the
/// classes, on a `(h, w)` map.
fn attanet_output(cin: usize, mid: usize, classes: usize, hw: (usize, usize)) -> Counts {
    let mut c = Counts::default();
    c.conv_bn(cin, mid, 3, ConvParams { stride: 1, padding: 1, dilation: 1 }, hw);
    c.conv(mid, classes, 1, 1, false, ConvParams::default(), hw);
    c
}

/// Counts of BiSeNetV2's four auxiliary heads (training only) on one `(h, w)` image.
pub fn bisenetv2_aux(cfg: &BiSeNetV2Config, (h, w): (usize, usize)) -> Counts {
    let s = cfg.semantic();
    let mut c = Counts::default();
    for i in 0..4 {
        let stride = 4 << i;
        let at = (h.div_ceil(stride), w.div_ceil(stride));
        c += fcn_head(s[i], cfg.scaled(AUX_CHANNELS[i]), 2, cfg.num_classes, at);
    }
    c
}

/// mmseg's `FCNHead`: `n` 3×3 conv-BN(-ReLU) units `cin → mid → mid`, a 1×1 classifier with
/// bias, on a `(h, w)` map.
fn fcn_head(cin: usize, mid: usize, n: usize, classes: usize, hw: (usize, usize)) -> Counts {
    let mut c = Counts::default();
    let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
    for i in 0..n {
        c.conv_bn(if i == 0 { cin } else { mid }, mid, 3, p, hw);
    }
    c.conv(mid, classes, 1, 1, true, ConvParams::default(), hw);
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

impl MitConfig {
    /// [`mit`] of this configuration.
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        mit(self, hw)
    }
}

impl SeaFormerConfig {
    /// [`seaformer`] of this configuration.
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        seaformer(self, hw)
    }
}

impl TopFormerConfig {
    /// [`topformer`] of this configuration.
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        topformer(self, hw)
    }
}

impl AttaNetConfig {
    /// [`attanet`] of this configuration (the inference network).
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        attanet(self, hw)
    }
}

impl BiSeNetV2Config {
    /// [`bisenetv2`] of this configuration (the inference network).
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        bisenetv2(self, hw)
    }
}

impl DeepLabV3PlusConfig {
    /// [`deeplab_v3_plus`] of this configuration.
    pub fn counts(&self, hw: (usize, usize)) -> Counts {
        deeplab_v3_plus(self, hw)
    }
}
