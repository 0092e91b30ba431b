//! Times conv2d forward + backward (f32, CPU) on 8×64×128×128, 3×3, 64→64, padding 1:
//! candle's own backward against `advent_nn::conv::conv2d` (with and without the input
//! gradient), depthwise convs at DeepLabv3+ sizes against candle's grouped conv, and the
//! two orientations of the weight gradient's gemm.
//! Run: `cargo run -p advent-nn --example bench_conv`.

use std::time::Instant;

use advent_nn::conv::{conv2d, depthwise_conv2d, ConvParams};
use candle_core::{Device, Result, Tensor, Var};

fn time(label: &str, reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<()> {
    f()?; // warm-up
    let t0 = Instant::now();
    for _ in 0..reps {
        f()?;
    }
    println!("{label:<60} {:>8.1} ms", t0.elapsed().as_secs_f64() * 1e3 / reps as f64);
    Ok(())
}

fn main() -> Result<()> {
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::randn(0f32, 1., (8, 64, 128, 128), &dev)?)?;
    let image = x.as_tensor().detach();
    let w = Var::from_tensor(&Tensor::randn(0f32, 0.05, (64, 64, 3, 3), &dev)?)?;
    let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
    time("advent conv2d forward", 3, || conv2d(x.as_tensor(), w.as_tensor(), p).map(|_| ()))?;
    time("candle conv2d forward", 3, || x.as_tensor().conv2d(w.as_tensor(), 1, 1, 1, 1).map(|_| ()))?;
    time("candle conv2d fwd+bwd (dx, dw)", 2, || {
        x.as_tensor().conv2d(w.as_tensor(), 1, 1, 1, 1)?.sum_all()?.backward().map(|_| ())
    })?;
    time("advent conv2d fwd+bwd (dx, dw)", 2, || {
        conv2d(x.as_tensor(), w.as_tensor(), p)?.sum_all()?.backward().map(|_| ())
    })?;
    time("advent conv2d fwd+bwd, image input (dw only)", 2, || {
        conv2d(&image, w.as_tensor(), p)?.sum_all()?.backward().map(|_| ())
    })?;
    for (c, h, wd, d) in [(512usize, 8usize, 16usize, 12usize), (304, 32, 64, 1)] {
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (8, c, h, wd), &dev)?)?;
        let k = Var::from_tensor(&Tensor::randn(0f32, 0.1, (c, 1, 3, 3), &dev)?)?;
        let p = ConvParams { stride: 1, padding: d, dilation: d };
        time(&format!("candle grouped conv (8,{c},{h},{wd}) 3x3 d{d} fwd+bwd"), 2, || {
            x.as_tensor().conv2d(k.as_tensor(), d, 1, d, c)?.sum_all()?.backward().map(|_| ())
        })?;
        time(&format!("advent depthwise (8,{c},{h},{wd}) 3x3 d{d} fwd+bwd"), 2, || {
            depthwise_conv2d(x.as_tensor(), k.as_tensor(), p)?.sum_all()?.backward().map(|_| ())
        })?;
    }
    // The weight gradient's gemm in its two orientations, for the shapes of the conv above
    // (per image: G (64, 16384), columns (576, 16384)); conv2d's backward takes the second.
    let g = Tensor::randn(0f32, 1.0, (8, 64, 128 * 128), &dev)?;
    let cols = Tensor::randn(0f32, 1.0, (8, 576, 128 * 128), &dev)?;
    time("dW gemm G·colsᵀ (64x576), 8 images", 3, || {
        (0..8).try_for_each(|i| g.get(i)?.matmul(&cols.get(i)?.t()?).map(|_| ()))
    })?;
    time("dWᵀ gemm cols·Gᵀ (576x64), 8 images", 3, || {
        (0..8).try_for_each(|i| cols.get(i)?.matmul(&g.get(i)?.t()?).map(|_| ()))
    })?;
    Ok(())
}
