//! Probes that candle still has the gaps this crate works around (`shared/design/CANDLE.md`).
//! Each asserts candle's wrong or missing behaviour; when one fails after a candle upgrade,
//! candle fixed that gap and the workaround named in its comment may go. They also show that
//! the finite-difference check catches a wrong gradient.

use advent_testkit as common;
use advent_testkit::device_tests;

use candle_core::{DType, Device, Result, Tensor, Var};
use common::{distinct_tensor, grad_error, rand_tensor};

fn backward_fails(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Tensor) -> Result<bool> {
    let v = Var::from_tensor(x)?;
    Ok(f(v.as_tensor())?.sum_all()?.backward().is_err())
}

/// `max_pool2d` with kernel = stride: the gradient comes back as 1/(k·k) of the true one
/// (backprop.rs, `Op::MaxPool2D`). Workaround: `advent_nn::pool::max_pool2d`.
fn case_max_pool_gradient_scaled(dev: &Device) -> Result<()> {
    let x = distinct_tensor(&[1, 1, 4, 6], 1, dev)?;
    let err = grad_error(|t| t.max_pool2d(2), &x)?;
    assert!(err > 0.1, "candle's 2×2 max-pool gradient is right now (error {err:e})");
    Ok(())
}

/// Pools with kernel ≠ stride have no backward (issue #1593). Workaround: `advent_nn::pool`.
fn case_pool_kernel_ne_stride(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 1, 7, 9], 2, dev)?;
    assert!(backward_fails(|t| t.max_pool2d_with_stride(3, 2), &x)?);
    assert!(backward_fails(|t| t.avg_pool2d_with_stride(3, 2), &x)?);
    Ok(())
}

/// `upsample_nearest2d` overwrites the input's gradient instead of adding (open PR #3507).
/// Workaround: `advent_nn::resize::upsample_nearest`.
fn case_upsample_nearest_overwrites(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 2, 3, 4], 3, dev)?;
    let err = grad_error(|t| t.upsample_nearest2d(6, 8)?.broadcast_add(&t.sqr()?.upsample_nearest2d(6, 8)?), &x)?;
    assert!(err > 0.1, "candle's nearest-upsample gradient accumulates now (error {err:e})");
    Ok(())
}

/// `upsample_bilinear2d` has no backward. Workaround: `advent_nn::resize::resize_bilinear`.
fn case_bilinear_no_backward(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 1, 3, 4], 4, dev)?;
    assert!(backward_fails(|t| t.upsample_bilinear2d(6, 8, false), &x)?);
    Ok(())
}

/// conv2d backward takes the transposed conv's output padding from the height only, so a
/// stride-2 conv on a 9×10 map fails in backward (backprop.rs, `Op::Conv2D`).
fn case_conv_non_square_backward(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 1, 9, 10], 5, dev)?;
    let k = rand_tensor(&[1, 1, 3, 3], 6, dev)?;
    assert!(backward_fails(|t| t.conv2d(&k, 1, 2, 1, 1), &x)?);
    Ok(())
}

/// conv2d backward also computes (and stores) the gradient of an input that depends on no
/// variable, such as the image. Workaround: `advent_nn::conv::conv2d` skips it.
fn case_conv_computes_image_gradient(dev: &Device) -> Result<()> {
    let image = rand_tensor(&[1, 1, 8, 8], 8, dev)?;
    let k = Var::from_tensor(&rand_tensor(&[1, 1, 3, 3], 9, dev)?)?;
    let g = image.conv2d(k.as_tensor(), 1, 1, 1, 1)?.sum_all()?.backward()?;
    assert!(g.get(&image).is_some(), "candle no longer computes the image's gradient");
    Ok(())
}

/// candle-nn's cross-entropy takes rank-2 logits only. Workaround: `advent_nn::loss`.
fn case_cross_entropy_rank2_only(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 3, 2, 2], 7, dev)?;
    let t = Tensor::zeros((1, 2, 2), DType::U32, dev)?;
    assert!(candle_nn::loss::cross_entropy(&x, &t).is_err());
    Ok(())
}

/// candle-nn's AdamW decays every variable it is given (a bias with a zero gradient shrinks).
/// Workaround: `advent_nn::optim` with parameter groups.
fn case_adamw_decays_everything(dev: &Device) -> Result<()> {
    use candle_nn::Optimizer;
    let b = Var::from_tensor(&Tensor::ones(3, DType::F64, dev)?)?;
    let params = candle_nn::ParamsAdamW { lr: 0.1, weight_decay: 0.5, ..Default::default() };
    let mut opt = candle_nn::AdamW::new(vec![b.clone()], params)?;
    // loss = Σ b·0: a zero gradient, so Adam's part of the step is 0 and only decay moves b.
    let loss = b.as_tensor().mul(&Tensor::zeros(3, DType::F64, dev)?)?.sum_all()?;
    opt.backward_step(&loss)?;
    let v = b.as_tensor().to_vec1::<f64>()?;
    assert!(v.iter().all(|x| (x - 0.95).abs() < 1e-12), "candle's AdamW no longer decays this bias: {v:?}");
    Ok(())
}

/// candle-nn's `softmax_last_dim` and `layer_norm` are custom ops without a backward
/// (`apply_op*_no_bwd`): the input gets no gradient at all. Workarounds:
/// `advent_nn::attention::softmax`, `advent_nn::norm::layer_norm`.
fn case_softmax_last_dim_and_layer_norm_no_gradient(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[2, 5], 5, dev)?.to_dtype(DType::F32)?;
    let (w, b) = (Tensor::ones(5, DType::F32, dev)?, Tensor::zeros(5, DType::F32, dev)?);
    // A weighted sum, so that a true gradient would not vanish by symmetry.
    let r = rand_tensor(&[2, 5], 6, dev)?.to_dtype(DType::F32)?;
    let v = Var::from_tensor(&x)?;
    let ys = [
        ("softmax_last_dim", candle_nn::ops::softmax_last_dim(v.as_tensor())?),
        ("layer_norm", candle_nn::ops::layer_norm(v.as_tensor(), &w, &b, 1e-5)?),
    ];
    for (name, y) in ys {
        let grads = (y * &r)?.sum_all()?.backward()?;
        assert!(grads.get(v.as_tensor()).is_none(), "candle-nn's {name} has a backward now");
    }
    Ok(())
}

device_tests!(
    case_softmax_last_dim_and_layer_norm_no_gradient,
    case_max_pool_gradient_scaled,
    case_pool_kernel_ne_stride,
    case_upsample_nearest_overwrites,
    case_bilinear_no_backward,
    case_conv_non_square_backward,
    case_conv_computes_image_gradient,
    case_cross_entropy_rank2_only,
    case_adamw_decays_everything,
);
