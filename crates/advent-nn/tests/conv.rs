//! Tests of `advent_nn::conv`: forward values computed by hand, gradients against central
//! finite differences (non-square maps, stride 2, dilation), agreement with candle's own
//! conv2d, and the skipped input gradient.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_nn::conv::{
    conv2d, conv2d_portable, conv2d_taps, depthwise_conv2d, depthwise_conv2d_multiplier, depthwise_conv2d_portable,
    with_frozen_weights, ConvParams,
};

type Dense = fn(&Tensor, &Tensor, ConvParams) -> Result<Tensor>;

/// The dense paths: CPU gemm backward, the portable choice, and the tap composition.
const DENSE: [(&str, Dense); 3] = [("gemm", conv2d), ("portable", conv2d_portable), ("taps", conv2d_taps)];
use candle_core::{DType, Device, Result, Tensor, Var};
use common::{assert_close, check_grad, rand_tensor, to_vec};

type Depthwise = fn(&Tensor, &Tensor, ConvParams) -> Result<Tensor>;

/// Both depthwise paths: the CPU kernel and the portable composition.
const DEPTHWISE: [(&str, Depthwise); 2] = [("kernel", depthwise_conv2d), ("portable", depthwise_conv2d_portable)];

fn params(stride: usize, padding: usize, dilation: usize) -> ConvParams {
    ConvParams { stride, padding, dilation }
}

/// A 3×3 kernel of ones with padding 1 on the 3×4 ramp 0..11: each output is the sum of its
/// real neighbours, e.g. (0, 0) = 0+1+4+5 and (1, 1) = 0+1+2+4+5+6+8+9+10.
fn case_conv_box_sum(dev: &Device) -> Result<()> {
    let x = Tensor::arange(0.0f64, 12.0, dev)?.reshape((1, 1, 3, 4))?;
    let w = Tensor::ones((1, 1, 3, 3), DType::F64, dev)?;
    let want = [10.0, 18.0, 24.0, 18.0, 27.0, 45.0, 54.0, 39.0, 26.0, 42.0, 48.0, 34.0];
    for (path, conv) in DENSE {
        assert_close(&to_vec(&conv(&x, &w, params(1, 1, 1))?)?, &want, 1e-12, path);
    }
    Ok(())
}

/// Depthwise 3×3 at dilation 2, padding 2, on the 5×5 ramp 0..24. Channel 0 sums taps with
/// weight 1: output (0, 0) reads rows/columns {−2, 0, 2} → 0+2+10+12 = 24, output (2, 2)
/// reads {0, 2, 4}² → 6+36+66 = 108. Channel 1 has only a centre tap of weight 2: twice its
/// input.
fn case_depthwise_dilated(dev: &Device) -> Result<()> {
    let ramp = Tensor::arange(0.0f64, 25.0, dev)?.reshape((1, 1, 5, 5))?;
    let x = Tensor::cat(&[&ramp, &ramp], 1)?;
    let centre = Tensor::new(&[[0.0f64, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 0.0]], dev)?.reshape((1, 1, 3, 3))?;
    let w = Tensor::cat(&[&Tensor::ones((1, 1, 3, 3), DType::F64, dev)?, &centre], 0)?;
    for (path, dw) in DEPTHWISE {
        let y = dw(&x, &w, params(1, 2, 2))?;
        assert_eq!(y.dims(), &[1, 2, 5, 5], "{path}");
        let c0 = to_vec(&y.narrow(1, 0, 1)?)?;
        assert_close(&[c0[0], c0[12]], &[24.0, 108.0], 1e-12, path);
        let c1 = to_vec(&y.narrow(1, 1, 1)?)?;
        let twice: Vec<f64> = (0..25).map(|v| 2.0 * v as f64).collect();
        assert_close(&c1, &twice, 1e-12, path);
    }
    Ok(())
}

/// (input, kernel, params): non-square maps, stride 2 on odd sizes (where candle's own backward
/// fails), dilation, a non-square kernel.
/// (stride, padding, dilation).
type Spd = (usize, usize, usize);

const CONV_CASES: &[([usize; 4], [usize; 4], Spd)] = &[
    ([1, 2, 7, 9], [3, 2, 3, 3], (1, 1, 1)),
    // A batch at stride 1: the weight gradient's columns lay the images side by side.
    ([3, 2, 5, 7], [3, 2, 3, 3], (1, 1, 1)),
    ([2, 2, 7, 9], [3, 2, 3, 3], (2, 1, 1)),
    ([1, 3, 9, 10], [2, 3, 3, 3], (2, 1, 1)),
    ([1, 2, 8, 7], [2, 2, 3, 3], (1, 2, 2)),
    ([1, 2, 6, 9], [2, 2, 2, 3], (2, 0, 1)),
    ([1, 3, 5, 6], [4, 3, 1, 1], (1, 0, 1)),
    // Pointwise over a batch (the forward reads the input as its own columns).
    ([3, 3, 5, 6], [4, 3, 1, 1], (1, 0, 1)),
    ([2, 3, 5, 6], [4, 3, 1, 1], (2, 0, 1)),
    // One image of at least 128 positions: on two or more threads the CPU forward cuts its
    // positions into tiles, mid-row (276 = 2 × 138 = 3 × 92; 156 = 2 × 78).
    ([1, 2, 12, 23], [3, 2, 3, 3], (1, 1, 1)),
    ([1, 2, 25, 23], [2, 2, 3, 3], (2, 1, 1)),
    ([1, 3, 12, 23], [2, 3, 1, 1], (1, 0, 1)),
    // More than 64 output channels: the weight gradient in its direct orientation (fewer
    // build its transpose).
    ([3, 2, 4, 5], [65, 2, 3, 3], (1, 1, 1)),
    // Dilation beyond the map (DeepLabv3+'s ASPP at rate 12 on a 4×6 stride-16 map): whole
    // kernel taps fall in the padding, on both axes.
    ([1, 2, 4, 6], [2, 2, 3, 3], (1, 12, 12)),
    ([1, 2, 6, 3], [2, 2, 3, 3], (1, 4, 4)),
];

fn case_grad_conv(dev: &Device) -> Result<()> {
    for (n, &(xs, ws, (s, p, d))) in CONV_CASES.iter().enumerate() {
        let x = rand_tensor(&xs, n as u64, dev)?;
        let w = rand_tensor(&ws, 100 + n as u64, dev)?;
        for (_, conv) in DENSE {
            check_grad(|t| conv(t, &w, params(s, p, d)), &x, 1e-6)?;
            check_grad(|k| conv(&x, k, params(s, p, d)), &w, 1e-6)?;
        }
    }
    Ok(())
}

/// (input, params) for depthwise 3×3 kernels.
const DEPTHWISE_CASES: &[([usize; 4], Spd)] = &[
    ([1, 3, 7, 9], (1, 1, 1)),
    ([2, 2, 7, 9], (2, 1, 1)),
    ([1, 3, 8, 7], (1, 2, 2)),
    ([1, 2, 7, 9], (1, 4, 4)),
    ([1, 2, 9, 6], (2, 0, 1)),
    // Dilation beyond the map: whole taps in the padding (ASPP rates 12–36 at 128×256).
    ([1, 2, 4, 6], (1, 12, 12)),
    ([2, 3, 8, 16], (1, 36, 36)),
    ([1, 2, 6, 3], (1, 4, 4)),
];

fn case_grad_depthwise(dev: &Device) -> Result<()> {
    for (n, &(xs, (s, p, d))) in DEPTHWISE_CASES.iter().enumerate() {
        let x = rand_tensor(&xs, 7 + n as u64, dev)?;
        let w = rand_tensor(&[xs[1], 1, 3, 3], 70 + n as u64, dev)?;
        for (_, dw) in DEPTHWISE {
            check_grad(|t| dw(t, &w, params(s, p, d)), &x, 1e-6)?;
            check_grad(|k| dw(&x, k, params(s, p, d)), &w, 1e-6)?;
        }
    }
    Ok(())
}

/// f32 on square maps: the same forward as candle's conv2d (groups 1 and C), the same
/// gradients as candle's backward where that one works.
fn case_agrees_with_candle(dev: &Device) -> Result<()> {
    let f32 = |t: Tensor| t.to_dtype(DType::F32);
    let x = f32(rand_tensor(&[2, 4, 8, 8], 1, dev)?)?;
    let w = f32(rand_tensor(&[5, 4, 3, 3], 2, dev)?)?;
    let grads = |f: &dyn Fn(&Tensor, &Tensor) -> Result<Tensor>, w: &Tensor| -> Result<[Vec<f64>; 3]> {
        let (xv, wv) = (Var::from_tensor(&x)?, Var::from_tensor(w)?);
        let y = f(xv.as_tensor(), wv.as_tensor())?;
        let r = f32(rand_tensor(y.dims(), 3, dev)?)?;
        let g = (&y * r)?.sum_all()?.backward()?;
        Ok([to_vec(&y)?, to_vec(g.get(xv.as_tensor()).expect("dx"))?, to_vec(g.get(wv.as_tensor()).expect("dw"))?])
    };
    let w1 = f32(rand_tensor(&[5, 4, 1, 1], 5, dev)?)?;
    // A stem whose columns (147 rows × 65·65 positions, 2.5 MB) are built block by block.
    let (xs, ws) = (f32(rand_tensor(&[2, 3, 130, 130], 6, dev)?)?, f32(rand_tensor(&[8, 3, 7, 7], 7, dev)?)?);
    let wv = Var::from_tensor(&ws)?;
    let r = f32(rand_tensor(&[2, 8, 65, 65], 8, dev)?)?;
    let stem = |y: Tensor| -> Result<[Vec<f64>; 2]> {
        let g = (&y * &r)?.sum_all()?.backward()?;
        Ok([to_vec(&y)?, to_vec(g.get(wv.as_tensor()).expect("dw"))?])
    };
    let ours = stem(conv2d(&xs, wv.as_tensor(), params(2, 3, 1))?)?;
    let theirs = stem(xs.conv2d(wv.as_tensor(), 3, 2, 1, 1)?)?;
    assert_close(&ours[0], &theirs[0], 1e-4, "blocked stem forward");
    assert_close(&ours[1], &theirs[1], 1e-4, "blocked stem weight gradient");
    for (w, (s, p, d)) in [(&w, (1, 1, 1)), (&w, (2, 1, 1)), (&w, (1, 2, 2)), (&w1, (1, 0, 1)), (&w1, (2, 0, 1))] {
        let ours = grads(&|x, w| conv2d(x, w, params(s, p, d)), w)?;
        let theirs = grads(&|x, w| x.conv2d(w, p, s, d, 1), w)?;
        for (a, b) in ours.iter().zip(&theirs) {
            assert_close(a, b, 1e-4, &format!("conv {:?} s{s} p{p} d{d}", w.dims()));
        }
    }
    let wd = f32(rand_tensor(&[4, 1, 3, 3], 4, dev)?)?;
    for (s, p, d) in [(1, 1, 1), (1, 2, 2)] {
        let ours = grads(&|x, w| depthwise_conv2d(x, w, params(s, p, d)), &wd)?;
        let theirs = grads(&|x, w| x.conv2d(w, p, s, d, 4), &wd)?;
        for (a, b) in ours.iter().zip(&theirs) {
            assert_close(a, b, 1e-4, &format!("depthwise s{s} p{p} d{d}"));
        }
    }
    Ok(())
}

/// The Winograd F(2×2, 3×3) path of the CPU conv (stride-1 3×3 kernels with at least 16
/// channels each side, batches of at least 128 output tiles): forward, input and weight
/// gradients equal candle's conv2d and its backward, in f64 to rounding and in f32 to 1e-4,
/// at dilations 1 and 2 and padding 0 to 2d; a shape below the tile count (one small image,
/// which takes im2col + gemm) agrees too.
fn case_winograd_agrees_with_candle(dev: &Device) -> Result<()> {
    let cases: [([usize; 4], usize, Spd); 5] = [
        ([2, 16, 16, 16], 16, (1, 1, 1)),
        ([4, 16, 13, 15], 20, (1, 0, 1)),
        ([2, 17, 24, 24], 16, (1, 2, 2)),
        ([2, 16, 18, 20], 16, (1, 3, 2)),
        ([1, 16, 8, 8], 16, (1, 1, 1)),
    ];
    for (n, (xs, cout, (s, p, d))) in cases.into_iter().enumerate() {
        for (dtype, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-4)] {
            let x = rand_tensor(&xs, 60 + n as u64, dev)?.to_dtype(dtype)?;
            let w = (rand_tensor(&[cout, xs[1], 3, 3], 70 + n as u64, dev)? * 0.3)?.to_dtype(dtype)?;
            let grads = |f: &dyn Fn(&Tensor, &Tensor) -> Result<Tensor>| -> Result<[Vec<f64>; 3]> {
                let (xv, wv) = (Var::from_tensor(&x)?, Var::from_tensor(&w)?);
                let y = f(xv.as_tensor(), wv.as_tensor())?;
                let r = rand_tensor(y.dims(), 80 + n as u64, dev)?.to_dtype(dtype)?;
                let g = (&y * r)?.sum_all()?.backward()?;
                Ok([
                    to_vec(&y)?,
                    to_vec(g.get(xv.as_tensor()).expect("dx"))?,
                    to_vec(g.get(wv.as_tensor()).expect("dw"))?,
                ])
            };
            let ours = grads(&|x, w| conv2d(x, w, params(s, p, d)))?;
            let theirs = grads(&|x, w| x.conv2d(w, p, s, d, 1))?;
            for (what, a, b) in
                [("forward", &ours[0], &theirs[0]), ("dx", &ours[1], &theirs[1]), ("dw", &ours[2], &theirs[2])]
            {
                assert_close(a, b, tol, &format!("case {n} {dtype:?} {what}"));
            }
        }
    }
    Ok(())
}

/// Inside `with_frozen_weights` a weight variable's Winograd transform is kept from the first
/// call: the values are those of the call outside the scope (bit for bit where both take the
/// Winograd path; to rounding for one image, which outside takes im2col + gemm), and after
/// the scope a changed weight is used, not its kept transform.
fn case_frozen_weights(dev: &Device) -> Result<()> {
    let p = params(1, 1, 1);
    let w = Var::from_tensor(&(rand_tensor(&[16, 16, 3, 3], 90, dev)? * 0.3)?.to_dtype(DType::F32)?)?;
    let batch = rand_tensor(&[2, 16, 16, 16], 91, dev)?.to_dtype(DType::F32)?;
    let one = rand_tensor(&[1, 16, 8, 8], 92, dev)?.to_dtype(DType::F32)?;
    let flat = |t: Tensor| t.flatten_all()?.to_vec1::<f32>();
    let outside = (flat(conv2d(&batch, w.as_tensor(), p)?)?, to_vec(&conv2d(&one, w.as_tensor(), p)?)?);
    let inside = with_frozen_weights(|| -> Result<_> {
        let first = flat(conv2d(&batch, w.as_tensor(), p)?)?;
        assert_eq!(first, flat(conv2d(&batch, w.as_tensor(), p)?)?, "second call in the scope");
        Ok((first, to_vec(&conv2d(&one, w.as_tensor(), p)?)?))
    })?;
    assert_eq!(outside.0, inside.0, "a batch inside and outside the scope");
    assert_close(&inside.1, &outside.1, 1e-5, "one image inside and outside the scope");
    w.set(&(w.as_tensor() * 2.0)?)?;
    let after = with_frozen_weights(|| conv2d(&batch, w.as_tensor(), p).and_then(flat))?;
    let want: Vec<f32> = outside.0.iter().map(|v| v * 2.0).collect();
    assert_close(
        &after.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        &want.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        1e-5,
        "after the weight changed",
    );
    Ok(())
}

/// An input that depends on no variable (the image) gets no gradient computed; the weight's
/// gradient is unchanged by that.
fn case_skips_input_gradient(dev: &Device) -> Result<()> {
    let image = rand_tensor(&[1, 2, 7, 9], 5, dev)?;
    let w = Var::from_tensor(&rand_tensor(&[3, 2, 3, 3], 6, dev)?)?;
    let g = conv2d(&image, w.as_tensor(), params(2, 1, 1))?.sum_all()?.backward()?;
    assert!(g.get(&image).is_none(), "input gradient computed");
    assert!(g.get(w.as_tensor()).is_some());
    let wd = Var::from_tensor(&rand_tensor(&[2, 1, 3, 3], 7, dev)?)?;
    let g = depthwise_conv2d(&image, wd.as_tensor(), params(1, 1, 1))?.sum_all()?.backward()?;
    assert!(g.get(&image).is_none(), "depthwise input gradient computed");
    assert!(g.get(wd.as_tensor()).is_some());
    Ok(())
}

fn case_errors(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 2, 4, 4], 1, dev)?;
    assert!(conv2d(&x, &rand_tensor(&[3, 3, 3, 3], 2, dev)?, params(1, 1, 1)).is_err(), "channels");
    assert!(conv2d(&x, &rand_tensor(&[3, 2, 5, 5], 2, dev)?, params(1, 0, 1)).is_err(), "kernel > map");
    assert!(depthwise_conv2d(&x, &rand_tensor(&[3, 1, 3, 3], 2, dev)?, params(1, 1, 1)).is_err(), "dw channels");
    assert!(depthwise_conv2d(&x, &rand_tensor(&[2, 1, 3, 3], 2, dev)?, params(0, 1, 1)).is_err(), "stride 0");
    Ok(())
}

/// A channel multiplier m = 3 is the grouped conv (groups = C) with m outputs a group: the
/// same as a dense conv whose weight is zero but at [o, o / m], which [`conv2d_portable`]
/// computes independently; and its gradients check against finite differences.
fn case_depthwise_multiplier(dev: &Device) -> Result<()> {
    let (c, m) = (2, 3);
    let x = rand_tensor(&[2, c, 5, 6], 11, dev)?;
    let w = rand_tensor(&[c * m, 1, 3, 3], 12, dev)?;
    let p = params(2, 1, 1);
    let got = to_vec(&depthwise_conv2d_multiplier(&x, &w, p)?)?;
    let mut dense = vec![0.0f64; c * m * c * 9];
    let wv = to_vec(&w)?;
    for o in 0..c * m {
        for t in 0..9 {
            dense[(o * c + o / m) * 9 + t] = wv[o * 9 + t];
        }
    }
    let dense = Tensor::from_vec(dense, (c * m, c, 3, 3), dev)?;
    let want = to_vec(&conv2d_portable(&x, &dense, p)?)?;
    assert_close(&got, &want, 1e-12, "multiplier 3 against the dense grouped weight");
    check_grad(|t| depthwise_conv2d_multiplier(t, &w, p), &x, 1e-6)?;
    check_grad(|k| depthwise_conv2d_multiplier(&x, k, p), &w, 1e-6)?;
    assert!(depthwise_conv2d_multiplier(&x, &rand_tensor(&[5, 1, 3, 3], 2, dev)?, p).is_err(), "5 is no multiple of 2");
    Ok(())
}

/// The CPU conv cuts the batch among the threads (and a lone image's products among them),
/// but every value, forward and both gradients, is the same bit for bit in pools of 1, 2, 3
/// and 5 threads: a batch of 5 (runs of 5, 3 + 2, 2 + 2 + 1), one image (whose forward is
/// cut into 2 or 3 tiles of positions when it has 128 or more; with 5 threads a 156-position
/// image has 2 tiles of 2 threads each), strided and pointwise, a 7×7 stem whose columns
/// are built block by block of positions (a batch, and one image cut into tiles), and two
/// shapes of the Winograd path (a batch of 5, whose blocks of images do not depend on the
/// pool; one image, whose transforms and products are split among the threads).
fn case_thread_count_independent(dev: &Device) -> Result<()> {
    let cases: [([usize; 4], [usize; 4], Spd); 12] = [
        ([3, 3, 130, 130], [8, 3, 7, 7], (2, 3, 1)),
        ([1, 3, 130, 130], [8, 3, 7, 7], (2, 3, 1)),
        ([5, 16, 12, 14], [16, 16, 3, 3], (1, 1, 1)),
        ([1, 16, 24, 24], [16, 16, 3, 3], (1, 2, 2)),
        ([5, 3, 9, 10], [4, 3, 3, 3], (1, 1, 1)),
        ([5, 2, 4, 5], [70, 2, 3, 3], (1, 1, 1)),
        ([1, 3, 9, 10], [4, 3, 3, 3], (1, 2, 2)),
        ([1, 3, 12, 23], [4, 3, 3, 3], (1, 1, 1)),
        ([1, 3, 25, 23], [4, 3, 3, 3], (2, 1, 1)),
        ([1, 3, 12, 23], [4, 3, 1, 1], (1, 0, 1)),
        ([5, 3, 9, 10], [4, 3, 3, 3], (2, 1, 1)),
        ([5, 3, 6, 7], [4, 3, 1, 1], (1, 0, 1)),
    ];
    for (n, (xs, ws, (s, p, d))) in cases.into_iter().enumerate() {
        let x = Var::from_tensor(&rand_tensor(&xs, 30 + n as u64, dev)?.to_dtype(DType::F32)?)?;
        let w = Var::from_tensor(&rand_tensor(&ws, 40 + n as u64, dev)?.to_dtype(DType::F32)?)?;
        let r = rand_tensor(&[xs[0], ws[0], 1, 1], 50 + n as u64, dev)?.to_dtype(DType::F32)?;
        let run = |threads: usize| -> Result<[Vec<f32>; 3]> {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("a rayon pool");
            pool.install(|| {
                let y = conv2d(x.as_tensor(), w.as_tensor(), params(s, p, d))?;
                let g = y.broadcast_mul(&r)?.sum_all()?.backward()?;
                let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
                Ok([flat(&y)?, flat(g.get(x.as_tensor()).expect("dx"))?, flat(g.get(w.as_tensor()).expect("dw"))?])
            })
        };
        let one = run(1)?;
        for threads in [2, 3, 5] {
            assert_eq!(one, run(threads)?, "case {n}: {threads} threads against 1");
        }
    }
    Ok(())
}

device_tests!(
    case_winograd_agrees_with_candle,
    case_frozen_weights,
    case_thread_count_independent,
    case_depthwise_multiplier,
    case_conv_box_sum,
    case_depthwise_dilated,
    case_grad_conv,
    case_grad_depthwise,
    case_agrees_with_candle,
    case_skips_input_gradient,
    case_errors,
);
