//! The Mix Transformer against HRDA's code (lhoyer/HRDA at commit c370b5b,
//! `mmseg/models/backbones/mix_transformer.py`, run by PyTorch 2.15 in float64 and eval mode),
//! every weight set by the formula of data-fixtures/make_deeplab_parity.py (its rank-2 rule for
//! the Linear weights). The fixture (data-fixtures/parity/mit.safetensors, made by
//! data-fixtures/make_mit_parity.py) holds MiT-B0's four stage maps on a (2, 3, 64, 96) batch,
//! those of a 9-channel B0 at width 0.25 on an odd (1, 9, 72, 104) image whose spatial
//! reductions drop remainders, and as metadata the reference's state_dict names of B0 and B5,
//! its drop path rates, its own parameter and FLOP counts, and the error of its check against
//! transformers' `SegformerModel`. Our encoder, built with the same names and filled by the same
//! formula, must give the same maps (to 1e-4 of their scale in f32, 1e-9 in f64, which also
//! tells the two LayerNorm eps apart); its counts must equal the reference's. Then the
//! reference's initialisation, shapes at a small width and seeded training.

mod common;
use advent_testkit::device_tests;

use std::path::PathBuf;

use advent_models::count;
use advent_models::{Mit, MitConfig, MitVariant, Mode};
use advent_testkit::{max_abs_diff, names_and_shapes, trainable_params};
use candle_core::{DType, Device, Result};
use candle_nn::{VarBuilder, VarMap};
use common::{check_close, fill_by_formula, formula_input, rand_tensor};

fn fixture() -> PathBuf {
    common::parity_fixture("mit.safetensors")
}

fn build(cfg: &MitConfig, dtype: DType, dev: &Device) -> Result<(VarMap, Mit)> {
    let vm = VarMap::new();
    let net = Mit::new(cfg, VarBuilder::from_varmap(&vm, dtype, dev))?;
    Ok((vm, net))
}

/// One row of the fixture's `counts`: the reference's own counts of a configuration.
#[derive(serde::Deserialize)]
struct Row {
    variant: String,
    in_channels: usize,
    width: f64,
    h: usize,
    w: usize,
    params: u64,
    flops: u64,
}

fn variant(name: &str) -> MitVariant {
    match name {
        "b0" => MitVariant::B0,
        "b5" => MitVariant::B5,
        _ => panic!("variant {name}"),
    }
}

fn meta(key: &str) -> serde_json::Value {
    serde_json::from_str(&advent_testkit::safetensors_metadata(&fixture())[key]).expect(key)
}

/// Our VarMaps hold exactly the reference's state_dict entries with its shapes, for B0 and B5.
#[test]
fn names_and_shapes_are_the_references() -> Result<()> {
    for (v, key) in [(MitVariant::B0, "state_dict"), (MitVariant::B5, "state_dict_b5")] {
        let theirs = common::fixture_names_at(&fixture(), key);
        let (vm, _) = build(&MitConfig::new(v, 3, 1.0), DType::F32, &Device::Cpu)?;
        assert_eq!(names_and_shapes(&vm), theirs, "{v:?}");
    }
    Ok(())
}

/// Parameters and FLOPs (the attention's products included) equal the reference's own counts
/// for every configuration the fixture holds, and the built model's variables agree. B0 has
/// 3,319,392 parameters and B5 81,443,008: BASELINES.md's 3.32 M and 81.44 M are the encoder
/// alone.
#[test]
fn counts_equal_the_references() -> Result<()> {
    let rows: Vec<Row> = serde_json::from_value(meta("counts")).expect("counts table");
    assert_eq!(rows.len(), 6);
    for r in &rows {
        let cfg = MitConfig::new(variant(&r.variant), r.in_channels, r.width);
        let got = count::mit(&cfg, (r.h, r.w));
        assert_eq!(
            (got.params, got.flops),
            (r.params, r.flops),
            "{} {}ch ×{} at {}×{}",
            r.variant,
            r.in_channels,
            r.width,
            r.h,
            r.w
        );
        if cfg.variant == MitVariant::B0 {
            let (vm, _) = build(&cfg, DType::F32, &Device::Cpu)?;
            assert_eq!(trainable_params(&vm), r.params);
        }
    }
    assert_eq!(count::mit(&MitConfig::new(MitVariant::B0, 3, 1.0), (512, 512)).params, 3_319_392);
    assert_eq!(count::mit(&MitConfig::new(MitVariant::B5, 3, 1.0), (512, 512)).params, 81_443_008);
    Ok(())
}

/// The drop path rate of every block is the reference's `linspace(0, 0.1, blocks)`, over all
/// the stages together (to f32 rounding).
#[test]
fn drop_path_rates_are_the_references() {
    let theirs = meta("drop_path");
    for (v, key) in [(MitVariant::B0, "b0"), (MitVariant::B5, "b5")] {
        let want: Vec<f64> = serde_json::from_value(theirs[key].clone()).expect("rates");
        let got = MitConfig::new(v, 3, 1.0).drop_path_rates();
        assert_eq!(got.len(), want.len(), "{key}");
        for (g, w) in got.iter().zip(&want) {
            assert!((*g as f64 - w).abs() < 1e-7, "{key}: {g} against {w}");
        }
    }
}

/// The four stage maps match the reference's to 1e-4 of their scale in f32 and 1e-9 in f64, for
/// B0 and for the 9-channel B0 at width 0.25 on the odd image; the reference itself agrees
/// with transformers' implementation (the script's check).
fn case_outputs_match_the_reference(dev: &Device) -> Result<()> {
    let hf = meta("hf_check");
    let hf_err = hf["max_abs_err"].as_f64().expect("hf_check error");
    assert!(hf_err < 1e-12, "reference against transformers: {hf_err}");
    let tensors = candle_core::safetensors::load(fixture(), dev)?;
    let cases = [
        (MitConfig::new(MitVariant::B0, 3, 1.0), "input", (2, 3, 64, 96), "stage"),
        (MitConfig::new(MitVariant::B0, 9, 0.25), "odd_input", (1, 9, 72, 104), "odd_stage"),
    ];
    for (cfg, input, shape, prefix) in cases {
        let x = &tensors[input];
        assert_eq!(max_abs_diff(x, &formula_input(input, shape, dev)?)?, 0.0, "input formula");
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::F64, 1e-9)] {
            let (vm, net) = build(&cfg, dtype, dev)?;
            fill_by_formula(&vm, dtype, dev)?;
            let outs = net.forward_features(&x.to_dtype(dtype)?, Mode::Eval)?;
            assert_eq!(outs.len(), 4);
            for (i, got) in outs.iter().enumerate() {
                let want = &tensors[&format!("{prefix}{}", i + 1)];
                let what = format!("{prefix}{} {dtype:?}", i + 1);
                check_close(&what, got, want, tol * common::max_abs(want)?, 1.0)?;
            }
        }
    }
    Ok(())
}

device_tests!(case_outputs_match_the_reference);

/// The reference's initialisation: LayerNorm weights 1 and every bias 0; Linear weights
/// N(0, 0.02²), convs N(0, 2/(k²·Cout/groups)) (sample standard deviations within 5 %, means
/// near 0, or within six standard errors of the sample's where that is wider).
#[test]
fn initialisation_is_the_references() -> Result<()> {
    let (vm, _) = build(&MitConfig::new(MitVariant::B0, 3, 1.0), DType::F64, &Device::Cpu)?;
    let data = vm.data().lock().unwrap();
    for (name, t) in data.iter() {
        let v: Vec<f64> = t.as_tensor().flatten_all()?.to_vec1()?;
        if name.ends_with(".bias") {
            assert!(v.iter().all(|&x| x == 0.0), "{name}");
        } else if t.dims().len() == 1 {
            assert!(v.iter().all(|&x| x == 1.0), "{name}: a LayerNorm weight");
        }
    }
    let check = |name: &str, want: f64| -> Result<()> {
        let t = data[name].as_tensor().flatten_all()?;
        let n = t.elem_count() as f64;
        let mean = t.sum_all()?.to_scalar::<f64>()? / n;
        let std = (t.sqr()?.sum_all()?.to_scalar::<f64>()? / n - mean * mean).sqrt();
        // 5 %, or six standard errors where the weight is small enough to need more.
        let (tol_std, tol_mean) = ((6.0 / (2.0 * n).sqrt()).max(0.05), (6.0 / n.sqrt()).max(0.05));
        assert!((std / want - 1.0).abs() < tol_std, "{name}: std {std}, want {want}");
        assert!(mean.abs() < tol_mean * want, "{name}: mean {mean}");
        Ok(())
    };
    check("block3.0.mlp.fc1.weight", 0.02)?;
    check("block4.1.attn.kv.weight", 0.02)?;
    check("patch_embed1.proj.weight", (2.0f64 / (49.0 * 32.0)).sqrt())?;
    check("patch_embed3.proj.weight", (2.0f64 / (9.0 * 160.0)).sqrt())?;
    check("block1.0.attn.sr.weight", (2.0f64 / (64.0 * 32.0)).sqrt())?;
    check("block2.1.mlp.dwconv.dwconv.weight", (2.0f64 / 9.0).sqrt())?;
    Ok(())
}

/// At width 0.25 with 9 input channels (LSM-CE's): 8 channels per head, the maps at 1/4 … 1/32
/// rounded up; too few channels or too small an input is refused. Training is reproducible
/// per seed and differs across seeds (drop path, the only randomness).
#[test]
fn shapes_and_seeded_training() -> Result<()> {
    let dev = Device::Cpu;
    let cfg = MitConfig::new(MitVariant::B0, 9, 0.25);
    assert_eq!(cfg.dims(), [8, 16, 40, 64]);
    assert_eq!(MitConfig::new(MitVariant::B5, 3, 0.3).dims(), [19, 38, 95, 152]);
    let (vm, net) = build(&cfg, DType::F32, &dev)?;
    assert_eq!(names_and_shapes(&vm)["patch_embed1.proj.weight"], [8, 9, 7, 7]);
    let x = rand_tensor(&[2, 9, 70, 100], 1, &dev)?;
    let dims: Vec<Vec<usize>> = net.forward_features(&x, Mode::Eval)?.iter().map(|t| t.dims().to_vec()).collect();
    assert_eq!(dims, [[2, 8, 18, 25], [2, 16, 9, 13], [2, 40, 5, 7], [2, 64, 3, 4]]);
    assert_eq!(cfg.stage_sizes((70, 100)), [(18, 25), (9, 13), (5, 7), (3, 4)]);
    assert_eq!(cfg.key_sizes((70, 100)), [(2, 3), (2, 3), (2, 3), (3, 4)]);
    let err = net.forward_features(&rand_tensor(&[1, 3, 64, 64], 1, &dev)?, Mode::Eval).expect_err("3 channels");
    assert!(err.to_string().contains("9 channels"), "{err}");
    let err = net.forward_features(&rand_tensor(&[1, 9, 28, 64], 1, &dev)?, Mode::Eval).expect_err("28");
    assert!(err.to_string().contains("too small"), "{err}");
    assert!(MitConfig::new(MitVariant::B0, 3, 0.0).validate().is_err());
    assert!(MitConfig::new(MitVariant::B0, 0, 1.0).validate().is_err());
    common::training_is_seeded(9, |x, mode| {
        let outs = net.forward_features(x, mode)?;
        Ok(outs[3].clone())
    })
}
