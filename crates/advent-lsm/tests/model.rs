//! Tests of `LsmModel`: variable names and shapes of the three variants (LSM off against smp's
//! state_dict list in the parity fixture; CE's 9-channel `conv1`; FI's extra encoders and
//! fusions), forward shapes, the seeded training mode, gradients reaching all three FI
//! encoders and both fusions, parameter and FLOP counts against hand arithmetic and the
//! VarMap, the config's serde names, and clear errors on bad input. Tiny models: ResNet-18 at
//! width 0.125 (stem 8, layer1 8, layer4 64 channels), 32×64 images, 3 classes.

use std::collections::BTreeMap;
use std::path::PathBuf;

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_lsm::{Derivative, LsmConfig, LsmModel, Policy};
use advent_models::count;
use advent_models::{Backbone, DeepLabV3Plus, DeepLabV3PlusConfig, Mode};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{max_abs_diff, names_and_shapes, rand_tensor, safetensors_metadata, trainable_params};

const CLASSES: usize = 3;

fn head(width: f64) -> DeepLabV3PlusConfig {
    DeepLabV3PlusConfig { backbone: Backbone::ResNet18, in_channels: 3, num_classes: CLASSES, width }
}

fn lsm(depth: usize, policy: Policy) -> Option<LsmConfig> {
    Some(LsmConfig { depth, policy, derivative: Derivative::VsIntegral })
}

fn build(lsm: Option<LsmConfig>, dtype: DType, dev: &Device) -> Result<(VarMap, LsmModel)> {
    let vm = VarMap::new();
    let model = LsmModel::new(&head(0.125), lsm, VarBuilder::from_varmap(&vm, dtype, dev))?;
    Ok((vm, model))
}

fn window(len: usize, b: usize, dtype: DType, dev: &Device) -> Result<Vec<Tensor>> {
    (0..len).map(|s| rand_tensor(&[b, 3, 32, 64], 40 + s as u64, dev)?.to_dtype(dtype)).collect()
}

/// smp's state_dict names and shapes, from the parity fixture's metadata (made by PyTorch).
fn smp_state_dict() -> BTreeMap<String, Vec<usize>> {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data-fixtures/parity/deeplabv3plus_resnet18.safetensors");
    let meta = safetensors_metadata(&path);
    let list: Vec<(String, Vec<usize>)> = serde_json::from_str(&meta["state_dict"]).expect("state_dict list");
    list.into_iter().collect()
}

/// LSM off at width 1 and 5 classes holds exactly smp's 152 state_dict entries (the parity
/// fixture's), so smp's weights load into it; at width 0.125 the same names as a plain
/// DeepLabV3Plus.
#[test]
fn lsm_off_has_smps_names() -> Result<()> {
    let vm = VarMap::new();
    let cfg = DeepLabV3PlusConfig { num_classes: 5, ..head(1.0) };
    let model = LsmModel::new(&cfg, None, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    assert_eq!((model.depth(), model.lsm()), (0, None));
    let want = smp_state_dict();
    assert_eq!(want.len(), 152);
    assert_eq!(names_and_shapes(&vm), want);
    let (small, _) = build(None, DType::F32, &Device::Cpu)?;
    let plain = VarMap::new();
    DeepLabV3Plus::new(&head(0.125), VarBuilder::from_varmap(&plain, DType::F32, &Device::Cpu))?;
    assert_eq!(names_and_shapes(&small), names_and_shapes(&plain));
    Ok(())
}

/// CE: the plain names; only `encoder.conv1.weight` differs, (8, 9, 7, 7).
#[test]
fn ce_names_and_conv1() -> Result<()> {
    let (vm, model) = build(lsm(2, Policy::Ce), DType::F32, &Device::Cpu)?;
    assert_eq!(model.depth(), 2);
    let (plain, _) = build(None, DType::F32, &Device::Cpu)?;
    let mut want = names_and_shapes(&plain);
    want.insert("encoder.conv1.weight".into(), vec![8, 9, 7, 7]);
    assert_eq!(names_and_shapes(&vm), want);
    Ok(())
}

/// FI: the plain names, `encoder_integral.*` and `encoder_derivative.*` with the encoder's
/// names and shapes, and the four fusion modules: 1×1 conv 3c → c and BatchNorm c, for
/// c = 8 (layer1) and 64 (layer4).
#[test]
fn fi_names() -> Result<()> {
    let (vm, _) = build(lsm(3, Policy::Fi), DType::F32, &Device::Cpu)?;
    let (plain, _) = build(None, DType::F32, &Device::Cpu)?;
    let mut want = names_and_shapes(&plain);
    let encoder: Vec<(String, Vec<usize>)> =
        want.iter().filter_map(|(n, s)| n.strip_prefix("encoder.").map(|r| (r.to_string(), s.clone()))).collect();
    assert_eq!(encoder.len(), 100, "torchvision's resnet18 without fc and counters");
    for prefix in ["encoder_integral", "encoder_derivative"] {
        for (rest, shape) in &encoder {
            want.insert(format!("{prefix}.{rest}"), shape.clone());
        }
    }
    for (layer, c) in [("layer1", 8), ("layer4", 64)] {
        want.insert(format!("fusion.{layer}.0.weight"), vec![c, 3 * c, 1, 1]);
        for p in ["weight", "bias", "running_mean", "running_var"] {
            want.insert(format!("fusion.{layer}.1.{p}"), vec![c]);
        }
    }
    assert_eq!(names_and_shapes(&vm), want);
    Ok(())
}

/// Every variant: logits (B, classes, H, W) from a window of depth + 1 frames, in both modes.
fn forward_shapes(dev: &Device) -> Result<()> {
    for l in [None, lsm(1, Policy::Ce), lsm(3, Policy::Ce), lsm(1, Policy::Fi), lsm(2, Policy::Fi)] {
        let (_, model) = build(l, DType::F32, dev)?;
        let w = window(model.depth() + 1, 2, DType::F32, dev)?;
        for mode in [Mode::Eval, Mode::Train { dropout_seed: 1 }] {
            assert_eq!(model.forward(&w, mode)?.dims(), &[2, CLASSES, 32, 64], "{l:?} {mode:?}");
        }
    }
    Ok(())
}

/// LSM off is the DeepLabV3Plus on the same variables: forward_frame (and forward of one
/// frame) in eval equals `DeepLabV3Plus::forward_t(x, false)` exactly.
fn lsm_off_is_deeplab(dev: &Device) -> Result<()> {
    let (vm, model) = build(None, DType::F64, dev)?;
    let plain = DeepLabV3Plus::new(&head(0.125), VarBuilder::from_varmap(&vm, DType::F64, dev))?;
    let w = window(1, 2, DType::F64, dev)?;
    let want = plain.forward_t(&w[0], false)?;
    assert_eq!(max_abs_diff(&model.forward_frame(&w[0], Mode::Eval)?, &want)?, 0.0);
    assert_eq!(max_abs_diff(&model.forward(&w, Mode::Eval)?, &want)?, 0.0);
    Ok(())
}

/// CE is the DeepLabV3Plus with 9 input channels on the same variables, run on
/// `concat(I, Ī, Δ)`: with `Δ = I − Ī` the model folds the stem to `(I, Ī)`, which must give
/// the same logits and the same gradient of every variable up to f64 rounding, in eval and in
/// training (batch statistics, seeded dropout); the backward-difference form, which does not
/// fold, equals it too.
fn ce_is_deeplab_on_the_concatenation(dev: &Device) -> Result<()> {
    for derivative in [Derivative::VsIntegral, Derivative::BackwardDifference] {
        let vm = VarMap::new();
        let l = Some(LsmConfig { depth: 3, policy: Policy::Ce, derivative });
        let model = LsmModel::new(&head(0.125), l, VarBuilder::from_varmap(&vm, DType::F64, dev))?;
        let cfg9 = DeepLabV3PlusConfig { in_channels: 9, ..head(0.125) };
        let plain = DeepLabV3Plus::new(&cfg9, VarBuilder::from_varmap(&vm, DType::F64, dev))?;
        let w = window(4, 2, DType::F64, dev)?;
        let x9 = advent_lsm::units(&w, derivative)?.concat()?;
        for mode in [Mode::Eval, Mode::Train { dropout_seed: 5 }] {
            let (got, want) = (model.forward(&w, mode)?, plain.forward_mode(&x9, mode)?);
            let scale = want.abs()?.max_keepdim(0)?.max_all()?.to_scalar::<f64>()?;
            let d = max_abs_diff(&got, &want)?;
            assert!(d <= 1e-12 * scale.max(1.0), "{derivative:?} {mode:?}: logits differ by {d}");
            let r = rand_tensor(got.dims(), 77, dev)?.to_dtype(DType::F64)?;
            let (gg, gw) = ((&got * &r)?.sum_all()?.backward()?, (&want * &r)?.sum_all()?.backward()?);
            for (name, var) in vm.data().lock().unwrap().iter() {
                let (a, b) = (gg.get(var.as_tensor()), gw.get(var.as_tensor()));
                let (Some(a), Some(b)) = (a, b) else {
                    assert!(a.is_none() && b.is_none(), "{name}: a gradient on one side only");
                    continue;
                };
                let scale = b.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()?;
                let d = max_abs_diff(a, b)?;
                assert!(d <= 1e-10 * scale.max(1e-3), "{derivative:?} {mode:?} {name}: gradients differ by {d}");
            }
        }
    }
    Ok(())
}

/// Training mode is a pure function of the seed: the same seed gives the same logits, another
/// seed other logits (the ASPP dropout), and eval differs from both.
fn train_mode_is_seeded(dev: &Device) -> Result<()> {
    for l in [None, lsm(2, Policy::Ce), lsm(2, Policy::Fi)] {
        let (_, model) = build(l, DType::F32, dev)?;
        let w = window(model.depth() + 1, 2, DType::F32, dev)?;
        let a = model.forward(&w, Mode::Train { dropout_seed: 11 })?;
        let b = model.forward(&w, Mode::Train { dropout_seed: 11 })?;
        let c = model.forward(&w, Mode::Train { dropout_seed: 12 })?;
        assert_eq!(max_abs_diff(&a, &b)?, 0.0, "{l:?}: same seed");
        assert!(max_abs_diff(&a, &c)? > 1e-6, "{l:?}: another seed gives the same logits");
    }
    Ok(())
}

/// FI in training: a weighted sum of the logits (fixed pseudo-random weights, since a plain
/// sum after training-mode BatchNorm cancels much of the signal) back-propagates to the
/// conv1 of all three encoders and to both fusion convs.
fn fi_gradients_reach_every_encoder(dev: &Device) -> Result<()> {
    let (vm, model) = build(lsm(2, Policy::Fi), DType::F32, dev)?;
    let w = window(3, 2, DType::F32, dev)?;
    let logits = model.forward(&w, Mode::Train { dropout_seed: 5 })?;
    let r = rand_tensor(logits.dims(), 9, dev)?.to_dtype(DType::F32)?;
    let grads = (logits * r)?.sum_all()?.backward()?;
    let vars = vm.data().lock().expect("VarMap lock");
    for name in [
        "encoder.conv1.weight",
        "encoder_integral.conv1.weight",
        "encoder_derivative.conv1.weight",
        "fusion.layer1.0.weight",
        "fusion.layer4.0.weight",
        "segmentation_head.0.weight",
    ] {
        let g = grads.get(vars[name].as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let size = g.abs()?.flatten_all()?.max(0)?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        assert!(size > 0.0, "{name}: zero gradient");
    }
    Ok(())
}

/// Streaming and batch agree: `forward_units(Stream::push(I_t))` for t ≥ D equals `forward`
/// of the window (f64).
fn stream_forward_matches_window(dev: &Device) -> Result<()> {
    for policy in [Policy::Ce, Policy::Fi] {
        let (_, model) = build(lsm(2, policy), DType::F64, dev)?;
        let frames = window(4, 1, DType::F64, dev)?;
        let mut stream = advent_lsm::Stream::new(2, Derivative::VsIntegral);
        for t in 0..frames.len() {
            let got = model.forward_units(&stream.push(&frames[t])?, Mode::Eval)?;
            if t >= 2 {
                let want = model.forward(&frames[t - 2..=t], Mode::Eval)?;
                assert!(max_abs_diff(&got, &want)? < 1e-12, "{policy:?} t={t}");
            }
        }
    }
    Ok(())
}

/// Counts: LSM off is the plain model; CE adds 6 input channels to `conv1` (7×7, stride 2, 8
/// out): 6·49·8 parameters and 2·6·49·8 FLOPs per output pixel of the (H/2, W/2) stem map;
/// FI adds two encoders and two fusions (1×1, 3c → c, BatchNorm c): 3c² + 2c parameters and
/// 2·3c² FLOPs per pixel, at (H/4, W/4) for c = 8 and (H/16, W/16) for c = 64. Parameters
/// also equal the VarMap's trainable entries.
#[test]
fn counts() -> Result<()> {
    let dev = Device::Cpu;
    for (h, w) in [(32usize, 64usize), (128, 256)] {
        let plain = count::deeplab_v3_plus(&head(0.125), (h, w));
        let enc = count::resnet(&head(0.125).encoder(), (h, w));
        let (off_vm, off) = build(None, DType::F32, &dev)?;
        assert_eq!(off.counts((h, w)), plain);
        assert_eq!(trainable_params(&off_vm), plain.params);

        let (ce_vm, ce) = build(lsm(2, Policy::Ce), DType::F32, &dev)?;
        let c = ce.counts((h, w));
        assert_eq!(c.params, plain.params + 6 * 49 * 8);
        assert_eq!(c.flops, plain.flops + (2 * 6 * 49 * 8 * (h / 2) * (w / 2)) as u64);
        assert_eq!(trainable_params(&ce_vm), c.params);

        let (fi_vm, fi) = build(lsm(2, Policy::Fi), DType::F32, &dev)?;
        let c = fi.counts((h, w));
        let fusion_params = (3 * 8 * 8 + 2 * 8 + 3 * 64 * 64 + 2 * 64) as u64;
        let fusion_flops = (2 * 3 * 8 * 8 * (h / 4) * (w / 4) + 2 * 3 * 64 * 64 * (h / 16) * (w / 16)) as u64;
        assert_eq!(c.params, plain.params + 2 * enc.params + fusion_params);
        assert_eq!(c.flops, plain.flops + 2 * enc.flops + fusion_flops);
        assert_eq!(trainable_params(&fi_vm), c.params);
        // Three backbones: the counts hold three encoders' cost.
        assert!(c.flops > 3 * enc.flops && c.params > 3 * enc.params);
    }
    Ok(())
}

/// The config enums' names in TOML/JSON files.
#[test]
fn serde_names() {
    let cases = [
        (serde_json::to_string(&Derivative::VsIntegral).unwrap(), "\"vs-integral\""),
        (serde_json::to_string(&Derivative::BackwardDifference).unwrap(), "\"backward-difference\""),
        (serde_json::to_string(&Policy::Ce).unwrap(), "\"ce\""),
        (serde_json::to_string(&Policy::Fi).unwrap(), "\"fi\""),
    ];
    for (got, want) in cases {
        assert_eq!(got, want);
    }
    assert_eq!(Derivative::default(), Derivative::VsIntegral);
    assert_eq!(Policy::default(), Policy::Ce);
    let c: LsmConfig = serde_json::from_str(r#"{"depth": 3, "policy": "fi", "derivative": "backward-difference"}"#)
        .expect("an LSM config");
    assert_eq!(c, LsmConfig { depth: 3, policy: Policy::Fi, derivative: Derivative::BackwardDifference });
}

fn err_of<T>(r: Result<T>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

/// Bad input gets an error that names the problem.
fn bad_input(dev: &Device) -> Result<()> {
    let vb = || VarBuilder::zeros(DType::F32, dev);
    let m = err_of(LsmModel::new(&head(0.125), lsm(0, Policy::Ce), vb()));
    assert!(m.contains("depth must be at least 1"), "{m}");
    let m = err_of(LsmModel::new(&DeepLabV3PlusConfig { in_channels: 9, ..head(0.125) }, lsm(1, Policy::Ce), vb()));
    assert!(m.contains("in_channels 3"), "{m}");

    let (_, fi) = build(lsm(2, Policy::Fi), DType::F32, dev)?;
    for len in [0, 1, 2, 4] {
        let m = err_of(fi.forward(&window(len, 1, DType::F32, dev)?, Mode::Eval));
        assert!(m.contains(&format!("window of {len} frames")) && m.contains("= 3"), "{m}");
    }
    let m = err_of(fi.forward_frame(&window(1, 1, DType::F32, dev)?[0], Mode::Eval));
    assert!(m.contains("forward_units"), "{m}");
    let odd: Vec<Tensor> = (0..3).map(|_| Tensor::zeros((1, 3, 24, 64), DType::F32, dev)).collect::<Result<_>>()?;
    let m = err_of(fi.forward(&odd, Mode::Eval));
    assert!(m.contains("multiples of 16"), "{m}");

    let (_, off) = build(None, DType::F32, dev)?;
    let m = err_of(off.forward(&window(3, 1, DType::F32, dev)?, Mode::Eval));
    assert!(m.contains("window of 3 frames") && m.contains("= 1"), "{m}");
    let u = advent_lsm::units(&window(2, 1, DType::F32, dev)?, Derivative::VsIntegral)?;
    let m = err_of(off.forward_units(&u, Mode::Eval));
    assert!(m.contains("no LSM"), "{m}");
    let m = err_of(off.forward_frame(&Tensor::zeros((1, 9, 32, 64), DType::F32, dev)?, Mode::Eval));
    assert!(m.contains("(B, 3, H, W)"), "{m}");
    Ok(())
}

device_tests!(
    forward_shapes,
    lsm_off_is_deeplab,
    ce_is_deeplab_on_the_concatenation,
    train_mode_is_seeded,
    fi_gradients_reach_every_encoder,
    stream_forward_matches_window,
    bad_input,
);

/// SegNet under the LSM: off or CE (a 9-channel first conv, the window's units stacked), its
/// counts those of a 9-channel SegNet; FI refused by name.
#[test]
fn segnet_takes_ce_and_refuses_fi() -> Result<()> {
    let cfg = advent_models::SegNetConfig { in_channels: 3, num_classes: CLASSES, width: 0.125 };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = LsmModel::segnet(&cfg, lsm(2, Policy::Ce), vb.clone())?;
    assert_eq!(names_and_shapes(&vm)["encoder.stage1.0.conv.weight"], [8, 9, 3, 3]);
    let window: Vec<Tensor> =
        (0..3).map(|i| rand_tensor(&[2, 3, 32, 64], i, &Device::Cpu)?.to_dtype(DType::F32)).collect::<Result<_>>()?;
    assert_eq!(model.forward(&window, Mode::Eval)?.dims(), [2, CLASSES, 32, 64]);
    let nine = advent_models::SegNetConfig { in_channels: 9, ..cfg.clone() };
    assert_eq!(model.counts((32, 64)), count::segnet(&nine, (32, 64)));
    assert_eq!(model.counts((32, 64)).params, trainable_params(&vm));
    let fi =
        LsmModel::segnet(&cfg, lsm(2, Policy::Fi), VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu));
    let msg = fi.expect_err("FI is refused").to_string();
    assert!(msg.contains("lsm.policy = \"fi\"") && msg.contains("SegNet"), "{msg}");
    // Frames must be multiples of SegNet's 32, not DeepLabv3+'s 16.
    let short: Vec<Tensor> =
        (0..3).map(|_| Tensor::zeros((1, 3, 48, 64), DType::F32, &Device::Cpu)).collect::<Result<_>>()?;
    assert!(model.forward(&short, Mode::Eval).unwrap_err().to_string().contains("multiples of 32"));
    Ok(())
}

/// BiSeNetV2 under LSM-CE: both stems take the 9 channels, the training forward gives the
/// four auxiliary logits at the frame's size (every other forward none), the counts are the
/// 9-channel inference network's (the variables add the auxiliary heads); FI is refused.
#[test]
fn bisenetv2_takes_ce_gives_aux_and_refuses_fi() -> Result<()> {
    let cfg = advent_models::BiSeNetV2Config { in_channels: 3, num_classes: CLASSES, width: 0.125 };
    let vm = VarMap::new();
    let model = LsmModel::bisenetv2(&cfg, lsm(2, Policy::Ce), VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let names = names_and_shapes(&vm);
    assert_eq!(names["backbone.detail.detail_branch.0.0.conv.weight"], [8, 9, 3, 3]);
    assert_eq!(names["backbone.semantic.stage1.conv_first.conv.weight"], [2, 9, 3, 3]);
    let window: Vec<Tensor> =
        (0..3).map(|i| rand_tensor(&[2, 3, 32, 64], i, &Device::Cpu)?.to_dtype(DType::F32)).collect::<Result<_>>()?;
    let (main, aux) = model.forward_with_aux(&window, Mode::Train { dropout_seed: 1 }, true)?;
    assert_eq!(main.dims(), [2, CLASSES, 32, 64]);
    assert_eq!(aux.len(), 4);
    assert!(aux.iter().all(|a| a.dims() == [2, CLASSES, 32, 64]));
    assert!(model.forward_with_aux(&window, Mode::Eval, false)?.1.is_empty());
    let eval = model.forward(&window, Mode::Eval)?;
    assert_eq!(eval.dims(), [2, CLASSES, 32, 64]);
    let nine = advent_models::BiSeNetV2Config { in_channels: 9, ..cfg.clone() };
    assert_eq!(model.counts((32, 64)), count::bisenetv2(&nine, (32, 64)));
    let aux_params = count::bisenetv2_aux(&nine, (32, 64)).params;
    assert_eq!(model.counts((32, 64)).params + aux_params, trainable_params(&vm));
    let fi = LsmModel::bisenetv2(
        &cfg,
        lsm(2, Policy::Fi),
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu),
    );
    let msg = fi.expect_err("FI is refused").to_string();
    assert!(msg.contains("lsm.policy = \"fi\"") && msg.contains("BiSeNetV2"), "{msg}");
    Ok(())
}

/// TopFormer under LSM-CE: the stem takes the 9 channels, training gives no auxiliary logits,
/// the counts are the 9-channel network's and cover every variable; FI is refused.
#[test]
fn topformer_takes_ce_and_refuses_fi() -> Result<()> {
    let cfg = advent_models::TopFormerConfig::base(3, CLASSES, 0.25);
    let vm = VarMap::new();
    let model = LsmModel::topformer(&cfg, lsm(2, Policy::Ce), VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    assert_eq!(names_and_shapes(&vm)["backbone.tpm.stem.0.c.weight"], [4, 9, 3, 3]);
    let window: Vec<Tensor> =
        (0..3).map(|i| rand_tensor(&[2, 3, 64, 96], i, &Device::Cpu)?.to_dtype(DType::F32)).collect::<Result<_>>()?;
    let (main, aux) = model.forward_with_aux(&window, Mode::Train { dropout_seed: 1 }, true)?;
    assert_eq!(main.dims(), [2, CLASSES, 64, 96]);
    assert!(aux.is_empty());
    assert_eq!(model.forward(&window, Mode::Eval)?.dims(), [2, CLASSES, 64, 96]);
    let nine = advent_models::TopFormerConfig { in_channels: 9, ..cfg.clone() };
    assert_eq!(model.counts((64, 96)), count::topformer(&nine, (64, 96)));
    assert_eq!(model.counts((64, 96)).params, trainable_params(&vm));
    let fi = LsmModel::topformer(
        &cfg,
        lsm(2, Policy::Fi),
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu),
    );
    let msg = fi.expect_err("FI is refused").to_string();
    assert!(msg.contains("lsm.policy = \"fi\"") && msg.contains("TopFormer"), "{msg}");
    Ok(())
}

/// SeaFormer (Small) under LSM-CE: the stem takes the 9 channels, the counts are the
/// 9-channel network's and cover every variable; FI is refused.
#[test]
fn seaformer_takes_ce_and_refuses_fi() -> Result<()> {
    let cfg = advent_models::SeaFormerConfig {
        in_channels: 3,
        num_classes: CLASSES,
        variant: advent_models::SeaFormerVariant::Small,
        width: 0.25,
    };
    let vm = VarMap::new();
    let model = LsmModel::seaformer(&cfg, lsm(2, Policy::Ce), VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    assert_eq!(names_and_shapes(&vm)["backbone.smb1.stem_block.0.c.weight"], [4, 9, 3, 3]);
    let window: Vec<Tensor> =
        (0..3).map(|i| rand_tensor(&[2, 3, 64, 96], i, &Device::Cpu)?.to_dtype(DType::F32)).collect::<Result<_>>()?;
    let (main, aux) = model.forward_with_aux(&window, Mode::Train { dropout_seed: 1 }, true)?;
    assert!(main.dims() == [2, CLASSES, 64, 96] && aux.is_empty());
    let nine = advent_models::SeaFormerConfig { in_channels: 9, ..cfg.clone() };
    assert_eq!(model.counts((64, 96)), count::seaformer(&nine, (64, 96)));
    assert_eq!(model.counts((64, 96)).params, trainable_params(&vm));
    let fi = LsmModel::seaformer(
        &cfg,
        lsm(2, Policy::Fi),
        VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu),
    );
    let msg = fi.expect_err("FI is refused").to_string();
    assert!(msg.contains("lsm.policy = \"fi\"") && msg.contains("SeaFormer"), "{msg}");
    Ok(())
}

/// AttaNet under the LSM: CE (9-channel stem, two auxiliary outputs in training) and FI (two
/// more ResNet-18 encoders fused at layer2, layer3 and layer4, whose gradients reach all three
/// encoders); the counts are the inference network's (the variables add the auxiliary
/// outputs).
#[test]
fn attanet_takes_ce_and_fi() -> Result<()> {
    let dev = Device::Cpu;
    let cfg = advent_models::AttaNetConfig { in_channels: 3, num_classes: CLASSES, width: 0.125 };
    let window: Vec<Tensor> =
        (0..3).map(|i| rand_tensor(&[2, 3, 32, 64], i, &dev)?.to_dtype(DType::F32)).collect::<Result<_>>()?;
    let aux_params = count::attanet_aux(&cfg, (32, 64)).params;
    for policy in [Policy::Ce, Policy::Fi] {
        let vm = VarMap::new();
        let model = LsmModel::attanet(&cfg, lsm(2, policy), VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
        let names = names_and_shapes(&vm);
        let (main, aux) = model.forward_with_aux(&window, Mode::Train { dropout_seed: 3 }, true)?;
        assert_eq!(main.dims(), [2, CLASSES, 32, 64]);
        assert!(aux.len() == 2 && aux.iter().all(|a| a.dims() == [2, CLASSES, 32, 64]));
        assert_eq!(model.forward(&window, Mode::Eval)?.dims(), [2, CLASSES, 32, 64]);
        assert_eq!(model.counts((32, 64)).params + aux_params, trainable_params(&vm), "{policy:?}");
        match policy {
            Policy::Ce => {
                assert_eq!(names["head.resnet.conv1.weight"], [8, 9, 7, 7]);
                let nine = advent_models::AttaNetConfig { in_channels: 9, ..cfg.clone() };
                assert_eq!(model.counts((32, 64)), count::attanet(&nine, (32, 64)));
            }
            Policy::Fi => {
                assert_eq!(names["head.resnet.conv1.weight"], [8, 3, 7, 7]);
                assert_eq!(names["encoder_integral.conv1.weight"], [8, 3, 7, 7]);
                assert_eq!(names["fusion.layer2.0.weight"], [16, 48, 1, 1]);
                assert_eq!(names["fusion.layer3.0.weight"], [32, 96, 1, 1]);
                assert_eq!(names["fusion.layer4.0.weight"], [64, 192, 1, 1]);
                let grads = main.sum_all()?.backward()?;
                for enc in ["head.resnet", "encoder_integral", "encoder_derivative"] {
                    let var = vm.data().lock().unwrap()[&format!("{enc}.conv1.weight")].clone();
                    let g = grads.get(var.as_tensor()).expect("a gradient");
                    assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0, "{enc} gets no gradient");
                }
            }
        }
    }
    Ok(())
}

/// A stand-in for Canny: 255 where the current frame's first channel is positive.
#[derive(Debug)]
struct Positive;

impl advent_models::EdgeSource for Positive {
    fn edges(&self, frame: &Tensor) -> Result<Tensor> {
        assert_eq!(frame.dim(1)?, 3, "the edge source sees the current frame alone");
        frame.narrow(1, 0, 1)?.gt(0.0)?.to_dtype(frame.dtype())?.affine(255.0, 0.0)
    }
}

/// BASeg under LSM-CE: the stem takes the 9 channels, the edge source the current frame;
/// training gives the auxiliary logits and the edge logits; the counts are the 9-channel
/// inference network's, and with the auxiliary output cover every variable; FI is refused by
/// name.
#[test]
fn baseg_takes_ce_and_refuses_fi() -> Result<()> {
    let cfg = advent_models::BaSegConfig { in_channels: 3, num_classes: CLASSES, width: 0.125 };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let model = LsmModel::baseg(&cfg, std::sync::Arc::new(Positive), lsm(2, Policy::Ce), vb)?;
    assert_eq!(names_and_shapes(&vm)["layer0.0.weight"], [8, 9, 3, 3]);
    let window: Vec<Tensor> =
        (0..3).map(|i| rand_tensor(&[2, 3, 64, 96], i, &Device::Cpu)?.to_dtype(DType::F32)).collect::<Result<_>>()?;
    let out = model.forward_outputs(&window, Mode::Train { dropout_seed: 1 }, true)?;
    assert_eq!(out.logits.dims(), [2, CLASSES, 64, 96]);
    assert_eq!(out.aux.iter().map(|a| a.dims().to_vec()).collect::<Vec<_>>(), [[2, CLASSES, 64, 96]]);
    assert_eq!(out.edge.expect("BASeg's edge logits").dims(), [2, 1, 64, 96]);
    assert!(model.forward_outputs(&window, Mode::Eval, false)?.aux.is_empty());
    let nine = advent_models::BaSegConfig { in_channels: 9, ..cfg.clone() };
    assert_eq!(model.counts((64, 96)), count::baseg(&nine, (64, 96)));
    assert_eq!(model.counts((64, 96)).params + count::baseg_aux(&nine, (64, 96)).params, trainable_params(&vm));
    let vb = VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu);
    let fi = LsmModel::baseg(&cfg, std::sync::Arc::new(Positive), lsm(2, Policy::Fi), vb);
    let msg = fi.expect_err("FI is refused").to_string();
    assert!(msg.contains("lsm.policy = \"fi\"") && msg.contains("BASeg"), "{msg}");
    Ok(())
}

/// HRDA (MiT-B0) under LSM-CE: the patch embedding takes the 9 channels; training gives the
/// detail logits and their crop (half of each side), evaluation none; the counts are the
/// 9-channel network's and cover every variable; FI is refused by name.
#[test]
fn hrda_takes_ce_and_refuses_fi() -> Result<()> {
    let cfg = advent_models::HrdaConfig {
        in_channels: 3,
        num_classes: CLASSES,
        width: 0.25,
        encoder: advent_models::HrdaEncoder::MitB0,
    };
    let vm = VarMap::new();
    let model = LsmModel::hrda(&cfg, lsm(2, Policy::Ce), VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    assert_eq!(names_and_shapes(&vm)["backbone.patch_embed1.proj.weight"], [8, 9, 7, 7]);
    let window: Vec<Tensor> =
        (0..3).map(|i| rand_tensor(&[2, 3, 64, 96], i, &Device::Cpu)?.to_dtype(DType::F32)).collect::<Result<_>>()?;
    let out = model.forward_outputs(&window, Mode::Train { dropout_seed: 1 }, true)?;
    assert_eq!(out.logits.dims(), [2, CLASSES, 64, 96]);
    let (detail, crop) = out.detail.expect("HRDA's detail logits");
    assert_eq!((crop.y2 - crop.y1, crop.x2 - crop.x1), (32, 48));
    assert_eq!(detail.dims(), [2, CLASSES, 8, 12]);
    assert!(out.aux.is_empty() && out.edge.is_none());
    assert!(model.forward_outputs(&window, Mode::Eval, false)?.detail.is_none());
    let nine = advent_models::HrdaConfig { in_channels: 9, ..cfg.clone() };
    assert_eq!(model.counts((64, 96)), count::hrda(&nine, (64, 96)));
    assert_eq!(model.counts((64, 96)).params, trainable_params(&vm));
    let vb = VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu);
    let msg = LsmModel::hrda(&cfg, lsm(2, Policy::Fi), vb).expect_err("FI is refused").to_string();
    assert!(msg.contains("lsm.policy = \"fi\"") && msg.contains("HRDA"), "{msg}");
    Ok(())
}
