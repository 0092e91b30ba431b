//! `BatchNorm2d` against a hand computation of PyTorch's formulas, against candle's own
//! `BatchNorm` (an independent implementation) and against finite differences, on the fused
//! CPU path and the portable path, in training and evaluation.

use advent_nn::norm::{batch_norm2d, BatchNorm2d};
use advent_testkit::{assert_close, check_grad, rand_tensor, to_vec};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};

/// A BatchNorm over `c` channels with weight `1 + 0.1·k` and bias `0.05·k − 0.1`, f64.
fn bn(c: usize, dev: &Device) -> Result<(VarMap, BatchNorm2d)> {
    let mut vm = VarMap::new();
    let b = batch_norm2d(c, VarBuilder::from_varmap(&vm, DType::F64, dev))?;
    let w: Vec<f64> = (0..c).map(|k| 1.0 + 0.1 * k as f64).collect();
    let bias: Vec<f64> = (0..c).map(|k| 0.05 * k as f64 - 0.1).collect();
    vm.set_one("weight", Tensor::from_vec(w, c, dev)?)?;
    vm.set_one("bias", Tensor::from_vec(bias, c, dev)?)?;
    Ok((vm, b))
}

/// PyTorch's training-mode BatchNorm by hand: y, and the running statistics after one step
/// from mean 0 and variance 1.
fn by_hand(x: &[f64], dims: [usize; 4]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let [b, c, h, w] = dims;
    let n = (b * h * w) as f64;
    let mut y = vec![0.0; x.len()];
    let (mut rm, mut rv) = (vec![0.0; c], vec![1.0; c]);
    for ch in 0..c {
        let idx = |bi: usize, p: usize| (bi * c + ch) * h * w + p;
        let vals: Vec<f64> =
            (0..b).flat_map(|bi| (0..h * w).map(move |p| (bi, p))).map(|(bi, p)| x[idx(bi, p)]).collect();
        let mean = vals.iter().sum::<f64>() / n;
        let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        let (wt, bs) = (1.0 + 0.1 * ch as f64, 0.05 * ch as f64 - 0.1);
        for bi in 0..b {
            for p in 0..h * w {
                y[idx(bi, p)] = (x[idx(bi, p)] - mean) / (var + 1e-5).sqrt() * wt + bs;
            }
        }
        rm[ch] = 0.1 * mean;
        rv[ch] = 0.9 + 0.1 * var * n / (n - 1.0);
    }
    (y, rm, rv)
}

fn check_training(dims: [usize; 4], portable: bool) -> Result<()> {
    let dev = Device::Cpu;
    let x = rand_tensor(&dims, 11, &dev)?.affine(3.0, 0.5)?;
    let (_, b) = bn(dims[1], &dev)?;
    let y = if portable { b.forward_portable(&x, true)? } else { b.forward_t(&x, true)? };
    let (want, rm, rv) = by_hand(&to_vec(&x)?, dims);
    let what = format!("{dims:?} portable={portable}");
    assert_close(&to_vec(&y)?, &want, 1e-10, &format!("output {what}"));
    assert_close(&to_vec(b.running_mean())?, &rm, 1e-12, &format!("running mean {what}"));
    assert_close(&to_vec(b.running_var())?, &rv, 1e-12, &format!("running var {what}"));
    // Evaluation uses the running statistics: y = (x − rm)/sqrt(rv + eps)·w + b.
    let ye = if portable { b.forward_portable(&x, false)? } else { b.forward_t(&x, false)? };
    let [_, c, h, w] = dims;
    let xs = to_vec(&x)?;
    let want: Vec<f64> = (0..xs.len())
        .map(|i| {
            let ch = (i / (h * w)) % c;
            (xs[i] - rm[ch]) / (rv[ch] + 1e-5).sqrt() * (1.0 + 0.1 * ch as f64) + 0.05 * ch as f64 - 0.1
        })
        .collect();
    assert_close(&to_vec(&ye)?, &want, 1e-10, &format!("eval output {what}"));
    Ok(())
}

#[test]
fn forward_and_running_statistics_match_pytorch_by_hand() -> Result<()> {
    for dims in [[2, 3, 4, 5], [3, 2, 1, 7], [1, 4, 3, 3]] {
        check_training(dims, false)?;
        check_training(dims, true)?;
    }
    Ok(())
}

#[test]
fn gradients_match_finite_differences_in_training_and_evaluation() -> Result<()> {
    let dev = Device::Cpu;
    for dims in [[2, 3, 4, 5], [3, 2, 3, 1]] {
        let x = (rand_tensor(&dims, 3, &dev)? * 2.0)?;
        for train in [true, false] {
            // The input gradient (the running statistics move on every call, which does not
            // change a training-mode output; evaluation is checked on fresh ones each time).
            check_grad(|x| bn(dims[1], &dev)?.1.forward_t(x, train), &x, 1e-6)?;
            check_grad(|x| bn(dims[1], &dev)?.1.forward_portable(x, train), &x, 1e-6)?;
            // Weight and bias gradients.
            let c = dims[1];
            let p0 = Tensor::from_vec(vec![0.7, -1.3, 0.4][..c].to_vec(), c, &dev)?;
            let fresh = |w: &Tensor, b: &Tensor| -> Result<BatchNorm2d> {
                let stats = (Tensor::zeros(c, DType::F64, &dev)?, (Tensor::ones(c, DType::F64, &dev)? * 1.7)?);
                BatchNorm2d::new(w.clone(), b.clone(), stats.0, stats.1)
            };
            check_grad(|w| fresh(w, &(&p0 * 0.5)?)?.forward_t(&x, train), &p0, 1e-6)?;
            check_grad(|b| fresh(&p0, b)?.forward_t(&x, train), &p0, 1e-6)?;
        }
    }
    Ok(())
}

#[test]
fn fused_path_agrees_with_candle_batch_norm_values_and_gradients() -> Result<()> {
    let dev = Device::Cpu;
    let dims = [4usize, 3, 6, 5];
    let x = candle_core::Var::from_tensor(&(rand_tensor(&dims, 5, &dev)? * 1.5)?)?;
    let r = rand_tensor(&dims, 9, &dev)?;
    // Ours.
    let (vm, ours) = bn(3, &dev)?;
    let y = ours.forward_t(x.as_tensor(), true)?;
    let g = (&y * &r)?.sum_all()?.backward()?;
    let (gx, gw) = (
        to_vec(g.get(x.as_tensor()).unwrap())?,
        to_vec(g.get(&vm.get(3, "weight", candle_nn::Init::Const(0.0), DType::F64, &dev)?).unwrap())?,
    );
    // candle's BatchNorm with the same parameters.
    let mut vm2 = VarMap::new();
    let cfg = candle_nn::BatchNormConfig { eps: 1e-5, remove_mean: true, affine: true, momentum: 0.1 };
    let theirs = candle_nn::batch_norm(3, cfg, VarBuilder::from_varmap(&vm2, DType::F64, &dev))?;
    vm2.set_one("weight", vm.get(3, "weight", candle_nn::Init::Const(0.0), DType::F64, &dev)?.detach())?;
    vm2.set_one("bias", vm.get(3, "bias", candle_nn::Init::Const(0.0), DType::F64, &dev)?.detach())?;
    let y2 = candle_nn::ModuleT::forward_t(&theirs, x.as_tensor(), true)?;
    let g2 = (&y2 * &r)?.sum_all()?.backward()?;
    let w2 = vm2.get(3, "weight", candle_nn::Init::Const(0.0), DType::F64, &dev)?;
    assert_close(&to_vec(&y)?, &to_vec(&y2)?, 1e-10, "output vs candle");
    assert_close(&gx, &to_vec(g2.get(x.as_tensor()).unwrap())?, 1e-9, "input gradient vs candle");
    assert_close(&gw, &to_vec(g2.get(&w2).unwrap())?, 1e-9, "weight gradient vs candle");
    assert_close(&to_vec(ours.running_var())?, &to_vec(theirs.running_var())?, 1e-12, "running var vs candle");
    assert_close(&to_vec(ours.running_mean())?, &to_vec(theirs.running_mean())?, 1e-12, "running mean vs candle");
    Ok(())
}

#[test]
fn bad_input_is_refused() -> Result<()> {
    let dev = Device::Cpu;
    let (_, b) = bn(3, &dev)?;
    let e = b.forward_t(&Tensor::zeros((2, 4, 3, 3), DType::F64, &dev)?, true).unwrap_err().to_string();
    assert!(e.contains("3 channels"), "{e}");
    let e = b.forward_t(&Tensor::zeros((1, 3, 1, 1), DType::F64, &dev)?, true).unwrap_err().to_string();
    assert!(e.contains("more than one value"), "{e}");
    let e = b.forward_t(&Tensor::zeros((2, 3, 2, 2), DType::F32, &dev)?, true).unwrap_err().to_string();
    assert!(e.contains("F32"), "{e}");
    Ok(())
}
