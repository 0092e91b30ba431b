//! BASeg against its authors' code (YangParky/BASeg at commit c7734f2, run by PyTorch 2.15 in
//! float64 and eval mode), every weight set by the formula of data-fixtures/make_deeplab_parity.py,
//! on a (2, 3, 48, 64) batch with a fixed edge map in place of Canny; at this size the ceil-mode
//! stem pool gives 13×17 (floor mode would give 12×16) and the stride-8 maps are 7×9. The
//! fixture (data-fixtures/parity/baseg.safetensors, made by data-fixtures/make_baseg_parity.py
//! from a checkout of that repository) holds the input, the edge map, the segmentation, edge and
//! auxiliary outputs and, as metadata, the reference's state_dict names and its own parameter
//! and FLOP counts. Our model, built with the same names and filled by the same formula, must
//! give the same outputs (to 3e-4 of their scale in f32, where a hundred layers deep the
//! error measured 9e-5 on this machine, and 1e-9 in f64); its counts must equal the reference's.
//! Then the initialisation, the shapes, seeded training and a loss that falls on a fixed batch.

mod common;
use advent_testkit::device_tests;

use std::path::PathBuf;
use std::sync::Arc;

use advent_models::count;
use advent_models::{BaSeg, BaSegConfig, EdgeSource, Mode};
use advent_testkit::{assert_rms_near, max_abs_diff, names_and_shapes, trainable_params};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{check_close, fill_by_formula, formula_input, rand_tensor};

fn fixture() -> PathBuf {
    common::parity_fixture("baseg.safetensors")
}

/// A stand-in for Canny in these tests: 255 where the frame's first channel is positive.
#[derive(Debug)]
struct Positive;

impl EdgeSource for Positive {
    fn edges(&self, frame: &Tensor) -> Result<Tensor> {
        assert_eq!(frame.dim(1)?, 3, "the edge source sees the current frame alone");
        frame.narrow(1, 0, 1)?.gt(0.0)?.to_dtype(frame.dtype())?.affine(255.0, 0.0)
    }
}

fn build(cfg: &BaSegConfig, dtype: DType, dev: &Device) -> Result<(VarMap, BaSeg)> {
    let vm = VarMap::new();
    let net = BaSeg::new(cfg, Arc::new(Positive), VarBuilder::from_varmap(&vm, dtype, dev))?;
    Ok((vm, net))
}

fn cfg(in_channels: usize, num_classes: usize, width: f64) -> BaSegConfig {
    BaSegConfig { in_channels, num_classes, width }
}

/// Our VarMap holds exactly the reference's state_dict entries (less `num_batches_tracked`),
/// with its shapes.
#[test]
fn names_and_shapes_are_the_references() -> Result<()> {
    let theirs = common::fixture_names(&fixture());
    let (vm, _) = build(&cfg(3, 5, 1.0), DType::F32, &Device::Cpu)?;
    assert_eq!(names_and_shapes(&vm), theirs);
    Ok(())
}

/// Parameters and FLOPs (the context aggregation's product included) equal the reference's own
/// counts for every configuration the fixture holds, and the built model's variables agree: at
/// 512×1024 with 19 classes that is BASELINES.md's 49.5 M.
#[test]
fn counts_equal_the_references() -> Result<()> {
    let rows = common::fixture_counts(&fixture());
    assert_eq!(rows.len(), 3);
    for r in &rows {
        let c = cfg(3, r.classes, 1.0);
        let got = count::baseg(&c, (r.h, r.w));
        assert_eq!((got.params, got.flops), (r.params, r.flops), "{} classes at {}×{}", r.classes, r.h, r.w);
        assert_eq!(count::baseg_aux(&c, (r.h, r.w)).params, r.aux_params, "aux, {} classes", r.classes);
    }
    let r = &rows[1];
    let (vm, _) = build(&cfg(3, r.classes, 1.0), DType::F32, &Device::Cpu)?;
    assert_eq!(trainable_params(&vm), r.params + r.aux_params);
    let cityscapes = count::baseg(&cfg(3, 19, 1.0), (512, 1024));
    assert_eq!((cityscapes.params, cityscapes.flops), (49_529_818, 851_872_334_552), "425.9 GMACs");
    Ok(())
}

/// The segmentation, edge and auxiliary outputs match the reference's to 3e-4 of their scale in
/// f32 and 1e-9 in f64.
fn case_outputs_match_the_reference(dev: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(fixture(), dev)?;
    let x = &tensors["input"];
    assert_eq!(max_abs_diff(x, &formula_input("input", (2, 3, 48, 64), dev)?)?, 0.0, "input formula");
    for (dtype, tol) in [(DType::F32, 3e-4), (DType::F64, 1e-9)] {
        let (vm, net) = build(&cfg(3, 5, 1.0), dtype, dev)?;
        fill_by_formula(&vm, dtype, dev)?;
        let out = net.forward_with_edges(&x.to_dtype(dtype)?, &tensors["canny"].to_dtype(dtype)?, Mode::Eval, true)?;
        let aux = out.aux.expect("asked for");
        for (name, got) in [("logits", &out.logits), ("edge", &out.edge), ("aux", &aux)] {
            let want = &tensors[name];
            check_close(&format!("{name} {dtype:?}"), got, want, tol * common::max_abs(want)?, 1.0)?;
        }
    }
    Ok(())
}

device_tests!(case_outputs_match_the_reference);

/// The initialisation: the encoder as torchvision's ResNet (N(0, 2/(k²·Cout))), every other conv
/// PyTorch's default U(±1/sqrt(fan_in)) for weight and bias (standard deviation bound/√3), every
/// BatchNorm weight 1 (root mean squares within sampling error, `assert_rms_near`).
#[test]
fn initialisation() -> Result<()> {
    let (vm, _) = build(&cfg(3, 19, 1.0), DType::F64, &Device::Cpu)?;
    let data = vm.data().lock().unwrap();
    let values = |name: &str| -> Result<Vec<f64>> { data[name].as_tensor().flatten_all()?.to_vec1() };
    assert_rms_near(data["layer0.0.weight"].as_tensor(), (2.0f64 / (9.0 * 64.0)).sqrt(), "stem conv1")?;
    assert_rms_near(data["layer3.7.conv2.weight"].as_tensor(), (2.0f64 / (9.0 * 256.0)).sqrt(), "layer3 3×3")?;
    assert_rms_near(
        data["conv_sege.0.weight"].as_tensor(),
        (1.0f64 / (9.0 * 2048.0)).sqrt() / 3f64.sqrt(),
        "conv_sege 3×3",
    )?;
    assert_rms_near(data["cont_aggreg.v.weight"].as_tensor(), (1.0f64 / 2048.0).sqrt() / 3f64.sqrt(), "context V")?;
    let bias = values("cont_aggreg.m.bias")?;
    let bound = (1.0f64 / 512.0).sqrt();
    assert!(bias.iter().all(|b| b.abs() <= bound) && bias.iter().any(|&b| b != 0.0), "m.bias in ±{bound}");
    for (name, t) in data.iter() {
        if name.ends_with(".weight") && t.as_tensor().rank() == 1 {
            assert!(t.as_tensor().to_vec1::<f64>()?.iter().all(|&x| x == 1.0), "{name}");
        }
    }
    Ok(())
}

/// Shapes at a small width with 9 input channels (LSM-CE's): the outputs at the input size,
/// the edge map read from the first three channels; a size that is no multiple of 8 is refused.
/// Training is reproducible per seed and differs across seeds (the fusion's dropout).
#[test]
fn shapes_and_seeded_training() -> Result<()> {
    let dev = Device::Cpu;
    let (vm, net) = build(&cfg(9, 4, 0.125), DType::F32, &dev)?;
    assert_eq!(names_and_shapes(&vm)["layer0.0.weight"], [8, 9, 3, 3]);
    let x = rand_tensor(&[2, 9, 40, 56], 1, &dev)?;
    let out = net.forward_outputs(&x, Mode::Eval, true)?;
    assert_eq!(out.logits.dims(), [2, 4, 40, 56]);
    assert_eq!(out.edge.dims(), [2, 1, 40, 56]);
    assert_eq!(out.aux.expect("asked for").dims(), [2, 4, 40, 56]);
    assert!(net.forward_outputs(&x, Mode::Eval, false)?.aux.is_none());
    // The forward takes its edge map from the first three channels: given that map, the same.
    let canny = Positive.edges(&x.narrow(1, 0, 3)?)?;
    let given = net.forward_with_edges(&x, &canny, Mode::Eval, false)?;
    assert_eq!(max_abs_diff(&given.logits, &net.forward_mode(&x, Mode::Eval)?)?, 0.0);
    let err = net.forward_mode(&rand_tensor(&[1, 9, 36, 64], 1, &dev)?, Mode::Eval).expect_err("36");
    assert!(err.to_string().contains("multiples of 8"), "{err}");
    common::training_is_seeded(9, |x, mode| net.forward_mode(x, mode))
}

/// Forty Adam steps of cross-entropy on one batch take it below 30 % of its start.
#[test]
fn loss_falls_on_a_fixed_batch() -> Result<()> {
    let dev = Device::Cpu;
    let (vm, net) = build(&cfg(3, 4, 0.125), DType::F32, &dev)?;
    common::cross_entropy_falls(&vm, |x, mode| net.forward_mode(x, mode))
}
