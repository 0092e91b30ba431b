//! Tests of `advent_nn::pool`: forward values derived by hand (PyTorch semantics) and every
//! gradient against central finite differences.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_nn::pool::{
    avg_pool2d, avg_pool2d_portable, ceil_out_len, global_avg_pool2d, max_pool2d, max_pool2d_ceil,
    max_pool2d_with_indices, max_pool2d_with_indices_portable, max_unpool2d,
};
use candle_core::{Device, Result, Tensor, Var};
use common::{assert_close, check_grad, distinct_tensor, rand_tensor, to_vec};

/// A ramp `x[h][w] = scale · (h·W + w) + offset` of shape (1, 1, H, W).
fn ramp(h: usize, w: usize, scale: f64, offset: f64, dev: &Device) -> Result<Tensor> {
    let data: Vec<f64> = (0..h * w).map(|i| scale * i as f64 + offset).collect();
    Tensor::from_vec(data, (1, 1, h, w), dev)
}

type MaxPool = fn(&Tensor, usize, usize, usize) -> Result<(Tensor, Tensor)>;
type AvgPool = fn(&Tensor, usize, usize, usize) -> Result<Tensor>;

/// Both paths of each pool: the CPU kernel and the portable composition.
const MAX_POOLS: [(&str, MaxPool); 2] =
    [("kernel", max_pool2d_with_indices), ("portable", max_pool2d_with_indices_portable)];
const AVG_POOLS: [(&str, AvgPool); 2] = [("kernel", avg_pool2d), ("portable", avg_pool2d_portable)];

fn indices_of(t: &Tensor) -> Result<Vec<u32>> {
    t.flatten_all()?.to_vec1::<u32>()
}

/// 3×3/s2/p1 on a rising 5×6 ramp: each window's maximum is its bottom-right real cell.
/// Output 3×3; window rows clip to [0, 4], columns to [0, 5].
fn case_max_pool_stem_rising(dev: &Device) -> Result<()> {
    let x = ramp(5, 6, 1.0, 0.0, dev)?;
    for (path, pool) in MAX_POOLS {
        let (y, idx) = pool(&x, 3, 2, 1)?;
        assert_eq!(y.dims(), &[1, 1, 3, 3]);
        let want = [7.0, 9.0, 11.0, 19.0, 21.0, 23.0, 25.0, 27.0, 29.0];
        assert_close(&to_vec(&y)?, &want, 0.0, path);
        assert_eq!(indices_of(&idx)?, vec![7, 9, 11, 19, 21, 23, 25, 27, 29], "{path}");
    }
    Ok(())
}

/// 3×3/s2/p1 on a falling, all-negative ramp: the maximum is each window's top-left real
/// cell; a zero padding would win everywhere if padded cells could.
fn case_max_pool_stem_padding_never_wins(dev: &Device) -> Result<()> {
    let x = ramp(5, 6, -1.0, -1.0, dev)?; // x = −(h·6 + w) − 1
    for (path, pool) in MAX_POOLS {
        let (y, idx) = pool(&x, 3, 2, 1)?;
        // Top-left rows 0, 1, 3 and columns 0, 1, 3.
        let want = [-1.0, -2.0, -4.0, -7.0, -8.0, -10.0, -19.0, -20.0, -22.0];
        assert_close(&to_vec(&y)?, &want, 0.0, path);
        assert_eq!(indices_of(&idx)?, vec![0, 1, 3, 6, 7, 9, 18, 19, 21], "{path}");
    }
    Ok(())
}

/// 2×2/s2: the whole gradient goes to the maximum (candle's own gives it a quarter).
fn case_max_pool_2x2_full_gradient(dev: &Device) -> Result<()> {
    for (path, pool) in MAX_POOLS {
        let x = Var::from_tensor(&Tensor::new(&[[[[1.0f64, 4.0], [3.0, 2.0]]]], dev)?)?;
        let y = pool(x.as_tensor(), 2, 2, 0)?.0;
        assert_close(&to_vec(&y)?, &[4.0], 0.0, path);
        let g = y.sum_all()?.backward()?;
        let g = g.get(x.as_tensor()).expect("gradient");
        assert_close(&to_vec(g)?, &[0.0, 1.0, 0.0, 0.0], 0.0, path);
    }
    assert_close(
        &to_vec(&max_pool2d(&Tensor::new(&[[[[1.0f64, 4.0], [3.0, 2.0]]]], dev)?, 2, 2, 0)?)?,
        &[4.0],
        0.0,
        "max_pool2d",
    );
    Ok(())
}

/// Ties: the first maximum in row-major order takes index and gradient, as in PyTorch.
fn case_max_pool_ties(dev: &Device) -> Result<()> {
    for (path, pool) in MAX_POOLS {
        let x = Var::from_tensor(&Tensor::ones((1, 1, 2, 2), candle_core::DType::F64, dev)?)?;
        let (y, idx) = pool(x.as_tensor(), 2, 2, 0)?;
        assert_eq!(indices_of(&idx)?, vec![0], "{path}");
        let g = y.sum_all()?.backward()?;
        let g = g.get(x.as_tensor()).expect("gradient");
        assert_close(&to_vec(g)?, &[1.0, 0.0, 0.0, 0.0], 0.0, path);
    }
    Ok(())
}

/// Unpooling puts each maximum back at its index, zeros elsewhere.
fn case_unpool_forward(dev: &Device) -> Result<()> {
    // (1, 1, 2, 4): windows [[1, 4], [3, 2]] and [[5, 0], [6, 7]].
    let x = Tensor::new(&[[[[1.0f64, 4.0, 5.0, 0.0], [3.0, 2.0, 6.0, 7.0]]]], dev)?;
    let (y, idx) = max_pool2d_with_indices(&x, 2, 2, 0)?;
    assert_eq!(indices_of(&idx)?, vec![1, 7]);
    let u = max_unpool2d(&y, &idx, (2, 4))?;
    assert_close(&to_vec(&u)?, &[0.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0, 7.0], 0.0, "unpool");
    Ok(())
}

/// Average 3×3/s2/p1 on a 3×4 ramp 0..11, count_include_pad: sums of the real cells / 9.
fn case_avg_pool_stride_ne_kernel(dev: &Device) -> Result<()> {
    let x = ramp(3, 4, 1.0, 0.0, dev)?;
    for (path, pool) in AVG_POOLS {
        let y = pool(&x, 3, 2, 1)?;
        assert_eq!(y.dims(), &[1, 1, 2, 2]);
        // (0,0): 0+1+4+5; (0,1): 1+2+3+5+6+7; (1,0): 4+5+8+9; (1,1): 5+6+7+9+10+11.
        let want = [10.0 / 9.0, 24.0 / 9.0, 26.0 / 9.0, 48.0 / 9.0];
        assert_close(&to_vec(&y)?, &want, 1e-15, path);
    }
    Ok(())
}

fn case_global_avg(dev: &Device) -> Result<()> {
    let x = Tensor::cat(&[ramp(3, 4, 1.0, 0.0, dev)?, ramp(3, 4, 0.0, 2.0, dev)?], 1)?;
    let y = global_avg_pool2d(&x)?;
    assert_eq!(y.dims(), &[1, 2, 1, 1]);
    assert_close(&to_vec(&y)?, &[5.5, 2.0], 1e-15, "global avg");
    Ok(())
}

/// (shape, kernel, stride, padding): odd, non-square maps, kernel ≠ stride and = stride.
const GRAD_CASES: &[([usize; 4], usize, usize, usize)] = &[
    ([1, 2, 7, 9], 3, 2, 1),
    ([2, 1, 6, 5], 3, 2, 1),
    ([1, 2, 7, 9], 2, 2, 0),
    ([1, 1, 5, 8], 3, 1, 1),
    ([1, 1, 6, 7], 2, 1, 0),
    ([1, 1, 7, 6], 3, 3, 0),
];

fn case_grad_max_pool(dev: &Device) -> Result<()> {
    for (n, &(shape, k, s, p)) in GRAD_CASES.iter().enumerate() {
        let x = distinct_tensor(&shape, n as u64, dev)?;
        for (_, pool) in MAX_POOLS {
            check_grad(|t| Ok(pool(t, k, s, p)?.0), &x, 1e-6)?;
        }
    }
    Ok(())
}

fn case_grad_avg_pool(dev: &Device) -> Result<()> {
    for (n, &(shape, k, s, p)) in GRAD_CASES.iter().enumerate() {
        let x = rand_tensor(&shape, n as u64, dev)?;
        for (_, pool) in AVG_POOLS {
            check_grad(|t| pool(t, k, s, p), &x, 1e-6)?;
        }
    }
    check_grad(global_avg_pool2d, &rand_tensor(&[2, 3, 5, 7], 9, dev)?, 1e-6)
}

/// Unpooling with fixed indices, and pool → unpool through both.
fn case_grad_unpool(dev: &Device) -> Result<()> {
    let x = distinct_tensor(&[1, 2, 7, 9], 11, dev)?;
    let (y, idx) = max_pool2d_with_indices(&x, 2, 2, 0)?;
    check_grad(|t| max_unpool2d(t, &idx, (7, 9)), &y, 1e-6)?;
    let pool_unpool = |t: &Tensor| {
        let (y, i) = max_pool2d_with_indices(t, 2, 2, 0)?;
        max_unpool2d(&y, &i, (7, 9))
    };
    check_grad(pool_unpool, &x, 1e-6)
}

/// The input used twice: the gradients of both uses add up.
fn case_grad_two_uses(dev: &Device) -> Result<()> {
    let x = distinct_tensor(&[1, 2, 7, 9], 12, dev)?;
    check_grad(|t| max_pool2d(t, 3, 2, 1)? + avg_pool2d(&t.sqr()?, 3, 2, 1)?, &x, 1e-6)?;
    check_grad(|t| max_pool2d_with_indices_portable(t, 3, 2, 1)?.0 + avg_pool2d_portable(&t.sqr()?, 3, 2, 1)?, &x, 1e-6)
}

/// Kernel and composition agree in f32 on a map with many ties (values in 0..4): same
/// indices, same values, same gradients.
fn case_paths_agree(dev: &Device) -> Result<()> {
    let x = (rand_tensor(&[2, 3, 11, 14], 21, dev)?.affine(2.0, 2.0)?.floor()?).to_dtype(candle_core::DType::F32)?;
    for &(_, k, s, p) in GRAD_CASES {
        let (a, ia) = max_pool2d_with_indices(&x, k, s, p)?;
        let (b, ib) = max_pool2d_with_indices_portable(&x, k, s, p)?;
        assert_eq!(indices_of(&ia)?, indices_of(&ib)?, "indices k{k} s{s} p{p}");
        assert_close(&to_vec(&a)?, &to_vec(&b)?, 0.0, "max values");
        let grad = |f: &dyn Fn(&Tensor) -> Result<Tensor>| -> Result<Vec<f64>> {
            let v = Var::from_tensor(&x)?;
            let y = f(v.as_tensor())?;
            let r = rand_tensor(y.dims(), 2, dev)?.to_dtype(candle_core::DType::F32)?;
            to_vec(y.mul(&r)?.sum_all()?.backward()?.get(v.as_tensor()).expect("gradient"))
        };
        let ga = grad(&|t| avg_pool2d(t, k, s, p))?;
        let gb = grad(&|t| avg_pool2d_portable(t, k, s, p))?;
        assert_close(&ga, &gb, 1e-6, "avg gradients");
        assert_close(&to_vec(&avg_pool2d(&x, k, s, p)?)?, &to_vec(&avg_pool2d_portable(&x, k, s, p)?)?, 1e-6, "avg");
    }
    Ok(())
}

/// 3×3/s2/p1 in ceil mode on 4×6 (BASeg's stem pool): ceil(3/2) + 1 = 3 rows and
/// ceil(5/2) + 1 = 4 columns (floor mode gives 2×3). Windows start at −1, 1, 3 (rows) and −1,
/// 1, 3, 5 (columns) and clip to the real cells {0, 1}, {1..3}, {3} and {0, 1}, {1..3}, {3..5},
/// {5}. On a rising ramp each maximum is the window's bottom-right real cell, on a falling one
/// its top-left (the −∞ cells past the input never win). Also the rule that drops a window
/// starting past the input and its padding: k 2, s 2, p 1 on 3 cells gives 2, not 3.
fn case_max_pool_ceil_mode(dev: &Device) -> Result<()> {
    let rising = ramp(4, 6, 1.0, 0.0, dev)?;
    let y = max_pool2d_ceil(&rising, 3, 2, 1)?;
    assert_eq!(y.dims(), &[1, 1, 3, 4]);
    let want = [7.0, 9.0, 11.0, 11.0, 19.0, 21.0, 23.0, 23.0, 19.0, 21.0, 23.0, 23.0];
    assert_close(&to_vec(&y)?, &want, 0.0, "rising");
    let falling = ramp(4, 6, -1.0, -1.0, dev)?;
    let want = [-1.0, -2.0, -4.0, -6.0, -7.0, -8.0, -10.0, -12.0, -19.0, -20.0, -22.0, -24.0];
    assert_close(&to_vec(&max_pool2d_ceil(&falling, 3, 2, 1)?)?, &want, 0.0, "falling");
    assert_eq!((ceil_out_len(4, 3, 2, 1)?, ceil_out_len(64, 3, 2, 1)?, ceil_out_len(3, 2, 2, 1)?), (3, 33, 2));
    // Where floor and ceil agree, so do the pools.
    let x = distinct_tensor(&[1, 2, 5, 7], 3, dev)?;
    assert_close(&to_vec(&max_pool2d_ceil(&x, 3, 2, 1)?)?, &to_vec(&max_pool2d(&x, 3, 2, 1)?)?, 0.0, "odd");
    for shape in [[1, 2, 4, 6], [2, 1, 6, 3]] {
        check_grad(|t| max_pool2d_ceil(t, 3, 2, 1), &distinct_tensor(&shape, 5, dev)?, 1e-6)?;
    }
    Ok(())
}

/// Bad arguments are errors, not panics.
fn case_errors(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 1, 4, 4], 1, dev)?;
    assert!(max_pool2d(&x, 3, 2, 2).is_err(), "padding above half the kernel");
    assert!(max_pool2d(&x, 5, 1, 0).is_err(), "kernel larger than the map");
    assert!(avg_pool2d(&x, 2, 0, 0).is_err(), "zero stride");
    Ok(())
}

device_tests!(
    case_max_pool_stem_rising,
    case_max_pool_stem_padding_never_wins,
    case_max_pool_2x2_full_gradient,
    case_max_pool_ties,
    case_max_pool_ceil_mode,
    case_unpool_forward,
    case_avg_pool_stride_ne_kernel,
    case_global_avg,
    case_grad_max_pool,
    case_grad_avg_pool,
    case_grad_unpool,
    case_grad_two_uses,
    case_paths_agree,
    case_errors,
);
