//! Where a training step of DeepLabv3+ ResNet-18 spends its time, layer by layer: every
//! convolution of the network (the shapes of `DeepLabV3Plus` at the given size, batch and
//! width) timed alone, forward and backward (input and weight gradients; the stem's input
//! needs none), plus BatchNorm+ReLU on each conv's output, the loss, the bilinear
//! upsampling and Adam over the model's parameters. Medians of the timed repetitions after
//! three warm-ups. `bench/pytorch_layers.py` times the same list with PyTorch, read from the file
//! this writes, so the two can be joined line by line.
//!
//! ```text
//! cargo run --release -p advent-models --example profile_layers -- [batch] [reps] [out.tsv]
//! python bench/pytorch_layers.py out.tsv torch.tsv
//! python bench/join_layers.py out.tsv torch.tsv     # the table of docs/BENCHMARKS.md
//! ```
//! Defaults: batch 8, 5 repetitions, `layers-rust.tsv`; 128×256, 23 classes, width 1.
//!
//! The backward of a conv is timed as the backward of `sum(y · g)` less that of the same
//! `sum(v · g)` on a variable `v` of `y`'s shape, so the product and the sum are not counted.

use std::io::Write;
use std::time::Instant;

use advent_models::{Backbone, DeepLabV3PlusConfig, ATROUS_RATES};
use advent_nn::conv::{conv2d, depthwise_conv2d, ConvParams};
use advent_nn::loss::{cross_entropy2d, IGNORE_INDEX};
use advent_nn::norm::BatchNorm2d as BatchNorm;
use advent_nn::optim::{Adam, AdamConfig};
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

fn arg<T: std::str::FromStr>(i: usize, default: T) -> T {
    std::env::args().nth(i).and_then(|s| s.parse().ok()).unwrap_or(default)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// One conv of the network: what it is, its input (C, H, W), output channels, kernel, params,
/// depthwise or not, and whether its input needs a gradient.
struct Layer {
    kind: &'static str,
    name: String,
    cin: usize,
    hw: (usize, usize),
    cout: usize,
    k: usize,
    p: ConvParams,
    depthwise: bool,
    input_grad: bool,
}

fn out_len(n: usize, k: usize, p: ConvParams) -> usize {
    (n + 2 * p.padding - p.dilation * (k - 1) - 1) / p.stride + 1
}

/// The convs of DeepLabV3Plus(ResNet-18) at `hw`, in forward order.
fn layers(cfg: &DeepLabV3PlusConfig, hw: (usize, usize)) -> Vec<Layer> {
    let enc = cfg.encoder();
    let mut v = Vec::new();
    let stem = ConvParams { stride: 2, padding: 3, dilation: 1 };
    let c0 = enc.stem_channels();
    v.push(Layer {
        kind: "stem 7×7",
        name: "encoder.conv1".into(),
        cin: 3,
        hw,
        cout: c0,
        k: 7,
        p: stem,
        depthwise: false,
        input_grad: false,
    });
    let mut size = (out_len(hw.0, 7, stem), out_len(hw.1, 7, stem));
    size = (size.0.div_ceil(2), size.1.div_ceil(2)); // the 3×3/2 max-pool
    for (b, spec) in enc.blocks().iter().enumerate() {
        let block_in = size;
        for (name, cin, cout, k, p) in spec.convs() {
            let input = if name == "downsample.0" { block_in } else { size };
            let kind = if k == 1 {
                "1×1 (downsample)"
            } else {
                ["3×3 layer1", "3×3 layer2", "3×3 layer3", "3×3 layer4"][stage_of(&enc, b)]
            };
            v.push(Layer {
                kind,
                name: format!("encoder block {b} {name}"),
                cin,
                hw: input,
                cout,
                k,
                p,
                depthwise: false,
                input_grad: true,
            });
            if name != "downsample.0" {
                size = (out_len(input.0, k, p), out_len(input.1, k, p));
            }
        }
    }
    let ch = enc.out_channels();
    let (dc, hc) = (cfg.decoder_channels(), cfg.highres_channels());
    let one = ConvParams::default();
    let deep = size;
    let pw = |name: &str, cin, cout, hw| Layer {
        kind: "1×1 (decoder)",
        name: name.into(),
        cin,
        hw,
        cout,
        k: 1,
        p: one,
        depthwise: false,
        input_grad: true,
    };
    let dw = |name: &str, c, rate, hw| Layer {
        kind: "depthwise 3×3",
        name: name.into(),
        cin: c,
        hw,
        cout: c,
        k: 3,
        p: ConvParams { stride: 1, padding: rate, dilation: rate },
        depthwise: true,
        input_grad: true,
    };
    v.push(pw("aspp 1×1", ch[5], dc, deep));
    for rate in ATROUS_RATES {
        v.push(dw(&format!("aspp rate {rate} depthwise"), ch[5], rate, deep));
        v.push(pw(&format!("aspp rate {rate} pointwise"), ch[5], dc, deep));
    }
    v.push(pw("aspp pooling 1×1", ch[5], dc, (1, 1)));
    v.push(pw("aspp projection", 5 * dc, dc, deep));
    v.push(dw("aspp.1 depthwise", dc, 1, deep));
    v.push(pw("aspp.1 pointwise", dc, dc, deep));
    let skip = (4 * deep.0, 4 * deep.1);
    v.push(pw("block1 1×1", ch[2], hc, skip));
    v.push(dw("block2 depthwise", hc + dc, 1, skip));
    v.push(pw("block2 pointwise", hc + dc, dc, skip));
    v.push(pw("head 1×1", dc, cfg.num_classes, skip));
    v
}

/// The stage (0..4) of block `b`.
fn stage_of(enc: &advent_models::ResNetConfig, b: usize) -> usize {
    let mut n = 0;
    for (s, &count) in enc.backbone.layers().iter().enumerate() {
        n += count;
        if b < n {
            return s;
        }
    }
    3
}

/// Median seconds of `f` over `reps` runs after three warm-ups (as the PyTorch twin).
fn time(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..3 {
        f()?;
    }
    let mut t = Vec::new();
    for _ in 0..reps {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64());
    }
    Ok(median(t))
}

/// Seconds of the backward of `sum(v · g)` alone, for a variable of `shape`.
fn product_backward(shape: &[usize], reps: usize, dev: &Device) -> Result<f64> {
    let v = Var::from_tensor(&Tensor::randn(0f32, 1.0, shape, dev)?)?;
    let g = Tensor::randn(0f32, 1.0, shape, dev)?;
    time(reps, || {
        let s = (v.as_tensor() * &g)?.sum_all()?;
        s.backward()?;
        Ok(())
    })
}

fn main() -> Result<()> {
    advent_nn::process::tune();
    let (batch, reps) = (arg(1, 8usize), arg(2, 5usize));
    let out: String = arg(3, "layers-rust.tsv".to_string());
    let (h, w, classes) = (128, 256, 23);
    let dev = Device::Cpu;
    let cfg = DeepLabV3PlusConfig { backbone: Backbone::ResNet18, in_channels: 3, num_classes: classes, width: 1.0 };
    let mut file = std::fs::File::create(&out)?;
    writeln!(file, "kind\tname\tbatch\tcin\th\tw\tcout\tk\tstride\tpadding\tdilation\tdepthwise\tinput_grad\tgflop\tfwd_ms\tbwd_ms")?;
    for l in layers(&cfg, (h, w)) {
        let x = Tensor::randn(0f32, 1.0, (batch, l.cin, l.hw.0, l.hw.1), &dev)?;
        let x = if l.input_grad { Var::from_tensor(&x)?.as_tensor().clone() } else { x };
        let wshape = if l.depthwise { (l.cout, 1, l.k, l.k) } else { (l.cout, l.cin, l.k, l.k) };
        let wv = Var::from_tensor(&(Tensor::randn(0f32, 1.0, wshape, &dev)? * 0.05)?)?;
        let run = |x: &Tensor| {
            if l.depthwise {
                depthwise_conv2d(x, wv.as_tensor(), l.p)
            } else {
                conv2d(x, wv.as_tensor(), l.p)
            }
        };
        let y = run(&x)?;
        let fwd = time(reps, || run(&x).map(|_| ()))?;
        let g = Tensor::randn(0f32, 1.0, y.dims(), &dev)?;
        let total = time(reps, || {
            let s = (run(&x)? * &g)?.sum_all()?;
            s.backward()?;
            Ok(())
        })?;
        let bwd = (total - fwd - product_backward(y.dims(), reps, &dev)?).max(0.0);
        let (ho, wo) = (y.dim(2)?, y.dim(3)?);
        let per = if l.depthwise { l.k * l.k } else { l.cin * l.k * l.k };
        let gflop = 2.0 * (batch * per * l.cout * ho * wo) as f64 / 1e9;
        writeln!(
            file,
            "{}\t{}\t{batch}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{gflop:.4}\t{:.3}\t{:.3}",
            l.kind,
            l.name,
            l.cin,
            l.hw.0,
            l.hw.1,
            l.cout,
            l.k,
            l.p.stride,
            l.p.padding,
            l.p.dilation,
            l.depthwise as u8,
            l.input_grad as u8,
            1e3 * fwd,
            1e3 * bwd
        )?;
        // BatchNorm (+ReLU) in training mode on the conv's output, forward and backward.
        let ones = Var::from_tensor(&Tensor::ones(l.cout, DType::F32, &dev)?)?;
        let zeros = Var::from_tensor(&Tensor::zeros(l.cout, DType::F32, &dev)?)?;
        let bn = BatchNorm::new(
            ones.as_tensor().clone(),
            zeros.as_tensor().clone(),
            Tensor::zeros(l.cout, DType::F32, &dev)?,
            Tensor::ones(l.cout, DType::F32, &dev)?,
        )?;
        let yv = Var::from_tensor(&y)?;
        let bn_fwd = time(reps, || bn.forward_relu_t(yv.as_tensor(), true).map(|_| ()))?;
        let bn_total = time(reps, || {
            let s = (bn.forward_relu_t(yv.as_tensor(), true)? * &g)?.sum_all()?;
            s.backward()?;
            Ok(())
        })?;
        let bn_bwd = (bn_total - bn_fwd - product_backward(y.dims(), reps, &dev)?).max(0.0);
        writeln!(
            file,
            "BatchNorm+ReLU\t{} bn\t{batch}\t{}\t{ho}\t{wo}\t{}\t0\t0\t0\t0\t0\t1\t0\t{:.3}\t{:.3}",
            l.name,
            l.cout,
            l.cout,
            1e3 * bn_fwd,
            1e3 * bn_bwd
        )?;
        eprintln!("{:<40} fwd {:>8.2} ms  bwd {:>8.2} ms", l.name, 1e3 * fwd, 1e3 * bwd);
    }
    // The machine's gemm rate on a square product and on layer4's backward shape
    // (M = 512 outputs, K = 512·9, N = batch·8·16), the yardstick of the convs' GFLOP/s.
    for (m, k, n) in [(1024, 1024, 1024), (512, 4608, batch * 128)] {
        let a = Tensor::randn(0f32, 1.0, (m, k), &dev)?;
        let b = Tensor::randn(0f32, 1.0, (k, n), &dev)?;
        let t = time(reps, || a.matmul(&b).map(|_| ()))?;
        let gflop = 2.0 * (m * k * n) as f64 / 1e9;
        writeln!(file, "gemm	{m}x{k}x{n}	1	{m}	{k}	{n}	0	0	0	0	0	0	0	{gflop:.4}	{:.3}	0", 1e3 * t)?;
        eprintln!("gemm {m}×{k}×{n}: {:.0} GFLOP/s", gflop / t);
    }
    // The ×4 upsampling of the logits, the loss, and Adam over 12.3 M parameters.
    let logits = Var::from_tensor(&Tensor::randn(0f32, 1.0, (batch, classes, h / 4, w / 4), &dev)?)?;
    let labels = Tensor::rand(0f32, classes as f32, (batch, h, w), &dev)?.floor()?.to_dtype(DType::U32)?;
    let up = |t: &Tensor| advent_nn::resize::resize_bilinear(t, (h, w), false);
    let up_fwd = time(reps, || up(logits.as_tensor()).map(|_| ()))?;
    let big = up(logits.as_tensor())?;
    let bigv = Var::from_tensor(&big)?;
    let loss_fwd = time(reps, || cross_entropy2d(bigv.as_tensor(), &labels, IGNORE_INDEX, None).map(|_| ()))?;
    let loss_total = time(reps, || {
        cross_entropy2d(bigv.as_tensor(), &labels, IGNORE_INDEX, None)?.backward()?;
        Ok(())
    })?;
    let up_total = time(reps, || {
        cross_entropy2d(&up(logits.as_tensor())?, &labels, IGNORE_INDEX, None)?.backward()?;
        Ok(())
    })?;
    let up_bwd = (up_total - up_fwd - loss_total).max(0.0);
    writeln!(
        file,
        "bilinear ×4\tlogits\t{batch}\t{classes}\t{}\t{}\t{classes}\t0\t0\t0\t0\t0\t1\t0\t{:.3}\t{:.3}",
        h / 4,
        w / 4,
        1e3 * up_fwd,
        1e3 * up_bwd
    )?;
    writeln!(
        file,
        "loss\tcross-entropy\t{batch}\t{classes}\t{h}\t{w}\t{classes}\t0\t0\t0\t0\t0\t1\t0\t{:.3}\t{:.3}",
        1e3 * loss_fwd,
        1e3 * (loss_total - loss_fwd).max(0.0)
    )?;
    let vm = VarMap::new();
    let _model = advent_models::DeepLabV3Plus::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
    let vars = vm.all_vars();
    let params: usize = vars.iter().map(|v| v.elem_count()).sum();
    let fake = (vars
        .iter()
        .map(|v| v.as_tensor().sum_all())
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .try_fold(Tensor::new(0f32, &dev)?, |a, b| a + b))?;
    let grads = fake.backward()?;
    let [decay, no_decay] = advent_nn::optim::split_decay(&vm, 1e-4)?;
    let mut opt = Adam::new(vec![decay, no_decay], AdamConfig::adam(3e-4))?;
    let adam = time(reps, || opt.step(&grads))?;
    writeln!(file, "Adam\t{params} parameters\t{batch}\t0\t0\t0\t0\t0\t0\t0\t0\t0\t0\t0\t{:.3}\t0", 1e3 * adam)?;
    eprintln!("wrote {out}");
    Ok(())
}
