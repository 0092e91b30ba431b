//! TopFormer-Base against its authors' code (hustvl/TopFormer at commit cc0f436, run by PyTorch
//! 2.15 in float64 and eval mode), every weight set by the formula of
//! data-fixtures/make_deeplab_parity.py, on a (2, 3, 96, 160) batch, where the 1/64 token grid
//! is 2×3 and most adaptive pooling windows overlap. The fixture
//! (data-fixtures/parity/topformer.safetensors, made by data-fixtures/make_topformer_parity.py
//! from a checkout of that repository) holds the input, the logits, the attention blocks'
//! output tokens and, as metadata, the reference's state_dict names and its own parameter and
//! FLOP counts. Our model, built with the same names and filled by the same formula, must give
//! the same tokens and logits (to 1e-4 of their scale in f32); its counts must equal the
//! reference's. Then the reference's initialisation, the shapes, seeded training and a loss
//! that falls on a fixed batch.

mod common;
use advent_testkit::device_tests;

use std::path::PathBuf;

use advent_models::count;
use advent_models::{Mode, TopFormer, TopFormerConfig};
use advent_testkit::{assert_rms_near, max_abs_diff, names_and_shapes, trainable_params};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{check_close, fill_by_formula, formula_input, rand_tensor};

fn fixture() -> PathBuf {
    common::parity_fixture("topformer.safetensors")
}

fn build(cfg: &TopFormerConfig, dtype: DType, dev: &Device) -> Result<(VarMap, TopFormer)> {
    let vm = VarMap::new();
    let net = TopFormer::new(cfg, VarBuilder::from_varmap(&vm, dtype, dev))?;
    Ok((vm, net))
}

/// Our VarMap holds exactly the reference's state_dict entries (less `num_batches_tracked`),
/// with its shapes.
#[test]
fn names_and_shapes_are_the_references() -> Result<()> {
    let theirs = common::fixture_names(&fixture());
    let (vm, _) = build(&TopFormerConfig::base(3, 5, 1.0), DType::F32, &Device::Cpu)?;
    assert_eq!(names_and_shapes(&vm), theirs);
    Ok(())
}

/// Parameters and FLOPs (the attention's products included) equal the reference's own counts
/// for every configuration the fixture holds, and the built model's variables agree: at
/// 512×1024 with 19 classes and the Cityscapes head that is BASELINES.md's 4.84 M and
/// 2.70 GMACs, with the ADE20K head (256 channels, 150 classes) its 5.06 M.
#[test]
fn counts_equal_the_references() -> Result<()> {
    let rows = common::fixture_counts(&fixture());
    assert_eq!(rows.len(), 4);
    for r in &rows {
        let c = TopFormerConfig {
            head_channels: r.head.expect("head channels"),
            ..TopFormerConfig::base(3, r.classes, 1.0)
        };
        let got = count::topformer(&c, (r.h, r.w));
        assert_eq!((got.params, got.flops), (r.params, r.flops), "{} classes at {}×{}", r.classes, r.h, r.w);
        let (vm, _) = build(&c, DType::F32, &Device::Cpu)?;
        assert_eq!(trainable_params(&vm), r.params);
    }
    let cityscapes = count::topformer(&TopFormerConfig::base(3, 19, 1.0), (512, 1024));
    assert_eq!((cityscapes.params, cityscapes.flops), (4_839_667, 5_394_006_016), "2.70 GMACs");
    let ade = TopFormerConfig { head_channels: 256, ..TopFormerConfig::base(3, 150, 1.0) };
    assert_eq!(count::topformer(&ade, (512, 512)).params, 5_062_646);
    Ok(())
}

/// The tokens and the logits match the reference's to 1e-4 of their scale in f32 and 1e-9 in
/// f64.
fn case_outputs_match_the_reference(dev: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(fixture(), dev)?;
    let x = &tensors["input"];
    assert_eq!(max_abs_diff(x, &formula_input("input", (2, 3, 96, 160), dev)?)?, 0.0, "input formula");
    for (dtype, tol) in [(DType::F32, 1e-4), (DType::F64, 1e-9)] {
        let (vm, net) = build(&TopFormerConfig::base(3, 5, 1.0), dtype, dev)?;
        fill_by_formula(&vm, dtype, dev)?;
        let x = x.to_dtype(dtype)?;
        let tokens = net.tokens(&net.pyramid(&x, false)?, Mode::Eval)?;
        let rel = |t: &Tensor| -> Result<f64> { Ok(tol * common::max_abs(t)?) };
        check_close(&format!("tokens {dtype:?}"), &tokens, &tensors["tokens"], rel(&tensors["tokens"])?, 1.0)?;
        let logits = net.forward_mode(&x, Mode::Eval)?;
        check_close(&format!("logits {dtype:?}"), &logits, &tensors["logits"], rel(&tensors["logits"])?, 1.0)?;
    }
    Ok(())
}

device_tests!(case_outputs_match_the_reference);

/// The reference's initialisation: the attention's output BatchNorm weights start at 0, every
/// other BatchNorm weight at 1; the depthwise convs at N(0, 2/k²), the dense ones at
/// N(0, 2/(k²·Cout)), `conv_seg` at N(0, 0.01²) (root mean squares within sampling error,
/// `assert_rms_near`).
#[test]
fn initialisation_is_the_references() -> Result<()> {
    let (vm, _) = build(&TopFormerConfig::base(3, 19, 1.0), DType::F64, &Device::Cpu)?;
    let data = vm.data().lock().unwrap();
    for (name, t) in data.iter() {
        if name.ends_with("bn.weight") {
            let v: Vec<f64> = t.as_tensor().to_vec1()?;
            let want = if name.contains(".attn.proj.") { 0.0 } else { 1.0 };
            assert!(v.iter().all(|&x| x == want), "{name}");
        }
    }
    assert_rms_near(data["backbone.tpm.layer9.conv.2.c.weight"].as_tensor(), (2.0f64 / 25.0).sqrt(), "5×5 depthwise")?;
    assert_rms_near(
        data["backbone.trans.transformer_blocks.0.mlp.dwconv.weight"].as_tensor(),
        (2.0f64 / 9.0).sqrt(),
        "MLP depthwise",
    )?;
    assert_rms_near(
        data["backbone.trans.transformer_blocks.0.mlp.fc1.c.weight"].as_tensor(),
        (2.0f64 / 768.0).sqrt(),
        "1×1 to 768",
    )?;
    assert_rms_near(
        data["backbone.SIM.1.global_act.conv.weight"].as_tensor(),
        (2.0f64 / 128.0).sqrt(),
        "injection 1×1",
    )?;
    assert_rms_near(data["decode_head.conv_seg.weight"].as_tensor(), 0.01, "conv_seg")?;
    Ok(())
}

/// Shapes at a small width with 9 input channels (LSM-CE's): the taps at 1/4 … 1/32, the
/// tokens on the 1/64 grid rounded up, the logits at the input size; a size that is no
/// multiple of 32 is refused. Training is reproducible per seed, and differs across seeds
/// (drop path and dropout).
#[test]
fn shapes_and_seeded_training() -> Result<()> {
    let dev = Device::Cpu;
    let cfg = TopFormerConfig::base(9, 4, 0.25);
    let (vm, net) = build(&cfg, DType::F32, &dev)?;
    assert_eq!(names_and_shapes(&vm)["backbone.tpm.stem.0.c.weight"], [4, 9, 3, 3]);
    let x = rand_tensor(&[2, 9, 96, 160], 1, &dev)?;
    let taps = net.pyramid(&x, false)?;
    let dims: Vec<Vec<usize>> = taps.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(dims, [[2, 8, 24, 40], [2, 16, 12, 20], [2, 32, 6, 10], [2, 40, 3, 5]]);
    assert_eq!(cfg.tap_sizes((96, 160)), [(24, 40), (12, 20), (6, 10), (3, 5)]);
    assert_eq!(cfg.token_grid((96, 160)), (2, 3));
    assert_eq!(net.tokens(&taps, Mode::Eval)?.dims(), [2, 96, 2, 3]);
    assert_eq!(net.forward_mode(&x, Mode::Eval)?.dims(), [2, 4, 96, 160]);
    let err = net.forward_mode(&rand_tensor(&[1, 9, 48, 64], 1, &dev)?, Mode::Eval).expect_err("48");
    assert!(err.to_string().contains("multiples of 32"), "{err}");
    common::training_is_seeded(9, |x, mode| net.forward_mode(x, mode))?;
    // The tokens differ across seeds by drop path alone (no dropout before them).
    common::training_is_seeded(9, |x, mode| net.tokens(&net.pyramid(x, true)?, mode))
}

/// Forty Adam steps on one batch with the reference's loss (cross-entropy) take it below 30 %
/// of its start. (The first steps move little: the attention's output BatchNorm starts at 0,
/// so no gradient reaches the attention until its weight has moved.)
#[test]
fn loss_falls_on_a_fixed_batch() -> Result<()> {
    let dev = Device::Cpu;
    let (vm, net) = build(&TopFormerConfig::base(3, 4, 0.5), DType::F32, &dev)?;
    common::cross_entropy_falls(&vm, |x, mode| net.forward_mode(x, mode))
}
