//! The ops of the transformer baselines: ReLU6, h_sigmoid, GELU, LayerNorm, multi-head
//! attention, adaptive average pooling, 1-D linear resizing and drop path. Values against hand
//! computations and against plain loops written here from PyTorch's definitions; gradients
//! against central finite differences (f64); on every device the crate is built for.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_nn::act::{gelu, hard_sigmoid, relu6};
use advent_nn::attention::{attention, softmax};
use advent_nn::dropout::{drop_path, keep_mask};
use advent_nn::norm::{layer_norm, LayerNorm};
use advent_nn::pool::adaptive_avg_pool2d;
use advent_nn::resize::resize_linear;
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use common::{assert_close, check_grad, rand_tensor, to_vec};

fn case_relu6_values_edges_and_gradient(dev: &Device) -> Result<()> {
    let x = Tensor::new(&[-2.0f64, 0.0, 0.5, 5.999, 6.0, 9.0, f64::INFINITY, f64::NEG_INFINITY], dev)?;
    assert_eq!(to_vec(&relu6(&x)?)?, vec![0.0, 0.0, 0.5, 5.999, 6.0, 6.0, 6.0, 0.0]);
    let nan = relu6(&Tensor::new(&[f32::NAN], dev)?)?.to_vec1::<f32>()?;
    assert!(nan[0].is_nan(), "NaN must stay NaN, got {}", nan[0]);
    // PyTorch's hardtanh backward: the gradient passes only strictly inside (0, 6).
    let v = Var::from_tensor(&x)?;
    let g = relu6(v.as_tensor())?.sum_all()?.backward()?;
    assert_eq!(to_vec(g.get(v.as_tensor()).unwrap())?, vec![0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
    check_grad(relu6, &((rand_tensor(&[2, 3, 4, 5], 1, dev)? * 5.0)? + 3.0)?, 1e-7)
}

fn case_hard_sigmoid_values_and_gradient(dev: &Device) -> Result<()> {
    let x = Tensor::new(&[-4.0f64, -3.0, 0.0, 1.5, 3.0, 10.0], dev)?;
    assert_close(&to_vec(&hard_sigmoid(&x)?)?, &[0.0, 0.0, 0.5, 0.75, 1.0, 1.0], 1e-15, "h_sigmoid");
    let v = Var::from_tensor(&x)?;
    let g = hard_sigmoid(v.as_tensor())?.sum_all()?.backward()?;
    let sixth = 1.0 / 6.0;
    assert_close(&to_vec(g.get(v.as_tensor()).unwrap())?, &[0.0, 0.0, sixth, sixth, 0.0, 0.0], 1e-15, "h_sigmoid grad");
    check_grad(hard_sigmoid, &(rand_tensor(&[3, 4, 5], 2, dev)? * 5.0)?, 1e-7)
}

fn case_gelu_values_and_gradient(dev: &Device) -> Result<()> {
    // x·Φ(x) with Φ(1) = 0.8413447460685429, Φ(2) = 0.9772498680518208 (normal table values).
    let x = Tensor::new(&[-1.0f64, 0.0, 1.0, 2.0], dev)?;
    let want = [-(1.0 - 0.8413447460685429), 0.0, 0.8413447460685429, 2.0 * 0.9772498680518208];
    assert_close(&to_vec(&gelu(&x)?)?, &want, 1e-12, "gelu");
    // d/dx x·Φ(x) = Φ(x) + x·φ(x); at 0 it is 1/2, at 1 it is Φ(1) + φ(1) (φ(1) = 0.24197072451914337).
    let v = Var::from_tensor(&Tensor::new(&[0.0f64, 1.0], dev)?)?;
    let g = gelu(v.as_tensor())?.sum_all()?.backward()?;
    assert_close(
        &to_vec(g.get(v.as_tensor()).unwrap())?,
        &[0.5, 0.8413447460685429 + 0.24197072451914337],
        1e-12,
        "gelu grad",
    );
    check_grad(gelu, &(rand_tensor(&[2, 3, 7], 3, dev)? * 3.0)?, 1e-7)
}

fn case_layer_norm_by_hand_and_gradients(dev: &Device) -> Result<()> {
    // Rows [1, 2, 3, 4] (mean 2.5, biased variance 1.25) and [2, 2, 2, 6] (mean 3, variance 3).
    let x = Tensor::new(&[[1.0f64, 2.0, 3.0, 4.0], [2.0, 2.0, 2.0, 6.0]], dev)?;
    let w = Tensor::new(&[1.0f64, 2.0, 0.5, -1.0], dev)?;
    let b = Tensor::new(&[0.0f64, 0.1, 0.2, 0.3], dev)?;
    let eps = 1e-5;
    let (s1, s2) = ((1.25f64 + eps).sqrt(), (3.0f64 + eps).sqrt());
    let want = [
        -1.5 / s1,
        2.0 * -0.5 / s1 + 0.1,
        0.5 * 0.5 / s1 + 0.2,
        -1.5 / s1 + 0.3,
        -1.0 / s2,
        -2.0 / s2 + 0.1,
        -0.5 / s2 + 0.2,
        -3.0 / s2 + 0.3,
    ];
    assert_close(&to_vec(&layer_norm(&x, &w, &b, eps)?)?, &want, 1e-12, "layer_norm");
    let x = (rand_tensor(&[2, 3, 6], 4, dev)? * 2.0)?;
    let (w, b) = (rand_tensor(&[6], 5, dev)?, rand_tensor(&[6], 6, dev)?);
    check_grad(|x| layer_norm(x, &w, &b, eps), &x, 1e-6)?;
    check_grad(|w| layer_norm(&x, w, &b, eps), &w, 1e-6)?;
    check_grad(|b| layer_norm(&x, &w, b, eps), &b, 1e-6)?;
    // The module: PyTorch's names and initialisation (1, 0), so it normalises only.
    let vm = VarMap::new();
    let ln = LayerNorm::new(6, eps, VarBuilder::from_varmap(&vm, DType::F64, dev))?;
    let ones = Tensor::ones(6, DType::F64, dev)?;
    assert_close(
        &to_vec(&ln.forward(&x)?)?,
        &to_vec(&layer_norm(&x, &ones, &ones.zeros_like()?, eps)?)?,
        0.0,
        "module",
    );
    let names: Vec<String> = common::names_and_shapes(&vm).into_keys().collect();
    assert_eq!(names, ["bias", "weight"]);
    assert!(layer_norm(&x, &Tensor::ones(5, DType::F64, dev)?, &b, eps).is_err());
    // bf16 in, bf16 out, normalised in f32: within bf16's rounding of the f64 result. The rows
    // have a large mean and a small spread, where statistics taken in bf16 would lose them.
    let shifted = (&x + 100.0)?;
    let half = |t: &Tensor| t.to_dtype(DType::BF16);
    let got = layer_norm(&half(&shifted)?, &half(&w)?, &half(&b)?, eps)?;
    assert_eq!(got.dtype(), DType::BF16);
    let want = layer_norm(&half(&shifted)?.to_dtype(DType::F64)?, &w, &b, eps)?;
    assert_close(&to_vec(&got)?, &to_vec(&want)?, 2e-2, "bf16 layer_norm");
    Ok(())
}

/// softmax(s·q·kᵀ)·v by loops over (batch·head, query, key), from flat row-major data.
fn naive_attention(
    q: &[f64],
    k: &[f64],
    v: &[f64],
    (bh, n, m, d, dv): (usize, usize, usize, usize, usize),
    s: f64,
) -> Vec<f64> {
    let mut out = vec![0.0; bh * n * dv];
    for b in 0..bh {
        for i in 0..n {
            let scores: Vec<f64> = (0..m)
                .map(|j| s * (0..d).map(|c| q[(b * n + i) * d + c] * k[(b * m + j) * d + c]).sum::<f64>())
                .collect();
            let top = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = scores.iter().map(|x| (x - top).exp()).collect();
            let z: f64 = e.iter().sum();
            for c in 0..dv {
                out[(b * n + i) * dv + c] = (0..m).map(|j| e[j] / z * v[(b * m + j) * dv + c]).sum();
            }
        }
    }
    out
}

fn case_attention_against_loops_and_gradients(dev: &Device) -> Result<()> {
    let (b, h, n, m, d, dv) = (2, 3, 4, 5, 2, 3);
    let q = (rand_tensor(&[b, h, n, d], 7, dev)? * 2.0)?;
    let k = (rand_tensor(&[b, h, m, d], 8, dev)? * 2.0)?;
    let v = rand_tensor(&[b, h, m, dv], 9, dev)?;
    for scale in [1.0, 1.0 / (d as f64).sqrt()] {
        let want = naive_attention(&to_vec(&q)?, &to_vec(&k)?, &to_vec(&v)?, (b * h, n, m, d, dv), scale);
        let got = attention(&q, &k, &v, scale)?;
        assert_eq!(got.dims(), &[b, h, n, dv]);
        assert_close(&to_vec(&got)?, &want, 1e-12, "attention");
    }
    check_grad(|q| attention(q, &k, &v, 1.0), &q, 1e-6)?;
    check_grad(|k| attention(&q, k, &v, 0.5), &k, 1e-6)?;
    check_grad(|v| attention(&q, &k, v, 1.0), &v, 1e-6)?;
    // Rows of the softmax sum to 1, and a huge logit does not overflow.
    let big = Tensor::new(&[[1000.0f64, 0.0, -5.0]], dev)?;
    assert_close(&to_vec(&softmax(&big)?)?, &[1.0, (-1000.0f64).exp(), (-1005.0f64).exp()], 1e-15, "softmax");
    assert!(attention(&q, &k.narrow(3, 0, 1)?, &v, 1.0).is_err(), "key width must equal query width");
    Ok(())
}

/// PyTorch's adaptive average pooling by loops, its window rule written with floor and ceil.
fn naive_adaptive(x: &[f64], (n, h, w): (usize, usize, usize), (oh, ow): (usize, usize)) -> Vec<f64> {
    let win = |i: usize, len: usize, out: usize| {
        let start = (i as f64 * len as f64 / out as f64).floor() as usize;
        let end = ((i + 1) as f64 * len as f64 / out as f64).ceil() as usize;
        start..end
    };
    let mut y = Vec::new();
    for p in 0..n {
        for i in 0..oh {
            for j in 0..ow {
                let (rows, cols) = (win(i, h, oh), win(j, w, ow));
                let count = (rows.len() * cols.len()) as f64;
                let sum: f64 =
                    rows.flat_map(|r| cols.clone().map(move |c| (r, c))).map(|(r, c)| x[(p * h + r) * w + c]).sum();
                y.push(sum / count);
            }
        }
    }
    y
}

fn case_adaptive_avg_pool_windows_and_gradient(dev: &Device) -> Result<()> {
    // 1×5 → 1×3: windows [0, 2), [1, 4), [3, 5) (overlapping), by hand.
    let x = Tensor::new(&[1.0f64, 2.0, 3.0, 4.0, 5.0], dev)?.reshape((1, 1, 1, 5))?;
    assert_close(&to_vec(&adaptive_avg_pool2d(&x, (1, 3))?)?, &[1.5, 3.0, 4.5], 1e-15, "1×5 → 1×3");
    for ((h, w), out) in [((24, 40), (2, 3)), ((3, 5), (2, 3)), ((7, 7), (7, 1)), ((6, 9), (3, 3))] {
        let x = rand_tensor(&[2, 3, h, w], 10, dev)?;
        let want = naive_adaptive(&to_vec(&x)?, (6, h, w), out);
        let got = adaptive_avg_pool2d(&x, out)?;
        assert_eq!(got.dims(), &[2, 3, out.0, out.1]);
        assert_close(&to_vec(&got)?, &want, 1e-13, "adaptive pool");
    }
    check_grad(|x| adaptive_avg_pool2d(x, (2, 3)), &rand_tensor(&[1, 2, 5, 7], 11, dev)?, 1e-7)?;
    assert!(adaptive_avg_pool2d(&rand_tensor(&[1, 1, 2, 2], 1, dev)?, (3, 1)).is_err());
    Ok(())
}

fn case_resize_linear_by_hand_and_gradient(dev: &Device) -> Result<()> {
    // 4 → 6, align_corners = false: sources (d + 0.5)·4/6 − 0.5 = 0 (clamped), 0.5, 7/6, 11/6,
    // 2.5, 19/6 (the last sample repeated).
    let x = Tensor::new(&[0.0f64, 1.0, 2.0, 3.0], dev)?.reshape((1, 1, 4))?;
    let want = [0.0, 0.5, 7.0 / 6.0, 11.0 / 6.0, 2.5, 3.0];
    assert_close(&to_vec(&resize_linear(&x, 6, false)?)?, &want, 1e-15, "4 → 6");
    // align_corners = true: sources d·3/5.
    let want: Vec<f64> = (0..6).map(|d| d as f64 * 3.0 / 5.0).collect();
    assert_close(&to_vec(&resize_linear(&x, 6, true)?)?, &want, 1e-15, "4 → 6 aligned");
    // 16 → 5 (SeaFormer's positional embedding to a short side): the mean of two neighbours at
    // sources 3.2·d + 1.1, so the ramp 0..15 maps to 1.1, 4.3, 7.5, 10.7, 13.9.
    let ramp = Tensor::arange(0.0f64, 16.0, dev)?.reshape((1, 1, 16))?;
    assert_close(&to_vec(&resize_linear(&ramp, 5, false)?)?, &[1.1, 4.3, 7.5, 10.7, 13.9], 1e-13, "16 → 5");
    check_grad(|x| resize_linear(x, 7, false), &rand_tensor(&[2, 3, 4], 12, dev)?, 1e-7)?;
    check_grad(|x| resize_linear(x, 3, true), &rand_tensor(&[2, 3, 8], 13, dev)?, 1e-7)
}

fn case_drop_path_per_sample(dev: &Device) -> Result<()> {
    let (b, p, seed) = (16, 0.25f32, 42);
    let x = (rand_tensor(&[b, 3, 2, 2], 14, dev)? + 2.0)?; // no zeros of its own
    let y = drop_path(&x, p, seed)?;
    let keep = keep_mask(b, p, seed);
    assert!(keep.iter().any(|&k| k) && keep.iter().any(|&k| !k), "the test wants both outcomes");
    let (xv, yv) = (to_vec(&x)?, to_vec(&y)?);
    for (i, &k) in keep.iter().enumerate() {
        for j in 0..12 {
            let want = if k { xv[i * 12 + j] / 0.75 } else { 0.0 };
            assert!((yv[i * 12 + j] - want).abs() < 1e-12, "sample {i} element {j}");
        }
    }
    // The gradient is the per-sample mask over (1 − p).
    let v = Var::from_tensor(&x)?;
    let g = drop_path(v.as_tensor(), p, seed)?.sum_all()?.backward()?;
    let gv = to_vec(g.get(v.as_tensor()).unwrap())?;
    for (i, &k) in keep.iter().enumerate() {
        assert!(gv[i * 12..(i + 1) * 12].iter().all(|&g| (g - if k { 1.0 / 0.75 } else { 0.0 }).abs() < 1e-12));
    }
    check_grad(|x| drop_path(x, p, seed), &x, 1e-7)?;
    assert_eq!(to_vec(&drop_path(&x, 0.0, seed)?)?, xv, "p = 0 is the identity");
    assert!(drop_path(&x, 1.0, seed).is_err());
    Ok(())
}

device_tests!(
    case_relu6_values_edges_and_gradient,
    case_hard_sigmoid_values_and_gradient,
    case_gelu_values_and_gradient,
    case_layer_norm_by_hand_and_gradients,
    case_attention_against_loops_and_gradients,
    case_adaptive_avg_pool_windows_and_gradient,
    case_resize_linear_by_hand_and_gradient,
    case_drop_path_per_sample,
);
