//! Times this crate's ops (forward + backward, f32, CPU) at the sizes a ResNet-18
//! DeepLabv3+ sees at batch 8 and 128×256, next to candle's own ops where candle has one.
//! Run: `cargo run -p advent-nn --example bench_ops`.

use std::time::Instant;

use advent_nn::{act, loss, norm, pool, resize};
use candle_core::{DType, Device, Result, Tensor, Var};

fn time(label: &str, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<()> {
    f()?; // warm-up
    let t0 = Instant::now();
    for _ in 0..reps {
        f()?;
    }
    println!("{label:<58} {:>8.1} ms", t0.elapsed().as_secs_f64() * 1e3 / reps as f64);
    Ok(())
}

fn fwd_bwd(x: &Var, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<()> {
    let y = f(x.as_tensor())?;
    let g = y.sum_all()?.backward()?;
    assert!(g.get(x.as_tensor()).is_some());
    Ok(())
}

fn main() -> Result<()> {
    let dev = Device::Cpu;
    let stem = Var::from_tensor(&Tensor::randn(0f32, 1., (8, 64, 64, 128), &dev)?)?;
    time("max_pool2d 3x3/s2/p1 (8,64,64,128) fwd+bwd", 5, || fwd_bwd(&stem, |t| pool::max_pool2d(t, 3, 2, 1)))?;
    time("  portable", 3, || fwd_bwd(&stem, |t| Ok(pool::max_pool2d_with_indices_portable(t, 3, 2, 1)?.0)))?;
    time("max_pool2d 2x2/s2 (8,64,64,128) fwd+bwd", 5, || fwd_bwd(&stem, |t| pool::max_pool2d(t, 2, 2, 0)))?;
    time("candle max_pool2d 2x2 (8,64,64,128) fwd+bwd (wrong grad)", 5, || fwd_bwd(&stem, |t| t.max_pool2d(2)))?;
    time("avg_pool2d 3x3/s2/p1 (8,64,64,128) fwd+bwd", 5, || fwd_bwd(&stem, |t| pool::avg_pool2d(t, 3, 2, 1)))?;
    time("  portable", 3, || fwd_bwd(&stem, |t| pool::avg_pool2d_portable(t, 3, 2, 1)))?;
    let aspp = Var::from_tensor(&Tensor::randn(0f32, 1., (8, 256, 8, 16), &dev)?)?;
    time("global_avg_pool2d (8,256,8,16) fwd+bwd", 20, || fwd_bwd(&aspp, pool::global_avg_pool2d))?;
    let dec = Var::from_tensor(&Tensor::randn(0f32, 1., (8, 256, 8, 16), &dev)?)?;
    time("resize_bilinear x4 (8,256,8,16)->32x64 fwd+bwd", 10, || {
        fwd_bwd(&dec, |t| resize::resize_bilinear(t, (32, 64), true))
    })?;
    let head = Var::from_tensor(&Tensor::randn(0f32, 1., (8, 23, 32, 64), &dev)?)?;
    time("resize_bilinear x4 (8,23,32,64)->128x256 fwd+bwd", 5, || {
        fwd_bwd(&head, |t| resize::resize_bilinear(t, (128, 256), true))
    })?;
    time("  portable", 3, || fwd_bwd(&head, |t| resize::resize_bilinear_portable(t, (128, 256), true)))?;
    time("candle upsample_bilinear2d (8,23,32,64)->128x256 fwd only", 5, || {
        head.as_tensor().upsample_bilinear2d(128, 256, true).map(|_| ())
    })?;
    time("upsample_nearest x2 (8,64,64,128) fwd+bwd", 5, || fwd_bwd(&stem, |t| resize::upsample_nearest(t, 2, 2)))?;
    time("  portable", 3, || fwd_bwd(&stem, |t| resize::upsample_nearest_portable(t, 2, 2)))?;
    let logits = Var::from_tensor(&Tensor::randn(0f32, 1., (8, 23, 128, 256), &dev)?)?;
    let targets = (Tensor::rand(0f32, 22.99, (8, 128, 256), &dev)?.floor()?).to_dtype(DType::U32)?;
    time("cross_entropy2d (8,23,128,256) fwd+bwd", 5, || {
        fwd_bwd(&logits, |t| loss::cross_entropy2d(t, &targets, loss::IGNORE_INDEX, None))
    })?;
    time("  portable", 3, || {
        fwd_bwd(&logits, |t| loss::cross_entropy2d_portable(t, &targets, loss::IGNORE_INDEX, None))
    })?;
    // BatchNorm in training mode at the stem's size: ours (fused), its portable composition,
    // and candle's BatchNorm, all with PyTorch's eps and momentum.
    let vm = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, &dev);
    let ours = norm::batch_norm2d(64, vb.pp("ours"))?;
    let cfg = candle_nn::BatchNormConfig { eps: 1e-5, remove_mean: true, affine: true, momentum: 0.1 };
    let theirs = candle_nn::batch_norm(64, cfg, vb.pp("candle"))?;
    time("batch_norm2d train (8,64,64,128) fwd+bwd", 5, || fwd_bwd(&stem, |t| ours.forward_t(t, true)))?;
    time("  portable", 3, || fwd_bwd(&stem, |t| ours.forward_portable(t, true)))?;
    time("candle BatchNorm train (8,64,64,128) fwd+bwd", 3, || {
        fwd_bwd(&stem, |t| candle_nn::ModuleT::forward_t(&theirs, t, true))
    })?;
    time("batch_norm2d train + candle relu (8,64,64,128) fwd+bwd", 5, || {
        fwd_bwd(&stem, |t| ours.forward_t(t, true)?.relu())
    })?;
    time("batch_norm2d train with fused relu (8,64,64,128) fwd+bwd", 5, || {
        fwd_bwd(&stem, |t| ours.forward_relu_t(t, true))
    })?;
    time("relu (8,64,64,128) fwd+bwd", 5, || fwd_bwd(&stem, act::relu))?;
    time("candle relu (8,64,64,128) fwd+bwd", 5, || fwd_bwd(&stem, |t| t.relu()))?;
    time("add_relu (8,64,64,128) fwd+bwd", 5, || fwd_bwd(&stem, |t| act::add_relu(t, &t.affine(0.5, 0.0)?)))?;
    time("candle add + relu (8,64,64,128) fwd+bwd", 5, || fwd_bwd(&stem, |t| (t + t.affine(0.5, 0.0)?)?.relu()))?;
    Ok(())
}
