//! Parity with segmentation_models.pytorch: smp 0.6.0's `DeepLabV3Plus("resnet18",
//! encoder_weights=None, in_channels=3, classes=5)` with every weight set by a formula
//! (described in data-fixtures/make_deeplab_parity.py, implemented again here), run by
//! PyTorch 2.15 in float64 and eval mode on two fixed batches, (2, 3, 64, 96) and
//! (2, 3, 32, 640). The fixture (data-fixtures/parity/deeplabv3plus_resnet18.safetensors, made
//! by that script) holds the first input, both batches' logits and, as metadata, smp's
//! state_dict names and shapes. Our model, built with the same names and filled by the same
//! formula, must give the same logits to 1e-4 (max abs) in f32, and far closer in f64.

mod common;
use advent_testkit::device_tests;

use std::collections::BTreeMap;
use std::path::PathBuf;

use advent_models::{Backbone, DeepLabV3Plus};
use advent_testkit::{max_abs_diff, names_and_shapes, safetensors_metadata};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{deeplab, fill_by_formula, formula_input, max_abs};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data-fixtures/parity/deeplabv3plus_resnet18.safetensors")
}

fn filled_model(dtype: DType, dev: &Device) -> Result<(VarMap, DeepLabV3Plus)> {
    let vm = VarMap::new();
    let model = DeepLabV3Plus::new(&deeplab(Backbone::ResNet18, 3, 5, 1.0), VarBuilder::from_varmap(&vm, dtype, dev))?;
    fill_by_formula(&vm, dtype, dev)?;
    Ok((vm, model))
}

/// Our VarMap holds exactly smp's state_dict entries (less `num_batches_tracked`), with
/// smp's shapes.
#[test]
fn names_and_shapes_are_smps() -> Result<()> {
    let meta = safetensors_metadata(&fixture());
    let smp: Vec<(String, Vec<usize>)> = serde_json::from_str(&meta["state_dict"]).expect("state_dict list");
    assert_eq!(smp.len(), 152);
    let smp: BTreeMap<String, Vec<usize>> = smp.into_iter().collect();
    let vm = VarMap::new();
    DeepLabV3Plus::new(
        &deeplab(Backbone::ResNet18, 3, 5, 1.0),
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )?;
    assert_eq!(names_and_shapes(&vm), smp);
    Ok(())
}

/// Our logits against PyTorch's for `x`, in f32 and f64, each within its tolerance.
fn check(name: &str, x: &Tensor, want: &Tensor, tols: [(DType, f64); 2], dev: &Device) -> Result<()> {
    let scale = max_abs(want)?;
    assert!(scale > 1.0, "{name}: logits too small to test anything: max |logit| {scale}");
    for (dtype, tol) in tols {
        let (_, model) = filled_model(dtype, dev)?;
        let got = model.forward_t(&x.to_dtype(dtype)?, false)?;
        assert_eq!(got.dims(), want.dims());
        let err = max_abs_diff(&got, want)?;
        eprintln!("parity {name} {dtype:?}: max abs error {err:e} (max |logit| {scale:.3})");
        assert!(err < tol, "{name} {dtype:?}: max abs error {err:e} ≥ {tol:e}");
    }
    Ok(())
}

/// (2, 3, 64, 96): the input is the formula's u_i of "input" (checked against the fixture's
/// copy); the logits (f64 in the fixture) match to 1e-4 in f32 and 1e-9 in f64. The
/// stride-16 map is 4×6, narrower than every ASPP rate, so only centre taps count there.
fn case_logits_match_pytorch(dev: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(fixture(), dev)?;
    let (x, want) = (&tensors["input"], &tensors["logits"]);
    assert_eq!(max_abs_diff(x, &formula_input("input", (2, 3, 64, 96), dev)?)?, 0.0, "input formula");
    check("64x96", x, want, [(DType::F32, 1e-4), (DType::F64, 1e-9)], dev)
}

/// (2, 3, 32, 640): a 2×40 stride-16 map, so the ASPP's dilated taps at 12, 24 and 36 all
/// reach real cells. The fixture's logits are f32 (rounding ≤ 3e-7 at |logit| < 5), so the
/// f64 model is held to 1e-6.
fn case_wide_logits_match_pytorch(dev: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(fixture(), dev)?;
    let x = formula_input("wide_input", (2, 3, 32, 640), dev)?;
    check("32x640", &x, &tensors["wide_logits"], [(DType::F32, 1e-4), (DType::F64, 1e-6)], dev)
}

device_tests!(case_logits_match_pytorch, case_wide_logits_match_pytorch);
