//! State_dict names and shapes against lists transcribed from the sources: torchvision's
//! `models/resnet.py` (`ResNet.__init__`, `_make_layer`, `BasicBlock`, `Bottleneck`) for the
//! encoder and segmentation_models.pytorch 0.6.0's `decoders/deeplabv3/decoder.py` and
//! `base/heads.py` for the rest. PyTorch's `num_batches_tracked` counters are not kept: the
//! expected lists leave them out (torchvision's resnet18 state_dict has 122 entries: 100 here,
//! 20 counters, `fc.weight` and `fc.bias`).

mod common;

use std::collections::BTreeMap;

use advent_models::{Backbone, DeepLabV3Plus, ResNet, ResNetConfig};
use advent_testkit::names_and_shapes;
use candle_core::{DType, Device, Result};
use candle_nn::{VarBuilder, VarMap};
use common::deeplab;

const BN: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

fn push_conv(out: &mut BTreeMap<String, Vec<usize>>, name: &str, shape: [usize; 4]) {
    out.insert(format!("{name}.weight"), shape.to_vec());
}

fn push_bn(out: &mut BTreeMap<String, Vec<usize>>, name: &str, c: usize) {
    for p in BN {
        out.insert(format!("{name}.{p}"), vec![c]);
    }
}

/// torchvision's ResNet-18/34 (BasicBlock) state_dict without fc and counters, transcribed:
/// `conv1` 7×7 3→64, `bn1`; `layer{1..4}` of [`n`] blocks with planes 64, 128, 256, 512,
/// each `conv1` 3×3, `bn1`, `conv2` 3×3, `bn2`, and in the first block of layers 2–4
/// `downsample.0` (1×1) and `downsample.1` (BN).
fn torchvision_basic(prefix: &str, blocks: [usize; 4], cin: usize) -> BTreeMap<String, Vec<usize>> {
    let mut m = BTreeMap::new();
    push_conv(&mut m, &format!("{prefix}conv1"), [64, cin, 7, 7]);
    push_bn(&mut m, &format!("{prefix}bn1"), 64);
    let mut inplanes = 64;
    for (l, &n) in blocks.iter().enumerate() {
        let planes = 64 << l;
        for b in 0..n {
            let p = format!("{prefix}layer{}.{b}", l + 1);
            push_conv(&mut m, &format!("{p}.conv1"), [planes, inplanes, 3, 3]);
            push_bn(&mut m, &format!("{p}.bn1"), planes);
            push_conv(&mut m, &format!("{p}.conv2"), [planes, planes, 3, 3]);
            push_bn(&mut m, &format!("{p}.bn2"), planes);
            if b == 0 && l > 0 {
                push_conv(&mut m, &format!("{p}.downsample.0"), [planes, inplanes, 1, 1]);
                push_bn(&mut m, &format!("{p}.downsample.1"), planes);
            }
            inplanes = planes;
        }
    }
    m
}

fn varmap_of(build: impl FnOnce(VarBuilder) -> Result<()>) -> Result<VarMap> {
    let varmap = VarMap::new();
    build(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
    Ok(varmap)
}

fn check_same(got: &BTreeMap<String, Vec<usize>>, want: &BTreeMap<String, Vec<usize>>) {
    let missing: Vec<_> = want.keys().filter(|k| !got.contains_key(*k)).collect();
    let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
    assert!(missing.is_empty() && extra.is_empty(), "missing {missing:?}, extra {extra:?}");
    for (k, s) in want {
        assert_eq!(&got[k], s, "shape of {k}");
    }
}

#[test]
fn resnet18_names_match_torchvision() -> Result<()> {
    let vm = varmap_of(|vb| ResNet::new(&ResNetConfig::new(Backbone::ResNet18), vb).map(drop))?;
    let got = names_and_shapes(&vm);
    let want = torchvision_basic("", [2, 2, 2, 2], 3);
    assert_eq!(want.len(), 100);
    check_same(&got, &want);
    Ok(())
}

#[test]
fn resnet34_names_match_torchvision_with_9_channels() -> Result<()> {
    let cfg = ResNetConfig { in_channels: 9, ..ResNetConfig::new(Backbone::ResNet34) };
    let vm = varmap_of(|vb| ResNet::new(&cfg, vb).map(drop))?;
    // torchvision resnet34: 218 entries = 36 BN counters + fc (2) + 180.
    let want = torchvision_basic("", [3, 4, 6, 3], 9);
    assert_eq!(want.len(), 180);
    check_same(&names_and_shapes(&vm), &want);
    Ok(())
}

/// ResNet-50 (Bottleneck, expansion 4): 265 entries (torchvision's 320 less 53 counters and
/// fc); selected shapes from `Bottleneck.__init__` (conv1 1×1 → width, conv2 3×3, conv3 1×1 →
/// planes·4) and layer1's downsample (64 → 256, created because inplanes ≠ planes·4).
#[test]
fn resnet50_names_match_torchvision() -> Result<()> {
    let vm = varmap_of(|vb| ResNet::new(&ResNetConfig::new(Backbone::ResNet50), vb).map(drop))?;
    let got = names_and_shapes(&vm);
    assert_eq!(got.len(), 265);
    let want: [(&str, &[usize]); 7] = [
        ("layer1.0.conv1.weight", &[64, 64, 1, 1]),
        ("layer1.0.conv2.weight", &[64, 64, 3, 3]),
        ("layer1.0.conv3.weight", &[256, 64, 1, 1]),
        ("layer1.0.downsample.0.weight", &[256, 64, 1, 1]),
        ("layer2.0.conv1.weight", &[128, 256, 1, 1]),
        ("layer4.2.bn3.running_var", &[2048]),
        ("layer4.0.downsample.0.weight", &[2048, 1024, 1, 1]),
    ];
    for (name, shape) in want {
        assert_eq!(got.get(name).map(Vec::as_slice), Some(shape), "{name}");
    }
    assert!(!got.contains_key("layer1.1.downsample.0.weight"));
    Ok(())
}

/// smp's DeepLabV3Plus(resnet18, classes=23): the encoder as torchvision under `encoder.`, then
/// the decoder and head transcribed from decoder.py / heads.py (152 = smp's 181 entries less
/// 29 counters).
#[test]
fn deeplab_names_match_smp() -> Result<()> {
    let cfg = deeplab(Backbone::ResNet18, 3, 23, 1.0);
    let vm = varmap_of(|vb| DeepLabV3Plus::new(&cfg, vb).map(drop))?;
    let mut want = torchvision_basic("encoder.", [2, 2, 2, 2], 3);
    let a = "decoder.aspp.0";
    push_conv(&mut want, &format!("{a}.convs.0.0"), [256, 512, 1, 1]);
    push_bn(&mut want, &format!("{a}.convs.0.1"), 256);
    for i in 1..=3 {
        push_conv(&mut want, &format!("{a}.convs.{i}.0.0"), [512, 1, 3, 3]);
        push_conv(&mut want, &format!("{a}.convs.{i}.0.1"), [256, 512, 1, 1]);
        push_bn(&mut want, &format!("{a}.convs.{i}.1"), 256);
    }
    push_conv(&mut want, &format!("{a}.convs.4.1"), [256, 512, 1, 1]);
    push_bn(&mut want, &format!("{a}.convs.4.2"), 256);
    push_conv(&mut want, &format!("{a}.project.0"), [256, 1280, 1, 1]);
    push_bn(&mut want, &format!("{a}.project.1"), 256);
    push_conv(&mut want, "decoder.aspp.1.0", [256, 1, 3, 3]);
    push_conv(&mut want, "decoder.aspp.1.1", [256, 256, 1, 1]);
    push_bn(&mut want, "decoder.aspp.2", 256);
    push_conv(&mut want, "decoder.block1.0", [48, 64, 1, 1]);
    push_bn(&mut want, "decoder.block1.1", 48);
    push_conv(&mut want, "decoder.block2.0.0", [304, 1, 3, 3]);
    push_conv(&mut want, "decoder.block2.0.1", [256, 304, 1, 1]);
    push_bn(&mut want, "decoder.block2.1", 256);
    push_conv(&mut want, "segmentation_head.0", [23, 256, 1, 1]);
    want.insert("segmentation_head.0.bias".into(), vec![23]);
    assert_eq!(want.len(), 152);
    check_same(&names_and_shapes(&vm), &want);
    Ok(())
}

/// Width 0.25: every channel count c becomes round(c/4): stem 16, layer4 128, ASPP 64,
/// skip 12, so block2's depthwise sees 12 + 64 = 76 channels.
#[test]
fn width_scales_every_channel_count() -> Result<()> {
    let cfg = deeplab(Backbone::ResNet18, 9, 5, 0.25);
    let vm = varmap_of(|vb| DeepLabV3Plus::new(&cfg, vb).map(drop))?;
    let got = names_and_shapes(&vm);
    let want: [(&str, &[usize]); 6] = [
        ("encoder.conv1.weight", &[16, 9, 7, 7]),
        ("encoder.layer4.1.conv2.weight", &[128, 128, 3, 3]),
        ("decoder.aspp.0.project.0.weight", &[64, 320, 1, 1]),
        ("decoder.block1.0.weight", &[12, 16, 1, 1]),
        ("decoder.block2.0.0.weight", &[76, 1, 3, 3]),
        ("segmentation_head.0.weight", &[5, 64, 1, 1]),
    ];
    for (name, shape) in want {
        assert_eq!(got.get(name).map(Vec::as_slice), Some(shape), "{name}");
    }
    assert_eq!(got.len(), 152);
    Ok(())
}

/// Rounding: 64·0.1 = 6.4 → 6, 48·0.1 = 4.8 → 5, 256·0.1 = 25.6 → 26, and a tiny width keeps
/// one channel.
#[test]
fn width_rounds_to_nearest_and_keeps_one() {
    let cfg = deeplab(Backbone::ResNet18, 3, 5, 0.1);
    assert_eq!((cfg.encoder().stem_channels(), cfg.highres_channels(), cfg.decoder_channels()), (6, 5, 26));
    let tiny = ResNetConfig { width: 0.001, ..ResNetConfig::new(Backbone::ResNet50) };
    assert_eq!(tiny.out_channels(), [3, 1, 4, 4, 4, 4]);
}
