//! SeaFormer-Base and -Small against their authors' code (fudan-zvg/SeaFormer at commit
//! 9718d05, run by PyTorch 2.15 in float64 and eval mode), every weight set by the formula of
//! data-fixtures/make_deeplab_parity.py, on a (2, 3, 96, 160) batch, where the 1/32 stage is
//! 3×5 and the 1/64 stage 2×3, so the positional embeddings are resized from 16 to 2, 3 and
//! 5. The fixture (data-fixtures/parity/seaformer.safetensors, made by
//! data-fixtures/make_seaformer_parity.py from a checkout of that repository) holds the input,
//! both variants' logits and, as metadata, the reference's state_dict names and its own
//! parameter and FLOP counts. Our models, built with the same names and filled by the same
//! formula, must give the same logits (to 1e-4 of their scale in f32); their counts must equal
//! the reference's. Then the initialisation, the shapes, seeded training and a loss that falls
//! on a fixed batch.

mod common;
use advent_testkit::device_tests;

use std::path::PathBuf;

use advent_models::count;
use advent_models::{Mode, SeaFormer, SeaFormerConfig, SeaFormerVariant};
use advent_testkit::{assert_rms_near, max_abs_diff, names_and_shapes, trainable_params};
use candle_core::{DType, Device, Result};
use candle_nn::{VarBuilder, VarMap};
use common::{check_close, fill_by_formula, formula_input, rand_tensor};

fn fixture() -> PathBuf {
    common::parity_fixture("seaformer.safetensors")
}

fn cfg(variant: SeaFormerVariant, in_channels: usize, num_classes: usize, width: f64) -> SeaFormerConfig {
    SeaFormerConfig { in_channels, num_classes, variant, width }
}

fn build(cfg: &SeaFormerConfig, dtype: DType, dev: &Device) -> Result<(VarMap, SeaFormer)> {
    let vm = VarMap::new();
    let net = SeaFormer::new(cfg, VarBuilder::from_varmap(&vm, dtype, dev))?;
    Ok((vm, net))
}

const VARIANTS: [(SeaFormerVariant, &str); 2] = [(SeaFormerVariant::Base, "base"), (SeaFormerVariant::Small, "small")];

/// Our VarMaps hold exactly the reference's state_dict entries of both variants (less
/// `num_batches_tracked`), with its shapes.
#[test]
fn names_and_shapes_are_the_references() -> Result<()> {
    for (v, key) in [(SeaFormerVariant::Base, "state_dict"), (SeaFormerVariant::Small, "small_state_dict")] {
        let theirs = common::fixture_names_at(&fixture(), key);
        let (vm, _) = build(&cfg(v, 3, 5, 1.0), DType::F32, &Device::Cpu)?;
        assert_eq!(names_and_shapes(&vm), theirs, "{v:?}");
    }
    Ok(())
}

/// Parameters and FLOPs (the axial attention's products included) equal the reference's own
/// counts for every configuration the fixture holds, and the built models' variables agree:
/// BASELINES.md's 8.61 M (Base) and 3.99 M (Small) with the 150-class head, Base's 1.76 GMACs
/// at 512×512 and 3.34 G at 512×1024.
#[test]
fn counts_equal_the_references() -> Result<()> {
    let rows = common::fixture_counts(&fixture());
    assert_eq!(rows.len(), 6);
    for r in &rows {
        let name = r.variant.as_deref().expect("variant");
        let v = VARIANTS.iter().find(|(_, n)| *n == name).expect("a known variant").0;
        let c = cfg(v, 3, r.classes, 1.0);
        let got = count::seaformer(&c, (r.h, r.w));
        assert_eq!((got.params, got.flops), (r.params, r.flops), "{name}, {} classes at {}×{}", r.classes, r.h, r.w);
        let (vm, _) = build(&c, DType::F32, &Device::Cpu)?;
        assert_eq!(trainable_params(&vm), r.params);
    }
    let base = |classes, hw| count::seaformer(&cfg(SeaFormerVariant::Base, 3, classes, 1.0), hw);
    assert_eq!((base(150, (512, 512)).params, base(150, (512, 512)).flops), (8_605_654, 3_515_170_816), "1.76 GMACs");
    assert_eq!(base(19, (512, 1024)).flops, 6_670_188_544, "3.34 GMACs");
    assert_eq!(count::seaformer(&cfg(SeaFormerVariant::Small, 3, 150, 1.0), (512, 512)).params, 3_990_118);
    Ok(())
}

/// Both variants' logits match the reference's to 1e-4 of their scale in f32 and 1e-9 in f64.
fn case_logits_match_the_reference(dev: &Device) -> Result<()> {
    let tensors = candle_core::safetensors::load(fixture(), dev)?;
    let x = &tensors["input"];
    assert_eq!(max_abs_diff(x, &formula_input("input", (2, 3, 96, 160), dev)?)?, 0.0, "input formula");
    for (v, name) in VARIANTS {
        let want = &tensors[&format!("{name}_logits")];
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::F64, 1e-9)] {
            let (vm, net) = build(&cfg(v, 3, 5, 1.0), dtype, dev)?;
            fill_by_formula(&vm, dtype, dev)?;
            let logits = net.forward_mode(&x.to_dtype(dtype)?, Mode::Eval)?;
            check_close(&format!("{name} logits {dtype:?}"), &logits, want, tol * common::max_abs(want)?, 1.0)?;
        }
    }
    Ok(())
}

device_tests!(case_logits_match_the_reference);

/// The reference's initialisation: the attention's three projection BatchNorms start at 0,
/// every other BatchNorm weight at 1; the positional embeddings N(0, 1), the depthwise convs
/// N(0, 2/k²), the head's depthwise 1×1 N(0, 2/Cout) (mmcv's fan-out), `conv_seg` N(0, 0.01²)
/// (root mean squares within sampling error, `assert_rms_near`).
#[test]
fn initialisation_is_the_references() -> Result<()> {
    let (vm, _) = build(&cfg(SeaFormerVariant::Base, 3, 19, 1.0), DType::F64, &Device::Cpu)?;
    let data = vm.data().lock().unwrap();
    let mut zeros = 0;
    for (name, t) in data.iter() {
        if name.ends_with("bn.weight") {
            let v: Vec<f64> = t.as_tensor().to_vec1()?;
            let zero =
                [".attn.proj.", ".attn.proj_encode_row.", ".attn.proj_encode_column."].iter().any(|p| name.contains(p));
            zeros += zero as usize;
            assert!(v.iter().all(|&x| x == if zero { 0.0 } else { 1.0 }), "{name}");
        }
    }
    assert_eq!(zeros, 3 * 8, "three projections in each of the eight blocks");
    let attn = "backbone.trans2.transformer_blocks.1.attn";
    assert_rms_near(data[&format!("{attn}.pos_emb_columnk.pos_embed")].as_tensor(), 1.0, "positional embedding")?;
    assert_rms_near(data[&format!("{attn}.dwconv.c.weight")].as_tensor(), (2.0f64 / 9.0).sqrt(), "detail depthwise")?;
    assert_rms_near(data["backbone.smb4.layer1.conv.2.c.weight"].as_tensor(), (2.0f64 / 25.0).sqrt(), "5×5 depthwise")?;
    assert_rms_near(
        data["decode_head.linear_fuse.conv.weight"].as_tensor(),
        (2.0f64 / 160.0).sqrt(),
        "head depthwise 1×1",
    )?;
    assert_rms_near(data["decode_head.conv_seg.weight"].as_tensor(), 0.01, "conv_seg")?;
    Ok(())
}

/// Shapes at a small width with 9 input channels (LSM-CE's): the three features at 1/8, 1/32
/// and 1/64 (rounded up), the logits at the input size, also where the 1/64 stage is 1×1;
/// a size that is no multiple of 32 is refused. Training is reproducible per seed and
/// differs across seeds.
#[test]
fn shapes_and_seeded_training() -> Result<()> {
    let dev = Device::Cpu;
    let c = cfg(SeaFormerVariant::Small, 9, 4, 0.25);
    let (vm, net) = build(&c, DType::F32, &dev)?;
    assert_eq!(names_and_shapes(&vm)["backbone.smb1.stem_block.0.c.weight"], [4, 9, 3, 3]);
    let x = rand_tensor(&[2, 9, 96, 160], 1, &dev)?;
    let feats = net.features(&x, Mode::Eval)?;
    let dims: Vec<Vec<usize>> = feats.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(dims, [[2, 12, 12, 20], [2, 40, 3, 5], [2, 48, 2, 3]]);
    assert_eq!(c.stage_sizes((96, 160)), [(24, 40), (12, 20), (6, 10), (3, 5), (2, 3)]);
    assert_eq!(net.forward_mode(&x, Mode::Eval)?.dims(), [2, 4, 96, 160]);
    assert_eq!(net.forward_mode(&rand_tensor(&[2, 9, 32, 64], 1, &dev)?, Mode::Eval)?.dims(), [2, 4, 32, 64]);
    let err = net.forward_mode(&rand_tensor(&[1, 9, 48, 64], 1, &dev)?, Mode::Eval).expect_err("48");
    assert!(err.to_string().contains("multiples of 32"), "{err}");
    common::training_is_seeded(9, |x, mode| net.forward_mode(x, mode))?;
    // The last stage's output differs across seeds by drop path alone.
    common::training_is_seeded(9, |x, mode| Ok(net.features(x, mode)?[2].clone()))
}

/// Forty Adam steps on one batch with the reference's loss (cross-entropy) take it below 30 %
/// of its start.
#[test]
fn loss_falls_on_a_fixed_batch() -> Result<()> {
    let dev = Device::Cpu;
    let (vm, net) = build(&cfg(SeaFormerVariant::Base, 3, 4, 0.5), DType::F32, &dev)?;
    common::cross_entropy_falls(&vm, |x, mode| net.forward_mode(x, mode))
}
