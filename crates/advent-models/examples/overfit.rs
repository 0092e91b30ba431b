//! Overfits DeepLabv3+ ResNet-18 on one fixed batch at 128×256 (issue 3's check that the
//! model trains): Adam, a constant learning rate, train mode (BatchNorm batch statistics,
//! ASPP dropout), pixel cross-entropy, and prints the loss every 10 steps with timings.
//!
//! ```text
//! cargo run --release -p advent-models --example overfit -- [width] [steps] [batch] [lr]
//! ```
//! Defaults: width 1 (smp's network), 200 steps, batch 2, lr 3e-3, 23 classes. Measured on
//! the 2-core dev machine: width 1, 0.98 s a step, loss 3.47 → 0.0129 (eval mode 0.0116),
//! 197 s; width 0.5, 1.4 s a step (a busier machine), 3.49 → 0.039 (eval mode 0.034). The labels are 16×16 blocks of class
//! (row block + column block + image) mod 23 on a pseudo-random image.

use std::time::Instant;

use advent_models::{Backbone, DeepLabV3Plus, DeepLabV3PlusConfig};
use advent_nn::loss::{cross_entropy2d, IGNORE_INDEX};
use advent_nn::optim::{split_decay, Adam, AdamConfig};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};

fn arg<T: std::str::FromStr>(i: usize, default: T) -> T {
    std::env::args().nth(i).and_then(|s| s.parse().ok()).unwrap_or(default)
}

fn main() -> Result<()> {
    advent_nn::process::tune();
    let (width, steps, batch, lr) = (arg(1, 1.0f64), arg(2, 200usize), arg(3, 2usize), arg(4, 3e-3f64));
    let (h, w, classes) = (128, 256, 23);
    let dev = Device::Cpu;
    let cfg = DeepLabV3PlusConfig { backbone: Backbone::ResNet18, in_channels: 3, num_classes: classes, width };
    let counts = cfg.counts((h, w));
    println!(
        "DeepLabv3+ ResNet-18 width {width}: {:.3} M parameters, {:.3} GFLOPs per image; batch {batch}, {steps} steps, lr {lr}",
        counts.params as f64 / 1e6,
        counts.flops as f64 / 1e9
    );
    let vm = VarMap::new();
    let model = DeepLabV3Plus::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    // A fixed pseudo-random image batch in [-1, 1) (64-bit LCG) and block labels.
    let mut s = 0x2545_F491_4F6C_DD1Du64;
    let pixels: Vec<f32> = (0..batch * 3 * h * w)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect();
    let x = Tensor::from_vec(pixels, (batch, 3, h, w), &dev)?; // (B, 3, H, W)
    let labels: Vec<u32> =
        (0..batch * h * w).map(|i| (((i / w) % h / 16 + (i % w) / 16 + i / (h * w)) % classes) as u32).collect();
    let y = Tensor::from_vec(labels, (batch, h, w), &dev)?; // (B, H, W)
    let mut opt = Adam::new(split_decay(&vm, 0.0)?.to_vec(), AdamConfig::adam(lr))?;
    let start = Instant::now();
    let mut first = None;
    for step in 0..steps {
        let loss = cross_entropy2d(&model.forward_t(&x, true)?, &y, IGNORE_INDEX, None)?;
        let l = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        first.get_or_insert(l);
        opt.backward_step(&loss)?;
        if step % 10 == 0 || step + 1 == steps {
            let t = start.elapsed().as_secs_f64();
            println!("step {step:4}  loss {l:.4}  {:.2} s/step", t / (step + 1) as f64);
        }
    }
    let eval = cross_entropy2d(&model.forward_t(&x, false)?, &y, IGNORE_INDEX, None)?.to_dtype(DType::F64)?;
    println!(
        "first loss {:.4}, eval-mode loss after training {:.4}, {:.1} s in all",
        first.unwrap_or(f64::NAN),
        eval.to_scalar::<f64>()?,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
