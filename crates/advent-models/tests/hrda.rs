//! HRDA against its authors' code (lhoyer/HRDA at commit c370b5b: `HRDAEncoderDecoder`,
//! `HRDAHead`, `DAFormerHead` and MiT-B0, run by PyTorch 2.15 in float64 and eval mode), every
//! weight set by the formula of data-fixtures/make_deeplab_parity.py, on a (1, 3, 64, 128)
//! image. The fixture (data-fixtures/parity/hrda.safetensors, made by
//! data-fixtures/make_hrda_parity.py from a checkout of that repository) holds the input, the
//! training pass's fused and detail logits for a fixed detail crop, the inference logits (nine
//! sliding detail crops) and, as metadata, the reference's state_dict names and its own
//! parameter and FLOP counts. Our model, built with the same names and filled by the same
//! formula, must give the same outputs (to 1e-4 of their scale in f32, 1e-9 in f64); its counts
//! must equal the reference's. Then the crop and sliding geometry, the shapes with a ResNet
//! encoder, seeded training and a loss that falls on a fixed batch.

mod common;
use advent_testkit::device_tests;

use std::path::PathBuf;

use advent_models::count;
use advent_models::{crop_box, slide_boxes, Backbone, CropBox, Hrda, HrdaConfig, HrdaEncoder, Mode};
use advent_testkit::{max_abs_diff, names_and_shapes, trainable_params};
use candle_core::{DType, Device, Result};
use candle_nn::{VarBuilder, VarMap};
use common::{check_close, fill_by_formula, formula_input, rand_tensor};

fn fixture() -> PathBuf {
    common::parity_fixture("hrda.safetensors")
}

fn cfg(in_channels: usize, num_classes: usize, width: f64, encoder: HrdaEncoder) -> HrdaConfig {
    HrdaConfig { in_channels, num_classes, width, encoder }
}

fn build(cfg: &HrdaConfig, dtype: DType, dev: &Device) -> Result<(VarMap, Hrda)> {
    let vm = VarMap::new();
    let net = Hrda::new(cfg, VarBuilder::from_varmap(&vm, dtype, dev))?;
    Ok((vm, net))
}

/// Our VarMap holds exactly the reference segmentor's state_dict entries (less
/// `num_batches_tracked`), with its shapes.
#[test]
fn names_and_shapes_are_the_references() -> Result<()> {
    let theirs = common::fixture_names(&fixture());
    let (vm, _) = build(&cfg(3, 5, 1.0, HrdaEncoder::MitB0), DType::F32, &Device::Cpu)?;
    assert_eq!(names_and_shapes(&vm), theirs);
    Ok(())
}

/// Parameters and FLOPs of inference (the context pass, the scale attention and nine sliding
/// detail crops) equal the reference's own counts: with MiT-B5 at 512×1024 and 19 classes that
/// is BASELINES.md's 85.69 M (MiT-B5 alone 81.44 M).
#[test]
fn counts_equal_the_references() -> Result<()> {
    let rows = common::fixture_counts(&fixture());
    assert_eq!(rows.len(), 3);
    for (r, encoder) in rows.iter().zip([HrdaEncoder::MitB0, HrdaEncoder::MitB5, HrdaEncoder::MitB0]) {
        let got = count::hrda(&cfg(3, r.classes, 1.0, encoder), (r.h, r.w));
        assert_eq!(
            (got.params, got.flops),
            (r.params, r.flops),
            "{encoder:?}, {} classes at {}×{}",
            r.classes,
            r.h,
            r.w
        );
    }
    let (vm, _) = build(&cfg(3, 5, 1.0, HrdaEncoder::MitB0), DType::F32, &Device::Cpu)?;
    assert_eq!(trainable_params(&vm), rows[2].params);
    let b5 = count::hrda(&cfg(3, 19, 1.0, HrdaEncoder::MitB5), (512, 1024));
    assert_eq!(b5.params, 85_685_990, "85.69 M");
    Ok(())
}

/// The training pass (the fixture's crop, eval mode) and inference match the reference's to
/// 1e-4 of their scale in f32 and 1e-9 in f64, except inference in f64 (1e-7): the reference's
/// `decode_hr` sums the sliding crops' logits into a float32 buffer (`torch.zeros` without a
/// dtype) even in a float64 model, so its f64 logits carry float32 rounding (measured 2.6e-8 of
/// the scale).
fn case_outputs_match_the_reference(dev: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(fixture(), dev)?;
    let x = &tensors["input"];
    assert_eq!(max_abs_diff(x, &formula_input("input", (1, 3, 64, 128), dev)?)?, 0.0, "input formula");
    let meta = advent_testkit::safetensors_metadata(&fixture());
    let b: Vec<usize> = serde_json::from_str(&meta["box"]).expect("the crop box");
    let crop = CropBox { y1: b[0], y2: b[1], x1: b[2], x2: b[3] };
    for (dtype, tol) in [(DType::F32, 1e-4), (DType::F64, 1e-9)] {
        let (vm, net) = build(&cfg(3, 5, 1.0, HrdaEncoder::MitB0), dtype, dev)?;
        fill_by_formula(&vm, dtype, dev)?;
        let x = x.to_dtype(dtype)?;
        let out = net.forward_train(&x, crop, Mode::Eval)?;
        let logits = net.forward_eval(&x)?;
        for (name, got) in [("fused", &out.fused), ("detail", &out.detail), ("logits", &logits)] {
            let want = &tensors[name];
            let tol = if name == "logits" && dtype == DType::F64 { 1e-7 } else { tol };
            check_close(&format!("{name} {dtype:?}"), got, want, tol * common::max_abs(want)?, 0.5)?;
        }
    }
    Ok(())
}

device_tests!(case_outputs_match_the_reference);

/// The detail crop is half of each side with its corner on multiples of 8 drawn as the
/// reference draws them, `randint(0, (margin + 1) // 8) · 8`, which never reaches the last
/// corner: on 64×128 the margins 32 and 64 give rows 0..=24 (4) and columns 0..=56 (8), every
/// one drawn over the seeds; the sliding crops are the reference's: half a
/// crop's stride, the last of a row moved back inside, three by three on 64×128.
#[test]
fn crop_and_sliding_geometry() {
    let mut seen = std::collections::BTreeSet::new();
    for seed in 0..400 {
        let c = crop_box((64, 128), seed);
        assert_eq!((c.y2 - c.y1, c.x2 - c.x1), (32, 64));
        assert!(c.y1.is_multiple_of(8) && c.x1.is_multiple_of(8) && c.y2 <= 64 && c.x2 <= 128, "{c:?}");
        seen.insert((c.y1, c.x1));
    }
    assert_eq!(seen.len(), 4 * 8);
    assert!(seen.iter().all(|&(y, x)| y <= 24 && x <= 56));
    let boxes = slide_boxes((64, 128));
    let corners: Vec<(usize, usize)> = boxes.iter().map(|c| (c.y1, c.x1)).collect();
    let want: Vec<(usize, usize)> = [0, 16, 32].iter().flat_map(|&y| [0, 32, 64].map(|x| (y, x))).collect();
    assert_eq!(corners, want);
    assert!(boxes.iter().all(|c| (c.y2 - c.y1, c.x2 - c.x1) == (32, 64)));
    // 96 rows: strides of 24 give corners 0, 24, 48 (the last one at 96 − 48).
    let rows: Vec<usize> = slide_boxes((96, 64)).iter().map(|c| c.y1).step_by(3).collect();
    assert_eq!(rows, [0, 24, 48]);
}

/// With a ResNet-18 encoder and 9 input channels: the training pass's shapes on the 1/4 grids,
/// inference at the input size, the parameter count equal to the count's; the scale attention
/// is zero outside the crop, so away from both of two crops (by the upsampling's reach) the fused
/// logits are the context's alone and the same for either crop; a MiT encoder refuses a too
/// small input; training is seeded.
#[test]
fn shapes_and_seeded_training() -> Result<()> {
    let dev = Device::Cpu;
    let c = cfg(9, 4, 0.25, HrdaEncoder::ResNet(Backbone::ResNet18));
    let (vm, net) = build(&c, DType::F32, &dev)?;
    assert_eq!(names_and_shapes(&vm)["backbone.conv1.weight"], [16, 9, 7, 7]);
    assert_eq!(count::hrda(&c, (64, 96)).params, trainable_params(&vm));
    let x = rand_tensor(&[2, 9, 64, 96], 1, &dev)?;
    let crop = crop_box((64, 96), 3);
    let out = net.forward_train(&x, crop, Mode::Train { dropout_seed: 1 })?;
    assert_eq!(out.fused.dims(), [2, 4, 16, 24]);
    assert_eq!(out.detail.dims(), [2, 4, 8, 12]);
    assert_eq!(net.forward_eval(&x)?.dims(), [2, 4, 64, 96]);
    // Crops in the top-left and bottom-right quadrants of 64×128; rows 0..6 and columns 17..32
    // of the 1/4 grid read, through the ×2 upsampling, only 1/8 cells outside both.
    let x = rand_tensor(&[1, 9, 64, 128], 2, &dev)?;
    let a = net.forward_train(&x, CropBox { y1: 0, y2: 32, x1: 0, x2: 64 }, Mode::Eval)?.fused;
    let b = net.forward_train(&x, CropBox { y1: 32, y2: 64, x1: 64, x2: 128 }, Mode::Eval)?.fused;
    let far = |t: &candle_core::Tensor| t.narrow(2, 0, 6)?.narrow(3, 17, 15);
    assert_eq!(max_abs_diff(&far(&a)?, &far(&b)?)?, 0.0, "outside both crops");
    assert!(max_abs_diff(&a, &b)? > 0.0, "inside them the detail pass counts");
    // On 64×128: a corner off the grid of 8, a crop past the bottom, a crop of the wrong size.
    let bad = [(4, 36, 0, 64), (40, 72, 0, 64), (0, 16, 0, 64)].map(|(y1, y2, x1, x2)| CropBox { y1, y2, x1, x2 });
    for bad in bad {
        let err = net.forward_train(&x, bad, Mode::Eval).expect_err("a bad crop");
        assert!(err.to_string().contains("detail crop"), "{err}");
    }
    let err = net.forward_eval(&rand_tensor(&[1, 9, 48, 64], 1, &dev)?).expect_err("48");
    assert!(err.to_string().contains("multiples of 32"), "{err}");
    let (_, mit) = build(&cfg(3, 4, 0.25, HrdaEncoder::MitB0), DType::F32, &dev)?;
    let err = mit.forward_eval(&rand_tensor(&[1, 3, 32, 64], 1, &dev)?).expect_err("32");
    assert!(err.to_string().contains("at least 64"), "{err}");
    common::training_is_seeded(9, |x, mode| net.forward_mode(x, mode))
}

/// Forty Adam steps on one batch with HRDA's loss, 0.9 · CE(fused) + 0.1 · CE(detail on the
/// crop's labels), take it below 30 % of its start.
#[test]
fn loss_falls_on_a_fixed_batch() -> Result<()> {
    use advent_nn::loss::{cross_entropy2d, IGNORE_INDEX};
    use advent_nn::resize::resize_bilinear;
    let dev = Device::Cpu;
    let (vm, net) = build(&cfg(3, 4, 0.5, HrdaEncoder::MitB0), DType::F32, &dev)?;
    common::reseed(&vm, &dev)?;
    let x = rand_tensor(&[2, 3, 64, 64], 3, &dev)?;
    let labels: Vec<u32> =
        (0..2 * 64 * 64).map(|i| if i % 97 == 0 { IGNORE_INDEX } else { ((i % 64) / 16) as u32 }).collect();
    let y = candle_core::Tensor::from_vec(labels, (2, 64, 64), &dev)?;
    let losses = common::adam_losses(&vm, 40, |step| {
        let mode = Mode::Train { dropout_seed: step };
        let out = net.forward_train(&x, crop_box((64, 64), step), mode)?;
        let fused = cross_entropy2d(&resize_bilinear(&out.fused, (64, 64), false)?, &y, IGNORE_INDEX, None)?;
        let yc = out.crop.crop(&y)?;
        let detail = cross_entropy2d(&resize_bilinear(&out.detail, (32, 32), false)?, &yc, IGNORE_INDEX, None)?;
        let loss = ((fused * 0.9)? + (detail * 0.1)?)?;
        Ok((loss.clone(), loss))
    })?;
    assert!(losses[39] < 0.3 * losses[0], "loss {} → {}", losses[0], losses[39]);
    Ok(())
}
