//! Benchmark of DeepLabv3+ ResNet-18 on CPU, the side-by-side twin of
//! `bench/pytorch_deeplab.py`: a training step (train-mode forward, pixel cross-entropy,
//! backward, Adam with weight decay 1e-4 off BatchNorm and biases) at batch B, 128×256,
//! 23 classes, and single-image inference in eval mode. Prints the median of the timed
//! repetitions after one warm-up each. Peak memory: run it under `/usr/bin/time -f %M`.
//!
//! ```text
//! cargo run --release -p advent-models --example bench_step -- [batch] [steps] [width] [infer_reps]
//! ```
//! Defaults: batch 8, 5 timed steps, width 1, 10 timed inferences.

use std::time::Instant;

use advent_models::{Backbone, DeepLabV3Plus, DeepLabV3PlusConfig};
use advent_nn::loss::{cross_entropy2d, IGNORE_INDEX};
use advent_nn::optim::{split_decay, Adam, AdamConfig};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};

fn arg<T: std::str::FromStr>(i: usize, default: T) -> T {
    std::env::args().nth(i).and_then(|s| s.parse().ok()).unwrap_or(default)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<()> {
    advent_nn::process::tune();
    let (batch, steps, width, reps) = (arg(1, 8usize), arg(2, 5usize), arg(3, 1.0f64), arg(4, 10usize));
    let (h, w, classes) = (128, 256, 23);
    let dev = Device::Cpu;
    let cfg = DeepLabV3PlusConfig { backbone: Backbone::ResNet18, in_channels: 3, num_classes: classes, width };
    let vm = VarMap::new();
    let model = DeepLabV3Plus::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    let x = Tensor::randn(0f32, 1.0, (batch, 3, h, w), &dev)?; // (B, 3, H, W)
    let y = Tensor::rand(0f32, classes as f32, (batch, h, w), &dev)?.floor()?.to_dtype(DType::U32)?; // (B, H, W)
    let [decay, no_decay] = split_decay(&vm, 1e-4)?;
    let mut opt = Adam::new(vec![decay, no_decay], AdamConfig::adam(3e-4))?;
    let (mut times, mut fwd, mut bwd, mut upd) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for step in 0..=steps {
        let t = Instant::now();
        let loss = cross_entropy2d(&model.forward_t(&x, true)?, &y, IGNORE_INDEX, None)?;
        let t_fwd = t.elapsed().as_secs_f64();
        let grads = loss.backward()?;
        let t_bwd = t.elapsed().as_secs_f64();
        opt.step(&grads)?;
        drop(grads);
        if step > 0 {
            times.push(t.elapsed().as_secs_f64());
            fwd.push(t_fwd);
            bwd.push(t_bwd - t_fwd);
            upd.push(times[times.len() - 1] - t_bwd);
        }
    }
    let step_s = median(times);
    let (fwd, bwd, upd) = (median(fwd), median(bwd), median(upd));
    let x1 = x.narrow(0, 0, 1)?;
    let mut inf = Vec::new();
    for rep in 0..=reps {
        let t = Instant::now();
        let logits = model.forward_t(&x1, false)?;
        logits.sum_all()?.to_scalar::<f32>()?; // wait for the result
        if rep > 0 {
            inf.push(t.elapsed().as_secs_f64());
        }
    }
    let inf_s = median(inf);
    println!(
        "candle: batch {batch} width {width}: train step {step_s:.3} s ({:.2} images/s), inference {:.1} ms ({:.2} images/s)",
        batch as f64 / step_s,
        inf_s * 1e3,
        1.0 / inf_s
    );
    println!("  of the step (medians): forward + loss {fwd:.3} s, backward {bwd:.3} s, Adam {upd:.3} s");
    Ok(())
}
