//! Parameter and FLOP counts against independent figures: torchvision's published ResNet
//! sizes (its model docs: ResNet-18 11,689,512 parameters and 1.81 G multiply-adds at 224²,
//! ResNet-34 21,797,672 and 3.66 G, ResNet-50 25,557,032 and 4.09 G; the `fc` layer,
//! 512·1000 + 1000 or 2048·1000 + 1000 parameters, is not in the encoder), SPEC.md §4's
//! 12.33 M / 4.59 GFLOPs for DeepLabv3+ ResNet-18 at 3×128×256 with 23 classes, the exact
//! figures `torch.utils.flop_counter` and `model.parameters()` gave for smp's models (the
//! parity fixture's metadata, written by data-fixtures/make_deeplab_parity.py), hand formulas
//! for scaled widths, and the parameters of the built model's VarMap.

mod common;

use advent_models::{count, Backbone, DeepLabV3Plus, ResNet, ResNetConfig};
use advent_testkit::trainable_params;
use candle_core::{DType, Device, Result};
use candle_nn::{VarBuilder, VarMap};
use common::deeplab;

fn rel_err(got: u64, want: f64) -> f64 {
    (got as f64 - want).abs() / want
}

#[test]
fn resnet_params_match_torchvision_without_fc() {
    for (bb, with_fc, fc_in) in [
        (Backbone::ResNet18, 11_689_512, 512),
        (Backbone::ResNet34, 21_797_672, 512),
        (Backbone::ResNet50, 25_557_032, 2048),
        (Backbone::ResNet101, 44_549_160, 2048),
    ] {
        let got = count::resnet(&ResNetConfig::new(bb), (224, 224)).params;
        assert_eq!(got, with_fc - (fc_in * 1000 + 1000), "{bb:?}");
    }
}

/// torchvision's GFLOPS column counts multiply-adds (fc included, 0.5–2 M of them, well
/// inside the 1% asked here).
#[test]
fn resnet_flops_match_torchvision_at_224() {
    let table = [
        (Backbone::ResNet18, 1.81),
        (Backbone::ResNet34, 3.66),
        (Backbone::ResNet50, 4.09),
        (Backbone::ResNet101, 7.80),
    ];
    for (bb, gmacs) in table {
        let got = count::resnet(&ResNetConfig::new(bb), (224, 224)).flops;
        assert!(rel_err(got, 2.0 * gmacs * 1e9) < 0.01, "{bb:?}: {got}");
    }
}

/// SPEC.md §4: 12.33 M parameters and 4.59 GFLOPs (±2%); exactly 12,334,951 by hand:
/// encoder 11,176,512; ASPP 1×1 131,584, three separable branches 3 × 136,192, pooling
/// 131,584, projection 328,192; aspp.1 + BN 68,352; block1 3,168; block2 81,072; head
/// 256·23 + 23 = 5,911.
#[test]
fn deeplab_resnet18_matches_spec() {
    let c = deeplab(Backbone::ResNet18, 3, 23, 1.0).counts((128, 256));
    let hand = 11_176_512 + 131_584 + 3 * 136_192 + 131_584 + 328_192 + 68_352 + 3_168 + 81_072 + 5_911;
    assert_eq!(c.params, hand);
    assert!(rel_err(c.params, 12.33e6) < 0.02, "{}", c.params);
    assert!(rel_err(c.flops, 4.59e9) < 0.02, "{}", c.flops);
}

/// The exact numbers torch 2.15 / smp 0.6.0 gave (FlopCounterMode, `parameters()`).
#[test]
fn deeplab_counts_match_torch_flop_counter() {
    let table = [
        (Backbone::ResNet18, 3, 23, (128, 256), 12_334_951, 4_585_291_776u64),
        (Backbone::ResNet18, 3, 5, (64, 96), 12_330_325, 856_416_256),
        (Backbone::ResNet34, 9, 5, (64, 96), 22_457_301, 1_537_073_152),
        (Backbone::ResNet50, 3, 23, (128, 256), 26_683_239, 9_164_292_096),
        (Backbone::ResNet101, 3, 23, (128, 256), 45_675_367, 14_012_907_520),
    ];
    for (bb, cin, classes, hw, params, flops) in table {
        let c = deeplab(bb, cin, classes, 1.0).counts(hw);
        assert_eq!((c.params, c.flops), (params, flops), "{bb:?} {cin} {classes} {hw:?}");
    }
}

/// A closed form for BasicBlock encoders with channels s (stem) and p₁..p₄: stem 49·cin·s + 2s;
/// a block cin→p has 9·cin·p + 9·p² + 4p, plus cin·p + 2p with a downsample.
fn basic_params(cin: u64, s: u64, p: [u64; 4], blocks: [u64; 4]) -> u64 {
    let mut total = 49 * cin * s + 2 * s;
    let mut prev = s;
    for (l, (&pl, &n)) in p.iter().zip(&blocks).enumerate() {
        total += 9 * prev * pl + 9 * pl * pl + 4 * pl;
        if l > 0 {
            total += prev * pl + 2 * pl;
        }
        total += (n - 1) * (18 * pl * pl + 4 * pl);
        prev = pl;
    }
    total
}

#[test]
fn scaled_widths_match_hand_formula() {
    // width 0.25: 16, 16, 32, 64, 128; width 0.1: 6, 6, 13, 26, 51 (12.8 → 13, 25.6 → 26,
    // 51.2 → 51).
    let cases = [(0.25, 3, [16, 16, 32, 64, 128]), (0.1, 9, [6, 6, 13, 26, 51])];
    for (width, cin, [s, p1, p2, p3, p4]) in cases {
        let cfg = ResNetConfig { in_channels: cin, width, ..ResNetConfig::new(Backbone::ResNet18) };
        let want = basic_params(cin as u64, s, [p1, p2, p3, p4], [2, 2, 2, 2]);
        assert_eq!(count::resnet(&cfg, (64, 64)).params, want, "width {width}");
    }
}

/// The count walks the same structure the constructors build: its parameters equal the
/// built VarMap's trainable ones for every backbone, several widths and input channels.
#[test]
fn counts_match_built_models() -> Result<()> {
    let dev = Device::Cpu;
    for (bb, cin, classes, width) in [
        (Backbone::ResNet18, 3, 5, 0.125),
        (Backbone::ResNet34, 9, 7, 0.25),
        (Backbone::ResNet50, 3, 23, 0.125),
        (Backbone::ResNet50, 1, 2, 0.1),
    ] {
        let cfg = deeplab(bb, cin, classes, width);
        let vm = VarMap::new();
        DeepLabV3Plus::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
        assert_eq!(cfg.counts((64, 64)).params, trainable_params(&vm), "{cfg:?}");
        let enc = cfg.encoder();
        let vm = VarMap::new();
        ResNet::new(&enc, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
        assert_eq!(enc.counts((64, 64)).params, trainable_params(&vm), "{enc:?}");
    }
    Ok(())
}

/// FLOPs scale with the pixel count (every map is a fixed fraction of the input) and the
/// batch is not in them; dilation changes FLOPs (stride 16 keeps layer4 at 1/16) but not
/// parameters.
#[test]
fn flops_scale_with_pixels_and_dilation() {
    let cfg = deeplab(Backbone::ResNet18, 3, 23, 1.0);
    let (a, b) = (cfg.counts((64, 128)), cfg.counts((128, 256)));
    assert_eq!(a.params, b.params);
    // The ASPP pooling conv runs on a 1×1 map whatever the input: 2·512·256 FLOPs.
    let pool = 2 * 512 * 256;
    assert_eq!(4 * (a.flops - pool), b.flops - pool);
    let plain = ResNetConfig::new(Backbone::ResNet18);
    let os16 = ResNetConfig { output_stride: 16, ..plain.clone() };
    let (p, d) = (plain.counts((128, 256)), os16.counts((128, 256)));
    assert_eq!(p.params, d.params);
    // layer4 on a 4× larger map; its first conv (stride 2 before) and the downsample too.
    let l4: u64 = 2 * (9 * 256 * 512 + 9 * 512 * 512 * 3 + 256 * 512) * (4 * 8);
    assert_eq!(d.flops - p.flops, 3 * l4);
}
