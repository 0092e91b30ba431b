//! BiSeNetV2 against mmsegmentation 1.2.2: its `BiSeNetV2` backbone, decode head and four
//! auxiliary `FCNHead`s (the default config), every weight set by the formula of
//! data-fixtures/make_deeplab_parity.py, run by PyTorch 2.15 in float64 and eval mode on a
//! (2, 3, 64, 96) batch. The fixture (data-fixtures/parity/bisenetv2.safetensors, made by
//! data-fixtures/make_bisenetv2_parity.py) holds the input, the main logits resized to the
//! input, the auxiliary logits at their strides and, as metadata, mmseg's state_dict names and
//! its own parameter and FLOP counts. Our model, built with the same names and filled by the
//! same formula, must give the same logits to 1e-4 in f32; its counts must equal mmseg's. Then
//! the blocks' shapes, the channel dropout's seeding, and a loss that falls on a fixed batch
//! with the auxiliary heads in it.

mod common;
use advent_testkit::device_tests;

use std::path::PathBuf;

use advent_models::count;
use advent_models::{BiSeNetV2, BiSeNetV2Config, Mode};
use advent_nn::loss::{cross_entropy2d, IGNORE_INDEX};
use advent_testkit::{max_abs_diff, names_and_shapes, trainable_params};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{adam_losses, check_close, fill_by_formula, fixed_batch, formula_input, rand_tensor, reseed};

fn fixture() -> PathBuf {
    common::parity_fixture("bisenetv2.safetensors")
}

fn cfg(in_channels: usize, num_classes: usize, width: f64) -> BiSeNetV2Config {
    BiSeNetV2Config { in_channels, num_classes, width }
}

fn build(cfg: &BiSeNetV2Config, dtype: DType, dev: &Device) -> Result<(VarMap, BiSeNetV2)> {
    let vm = VarMap::new();
    let net = BiSeNetV2::new(cfg, VarBuilder::from_varmap(&vm, dtype, dev))?;
    Ok((vm, net))
}

/// Our VarMap holds exactly mmseg's state_dict entries (less `num_batches_tracked`), with its
/// shapes.
#[test]
fn names_and_shapes_are_mmsegs() -> Result<()> {
    let theirs = common::fixture_names(&fixture());
    let (vm, _) = build(&cfg(3, 5, 1.0), DType::F32, &Device::Cpu)?;
    assert_eq!(names_and_shapes(&vm), theirs);
    Ok(())
}

/// Parameters (inference network and auxiliary heads) and FLOPs equal mmseg's own counts
/// (`sum(p.numel())`, `FlopCounterMode`) for every configuration the fixture holds, and the
/// built model's variables agree; at 512×1024 with 19 classes that is BASELINES.md's 3.36 M
/// (+ 11.45 M auxiliary) and 24.6 GMACs.
#[test]
fn counts_equal_mmsegs() -> Result<()> {
    let rows = common::fixture_counts(&fixture());
    assert_eq!(rows.len(), 3);
    for r in &rows {
        let c = cfg(3, r.classes, 1.0);
        let main = count::bisenetv2(&c, (r.h, r.w));
        let aux = count::bisenetv2_aux(&c, (r.h, r.w));
        assert_eq!((main.params, aux.params, main.flops), (r.params, r.aux_params, r.flops), "{} classes", r.classes);
        let (vm, _) = build(&c, DType::F32, &Device::Cpu)?;
        assert_eq!(trainable_params(&vm), r.params + r.aux_params);
    }
    let cityscapes = count::bisenetv2(&cfg(3, 19, 1.0), (512, 1024));
    assert_eq!(cityscapes.params, 3_358_883);
    assert_eq!(count::bisenetv2_aux(&cfg(3, 19, 1.0), (512, 1024)).params, 11_445_372);
    assert_eq!(cityscapes.flops, 49_206_624_256, "24.6 GMACs");
    Ok(())
}

/// The main logits (resized to the input) and the four auxiliary heads' logits match mmseg's
/// to 1e-4 in f32 and 1e-9 in f64; the input is the formula's (checked against the fixture).
fn case_logits_match_mmseg(dev: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(fixture(), dev)?;
    let x = &tensors["input"];
    assert_eq!(max_abs_diff(x, &formula_input("input", (2, 3, 64, 96), dev)?)?, 0.0, "input formula");
    for (dtype, tol) in [(DType::F32, 1e-4), (DType::F64, 1e-9)] {
        let (vm, net) = build(&cfg(3, 5, 1.0), dtype, dev)?;
        fill_by_formula(&vm, dtype, dev)?;
        let x = x.to_dtype(dtype)?;
        check_close(&format!("logits {dtype:?}"), &net.forward_mode(&x, Mode::Eval)?, &tensors["logits"], tol, 0.1)?;
        let out = net.forward_heads(&x, Mode::Eval, true)?;
        for (i, a) in out.aux.iter().enumerate() {
            check_close(&format!("aux{i} {dtype:?}"), a, &tensors[&format!("aux{i}")], tol, 0.1)?;
        }
    }
    Ok(())
}

device_tests!(case_logits_match_mmseg);

/// Shapes of every output at a small width with 9 input channels (LSM-CE's), the heads'
/// strides, and the refusal of a size that is no multiple of 32.
#[test]
fn outputs_have_the_heads_strides() -> Result<()> {
    let dev = Device::Cpu;
    let c = cfg(9, 4, 0.125);
    let (vm, net) = build(&c, DType::F32, &dev)?;
    let names = names_and_shapes(&vm);
    assert_eq!(names["backbone.detail.detail_branch.0.0.conv.weight"], [8, 9, 3, 3]);
    assert_eq!(names["backbone.semantic.stage1.conv_first.conv.weight"], [2, 9, 3, 3]);
    assert_eq!(names["backbone.semantic.stage1.convs.0.conv.weight"], [1, 2, 1, 1], "the stem's half, at least 1");
    assert_eq!(names["backbone.semantic.stage2.0.dwconv.0.conv.weight"], [12, 1, 3, 3], "expansion 6 of 2");
    let x = rand_tensor(&[2, 9, 64, 96], 1, &dev)?;
    let out = net.forward_heads(&x, Mode::Eval, true)?;
    assert_eq!(out.logits.dims(), [2, 4, 8, 12]);
    let dims: Vec<Vec<usize>> = out.aux.iter().map(|a| a.dims().to_vec()).collect();
    assert_eq!(dims, [[2, 4, 16, 24], [2, 4, 8, 12], [2, 4, 4, 6], [2, 4, 2, 3]]);
    let (main, aux) = net.forward_with_aux(&x, Mode::Eval, true)?;
    assert_eq!(main.dims(), [2, 4, 64, 96]);
    assert!(aux.iter().all(|a| a.dims() == [2, 4, 64, 96]));
    assert!(net.forward_mode(&x, Mode::Eval)?.dims() == [2, 4, 64, 96]);
    let err = net.forward_mode(&rand_tensor(&[1, 9, 48, 64], 1, &dev)?, Mode::Eval).expect_err("48 is no multiple");
    assert!(err.to_string().contains("multiples of 32"), "{err}");
    Ok(())
}

/// In training the heads' channel dropout comes from the mode's seed alone: the same seed
/// gives the same logits, another seed other logits; evaluation has no dropout.
#[test]
fn training_dropout_is_seeded() -> Result<()> {
    let dev = Device::Cpu;
    let (vm, net) = build(&cfg(3, 3, 0.25), DType::F32, &dev)?;
    reseed(&vm, &dev)?;
    let x = rand_tensor(&[2, 3, 32, 64], 2, &dev)?;
    let run = |seed| net.forward_with_aux(&x, Mode::Train { dropout_seed: seed }, true);
    let (a, aa) = run(5)?;
    let (b, ab) = run(5)?;
    assert_eq!(max_abs_diff(&a, &b)?, 0.0);
    assert_eq!(max_abs_diff(&aa[3], &ab[3])?, 0.0);
    let (c, _) = run(6)?;
    assert!(max_abs_diff(&a, &c)? > 1e-4, "another seed, another mask");
    let e1 = net.forward_mode(&x, Mode::Eval)?;
    let e2 = net.forward_mode(&x, Mode::Eval)?;
    assert_eq!(max_abs_diff(&e1, &e2)?, 0.0);
    Ok(())
}

/// Forty Adam steps on one batch with the main and the four auxiliary losses (weight 1 each,
/// as mmseg's config) take the main loss below 30 % of its start.
#[test]
fn loss_falls_on_a_fixed_batch() -> Result<()> {
    let dev = Device::Cpu;
    let (vm, net) = build(&cfg(3, 4, 0.25), DType::F32, &dev)?;
    reseed(&vm, &dev)?;
    let (x, y) = fixed_batch(&dev)?;
    let ce = |t: &Tensor| cross_entropy2d(t, &y, IGNORE_INDEX, None);
    let losses = adam_losses(&vm, 40, |step| {
        let (main, aux) = net.forward_with_aux(&x, Mode::Train { dropout_seed: step }, true)?;
        let main = ce(&main)?;
        let total = aux.iter().try_fold(main.clone(), |sum, a| sum + ce(a)?)?;
        Ok((main, total))
    })?;
    assert!(losses[39] < 0.3 * losses[0], "loss {} → {}", losses[0], losses[39]);
    Ok(())
}
