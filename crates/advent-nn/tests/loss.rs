//! Tests of `advent_nn::loss::cross_entropy2d`: values computed by hand from chosen
//! softmaxes, the ignore index, class weights, stability, the empty case, and gradients
//! against central finite differences.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_nn::loss::{
    balanced_bce_with_logits, cross_entropy2d, cross_entropy2d_portable, image_class_weights,
    image_weighted_cross_entropy2d, ohem_cross_entropy2d, pixel_cross_entropy, IGNORE_INDEX,
};

type Ce = fn(&Tensor, &Tensor, u32, Option<&Tensor>) -> Result<Tensor>;

/// Both paths: the fused CPU kernel and the portable composition.
const PATHS: [(&str, Ce); 2] = [("kernel", cross_entropy2d), ("portable", cross_entropy2d_portable)];
use candle_core::{Device, Result, Tensor, Var};
use common::{assert_close, check_grad, rand_tensor, to_vec};

/// Logits (1, 3, 1, 3) whose softmaxes are round: pixel 0 has exps (1, 2, 3) → p = (1/6,
/// 1/3, 1/2); pixel 1 exps (4, 1, 4) → p = (4/9, 1/9, 4/9); pixel 2 is ignored.
fn logits(dev: &Device) -> Result<Tensor> {
    let l = |v: f64| v.ln();
    // (C, W) laid out as (1, C, 1, W).
    let data = [[l(1.0), l(4.0), 5.0], [l(2.0), l(1.0), -3.0], [l(3.0), l(4.0), 0.5]];
    Tensor::new(&data, dev)?.reshape((1, 3, 1, 3))
}

fn targets(dev: &Device) -> Result<Tensor> {
    Tensor::new(&[[[2u32, 1, IGNORE_INDEX]]], dev)
}

fn scalar(t: &Tensor) -> Result<f64> {
    Ok(to_vec(t)?[0])
}

/// Mean over the two valid pixels: (−ln(1/2) − ln(1/9)) / 2 = ln(18)/2.
fn case_value(dev: &Device) -> Result<()> {
    for (path, ce) in PATHS {
        let loss = ce(&logits(dev)?, &targets(dev)?, IGNORE_INDEX, None)?;
        assert_close(&[scalar(&loss)?], &[18f64.ln() / 2.0], 1e-14, &format!("{path}: plain CE"));
    }
    Ok(())
}

/// Weights (1, 3, 0.5): (0.5·ln 2 + 3·ln 9) / (0.5 + 3), PyTorch's weighted mean.
fn case_weighted(dev: &Device) -> Result<()> {
    for (path, ce) in PATHS {
        let w = Tensor::new(&[1.0f64, 3.0, 0.5], dev)?;
        let loss = ce(&logits(dev)?, &targets(dev)?, IGNORE_INDEX, Some(&w))?;
        let want = (0.5 * 2f64.ln() + 3.0 * 9f64.ln()) / 3.5;
        assert_close(&[scalar(&loss)?], &[want], 1e-14, &format!("{path}: weighted CE"));
    }
    Ok(())
}

/// Logits ±1000: −log softmax is (0, 1000, 2000) up to e^−1000; no overflow to inf/NaN.
fn case_stable(dev: &Device) -> Result<()> {
    for (path, ce) in PATHS {
        let x = Tensor::new(&[[1000.0f64, 1000.0, 1000.0], [0.0, 0.0, 0.0], [-1000.0, -1000.0, -1000.0]], dev)?
            .to_dtype(candle_core::DType::F32)?
            .reshape((1, 3, 1, 3))?;
        let t = Tensor::new(&[[[0u32, 1, 2]]], dev)?;
        let loss = ce(&x, &t, IGNORE_INDEX, None)?;
        assert_close(&[scalar(&loss)?], &[1000.0], 1e-6, &format!("{path}: stable CE"));
    }
    Ok(())
}

/// No valid pixel: 0 and a zero gradient, not NaN.
fn case_all_ignored(dev: &Device) -> Result<()> {
    for (path, ce) in PATHS {
        let x = Var::from_tensor(&logits(dev)?)?;
        let t = Tensor::new(&[[[IGNORE_INDEX; 3]]], dev)?;
        let loss = ce(x.as_tensor(), &t, IGNORE_INDEX, None)?;
        assert_eq!(scalar(&loss)?, 0.0, "{path}");
        let g = loss.backward()?;
        let g = to_vec(g.get(x.as_tensor()).expect("gradient"))?;
        assert!(g.iter().all(|v| *v == 0.0), "{path}: gradient {g:?}");
        // Valid pixels whose classes all weigh 0 count as none, too.
        let w = Tensor::new(&[1.0f64, 0.0, 0.0], dev)?;
        let loss = ce(x.as_tensor(), &targets(dev)?, IGNORE_INDEX, Some(&w))?;
        assert_eq!(scalar(&loss)?, 0.0);
    }
    Ok(())
}

/// Another ignore index works the same way, and 255 is then an invalid class.
fn case_other_ignore_index(dev: &Device) -> Result<()> {
    for (path, ce) in PATHS {
        let t = Tensor::new(&[[[2u32, 1, 0]]], dev)?;
        let loss = ce(&logits(dev)?, &t, 0, None)?;
        assert_close(&[scalar(&loss)?], &[18f64.ln() / 2.0], 1e-14, &format!("{path}: ignore 0"));
        assert!(ce(&logits(dev)?, &targets(dev)?, 0, None).is_err(), "class 255 of 3");
    }
    Ok(())
}

fn case_errors(dev: &Device) -> Result<()> {
    for (_, ce) in PATHS {
        let x = logits(dev)?;
        assert!(ce(&x, &targets(dev)?.to_dtype(candle_core::DType::I64)?, 255, None).is_err());
        assert!(ce(&x, &Tensor::zeros((1, 1, 2), candle_core::DType::U32, dev)?, 255, None).is_err());
        let w = Tensor::new(&[1.0f64, 2.0], dev)?;
        assert!(ce(&x, &targets(dev)?, 255, Some(&w)).is_err());
    }
    Ok(())
}

/// (2, 4, 3, 5) logits with a few ignored pixels, with and without weights.
fn case_grad(dev: &Device) -> Result<()> {
    for (_, ce) in PATHS {
        let x = rand_tensor(&[2, 4, 3, 5], 7, dev)?.affine(3.0, 0.0)?;
        let t: Vec<u32> = (0..30).map(|i| if i % 7 == 3 { IGNORE_INDEX } else { (i * 5 % 4) as u32 }).collect();
        let t = Tensor::from_vec(t, (2, 3, 5), dev)?;
        check_grad(|l| ce(l, &t, IGNORE_INDEX, None), &x, 1e-6)?;
        let w = Tensor::new(&[0.5f64, 2.0, 1.0, 0.25], dev)?;
        check_grad(|l| ce(l, &t, IGNORE_INDEX, Some(&w)), &x, 1e-6)?;
    }
    Ok(())
}

/// Kernel and composition agree in f32 on (3, 23, 17, 30) with ignored pixels and weights,
/// value and gradient.
fn case_paths_agree(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[3, 23, 17, 30], 8, dev)?.affine(4.0, 0.0)?.to_dtype(candle_core::DType::F32)?;
    let t: Vec<u32> = (0..3 * 17 * 30).map(|i| if i % 11 == 0 { IGNORE_INDEX } else { (i * 7 % 23) as u32 }).collect();
    let t = Tensor::from_vec(t, (3, 17, 30), dev)?;
    let w = rand_tensor(&[23], 9, dev)?.affine(0.5, 1.0)?.to_dtype(candle_core::DType::F32)?;
    let run = |ce: Ce| -> Result<(f64, Vec<f64>)> {
        let v = Var::from_tensor(&x)?;
        let loss = ce(v.as_tensor(), &t, IGNORE_INDEX, Some(&w))?;
        let g = loss.backward()?;
        Ok((scalar(&loss)?, to_vec(g.get(v.as_tensor()).expect("gradient"))?))
    };
    let (la, ga) = run(cross_entropy2d)?;
    let (lb, gb) = run(cross_entropy2d_portable)?;
    assert_close(&[la], &[lb], 1e-6, "loss");
    assert_close(&ga, &gb, 1e-6, "gradient");
    Ok(())
}

/// OHEM on the three pixels of [`logits`]: losses −ln(1/2) = 0.693, −ln(1/9) = 2.197 and 0
/// (ignored). thresh 0.7 (cut −ln 0.7 = 0.357): with n_min = 1, the loss at position 1 of
/// the sorted (2.197, 0.693, 0) is above the cut, so the mean of those above it,
/// (ln 2 + ln 9) / 2; with n_min = 2, position 2 (0) is not, so the mean of the two largest,
/// the same here; thresh 0.4 (cut 0.916) with n_min = 1: 0.693 is below, so the top one,
/// ln 9; with n_min = 0 and thresh 0.05 (cut 3.0): the top one again.
fn case_ohem(dev: &Device) -> Result<()> {
    let (x, y) = (logits(dev)?, targets(dev)?);
    let per_pixel = to_vec(&pixel_cross_entropy(&x, &y, IGNORE_INDEX)?)?;
    assert_close(&per_pixel, &[2f64.ln(), 9f64.ln(), 0.0], 1e-14, "per-pixel losses");
    let ohem = |thresh, n_min| -> Result<f64> { scalar(&ohem_cross_entropy2d(&x, &y, IGNORE_INDEX, thresh, n_min)?) };
    assert_close(&[ohem(0.7, 1)?], &[18f64.ln() / 2.0], 1e-14, "above the cut");
    assert_close(&[ohem(0.7, 2)?], &[18f64.ln() / 2.0], 1e-14, "the n_min largest");
    assert_close(&[ohem(0.4, 1)?], &[9f64.ln()], 1e-14, "the top one");
    assert_close(&[ohem(0.05, 0)?], &[9f64.ln()], 1e-14, "at least one");
    assert!(ohem_cross_entropy2d(&x, &y, IGNORE_INDEX, 0.0, 1).is_err());
    // The gradient of the selected mean, by finite differences (the selection does not move
    // under a small step here).
    check_grad(|t| ohem_cross_entropy2d(t, &y, IGNORE_INDEX, 0.4, 1), &x, 1e-6)?;
    check_grad(|t| ohem_cross_entropy2d(t, &y, IGNORE_INDEX, 0.7, 2), &x, 1e-6)?;
    Ok(())
}

/// BASeg's per-image weights by hand: labels {0, 0, 0, 1, ignored} of 3 classes give shares
/// 3/4 and 1/4, so weights 1 + 1/4, 1 + 3/4 and 1 for the absent class; no label, all 1.
#[test]
fn image_class_weights_by_hand() {
    assert_eq!(image_class_weights(&[0, 0, 0, 1, IGNORE_INDEX], 3, 1.0), vec![1.25, 1.75, 1.0]);
    assert_eq!(image_class_weights(&[IGNORE_INDEX; 4], 3, 1.0), vec![1.0; 3]);
}

/// Two images of the round logits. Image A has targets (2, 1, 1): shares 1/3 and 2/3, weights
/// 5/3 (class 2) and 4/3 (class 1); its losses ln 2, ln 9 and, for pixel 2 (logits 5, −3, 0.5),
/// lse(5, −3, 0.5) + 3; the weighted mean of those. Image B has (2, 1, ignored): equal weights,
/// so ln(18)/2. The loss is the sum of the two, and its gradient matches finite differences.
fn case_image_weighted(dev: &Device) -> Result<()> {
    let one = logits(dev)?;
    let x = Tensor::cat(&[&one, &one], 0)?;
    let y = Tensor::new(&[[[2u32, 1, 1]], [[2, 1, IGNORE_INDEX]]], dev)?;
    let lse = (5f64.exp() + (-3f64).exp() + 0.5f64.exp()).ln();
    let a = (5.0 / 3.0 * 2f64.ln() + 4.0 / 3.0 * 9f64.ln() + 4.0 / 3.0 * (lse + 3.0)) / (5.0 / 3.0 + 8.0 / 3.0);
    let want = a + 18f64.ln() / 2.0;
    let got = scalar(&image_weighted_cross_entropy2d(&x, &y, IGNORE_INDEX)?)?;
    assert_close(&[got], &[want], 1e-13, "image-weighted CE");
    check_grad(|t| image_weighted_cross_entropy2d(t, &y, IGNORE_INDEX), &x, 1e-6)?;
    Ok(())
}

/// Logits (0.5, −1, 2, 3) against targets (1, 0, 0, ignored): one positive and two negatives,
/// so weights 2/3, 1/3, 1/3, 0, and the mean over all four elements of the weighted
/// ln(1 + e^{∓x}); logits ±1000 stay finite; no 0 or 1 target gives 0; finite differences.
fn case_balanced_bce(dev: &Device) -> Result<()> {
    let x = Tensor::new(&[0.5f64, -1.0, 2.0, 3.0], dev)?.reshape((1, 1, 1, 4))?;
    let t = Tensor::new(&[1.0f64, 0.0, 0.0, 2.0], dev)?.reshape((1, 1, 1, 4))?;
    let sp = |v: f64| (1.0 + v.exp()).ln();
    let want = (2.0 / 3.0 * sp(-0.5) + 1.0 / 3.0 * sp(-1.0) + 1.0 / 3.0 * sp(2.0)) / 4.0;
    assert_close(&[scalar(&balanced_bce_with_logits(&x, &t)?)?], &[want], 1e-14, "balanced BCE");
    let big = Tensor::new(&[1000.0f64, -1000.0, 1000.0, 0.0], dev)?.reshape((1, 1, 1, 4))?;
    // Only the third (target 0, logit 1000) costs: 1000 · 1/3, over 4.
    assert_close(&[scalar(&balanced_bce_with_logits(&big, &t)?)?], &[1000.0 / 3.0 / 4.0], 1e-12, "large logits");
    assert_eq!(scalar(&balanced_bce_with_logits(&x, &t.affine(0.0, 2.0)?)?)?, 0.0, "all ignored");
    check_grad(|v| balanced_bce_with_logits(v, &t), &x, 1e-6)?;
    assert!(balanced_bce_with_logits(&x, &t.reshape((1, 1, 4, 1))?).is_err(), "shapes differ");
    Ok(())
}

device_tests!(
    case_image_weighted,
    case_balanced_bce,
    case_ohem,
    case_value,
    case_weighted,
    case_stable,
    case_all_ignored,
    case_other_ignore_index,
    case_errors,
    case_grad,
    case_paths_agree
);
