//! Loading PyTorch-written weights by name (`advent_models::pretrained`), against PyTorch:
//! the fixtures of data-fixtures/make_init_fixture.py are a torchvision resnet18 and an smp
//! DeepLabV3Plus state_dict written by `torch.save` (every channel dimension cut to an
//! eighth, so our models at width 0.125 have their shapes), and the outputs torchvision and
//! smp compute with them. Loaded here, our models must give the same outputs.

mod common;

use std::path::{Path, PathBuf};

use advent_models::pretrained::{self, Naming, PretrainedError};
use advent_models::{AttaNet, AttaNetConfig, Backbone, DeepLabV3Plus, Mode, ResNet, ResNetConfig};
use advent_testkit::max_abs_diff;
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::deeplab;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data-fixtures/init").join(name)
}

fn reference(name: &str) -> Tensor {
    let all = candle_core::safetensors::load(fixture("reference.safetensors"), &Device::Cpu).expect("fixture reads");
    all.get(name).unwrap_or_else(|| panic!("reference.safetensors has `{name}`")).clone()
}

fn model(in_channels: usize, width: f64) -> Result<(VarMap, DeepLabV3Plus)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let m = DeepLabV3Plus::new(&deeplab(Backbone::ResNet18, in_channels, 5, width), vb)?;
    Ok((vm, m))
}

fn load(vm: &VarMap, file: &Path) -> std::result::Result<pretrained::Report, PretrainedError> {
    pretrained::apply(vm, pretrained::read(file)?, file)
}

#[test]
fn smp_state_dict_gives_smps_logits() -> Result<()> {
    let (vm, m) = model(3, 0.125)?;
    let report = load(&vm, &fixture("deeplabv3plus_w8.pth")).expect("the smp file loads");
    assert_eq!(report.naming, Naming::Model);
    assert!(report.untouched.is_empty(), "left: {:?}", report.untouched);
    assert_eq!(report.loaded.len(), vm.all_vars().len());
    // Only the counters are left over: 20 in the encoder, 6 in the decoder.
    assert!(report.ignored.iter().all(|n| n.ends_with("num_batches_tracked")), "{:?}", report.ignored);
    let logits = m.forward_mode(&reference("input"), Mode::Eval)?;
    let d = max_abs_diff(&logits, &reference("logits"))?;
    assert!(d < 1e-4, "max |ours − smp| = {d}");
    Ok(())
}

#[test]
fn torchvision_resnet_loads_under_encoder_and_gives_its_features() -> Result<()> {
    let vm = VarMap::new();
    let cfg = ResNetConfig { width: 0.125, ..ResNetConfig::new(Backbone::ResNet18) };
    let net = ResNet::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu).pp("encoder"))?;
    let report = load(&vm, &fixture("resnet18_w8.pth")).expect("the torchvision file loads");
    assert_eq!(report.naming, Naming::Torchvision);
    assert_eq!(report.loaded.len(), 100, "torchvision's resnet18 less fc and counters");
    let mut ignored = report.ignored.clone();
    ignored.retain(|n| !n.ends_with("num_batches_tracked"));
    assert_eq!(ignored, ["fc.bias", "fc.weight"]);
    assert_eq!(report.ignored.len(), 22);
    let feats = net.forward_features(&reference("input"), false)?;
    let d = max_abs_diff(&feats[5], &reference("layer4"))?;
    assert!(d < 1e-4, "max |ours − torchvision| at layer4 = {d}");
    Ok(())
}

#[test]
fn encoder_only_file_leaves_the_head_and_says_so() -> Result<()> {
    let (vm, _) = model(3, 0.125)?;
    let report = load(&vm, &fixture("resnet18_w8.pth")).expect("loads");
    assert_eq!(report.loaded.len(), 100);
    assert!(!report.untouched.is_empty());
    assert!(report.untouched.iter().all(|n| n.starts_with("decoder.") || n.starts_with("segmentation_head.")));
    assert_eq!(report.loaded.len() + report.untouched.len(), vm.all_vars().len());
    let s = report.summary();
    assert!(s.contains("left at their initial value: decoder.aspp") && s.contains("segmentation_head"), "{s}");
    Ok(())
}

/// LSM-CE's 9-channel stem from a 3-channel file: smp's `patch_first_conv` weight, and smp's
/// logits of the patched model.
#[test]
fn nine_channel_stem_is_widened_as_smp_does() -> Result<()> {
    let (vm, m) = model(9, 0.125)?;
    let report = load(&vm, &fixture("deeplabv3plus_w8.pth")).expect("loads");
    assert_eq!(report.expanded, [("encoder.conv1.weight".to_string(), 9)]);
    let conv1 = vm.data().lock().unwrap()["encoder.conv1.weight"].as_tensor().clone();
    assert_eq!(max_abs_diff(&conv1, &reference("conv1_9"))?, 0.0, "the same bits as smp's");
    let logits = m.forward_mode(&reference("input9"), Mode::Eval)?;
    let d = max_abs_diff(&logits, &reference("logits9"))?;
    assert!(d < 1e-4, "max |ours − smp| = {d}");
    Ok(())
}

/// smp's rule for one input channel: the sum of the three.
#[test]
fn one_channel_stem_is_the_sum() -> Result<()> {
    let w = Tensor::arange(0f32, 24.0, &Device::Cpu)?.reshape((2, 3, 2, 2))?;
    let one = pretrained::widen(&w, 1)?;
    assert_eq!(one.dims(), [2, 1, 2, 2]);
    // Output 0, tap (0, 0): channels hold 0, 4, 8.
    assert_eq!(one.flatten_all()?.to_vec1::<f32>()?[0], 12.0);
    let two = pretrained::widen(&w, 2)?;
    // Channel 1 of the widened weight is channel 1 of the file, times 3/2: 4 · 1.5.
    assert_eq!(two.flatten_all()?.to_vec1::<f32>()?[4], 6.0);
    Ok(())
}

/// FI's extra encoders get copies of the file's encoder.
#[test]
fn extra_encoders_get_copies() -> Result<()> {
    let (vm, _) = model(3, 0.125)?;
    let cfg = ResNetConfig { width: 0.125, ..ResNetConfig::new(Backbone::ResNet18) };
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    for p in pretrained::EXTRA_ENCODERS {
        ResNet::new(&cfg, vb.pp(p))?;
    }
    let report = load(&vm, &fixture("resnet18_w8.pth")).expect("loads");
    assert_eq!(report.copied.len(), 200);
    let vars = vm.data().lock().unwrap();
    for p in pretrained::EXTRA_ENCODERS {
        let name = format!("{p}.layer3.1.bn2.running_var");
        assert_eq!(max_abs_diff(vars[&name].as_tensor(), vars["encoder.layer3.1.bn2.running_var"].as_tensor())?, 0.0);
    }
    Ok(())
}

/// AttaNet keeps its ResNet-18 at `head.resnet`: a torchvision file loads there (as the
/// reference loads ImageNet weights), gives torchvision's layer4, leaves the attention modules
/// and outputs at their initial values, and is copied into FI's extra encoders.
#[test]
fn torchvision_resnet_loads_into_attanets_encoder_and_its_copies() -> Result<()> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
    let net = AttaNet::new(&AttaNetConfig { in_channels: 3, num_classes: 5, width: 0.125 }, vb.clone())?;
    let cfg = ResNetConfig { width: 0.125, ..ResNetConfig::new(Backbone::ResNet18) };
    for p in pretrained::EXTRA_ENCODERS {
        ResNet::new(&cfg, vb.pp(p))?;
    }
    let report = load(&vm, &fixture("resnet18_w8.pth")).expect("the torchvision file loads");
    assert_eq!(report.naming, Naming::Torchvision);
    assert_eq!(report.loaded.len(), 100);
    assert!(report.loaded.iter().all(|n| n.starts_with("head.resnet.")), "{:?}", report.loaded);
    assert!(report.summary().starts_with("loaded 100 tensors (torchvision ResNet names, put under `head.resnet.`)"));
    assert_eq!(report.copied.len(), 200);
    assert!(
        report.untouched.iter().any(|n| n.starts_with("head.afm."))
            && report.untouched.iter().any(|n| n.starts_with("conv_out."))
    );
    assert!(!report.untouched.iter().any(|n| n.starts_with("head.resnet.")));
    let feats = net.encoder().forward_features(&reference("input"), false)?;
    let d = max_abs_diff(&feats[5], &reference("layer4"))?;
    assert!(d < 1e-4, "max |ours − torchvision| at layer4 = {d}");
    let vars = vm.data().lock().unwrap();
    let copy = vars["encoder_derivative.layer2.0.conv1.weight"].as_tensor();
    assert_eq!(max_abs_diff(copy, vars["head.resnet.layer2.0.conv1.weight"].as_tensor())?, 0.0);
    // LSM-CE's 9-channel stem is widened there too.
    let vm = VarMap::new();
    AttaNet::new(
        &AttaNetConfig { in_channels: 9, num_classes: 5, width: 0.125 },
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
    )?;
    let report = load(&vm, &fixture("resnet18_w8.pth")).expect("loads");
    assert_eq!(report.expanded, [("head.resnet.conv1.weight".to_string(), 9)]);
    Ok(())
}

#[test]
fn a_missing_tensor_is_named() -> Result<()> {
    let (vm, _) = model(3, 0.125)?;
    let file = fixture("deeplabv3plus_w8.pth");
    let mut tensors = pretrained::read(&file).expect("reads");
    tensors.retain(|(n, _)| n != "decoder.aspp.0.convs.1.0.0.weight");
    let e = pretrained::apply(&vm, tensors, &file).expect_err("a tensor is missing");
    assert!(matches!(&e, PretrainedError::Missing { name, .. } if name == "decoder.aspp.0.convs.1.0.0.weight"), "{e}");
    assert!(e.to_string().contains("deeplabv3plus_w8.pth"), "{e}");
    Ok(())
}

#[test]
fn a_shape_mismatch_is_named() -> Result<()> {
    let (vm, _) = model(3, 0.25)?;
    let e = load(&vm, &fixture("resnet18_w8.pth")).expect_err("width 0.25 is not the file's");
    let msg = e.to_string();
    assert!(matches!(e, PretrainedError::Shape { .. }), "{msg}");
    // Variables are visited in name order: `encoder.bn1.bias` comes first.
    assert!(msg.contains("tensor `bn1.bias` has shape [8], the model's `encoder.bn1.bias` has [16]"), "{msg}");
    Ok(())
}

#[test]
fn unreadable_and_unrelated_files_are_errors() -> Result<()> {
    let (vm, _) = model(3, 0.125)?;
    let e = load(&vm, Path::new("/nonexistent/resnet18.pth")).expect_err("no file");
    assert!(e.to_string().contains("/nonexistent/resnet18.pth"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("garbage.pth");
    std::fs::write(&garbage, b"not a zip").unwrap();
    assert!(matches!(load(&vm, &garbage), Err(PretrainedError::Read { .. })));
    let unrelated = dir.path().join("other.safetensors");
    Tensor::zeros(3, DType::F32, &Device::Cpu)?.save_safetensors("embedding.weight", &unrelated)?;
    let e = load(&vm, &unrelated).expect_err("nothing matches");
    assert!(matches!(e, PretrainedError::NothingMatches { .. }), "{e}");
    Ok(())
}

/// The same smp state_dict as a `.safetensors` file (what `safetensors.torch.save_file`
/// writes) loads the same way.
#[test]
fn smp_safetensors_file_loads_too() -> Result<()> {
    let tensors = pretrained::read(&fixture("deeplabv3plus_w8.pth")).expect("reads");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("deeplab.safetensors");
    let map: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
    candle_core::safetensors::save(&map, &path)?;
    let (vm, m) = model(3, 0.125)?;
    let report = load(&vm, &path).expect("the safetensors file loads");
    assert!(report.untouched.is_empty());
    let d = max_abs_diff(&m.forward_mode(&reference("input"), Mode::Eval)?, &reference("logits"))?;
    assert!(d < 1e-4, "max |ours − smp| = {d}");
    Ok(())
}

/// An archive on which candle's pickle reader panics (found by advent-fuzz) is an error
/// naming the file, not a crash.
#[test]
fn a_malformed_archive_is_an_error_not_a_panic() {
    let bad = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../advent-fuzz/regressions/pth/stack-index-panic.pth");
    let e = pretrained::read(&bad).expect_err("malformed");
    assert!(matches!(e, PretrainedError::Read { .. }) && e.to_string().contains("stack-index-panic.pth"), "{e}");
}

/// HRDA keeps its MiT at `backbone`: a file of SegFormer's MiT names (the reference's, which
/// tests/mit.rs checks ours against) with its classification `head.*` loads there, as HRDA
/// loads ImageNet weights, every encoder variable set to the file's tensor; the heads are left
/// and the file's head ignored, both said; LSM-CE's 9-channel patch embedding is widened. With
/// HRDA's ResNet encoder a torchvision file goes under `backbone.` as well.
#[test]
fn segformer_mit_loads_under_hrdas_backbone() -> Result<()> {
    use advent_models::{Hrda, HrdaConfig, HrdaEncoder, Mit, MitConfig, MitVariant};
    let dev = Device::Cpu;
    let mit_vm = VarMap::new();
    Mit::new(&MitConfig::new(MitVariant::B0, 3, 0.25), VarBuilder::from_varmap(&mit_vm, DType::F32, &dev))?;
    let mut tensors: std::collections::HashMap<String, Tensor> =
        mit_vm.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    let n = tensors.len();
    tensors.insert("head.weight".into(), Tensor::zeros((1000, 64), DType::F32, &dev)?);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("mit_b0.safetensors");
    candle_core::safetensors::save(&tensors, &file)?;
    let hrda = |in_channels| -> Result<VarMap> {
        let vm = VarMap::new();
        let cfg = HrdaConfig { in_channels, num_classes: 5, width: 0.25, encoder: HrdaEncoder::MitB0 };
        Hrda::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
        Ok(vm)
    };
    let vm = hrda(3)?;
    let report = load(&vm, &file).expect("the MiT file loads");
    assert_eq!((report.naming, report.root), (Naming::SegFormer, "backbone"));
    assert_eq!(report.loaded.len(), n);
    assert!(report.summary().starts_with(&format!("loaded {n} tensors (SegFormer MiT names, put under `backbone.`)")));
    assert_eq!(report.ignored, ["head.weight"]);
    assert!(!report.untouched.is_empty() && report.untouched.iter().all(|n| n.starts_with("decode_head.")));
    let vars = vm.data().lock().unwrap();
    for name in ["block3.1.attn.kv.weight", "patch_embed1.proj.weight", "norm4.bias"] {
        assert_eq!(max_abs_diff(vars[&format!("backbone.{name}")].as_tensor(), &tensors[name])?, 0.0, "{name}");
    }
    drop(vars);
    let report = load(&hrda(9)?, &file).expect("loads");
    assert_eq!(report.expanded, [("backbone.patch_embed1.proj.weight".to_string(), 9)]);
    // With the ResNet encoder, a torchvision file goes under `backbone.` too.
    let vm = VarMap::new();
    let cfg =
        HrdaConfig { in_channels: 3, num_classes: 5, width: 0.125, encoder: HrdaEncoder::ResNet(Backbone::ResNet18) };
    Hrda::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    let report = load(&vm, &fixture("resnet18_w8.pth")).expect("the torchvision file loads");
    assert_eq!((report.naming, report.root, report.loaded.len()), (Naming::Torchvision, "backbone", 100));
    Ok(())
}
