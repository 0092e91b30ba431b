//! Forward passes of tiny models: output shapes (sizes multiples of 32, 3 or 9 input
//! channels, every backbone), the encoder's feature strides at output stride 32/16/8, train
//! vs eval (BatchNorm batch statistics and running-stat updates, dropout), eval determinism,
//! the stem's folded input mix against the mixed input, and the errors.

mod common;
use advent_testkit::device_tests;

use advent_models::{Backbone, DeepLabV3Plus, DeepLabV3PlusConfig, ResNet, ResNetConfig};
use advent_testkit::max_abs_diff;
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{deeplab, rand_tensor};

fn build(cfg: &DeepLabV3PlusConfig, dev: &Device) -> Result<(VarMap, DeepLabV3Plus)> {
    let vm = VarMap::new();
    let model = DeepLabV3Plus::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, dev))?;
    Ok((vm, model))
}

fn case_logits_shape(dev: &Device) -> Result<()> {
    for (bb, cin, classes, (b, h, w)) in [
        (Backbone::ResNet18, 3, 5, (2, 64, 64)),
        (Backbone::ResNet18, 9, 23, (1, 64, 96)),
        (Backbone::ResNet34, 3, 2, (1, 96, 64)),
        (Backbone::ResNet50, 9, 4, (2, 32, 64)),
    ] {
        let (_, model) = build(&deeplab(bb, cin, classes, 0.125), dev)?;
        let x = rand_tensor(&[b, cin, h, w], 1, dev)?;
        for train in [false, true] {
            let y = model.forward_t(&x, train)?;
            assert_eq!(y.dims(), &[b, classes, h, w], "{bb:?} {cin} train={train}");
            if b == 1 {
                break; // BatchNorm in training needs B > 1 on the 1×1 ASPP pooling map.
            }
        }
    }
    Ok(())
}

/// smp's encoder outputs (strides 1, 2, 4, 8, 16, 32 at output stride 32; layer4 stays at 16
/// when dilated for 16; layer3 and layer4 at 8 for 8) and channels (ResNet-50 expands ×4).
fn case_feature_strides(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 9, 64, 96], 2, dev)?;
    for (bb, os, strides) in [
        (Backbone::ResNet18, 32, [1, 2, 4, 8, 16, 32]),
        (Backbone::ResNet18, 16, [1, 2, 4, 8, 16, 16]),
        (Backbone::ResNet50, 8, [1, 2, 4, 8, 8, 8]),
    ] {
        let cfg = ResNetConfig { backbone: bb, in_channels: 9, width: 0.25, output_stride: os };
        let enc = ResNet::new(&cfg, VarBuilder::from_varmap(&VarMap::new(), DType::F32, dev))?;
        let feats = enc.forward_features(&x, false)?;
        assert_eq!(feats.len(), 6);
        let e = bb.expansion();
        let channels = [9, 16, 16 * e, 32 * e, 64 * e, 128 * e];
        for (i, f) in feats.iter().enumerate() {
            assert_eq!(f.dims(), &[1, channels[i], 64 / strides[i], 96 / strides[i]], "{bb:?} os {os} feature {i}");
        }
    }
    Ok(())
}

/// Eval twice gives the same logits bit for bit; train mode differs from eval (batch
/// statistics), two train passes differ from each other (dropout draws), train updates the
/// running statistics and eval leaves them alone.
fn case_train_eval(dev: &Device) -> Result<()> {
    let (vm, model) = build(&deeplab(Backbone::ResNet18, 3, 5, 0.125), dev)?;
    let x = rand_tensor(&[2, 3, 64, 64], 3, dev)?;
    let stat = |vm: &VarMap| -> Result<Tensor> {
        let data = vm.data().lock().expect("VarMap lock");
        data["encoder.bn1.running_mean"].as_tensor().copy()
    };
    let before = stat(&vm)?;
    let e1 = model.forward_t(&x, false)?;
    let e2 = model.forward_t(&x, false)?;
    assert_eq!(max_abs_diff(&e1, &e2)?, 0.0, "eval is not deterministic");
    assert_eq!(max_abs_diff(&before, &stat(&vm)?)?, 0.0, "eval changed running stats");
    let t1 = model.forward_t(&x, true)?;
    let after = stat(&vm)?;
    assert!(max_abs_diff(&before, &after)? > 0.0, "train did not update running stats");
    let t2 = model.forward_t(&x, true)?;
    assert!(max_abs_diff(&t1, &e1)? > 1e-3, "train equals eval");
    assert!(max_abs_diff(&t1, &t2)? > 1e-3, "no dropout in train mode");
    Ok(())
}

/// With dropout out of the picture (eval), BatchNorm's batch statistics make the encoder's
/// train output depend on the other images of the batch; in eval it does not.
fn case_batch_statistics(dev: &Device) -> Result<()> {
    let cfg = ResNetConfig { width: 0.125, ..ResNetConfig::new(Backbone::ResNet18) };
    let enc = ResNet::new(&cfg, VarBuilder::from_varmap(&VarMap::new(), DType::F32, dev))?;
    let a = rand_tensor(&[1, 3, 32, 32], 4, dev)?;
    let b = rand_tensor(&[1, 3, 32, 32], 5, dev)?;
    let c = rand_tensor(&[1, 3, 32, 32], 6, dev)?;
    let first = |x: &Tensor, train| -> Result<Tensor> { enc.forward_features(x, train)?[5].narrow(0, 0, 1) };
    let ab = Tensor::cat(&[&a, &b], 0)?;
    let ac = Tensor::cat(&[&a, &c], 0)?;
    assert!(max_abs_diff(&first(&ab, true)?, &first(&ac, true)?)? > 1e-4);
    assert!(max_abs_diff(&first(&ab, false)?, &first(&ac, false)?)? < 1e-5);
    Ok(())
}

/// `forward_features_mixed(x, mix)` is `forward_features` of the mixed input `mix · x`, built
/// here channel by channel, for a mix of arbitrary real entries taking 2 channels to 4: every
/// feature map after the input equal up to f64 rounding, in eval and with batch statistics.
/// A mix of the wrong shape is an error that names it.
fn case_mixed_input(dev: &Device) -> Result<()> {
    let cfg = ResNetConfig { in_channels: 4, width: 0.125, ..ResNetConfig::new(Backbone::ResNet18) };
    let enc = ResNet::new(&cfg, VarBuilder::from_varmap(&VarMap::new(), DType::F64, dev))?;
    let x = rand_tensor(&[2, 2, 32, 64], 8, dev)?.to_dtype(DType::F64)?;
    let mix = vec![vec![1.0, 0.0], vec![0.5, -2.0], vec![0.0, 1.0], vec![-0.25, 0.75]];
    let channel = |j: usize| x.narrow(1, j, 1);
    let rows: Vec<Tensor> =
        mix.iter().map(|r| channel(0)?.affine(r[0], 0.0)? + channel(1)?.affine(r[1], 0.0)?).collect::<Result<_>>()?;
    let mixed = Tensor::cat(&rows, 1)?;
    for train in [false, true] {
        let got = enc.forward_features_mixed(&x, &mix, train)?;
        let want = enc.forward_features(&mixed, train)?;
        assert_eq!(got[0].dims(), x.dims(), "feature 0 is the input as given");
        for i in 1..6 {
            let d = max_abs_diff(&got[i], &want[i])?;
            assert!(d < 1e-11, "train={train} feature {i}: {d}");
        }
    }
    let m = enc.forward_features_mixed(&x, &mix[..3], false).unwrap_err().to_string();
    assert!(m.contains("4 rows of 2"), "{m}");
    Ok(())
}

fn case_errors(dev: &Device) -> Result<()> {
    let (_, model) = build(&deeplab(Backbone::ResNet18, 3, 5, 0.125), dev)?;
    assert!(model.forward_t(&rand_tensor(&[1, 3, 40, 64], 1, dev)?, false).is_err(), "40 is not a multiple of 16");
    assert!(model.forward_t(&rand_tensor(&[1, 4, 64, 64], 1, dev)?, false).is_err(), "channels");
    for bad in [
        deeplab(Backbone::ResNet18, 3, 5, 0.0),
        deeplab(Backbone::ResNet18, 0, 5, 1.0),
        deeplab(Backbone::ResNet18, 3, 0, 1.0),
    ] {
        assert!(build(&bad, dev).is_err(), "{bad:?}");
    }
    let bad_os = ResNetConfig { output_stride: 4, ..ResNetConfig::new(Backbone::ResNet18) };
    assert!(ResNet::new(&bad_os, VarBuilder::zeros(DType::F32, dev)).is_err());
    Ok(())
}

device_tests!(
    case_logits_shape,
    case_feature_strides,
    case_train_eval,
    case_batch_statistics,
    case_mixed_input,
    case_errors
);
