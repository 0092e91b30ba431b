//! AttaNet against the authors' code (songqi-github/AttaNet at commit 7ccb67b, run by PyTorch
//! 2.15 in float64 and eval mode), every weight set by the formula of
//! data-fixtures/make_deeplab_parity.py, on a (2, 3, 64, 96) batch. The fixture
//! (data-fixtures/parity/attanet.safetensors, made by data-fixtures/make_attanet_parity.py from
//! a checkout of that repository) holds the input, the main and both auxiliary outputs and, as
//! metadata, the reference's state_dict names (less its unused `fc`) and its own parameter and
//! FLOP counts. Our model, built with the same names and filled by the same formula, must give
//! the same outputs to 1e-4 in f32; its counts must equal the reference's. Then the strip
//! attention against a hand computation, the outputs' shapes, and a loss (OHEM on all three
//! outputs, as the reference trains) that falls on a fixed batch.

mod common;
use advent_testkit::device_tests;

use std::path::PathBuf;

use advent_models::count;
use advent_models::{strip_attention, AttaNet, AttaNetConfig, Mode};
use advent_nn::loss::{ohem_cross_entropy2d, IGNORE_INDEX};
use advent_testkit::{max_abs_diff, names_and_shapes, trainable_params};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{adam_losses, check_close, fill_by_formula, fixed_batch, formula_input, rand_tensor, reseed};

fn fixture() -> PathBuf {
    common::parity_fixture("attanet.safetensors")
}

fn cfg(in_channels: usize, num_classes: usize, width: f64) -> AttaNetConfig {
    AttaNetConfig { in_channels, num_classes, width }
}

fn build(cfg: &AttaNetConfig, dtype: DType, dev: &Device) -> Result<(VarMap, AttaNet)> {
    let vm = VarMap::new();
    let net = AttaNet::new(cfg, VarBuilder::from_varmap(&vm, dtype, dev))?;
    Ok((vm, net))
}

/// Our VarMap holds exactly the reference's state_dict entries (less `num_batches_tracked`
/// and the ResNet's unused `fc`), with its shapes.
#[test]
fn names_and_shapes_are_the_references() -> Result<()> {
    let theirs = common::fixture_names(&fixture());
    let (vm, _) = build(&cfg(3, 5, 1.0), DType::F32, &Device::Cpu)?;
    assert_eq!(names_and_shapes(&vm), theirs);
    Ok(())
}

/// Parameters (inference network and auxiliary outputs) and FLOPs (the strip attention's
/// batched products included) equal the reference's own counts for every configuration the
/// fixture holds, and the built model's variables agree; at 512×1024 with 19 classes that is
/// BASELINES.md's 12.64 M and 22.9 GMACs.
#[test]
fn counts_equal_the_references() -> Result<()> {
    let rows = common::fixture_counts(&fixture());
    assert_eq!(rows.len(), 3);
    for r in &rows {
        let c = cfg(3, r.classes, 1.0);
        let main = count::attanet(&c, (r.h, r.w));
        let aux = count::attanet_aux(&c, (r.h, r.w));
        assert_eq!((main.params, aux.params, main.flops), (r.params, r.aux_params, r.flops), "{} classes", r.classes);
        let (vm, _) = build(&c, DType::F32, &Device::Cpu)?;
        assert_eq!(trainable_params(&vm), r.params + r.aux_params);
    }
    let cityscapes = count::attanet(&cfg(3, 19, 1.0), (512, 1024));
    assert_eq!(cityscapes.params, 12_639_424);
    assert_eq!(cityscapes.flops, 45_707_460_608, "22.85 GMACs");
    Ok(())
}

/// The main and both auxiliary outputs match the reference's to 1e-4 in f32 and 1e-9 in f64.
fn case_outputs_match_the_reference(dev: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(fixture(), dev)?;
    let x = &tensors["input"];
    assert_eq!(max_abs_diff(x, &formula_input("input", (2, 3, 64, 96), dev)?)?, 0.0, "input formula");
    for (dtype, tol) in [(DType::F32, 1e-4), (DType::F64, 1e-9)] {
        let (vm, net) = build(&cfg(3, 5, 1.0), dtype, dev)?;
        fill_by_formula(&vm, dtype, dev)?;
        let (main, aux) = net.forward_with_aux(&x.to_dtype(dtype)?, Mode::Eval, true)?;
        check_close(&format!("logits {dtype:?}"), &main, &tensors["logits"], tol, 1.0)?;
        check_close(&format!("aux1 {dtype:?}"), &aux[0], &tensors["aux1"], tol, 1.0)?;
        check_close(&format!("aux2 {dtype:?}"), &aux[1], &tensors["aux2"], tol, 1.0)?;
    }
    Ok(())
}

/// The strip attention by hand on a 2×2 map with one channel and one key channel: q = (0, 1)
/// for the two columns, k = (0, ln 3, −ln 3, 0) for the four positions, so the softmax over
/// the columns at each position is (1/2, 1/2), (1/4, 3/4), (3/4, 1/4), (1/2, 1/2); with
/// v = (2, 6) the attended values are 4, 5, 3, 4, added to x = (1, 2, 3, 4).
fn case_strip_attention_by_hand(dev: &Device) -> Result<()> {
    let x = Tensor::new(&[1.0f64, 2.0, 3.0, 4.0], dev)?.reshape((1, 1, 2, 2))?;
    let q = Tensor::new(&[0.0f64, 1.0], dev)?.reshape((1, 2, 1))?;
    let l3 = 3f64.ln();
    let k = Tensor::new(&[0.0f64, l3, -l3, 0.0], dev)?.reshape((1, 1, 4))?;
    let v = Tensor::new(&[2.0f64, 6.0], dev)?.reshape((1, 1, 2))?;
    let y = strip_attention(&x, &q, &k, &v)?.flatten_all()?.to_vec1::<f64>()?;
    let want = [5.0, 7.0, 6.0, 8.0];
    for (g, w) in y.iter().zip(want) {
        assert!((g - w).abs() < 1e-12, "{y:?} against {want:?}");
    }
    Ok(())
}

device_tests!(case_outputs_match_the_reference, case_strip_attention_by_hand);

/// Shapes at a small width with 9 input channels (LSM-CE's): the decoded maps at 1/8, 1/16
/// and 1/8, the outputs at the input size; a size that is no multiple of 32 is refused.
#[test]
fn outputs_have_the_input_size() -> Result<()> {
    let dev = Device::Cpu;
    let (vm, net) = build(&cfg(9, 4, 0.125), DType::F32, &dev)?;
    assert_eq!(names_and_shapes(&vm)["head.resnet.conv1.weight"], [8, 9, 7, 7]);
    let x = rand_tensor(&[2, 9, 64, 96], 1, &dev)?;
    let feats = net.encoder().forward_features(&x, false)?;
    let maps = net.decode(&feats, false)?;
    let dims: Vec<Vec<usize>> = maps.iter().map(|m| m.dims().to_vec()).collect();
    assert_eq!(dims, [[2, 16, 8, 12], [2, 16, 4, 6], [2, 16, 8, 12]]);
    let (main, aux) = net.forward_with_aux(&x, Mode::Eval, true)?;
    assert_eq!(main.dims(), [2, 4, 64, 96]);
    assert!(aux.len() == 2 && aux.iter().all(|a| a.dims() == [2, 4, 64, 96]));
    assert!(net.forward_with_aux(&x, Mode::Eval, false)?.1.is_empty());
    let err = net.forward_mode(&rand_tensor(&[1, 9, 48, 64], 1, &dev)?, Mode::Eval).expect_err("48");
    assert!(err.to_string().contains("multiples of 32"), "{err}");
    Ok(())
}

/// Forty Adam steps on one batch with the reference's loss (OHEM cross-entropy, threshold 0.7,
/// at least H·W/2 pixels, on the main and both auxiliary outputs) take the main output's
/// loss below 30 % of its start; the dropout of a step comes from its seed.
#[test]
fn loss_falls_on_a_fixed_batch() -> Result<()> {
    let dev = Device::Cpu;
    let (vm, net) = build(&cfg(3, 4, 0.25), DType::F32, &dev)?;
    reseed(&vm, &dev)?;
    let (x, y) = fixed_batch(&dev)?;
    let ohem = |t: &Tensor| ohem_cross_entropy2d(t, &y, IGNORE_INDEX, 0.7, 32 * 64 / 2);
    let a = net.forward_with_aux(&x, Mode::Train { dropout_seed: 9 }, true)?;
    let b = net.forward_with_aux(&x, Mode::Train { dropout_seed: 9 }, true)?;
    assert_eq!(max_abs_diff(&a.0, &b.0)?, 0.0, "the same seed, the same step");
    let losses = adam_losses(&vm, 40, |step| {
        let (main, aux) = net.forward_with_aux(&x, Mode::Train { dropout_seed: step }, true)?;
        let main = ohem(&main)?;
        let total = aux.iter().try_fold(main.clone(), |sum, a| sum + ohem(a)?)?;
        Ok((main, total))
    })?;
    assert!(losses[39] < 0.3 * losses[0], "loss {} → {}", losses[0], losses[39]);
    Ok(())
}
