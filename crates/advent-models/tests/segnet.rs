//! SegNet against hand computations: its parameter count (pinned below from the layer list
//! of SegNet-Tutorial's prototxt, summed by hand) and MACs against BASELINES.md, its
//! variable names and output shapes, a forward whose value follows from the pool-unpool
//! plumbing alone, and its loss falling on a fixed batch.

mod common;

use advent_models::count;
use advent_models::{Mode, SegNet, SegNetConfig};
use advent_nn::loss::{cross_entropy2d, IGNORE_INDEX};
use advent_testkit::{names_and_shapes, trainable_params};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{adam_losses, fixed_batch, rand_tensor, reseed};

fn build(cfg: &SegNetConfig) -> Result<(VarMap, SegNet)> {
    let vm = VarMap::new();
    let net = SegNet::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    Ok((vm, net))
}

/// Encoder: VGG-16's 13 convs with biases, 14,714,688, and their BatchNorms, 2·4,224.
/// Decoder convs: stage 5 3·(512·512·9 + 512) = 7,079,424; stage 4 2·2,359,808 + (512·256·9 +
/// 256) = 5,899,520; stage 3 2·(256·256·9 + 256) + (256·128·9 + 128) = 1,475,200; stage 2
/// (128·128·9 + 128) + (128·64·9 + 64) = 221,376; stage 1 64·64·9 + 64 = 36,928; their
/// BatchNorms 2·3,712. Classifier 64·9·C + C. For CamVid's 11 classes: 29,449,355
/// (BASELINES.md: 29.45 M).
#[test]
fn parameters_and_macs_match_the_published_sizes() -> Result<()> {
    let cfg = SegNetConfig { in_channels: 3, num_classes: 11, width: 1.0 };
    let (vm, _) = build(&cfg)?;
    let by_hand = 14_714_688 + 2 * 4_224 + 7_079_424 + 5_899_520 + 1_475_200 + 221_376 + 36_928 + 2 * 3_712 + 577 * 11;
    assert_eq!(trainable_params(&vm), by_hand);
    assert_eq!(count::segnet(&cfg, (512, 1024)).params, by_hand);
    // BASELINES.md: 325 GMACs at 512×1024, Cityscapes' 19 classes (2 FLOPs a multiply-add):
    // 323.13 G for the layers before the classifier, 19 · 0.302 G for it.
    let cityscapes = SegNetConfig { num_classes: 19, ..cfg.clone() };
    let gmacs = count::segnet(&cityscapes, (512, 1024)).flops as f64 / 2e9;
    assert!((gmacs - 325.0).abs() / 325.0 < 0.005, "{gmacs} GMACs at 512×1024");
    Ok(())
}

#[test]
fn names_and_shapes_follow_the_stages() -> Result<()> {
    let cfg = SegNetConfig { in_channels: 9, num_classes: 5, width: 0.125 };
    let (vm, net) = build(&cfg)?;
    let names = names_and_shapes(&vm);
    assert_eq!(names["encoder.stage1.0.conv.weight"], [8, 9, 3, 3]);
    assert_eq!(names["encoder.stage5.2.bn.running_var"], [64]);
    assert_eq!(names["decoder.stage4.2.conv.weight"], [32, 64, 3, 3], "stage 4's last conv halves");
    assert_eq!(names["decoder.stage1.0.conv.weight"], [8, 8, 3, 3]);
    assert_eq!(names["classifier.weight"], [5, 8, 3, 3]);
    assert_eq!(names.keys().filter(|n| n.ends_with("conv.weight")).count(), 13 + 12);
    let x = rand_tensor(&[2, 9, 64, 96], 1, &Device::Cpu)?.to_dtype(DType::F32)?;
    assert_eq!(net.forward_mode(&x, Mode::Eval)?.dims(), [2, 5, 64, 96]);
    assert!(
        net.forward_mode(&rand_tensor(&[1, 9, 48, 64], 1, &Device::Cpu)?, Mode::Eval).is_err(),
        "48 is no multiple of 32"
    );
    Ok(())
}

/// One channel everywhere (width 1/512) and every conv the identity (centre tap 1, bias 0),
/// BatchNorm at its eval-mode defaults (x / √(1 + 1e-5)), ReLU on positive values: what is
/// left is the pooling. Five 2×2 pools take a 32×32 map of distinct positive values to its
/// maximum; five unpools put it back at its place; so the output is that maximum, there
/// alone, scaled by the 25 BatchNorms.
#[test]
fn pools_and_unpools_carry_the_maximum_home() -> Result<()> {
    let cfg = SegNetConfig { in_channels: 1, num_classes: 1, width: 1.0 / 512.0 };
    let (vm, net) = build(&cfg)?;
    for (name, var) in vm.data().lock().unwrap().iter() {
        if name.ends_with("conv.weight") || name == "classifier.weight" {
            var.set(&Tensor::from_vec(vec![0f32, 0., 0., 0., 1., 0., 0., 0., 0.], (1, 1, 3, 3), &Device::Cpu)?)?;
        }
    }
    // Distinct values 1..=1024 in a scrambled order; the maximum at (13, 21).
    let mut v: Vec<f32> = (0..1024u32).map(|i| ((i * 389) % 1024) as f32 + 1.0).collect();
    let top = v.iter().position(|&x| x == 1024.0).unwrap();
    v.swap(top, 13 * 32 + 21);
    let x = Tensor::from_vec(v, (1, 1, 32, 32), &Device::Cpu)?;
    let y = net.forward_mode(&x, Mode::Eval)?.flatten_all()?.to_vec1::<f32>()?;
    let want = 1024.0 * (1.0f64 + 1e-5).powf(-12.5);
    for (i, &got) in y.iter().enumerate() {
        let expect = if i == 13 * 32 + 21 { want } else { 0.0 };
        assert!((got as f64 - expect).abs() < 1e-3, "pixel {i}: {got} against {expect}");
    }
    Ok(())
}

/// A small SegNet learns a fixed batch: Adam takes its cross-entropy far down (weights
/// seeded, so the run is the same every time).
#[test]
fn loss_falls_on_a_fixed_batch() -> Result<()> {
    let dev = Device::Cpu;
    let cfg = SegNetConfig { in_channels: 3, num_classes: 4, width: 0.125 };
    let (vm, net) = build(&cfg)?;
    reseed(&vm, &dev)?;
    let (x, y) = fixed_batch(&dev)?;
    let losses = adam_losses(&vm, 40, |step| {
        let loss = cross_entropy2d(&net.forward_mode(&x, Mode::Train { dropout_seed: step })?, &y, IGNORE_INDEX, None)?;
        Ok((loss.clone(), loss))
    })?;
    assert!(losses[39] < 0.3 * losses[0], "loss {} → {}", losses[0], losses[39]);
    Ok(())
}
