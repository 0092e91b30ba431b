//! Times the URs(K) unfolding on training-sized logits: forward, and forward + backward of
//! `Σ out · R`, median over several runs after one warm-up, in ms per call.
//!
//! `cargo run --release -p advent-unfold --example bench_unfold -- [--layers K] [--anchors M]
//! [--batch B] [--runs N] [--classes K] [--predicted] [--forward-only]`; defaults K = 5,
//! M = 64, B = 8, N = 5, logits (B, 23, 128, 256) f32, labels in blocks of `--classes`
//! classes (default all 23; a weather-world frame has about 16) with about 10% ignored.
//! `--forward-only` skips the backward's timing (for a profile of inference). `--anchors 0`
//! turns the InfoNCE term off (no anchors), which separates its cost from the Bhattacharyya
//! term's. Runs on CUDA device 0 when built with `--features cuda` and one is present.
//! A benchmark, not a test: the numbers depend on the machine and its load.

use std::time::Instant;

use advent_unfold::{ContrastConfig, RegLabels, UnfoldConfig, Unfolding};
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

const C: usize = 23;
const H: usize = 128;
const W: usize = 256;
const IGN: u32 = 255;

/// Deterministic values in [-1, 1) from a 64-bit LCG.
fn lcg_values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Labels (B, H, W): 32×32 blocks cycling through `classes` of the 23 classes (shifted per
/// image), the bottom 8 rows and a diagonal stripe ignored.
fn labels(b: usize, classes: usize, dev: &Device) -> Result<Tensor> {
    let mut data = Vec::with_capacity(b * H * W);
    for img in 0..b {
        for y in 0..H {
            for x in 0..W {
                let ignored = y >= H - 8 || (x + 2 * y) % 97 < 6;
                data.push(if ignored { IGN } else { (((y / 32) * 8 + x / 32 + img) % classes) as u32 });
            }
        }
    }
    Tensor::from_vec(data, (b, H, W), dev)
}

fn median_ms(mut f: impl FnMut() -> Result<()>, runs: usize) -> Result<f64> {
    f()?; // warm-up
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t0 = Instant::now();
        f()?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[runs / 2])
}

fn main() -> Result<()> {
    // What advent-cli does too: no /proc/cpuinfo parse per matmul, freed memory kept.
    advent_nn::process::tune();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let flag = |name: &str, default: usize| -> usize {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let (layers, m, b, runs) =
        (flag("--layers", 5), flag("--anchors", 64), flag("--batch", 8), flag("--runs", 5).max(1));
    let classes = flag("--classes", C).clamp(1, C);
    let predicted = args.iter().any(|a| a == "--predicted");
    let forward_only = args.iter().any(|a| a == "--forward-only");
    let dev = Device::cuda_if_available(0)?;
    let sync = |t: &Tensor| -> Result<()> { t.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>().map(|_| ()) };

    let cfg = UnfoldConfig {
        layers,
        contrast: ContrastConfig { anchors_per_class: m, ignore_index: IGN, ..ContrastConfig::default() },
        ..UnfoldConfig::default()
    };
    let vm = VarMap::new();
    let unfold = Unfolding::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev).pp("unfold"))?;
    let shape = (b, C, H, W);
    let n = b * C * H * W;
    let x = Var::from_tensor(&(Tensor::from_vec(lcg_values(n, 1), shape, &dev)? * 3.0)?)?;
    let r = Tensor::from_vec(lcg_values(n, 2), shape, &dev)?;
    let y = labels(b, classes, &dev)?;
    let lab = || if predicted { RegLabels::Predicted } else { RegLabels::Truth(&y) };

    let mut step = 0u64;
    let fwd = median_ms(
        || {
            step += 1;
            sync(&unfold.forward(x.as_tensor(), lab(), step)?)
        },
        runs,
    )?;
    let fwd_bwd = if forward_only {
        None
    } else {
        Some(median_ms(
            || {
                step += 1;
                let out = unfold.forward(x.as_tensor(), lab(), step)?;
                let grads = (out * &r)?.sum_all()?.backward()?;
                sync(grads.get(x.as_tensor()).expect("logits gradient"))
            },
            runs,
        )?)
    };
    let fwd_bwd = fwd_bwd.map(|t| format!(", forward+backward {t:.1} ms")).unwrap_or_default();
    println!(
        "URs({layers}) on logits {:?} f32, M = {m}, {} labels of {classes} classes, {dev:?}, median of {runs}: \
         forward {fwd:.1} ms{fwd_bwd}",
        [b, C, H, W],
        if predicted { "predicted" } else { "ground-truth" },
    );
    Ok(())
}
