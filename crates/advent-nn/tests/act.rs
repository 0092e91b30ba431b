//! ReLU, the residual `relu(a + b)` and BatchNorm fused with a ReLU: values against candle's
//! ops and by hand, gradients against finite differences (f64) and against candle's
//! autograd of the unfused composition.

use advent_nn::act::{add_relu, add_relu_portable, relu, relu_portable};
use advent_nn::norm::batch_norm2d;
use advent_testkit::{assert_close, check_grad, rand_tensor, to_vec};
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};

/// `Σ f(x)·R` and its gradient with respect to `x`, for comparing two implementations.
fn value_and_grad(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Tensor) -> Result<(Vec<f64>, Vec<f64>)> {
    let v = Var::from_tensor(x)?;
    let y = f(v.as_tensor())?;
    let r = rand_tensor(y.dims(), 77, x.device())?;
    let g = (&y * &r)?.sum_all()?.backward()?;
    Ok((to_vec(&y)?, to_vec(g.get(v.as_tensor()).expect("a gradient"))?))
}

#[test]
fn relu_matches_hand_values_candle_and_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    let x = Tensor::new(&[-2.0f64, -0.5, 0.25, 3.0, -1e-3, 7.5], &dev)?.reshape((1, 2, 3))?;
    assert_eq!(to_vec(&relu(&x)?)?, vec![0.0, 0.0, 0.25, 3.0, 0.0, 7.5]);
    for dims in [vec![2usize, 3, 5, 7], vec![70_001]] {
        let x = (rand_tensor(&dims, 4, &dev)? * 3.0)?;
        let (y, g) = value_and_grad(relu, &x)?;
        let (yp, gp) = value_and_grad(relu_portable, &x)?;
        assert_close(&y, &yp, 0.0, "relu values vs candle");
        assert_close(&g, &gp, 0.0, "relu gradient vs candle");
    }
    check_grad(relu, &(rand_tensor(&[2, 3, 4, 5], 8, &dev)? * 2.0)?, 1e-7)?;
    // f32 takes the kernel too.
    let x32 = rand_tensor(&[3, 4, 5], 2, &dev)?.to_dtype(DType::F32)?;
    assert_eq!(relu(&x32)?.to_vec3::<f32>()?, x32.relu()?.to_vec3::<f32>()?);
    Ok(())
}

#[test]
fn relu_keeps_nan_and_gives_zero_gradient_at_zero() -> Result<()> {
    let dev = Device::Cpu;
    let x = Var::from_tensor(&Tensor::new(&[f32::NAN, 0.0, 1.0, -1.0], &dev)?)?;
    let y = relu(x.as_tensor())?;
    let v = y.to_vec1::<f32>()?;
    assert!(v[0].is_nan(), "NaN must stay NaN, got {}", v[0]);
    assert_eq!(&v[1..], &[0.0, 1.0, 0.0]);
    let g = y.affine(2.0, 0.0)?.sum_all();
    // NaN · 2 summed is NaN; the gradient is still defined elementwise.
    let grads = g?.backward()?;
    let gx = grads.get(x.as_tensor()).unwrap().to_vec1::<f32>()?;
    assert_eq!(gx, vec![0.0, 0.0, 2.0, 0.0], "PyTorch's convention: gradient 0 at 0 and at NaN");
    Ok(())
}

#[test]
fn add_relu_matches_candle_and_finite_differences_for_both_operands() -> Result<()> {
    let dev = Device::Cpu;
    let a = (rand_tensor(&[2, 3, 5, 4], 1, &dev)? * 2.0)?;
    let b = (rand_tensor(&[2, 3, 5, 4], 2, &dev)? * 2.0)?;
    let (y, ga) = value_and_grad(|a| add_relu(a, &b), &a)?;
    let (yp, gap) = value_and_grad(|a| add_relu_portable(a, &b), &a)?;
    assert_close(&y, &yp, 0.0, "add_relu values vs candle");
    assert_close(&ga, &gap, 0.0, "add_relu first-operand gradient vs candle");
    check_grad(|a| add_relu(a, &b), &a, 1e-7)?;
    check_grad(|b| add_relu(&a, b), &b, 1e-7)?;
    // Both operands one variable: the gradient is the sum of the two paths.
    check_grad(|a| add_relu(a, &a.affine(-0.5, 0.3)?), &a, 1e-7)?;
    Ok(())
}

#[test]
fn add_relu_refuses_mismatched_operands() -> Result<()> {
    let dev = Device::Cpu;
    let a = Tensor::zeros((2, 3), DType::F32, &dev)?;
    let err = add_relu(&a, &Tensor::zeros((3, 2), DType::F32, &dev)?).unwrap_err().to_string();
    assert!(err.contains("add_relu") && err.contains("[2, 3]"), "{err}");
    let err = add_relu(&a, &Tensor::zeros((2, 3), DType::F64, &dev)?).unwrap_err().to_string();
    assert!(err.contains("dtypes"), "{err}");
    Ok(())
}

#[test]
fn batch_norm_with_fused_relu_matches_the_composition_and_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    for dims in [[2usize, 3, 4, 5], [3, 2, 3, 1]] {
        let x = (rand_tensor(&dims, 13, &dev)? * 2.0)?;
        for train in [true, false] {
            let bn = || -> Result<advent_nn::norm::BatchNorm2d> {
                let vm = VarMap::new();
                batch_norm2d(dims[1], VarBuilder::from_varmap(&vm, DType::F64, &dev))
            };
            let (y, g) = value_and_grad(|x| bn()?.forward_relu_t(x, train), &x)?;
            let (yc, gc) = value_and_grad(|x| bn()?.forward_t(x, train)?.relu(), &x)?;
            let what = format!("{dims:?} train={train}");
            assert_close(&y, &yc, 1e-12, &format!("fused relu values {what}"));
            assert_close(&g, &gc, 1e-10, &format!("fused relu input gradient {what}"));
            assert!(y.contains(&0.0) && y.iter().any(|&v| v > 0.0), "both sides of the kink {what}");
            check_grad(|x| bn()?.forward_relu_t(x, train), &x, 1e-6)?;
        }
    }
    // The weight and bias gradients pass through the ReLU too.
    let dims = [2usize, 3, 4, 5];
    let x = (rand_tensor(&dims, 21, &dev)? * 2.0)?;
    let p0 = Tensor::new(&[0.7f64, -1.3, 0.4], &dev)?;
    let stats = || -> Result<(Tensor, Tensor)> {
        Ok((Tensor::zeros(3, DType::F64, &dev)?, (Tensor::ones(3, DType::F64, &dev)? * 1.7)?))
    };
    check_grad(
        |w| {
            let (m, v) = stats()?;
            advent_nn::norm::BatchNorm2d::new(w.clone(), (&p0 * 0.5)?, m, v)?.forward_relu_t(&x, true)
        },
        &p0,
        1e-6,
    )?;
    check_grad(
        |b| {
            let (m, v) = stats()?;
            advent_nn::norm::BatchNorm2d::new(p0.clone(), b.clone(), m, v)?.forward_relu_t(&x, true)
        },
        &p0,
        1e-6,
    )?;
    Ok(())
}
