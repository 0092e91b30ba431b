//! Tests of `advent_nn::resize`: bilinear values derived by hand from PyTorch's source-index
//! rule, nearest upsampling, and gradients against central finite differences.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_nn::resize::{
    linear_taps, resize_bilinear, resize_bilinear_portable, upsample_nearest, upsample_nearest_portable,
};

type Bilinear = fn(&Tensor, (usize, usize), bool) -> Result<Tensor>;

/// Both bilinear paths: the CPU kernel and the portable matmuls.
const BILINEAR: [(&str, Bilinear); 2] = [("kernel", resize_bilinear), ("portable", resize_bilinear_portable)];

type Nearest = fn(&Tensor, usize, usize) -> Result<Tensor>;

/// Both paths: the CPU kernel and the portable composition.
const NEAREST: [(&str, Nearest); 2] = [("kernel", upsample_nearest), ("portable", upsample_nearest_portable)];
use candle_core::{Device, Result, Tensor};
use common::{assert_close, check_grad, rand_tensor, to_vec};

fn check_bilinear(input: Tensor, out: (usize, usize), align_corners: bool, want: &[f64], dev: &Device) -> Result<()> {
    for (path, resize) in BILINEAR {
        let y = resize(&input.to_device(dev)?, out, align_corners)?;
        assert_eq!(&y.dims()[2..], &[out.0, out.1]);
        assert_close(&to_vec(&y)?, want, 1e-15, &format!("{path}: bilinear to {out:?}, align_corners={align_corners}"));
    }
    Ok(())
}

/// 2×2 → 4×4, align_corners=false: per axis the source coordinates are (d + 0.5)/2 − 0.5 =
/// −0.25 (clamped to 0), 0.25, 0.75, 1.25 (the last sample repeats), so each axis maps
/// (a, b) to (a, .75a + .25b, .25a + .75b, b). (The example in PyTorch's docs.)
fn case_bilinear_up_2x2(dev: &Device) -> Result<()> {
    let x = Tensor::new(&[[[[1.0f64, 2.0], [3.0, 4.0]]]], dev)?;
    #[rustfmt::skip]
    let want = [
        1.0, 1.25, 1.75, 2.0,
        1.5, 1.75, 2.25, 2.5,
        2.5, 2.75, 3.25, 3.5,
        3.0, 3.25, 3.75, 4.0,
    ];
    check_bilinear(x, (4, 4), false, &want, dev)
}

/// The same with align_corners=true: sources d/3, so each axis is (a, a + (b−a)/3, …, b).
fn case_bilinear_up_2x2_align_corners(dev: &Device) -> Result<()> {
    let x = Tensor::new(&[[[[1.0f64, 2.0], [3.0, 4.0]]]], dev)?;
    let t = 1.0 / 3.0;
    #[rustfmt::skip]
    let want = [
        1.0, 1.0 + t, 1.0 + 2.0 * t, 2.0,
        1.0 + 2.0 * t, 2.0, 2.0 + t, 2.0 + 2.0 * t,
        2.0 + t, 2.0 + 2.0 * t, 3.0, 3.0 + t,
        3.0, 3.0 + t, 3.0 + 2.0 * t, 4.0,
    ];
    check_bilinear(x, (4, 4), true, &want, dev)
}

/// 3×5 → 2×3 on the ramp x = 5h + w. Sources: rows (d + .5)·1.5 − .5 = 0.25, 1.75; columns
/// (d + .5)·5/3 − .5 = 1/3, 2, 11/3 — none clamped, and linear interpolation of a linear
/// ramp is the ramp at the source point: 5·src_h + src_w.
fn case_bilinear_down_3x5(dev: &Device) -> Result<()> {
    let x = Tensor::arange(0.0f64, 15.0, dev)?.reshape((1, 1, 3, 5))?;
    let want = [1.25 + 1.0 / 3.0, 3.25, 1.25 + 11.0 / 3.0, 8.75 + 1.0 / 3.0, 10.75, 8.75 + 11.0 / 3.0];
    check_bilinear(x, (2, 3), false, &want, dev)
}

/// align_corners=true down to 2×3: sources rows 0, 2 and columns 0, 2, 4 — plain samples.
fn case_bilinear_down_align_corners(dev: &Device) -> Result<()> {
    let x = Tensor::arange(0.0f64, 15.0, dev)?.reshape((1, 1, 3, 5))?;
    check_bilinear(x, (2, 3), true, &[0.0, 2.0, 4.0, 10.0, 12.0, 14.0], dev)
}

/// Same size is the identity in both conventions.
fn case_bilinear_identity(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[2, 3, 5, 4], 1, dev)?;
    for ac in [false, true] {
        for (path, resize) in BILINEAR {
            assert_close(&to_vec(&resize(&x, (5, 4), ac)?)?, &to_vec(&x)?, 1e-15, path);
        }
    }
    Ok(())
}

fn case_nearest(dev: &Device) -> Result<()> {
    let x = Tensor::new(&[[[[1.0f64, 2.0], [3.0, 4.0]]]], dev)?;
    #[rustfmt::skip]
    let want = [
        1.0, 1.0, 1.0, 2.0, 2.0, 2.0,
        1.0, 1.0, 1.0, 2.0, 2.0, 2.0,
        3.0, 3.0, 3.0, 4.0, 4.0, 4.0,
        3.0, 3.0, 3.0, 4.0, 4.0, 4.0,
    ];
    for (path, up) in NEAREST {
        let y = up(&x, 2, 3)?;
        assert_eq!(y.dims(), &[1, 1, 4, 6]);
        assert_close(&to_vec(&y)?, &want, 0.0, path);
    }
    Ok(())
}

fn case_grad_bilinear(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 2, 7, 9], 3, dev)?;
    for &out in &[(4, 5), (13, 17), (7, 20), (14, 18), (1, 1)] {
        for ac in [false, true] {
            for (_, resize) in BILINEAR {
                check_grad(|t| resize(t, out, ac), &x, 1e-6)?;
            }
        }
    }
    Ok(())
}

/// Nearest upsampling's gradient sums each block and adds to the input's other uses.
fn case_grad_nearest(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[2, 3, 3, 5], 4, dev)?;
    for (_, up) in NEAREST {
        check_grad(|t| up(t, 2, 3), &x, 1e-6)?;
        check_grad(|t| up(t, 3, 1), &x, 1e-6)?;
        let two_uses = |t: &Tensor| up(t, 2, 2)? + up(&t.sqr()?, 2, 2)?;
        check_grad(two_uses, &x, 1e-6)?;
        let with_skip = |t: &Tensor| up(t, 1, 1)?.broadcast_mul(t);
        check_grad(with_skip, &x, 1e-6)?;
    }
    Ok(())
}

/// The taps for 2 → 4 (align_corners = false) by hand: sources −0.25 (clamped), 0.25, 0.75,
/// 1.25 (the last sample repeated).
fn case_taps(_dev: &Device) -> Result<()> {
    let want = [(0, 1, 1.0, 0.0), (0, 1, 0.75, 0.25), (0, 1, 0.25, 0.75), (1, 1, 0.75, 0.25)];
    assert_eq!(linear_taps(2, 4, false), want);
    Ok(())
}

/// Kernel and matmuls agree in f32 on a decoder-like map, values and gradients.
fn case_paths_agree(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[2, 5, 9, 13], 6, dev)?.to_dtype(candle_core::DType::F32)?;
    for &(out, ac) in &[((36, 52), true), ((36, 52), false), ((5, 20), false), ((9, 6), true)] {
        let run = |resize: Bilinear| -> Result<(Vec<f64>, Vec<f64>)> {
            let v = candle_core::Var::from_tensor(&x)?;
            let y = resize(v.as_tensor(), out, ac)?;
            let r = rand_tensor(y.dims(), 1, dev)?.to_dtype(candle_core::DType::F32)?;
            let g = (&y * r)?.sum_all()?.backward()?;
            Ok((to_vec(&y)?, to_vec(g.get(v.as_tensor()).expect("gradient"))?))
        };
        let (ya, ga) = run(resize_bilinear)?;
        let (yb, gb) = run(resize_bilinear_portable)?;
        assert_close(&ya, &yb, 1e-5, "values");
        assert_close(&ga, &gb, 1e-5, "gradients");
    }
    Ok(())
}

fn case_errors(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 1, 3, 3], 1, dev)?;
    assert!(resize_bilinear(&x, (0, 4), false).is_err());
    assert!(resize_bilinear_portable(&x, (3, 0), false).is_err());
    assert!(upsample_nearest(&x, 0, 2).is_err());
    assert!(upsample_nearest_portable(&x, 2, 0).is_err());
    assert!(resize_bilinear(&x.flatten_all()?, (2, 2), false).is_err());
    Ok(())
}

device_tests!(
    case_bilinear_up_2x2,
    case_bilinear_up_2x2_align_corners,
    case_bilinear_down_3x5,
    case_bilinear_down_align_corners,
    case_bilinear_identity,
    case_nearest,
    case_grad_bilinear,
    case_grad_nearest,
    case_taps,
    case_paths_agree,
    case_errors,
);
