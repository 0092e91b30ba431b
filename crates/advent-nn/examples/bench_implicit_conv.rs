//! An experiment for issue 18's profile: a stride-1 3×3 conv forward without im2col. The
//! input is zero-padded once to (B, C, H+2, W+2) and flattened per channel; for each of the
//! nine taps the (C, H·(W+2)) window that starts at the tap's offset is a plain strided
//! matrix, so the output on a (W+2)-wide grid is the sum of nine gemms `W_tap (Cout, C) ·
//! window`, whose two extra columns a row are dropped at the end. Timed against
//! `advent_nn::conv::conv2d` (im2col + one gemm) on ResNet-18's layer1 and layer2 shapes,
//! and checked to give the same output.
//!
//! ```text
//! cargo run --release -p advent-nn --example bench_implicit_conv
//! ```

use std::time::Instant;

use advent_nn::conv::{conv2d, ConvParams};
use candle_core::{Device, Result, Tensor};

fn median_ms(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..2 {
        f()?;
    }
    let mut t = Vec::new();
    for _ in 0..reps {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

/// The nine-gemm forward: x (B, C, H, W), w (Cout, C, 3, 3), stride 1, padding 1.
fn implicit(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let (b, c, h, wd) = x.dims4()?;
    let cout = w.dim(0)?;
    let (hp, wp) = (h + 2, wd + 2);
    // (B, C, (H+2)·(W+2) + 2): two spare cells so the last tap's window stays inside.
    let padded =
        x.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?.reshape((b, c, hp * wp))?.pad_with_zeros(2, 0, 2)?;
    let n = h * wp;
    let mut out: Option<Tensor> = None;
    for i in 0..3 {
        for j in 0..3 {
            let tap = w.narrow(2, i, 1)?.narrow(3, j, 1)?.reshape((cout, c))?.contiguous()?; // (Cout, C)
            let window = padded.narrow(2, i * wp + j, n)?; // (B, C, N), rows of stride (H+2)(W+2)+2
            let term = tap.broadcast_matmul(&window)?; // (B, Cout, N)
            out = Some(match out {
                None => term,
                Some(o) => (o + term)?,
            });
        }
    }
    let out = out.expect("nine taps").reshape((b, cout, h, wp))?;
    out.narrow(3, 0, wd)?.contiguous()
}

fn main() -> Result<()> {
    advent_nn::process::tune();
    let dev = Device::Cpu;
    let p = ConvParams { stride: 1, padding: 1, dilation: 1 };
    println!("| shape (B, C→Cout, H×W) | conv2d (im2col + gemm) ms | nine gemms ms | ratio | max |diff| |");
    println!("|---|--:|--:|--:|--:|");
    for (c, h, wd) in [(64usize, 32usize, 64usize), (128, 16, 32), (256, 8, 16)] {
        let x = Tensor::randn(0f32, 1.0, (8, c, h, wd), &dev)?;
        let w = (Tensor::randn(0f32, 1.0, (c, c, 3, 3), &dev)? * 0.05)?;
        let a = conv2d(&x, &w, p)?;
        let b = implicit(&x, &w)?;
        let diff = (a - &b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        let t_im2col = median_ms(9, || conv2d(&x, &w, p).map(|_| ()))?;
        let t_implicit = median_ms(9, || implicit(&x, &w).map(|_| ()))?;
        println!(
            "| (8, {c}→{c}, {h}×{wd}) | {t_im2col:.1} | {t_implicit:.1} | {:.2} | {diff:.1e} |",
            t_implicit / t_im2col
        );
    }
    Ok(())
}
