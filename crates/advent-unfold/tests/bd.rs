//! The Bhattacharyya regularizer (SPEC §3.1): its loss against a hand computation, its
//! autograd against finite differences, and the closed-form `G_BD` against
//! `B′ · N_b · ∂bd_loss/∂x`, with ignored pixels, an all-ignored image and a one-class image.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_unfold::{bd_grad, bd_loss};
use candle_core::{DType, Device, Result, Tensor, Var};
use common::{assert_close, check_grad, rand_tensor, to_vec};

const IGN: u32 = 255;

/// Logits (2, 2, 1, 3): image 0 has pixels (0, 0), (ln 3, 0), (5, −5); image 1 anything.
fn tiny_logits(dev: &Device) -> Result<Tensor> {
    let l3 = 3f64.ln();
    let data = [0.0, l3, 5.0, 0.0, 0.0, -5.0, 1.0, 2.0, 3.0, 3.0, 2.0, 1.0];
    Tensor::new(&data, dev)?.reshape((2, 2, 1, 3))
}

/// Image 0 labels (0, 1, ignore); image 1 all ignored.
fn tiny_target(dev: &Device) -> Result<Tensor> {
    Tensor::new(&[[[0u32, 1, IGN]], [[IGN, IGN, IGN]]], dev)
}

/// Hand computation. Image 0: s_0 = (1/2, 1/2), s_1 = (3/4, 1/4), pixel 2 ignored, N = 2,
/// P_X = (0.625, 0.375), P_Y = (0.5, 0.5), BC = sqrt(0.3125) + sqrt(0.1875)
/// = 0.5590169944 + 0.4330127019 = 0.9920296963, L = −ln BC = 0.0080022. Image 1 has no
/// valid pixel and is left out of the mean, so bd_loss = L.
fn bd_loss_by_hand(dev: &Device) -> Result<()> {
    let want = -(0.3125f64.sqrt() + 0.1875f64.sqrt()).ln();
    let got = bd_loss(&tiny_logits(dev)?, &tiny_target(dev)?, IGN)?.to_scalar::<f64>()?;
    assert_close(&[got], &[want], 1e-12, "bd_loss tiny");
    assert!((got - 0.0080022).abs() < 1e-6, "{got}");
    Ok(())
}

/// Hand computation of G_BD on the tiny case: g_c = −sqrt(0.5) / (2 · BC · sqrt(P_X(c))).
/// Pixel 0, s = (1/2, 1/2): G = (1/4)(g_0 − g_1) · (1, −1). Pixel 1, s = (3/4, 1/4):
/// G_0 = (3/4)(g_0 − (3/4 g_0 + 1/4 g_1)) = (3/16)(g_0 − g_1), G_1 = −G_0. Pixel 2 and
/// image 1: 0.
fn bd_grad_by_hand(dev: &Device) -> Result<()> {
    let bc = 0.3125f64.sqrt() + 0.1875f64.sqrt();
    let g0 = -(0.5f64.sqrt()) / (2.0 * bc * 0.625f64.sqrt());
    let g1 = -(0.5f64.sqrt()) / (2.0 * bc * 0.375f64.sqrt());
    let a = 0.25 * (g0 - g1);
    let b = 3.0 / 16.0 * (g0 - g1);
    let want = [a, b, 0.0, -a, -b, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let got = to_vec(&bd_grad(&tiny_logits(dev)?, &tiny_target(dev)?, IGN)?)?;
    assert_close(&got, &want, 1e-12, "bd_grad tiny");
    Ok(())
}

/// Labels (3, 3, 5): image 0 mixed with ignored pixels, image 1 all ignored, image 2 one
/// class only (class 1) with two ignored pixels.
fn mixed_target(dev: &Device) -> Result<Tensor> {
    #[rustfmt::skip]
    let data: [u32; 45] = [
        0, 1, 2, 2, IGN,  1, 1, 0, IGN, 2,  0, 0, 1, 2, 1,
        IGN, IGN, IGN, IGN, IGN,  IGN, IGN, IGN, IGN, IGN,  IGN, IGN, IGN, IGN, IGN,
        1, 1, 1, 1, 1,  1, IGN, 1, 1, 1,  1, 1, 1, IGN, 1,
    ];
    Tensor::from_vec(data.to_vec(), (3, 3, 5), dev)
}

/// `G_BD[b] == B′ · N_b · ∂bd_loss/∂x[b]` for images with `N_b > 0`; both are 0 on the
/// all-ignored image and on ignored pixels.
fn check_grad_identity(x: &Tensor, t: &Tensor) -> Result<()> {
    let (b, c, h, w) = x.dims4()?;
    let labels = to_vec(&t.to_dtype(DType::F64)?)?;
    let n: Vec<f64> = (0..b)
        .map(|i| labels[i * h * w..(i + 1) * h * w].iter().filter(|&&y| y != IGN as f64).count() as f64)
        .collect();
    let b_prime = n.iter().filter(|&&k| k > 0.0).count() as f64;
    let var = Var::from_tensor(x)?;
    let grads = bd_loss(var.as_tensor(), t, IGN)?.backward()?;
    let auto = to_vec(grads.get(var.as_tensor()).expect("bd_loss has a gradient"))?;
    let closed = to_vec(&bd_grad(x, t, IGN)?)?;
    let per = c * h * w;
    for i in 0..b {
        let scale = if n[i] > 0.0 { b_prime * n[i] } else { 0.0 };
        let want: Vec<f64> = auto[i * per..(i + 1) * per].iter().map(|g| g * scale).collect();
        assert_close(&closed[i * per..(i + 1) * per], &want, 1e-10, &format!("G_BD image {i}"));
        if n[i] == 0.0 {
            assert!(auto[i * per..(i + 1) * per].iter().all(|&g| g == 0.0), "autograd nonzero on empty image {i}");
        }
        for ci in 0..c {
            for p in 0..h * w {
                if labels[i * h * w + p] == IGN as f64 {
                    assert_eq!(closed[i * per + ci * h * w + p], 0.0, "G_BD at ignored pixel");
                }
            }
        }
    }
    Ok(())
}

fn bd_grad_matches_autograd(dev: &Device) -> Result<()> {
    check_grad_identity(&tiny_logits(dev)?, &tiny_target(dev)?)?;
    let t = mixed_target(dev)?;
    for seed in [1, 2, 3] {
        let x = (rand_tensor(&[3, 3, 3, 5], seed, dev)? * 3.0)?;
        check_grad_identity(&x, &t)?;
    }
    // All images valid (B′ = B), one of them one class only.
    let t2 = Tensor::cat(&[mixed_target(dev)?.narrow(0, 0, 1)?, mixed_target(dev)?.narrow(0, 2, 1)?], 0)?;
    check_grad_identity(&rand_tensor(&[2, 3, 3, 5], 7, dev)?, &t2)?;
    Ok(())
}

fn bd_loss_finite_differences(dev: &Device) -> Result<()> {
    let t = mixed_target(dev)?;
    for seed in [4, 5] {
        let x = (rand_tensor(&[3, 3, 3, 5], seed, dev)? * 2.0)?;
        check_grad(|x| bd_loss(x, &t, IGN), &x, 1e-6)?;
    }
    check_grad(|x| bd_loss(x, &tiny_target(dev)?, IGN), &tiny_logits(dev)?, 1e-6)?;
    Ok(())
}

/// Logits ×1000 (exp underflows to exactly 0): loss, G_BD and autograd stay finite, in f32
/// and f64.
fn bd_large_logits_finite(dev: &Device) -> Result<()> {
    let t = mixed_target(dev)?;
    for dt in [DType::F64, DType::F32] {
        let x = (rand_tensor(&[3, 3, 3, 5], 9, dev)? * 1000.0)?.to_dtype(dt)?;
        let loss = to_vec(&bd_loss(&x, &t, IGN)?)?;
        let g = to_vec(&bd_grad(&x, &t, IGN)?)?;
        let var = Var::from_tensor(&x)?;
        let grads = bd_loss(var.as_tensor(), &t, IGN)?.backward()?;
        let auto = to_vec(grads.get(var.as_tensor()).expect("gradient"))?;
        assert!(loss.iter().chain(&g).chain(&auto).all(|v| v.is_finite()), "{dt:?}: non-finite value");
    }
    Ok(())
}

fn bd_all_ignored_is_zero(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[1, 3, 3, 5], 11, dev)?;
    let t = Tensor::full(IGN, (1, 3, 5), dev)?;
    assert_eq!(bd_loss(&x, &t, IGN)?.to_scalar::<f64>()?, 0.0);
    assert!(to_vec(&bd_grad(&x, &t, IGN)?)?.iter().all(|&v| v == 0.0));
    Ok(())
}

device_tests!(
    bd_loss_by_hand,
    bd_grad_by_hand,
    bd_grad_matches_autograd,
    bd_loss_finite_differences,
    bd_large_logits_finite,
    bd_all_ignored_is_zero,
);
