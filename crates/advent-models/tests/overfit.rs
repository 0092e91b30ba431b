//! Training works end to end: a tiny DeepLabv3+ (ResNet-18, width 0.125, 5 classes) trained
//! with Adam on one fixed 2×3×64×64 batch drives its pixel cross-entropy far down (it
//! memorises the batch). Gradients flow through every op the model uses (advent-nn's convs,
//! max pool, resize and loss; candle's BatchNorm in training mode). The 200-step run at
//! 128×256 is `examples/overfit.rs`.

mod common;
use advent_testkit::device_tests;

use advent_models::{Backbone, DeepLabV3Plus};
use advent_nn::loss::{cross_entropy2d, IGNORE_INDEX};
use advent_nn::optim::{split_decay, Adam, AdamConfig};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use common::{deeplab, rand_tensor, reseed};

/// Labels (B, H, W): 16×16 blocks whose class is (row block + column block + image) mod 5,
/// with one ignored block per image.
fn labels(b: usize, h: usize, w: usize, dev: &Device) -> Result<Tensor> {
    let mut v = Vec::with_capacity(b * h * w);
    for i in 0..b {
        for y in 0..h {
            for x in 0..w {
                let (by, bx) = (y / 16, x / 16);
                v.push(if (by, bx) == (i, 0) { IGNORE_INDEX } else { ((by + bx + i) % 5) as u32 });
            }
        }
    }
    Tensor::from_vec(v, (b, h, w), dev)
}

fn case_overfits_fixed_batch(dev: &Device) -> Result<()> {
    let vm = VarMap::new();
    let model =
        DeepLabV3Plus::new(&deeplab(Backbone::ResNet18, 3, 5, 0.125), VarBuilder::from_varmap(&vm, DType::F32, dev))?;
    reseed(&vm, dev)?;
    let x = rand_tensor(&[2, 3, 64, 64], 7, dev)?;
    let y = labels(2, 64, 64, dev)?;
    let mut opt = Adam::new(split_decay(&vm, 0.0)?.to_vec(), AdamConfig::adam(1e-2))?;
    let mut losses = Vec::new();
    for _ in 0..60 {
        let loss = cross_entropy2d(&model.forward_t(&x, true)?, &y, IGNORE_INDEX, None)?;
        losses.push(loss.to_dtype(DType::F64)?.to_scalar::<f64>()?);
        opt.backward_step(&loss)?;
    }
    // The last five losses, averaged against dropout's noise.
    let (first, last) = (losses[0], losses[losses.len() - 5..].iter().sum::<f64>() / 5.0);
    eprintln!("overfit: loss {first:.4} → {last:.4}");
    // ln 5 ≈ 1.61 at chance; memorised means a fifth of the first loss or less. The weights
    // start from seeded values (`reseed`); only the ASPP dropout still draws from candle's
    // unseedable generator.
    assert!(first > 1.0 && last < 0.2 * first, "losses {losses:?}");
    Ok(())
}

device_tests!(case_overfits_fixed_batch);
