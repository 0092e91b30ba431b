//! Times the dense convs of DeepLabv3+ ResNet-18 at 128×256 (output stride 16) that cost the
//! most, on CPU in f32: the 7×7 stride-2 stem on an image of 3 channels, of CE's 9 and of
//! the 6 that CE's folded stem takes (no input gradient), the stride-1 3×3 convs of each
//! stage, and two 3×3 convs with few channels; forward at batch 8 and batch 1 (for the 3×3s
//! also inside `with_frozen_weights`, as inference runs them), and forward +
//! backward (input and weight gradients) at batch 8, median of `--runs` (default 7) after
//! one warm-up, in ms. Run it
//! once as it is (Winograd F(2×2, 3×3) where `advent_nn::conv` takes it) and once with
//! `ADVENT_CONV=gemm` (im2col + gemm everywhere) to compare the two, or build it at two
//! commits: `cargo run --release -p advent-nn --example bench_resnet_convs [-- --runs N]`.
//! A benchmark, not a test: the numbers depend on the machine and its load.

use std::time::Instant;

use advent_nn::conv::{conv2d, with_frozen_weights, ConvParams};
use candle_core::{Device, Result, Tensor, Var};

fn median_ms(runs: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let t0 = Instant::now();
            f().map(|_| t0.elapsed().as_secs_f64() * 1e3)
        })
        .collect::<Result<_>>()?;
    t.sort_by(f64::total_cmp);
    Ok(t[runs / 2])
}

fn main() -> Result<()> {
    advent_nn::process::tune();
    let args: Vec<String> = std::env::args().collect();
    let runs = args.iter().position(|a| a == "--runs").and_then(|i| args.get(i + 1)?.parse().ok()).unwrap_or(7usize);
    let mode = std::env::var("ADVENT_CONV").unwrap_or_else(|_| "winograd".into());
    let dev = Device::Cpu;
    // (name, C in, C out, H, W, dilation): the stride-1 3×3 convs of each stage, and two with
    // few channels (the smallest that take the Winograd path, 16, and 8, which does not).
    let shapes = [
        ("8→8 at 64×128", 8, 8, 64, 128, 1),
        ("16→16 at 64×128", 16, 16, 64, 128, 1),
        ("layer1 64→64", 64, 64, 32, 64, 1),
        ("layer2 128→128", 128, 128, 16, 32, 1),
        ("layer3 256→256", 256, 256, 8, 16, 1),
        ("layer4 256→512 d2", 256, 512, 8, 16, 2),
        ("layer4 512→512 d2", 512, 512, 8, 16, 2),
    ];
    println!("{mode}: median of {runs} runs, ms");
    println!("{:<20} {:>10} {:>10} {:>12} {:>14}", "conv", "fwd b8", "fwd b1", "fwd b1 kept", "fwd+bwd b8");
    for c in [3, 6, 9] {
        let p = ConvParams { stride: 2, padding: 3, dilation: 1 };
        let x = Tensor::randn(0f32, 1., (8, c, 128, 256), &dev)?;
        let x1 = x.narrow(0, 0, 1)?.contiguous()?;
        let k = Var::from_tensor(&Tensor::randn(0f32, 0.05, (64, c, 7, 7), &dev)?)?;
        let f8 = median_ms(runs, || conv2d(&x, k.as_tensor(), p).map(|_| ()))?;
        let f1 = median_ms(runs, || conv2d(&x1, k.as_tensor(), p).map(|_| ()))?;
        let fb = median_ms(runs, || conv2d(&x, k.as_tensor(), p)?.sum_all()?.backward().map(|_| ()))?;
        println!("{:<20} {f8:>10.2} {f1:>10.2} {:>12} {fb:>14.2}", format!("stem 7×7 s2 {c}→64"), "");
    }
    for (name, c, co, h, w, d) in shapes {
        let p = ConvParams { stride: 1, padding: d, dilation: d };
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (8, c, h, w), &dev)?)?;
        let x1 = Tensor::randn(0f32, 1., (1, c, h, w), &dev)?;
        let k = Var::from_tensor(&Tensor::randn(0f32, 0.05, (co, c, 3, 3), &dev)?)?;
        let f8 = median_ms(runs, || conv2d(x.as_tensor(), k.as_tensor(), p).map(|_| ()))?;
        let f1 = median_ms(runs, || conv2d(&x1, k.as_tensor(), p).map(|_| ()))?;
        // As inference runs: the weight's transform kept for the scope (made in the warm-up).
        let fk = with_frozen_weights(|| median_ms(runs, || conv2d(&x1, k.as_tensor(), p).map(|_| ())))?;
        let fb = median_ms(runs, || conv2d(x.as_tensor(), k.as_tensor(), p)?.sum_all()?.backward().map(|_| ()))?;
        println!("{name:<20} {f8:>10.2} {f1:>10.2} {fk:>12.2} {fb:>14.2}");
    }
    Ok(())
}
