//! The InfoNCE regularizer (SPEC §3.2): the seeded anchor sampling, the loss and `G_con`
//! against a test-side reference (a plain per-anchor loop with raw `exp`, keys detached),
//! finite differences, and finiteness at large logits.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_unfold::{info_nce_grad, info_nce_loss, sample_anchors, ContrastConfig, ImageAnchors};
use candle_core::{DType, Device, Result, Tensor, Var};
use common::{assert_close, check_grad, rand_tensor, to_vec};

const IGN: u32 = 255;

fn cfg(m: usize, seed: u64) -> ContrastConfig {
    ContrastConfig { tau: 0.1, anchors_per_class: m, ignore_index: IGN, seed }
}

/// Labels (3, 3, 5). Image 0: class 0 × 6, class 1 × 5, class 2 × 1 (a single pixel: its
/// anchor has empty U), 3 ignored. Image 1: class 1 only (13 pixels, empty V), 2 ignored.
/// Image 2: class 0 × 7 and class 2 × 7, 1 ignored.
fn target(dev: &Device) -> Result<Tensor> {
    #[rustfmt::skip]
    let data: [u32; 45] = [
        0, 0, 1, 1, IGN,  0, 1, 0, IGN, 2,  0, 0, 1, 1, IGN,
        1, 1, 1, 1, 1,  1, IGN, 1, 1, 1,  1, 1, 1, IGN, 1,
        0, 2, 0, 2, 0,  2, 2, 0, 0, 2,  IGN, 0, 2, 2, 0,
    ];
    Tensor::from_vec(data.to_vec(), (3, 3, 5), dev)
}

/// The test's own softmax over C at pixel `p` of image `b` of `x` (B, C, H·W): (C,).
fn embed(x: &Tensor, b: usize, p: usize) -> Result<Tensor> {
    let col = x.get(b)?.narrow(1, p, 1)?.squeeze(1)?; // (C,)
    let e = col.exp()?;
    e.broadcast_div(&e.sum_all()?)
}

/// Σ_a ℓ_a over the given anchors with anchor embeddings from `x` and key embeddings from
/// `keys` (pass a detached or constant tensor), written as a loop with raw `exp`; and the
/// number of anchors with a loss.
fn reference(x: &Tensor, keys: &Tensor, anchors: &[ImageAnchors], tau: f64) -> Result<(Tensor, usize)> {
    let (b, c, h, w) = x.dims4()?;
    let x = x.reshape((b, c, h * w))?;
    let keys = keys.reshape((b, c, h * w))?;
    let mut total = Tensor::zeros((), x.dtype(), x.device())?;
    let mut count = 0;
    for (img, a) in anchors.iter().enumerate() {
        for (i, (&pa, &ya)) in a.pixels.iter().zip(&a.classes).enumerate() {
            let ea = embed(&x, img, pa as usize)?;
            let mut num = Vec::new();
            let mut all = Vec::new();
            for (j, (&pk, &yk)) in a.pixels.iter().zip(&a.classes).enumerate() {
                if j == i {
                    continue;
                }
                let ek = embed(&keys, img, pk as usize)?;
                let term = ((&ea * &ek)?.sum_all()? / tau)?.exp()?;
                if yk == ya {
                    num.push(term.clone());
                }
                all.push(term);
            }
            if num.is_empty() || num.len() == all.len() {
                continue;
            }
            let num = Tensor::stack(&num, 0)?.sum_all()?;
            let den = Tensor::stack(&all, 0)?.sum_all()?;
            total = (total + (den.log()? - num.log()?)?)?;
            count += 1;
        }
    }
    Ok((total, count))
}

fn logits(seed: u64, dev: &Device) -> Result<Tensor> {
    rand_tensor(&[3, 3, 3, 5], seed, dev)? * 2.0
}

/// Same seed → same anchors; M ≥ class size → every valid pixel; M < class size → M
/// distinct pixels of that class; ignored pixels never.
fn sampling_is_seeded(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let labels: Vec<u32> = t.flatten_all()?.to_vec1()?;
    let full = sample_anchors(&t, &cfg(64, 3))?;
    for (b, a) in full.iter().enumerate() {
        let mut want: Vec<(u32, u32)> =
            (0..15u32).map(|p| (labels[b * 15 + p as usize], p)).filter(|&(y, _)| y != IGN).collect();
        want.sort();
        let got: Vec<(u32, u32)> = a.classes.iter().copied().zip(a.pixels.iter().copied()).collect();
        assert_eq!(got, want, "image {b}: M = 64 takes every valid pixel");
    }
    assert_eq!(sample_anchors(&t, &cfg(13, 3))?, full, "M = largest class size (13) takes all");
    let m = 3;
    let a1 = sample_anchors(&t, &cfg(m, 42))?;
    assert_eq!(a1, sample_anchors(&t, &cfg(m, 42))?, "same seed, same anchors");
    for (b, a) in a1.iter().enumerate() {
        for class in [0u32, 1, 2] {
            let size = labels[b * 15..(b + 1) * 15].iter().filter(|&&y| y == class).count();
            let picked: Vec<u32> =
                a.pixels.iter().zip(&a.classes).filter(|(_, &y)| y == class).map(|(&p, _)| p).collect();
            assert_eq!(picked.len(), size.min(m), "image {b} class {class}");
            let mut dedup = picked.clone();
            dedup.dedup();
            assert_eq!(dedup.len(), picked.len(), "without replacement");
            assert!(picked.iter().all(|&p| labels[b * 15 + p as usize] == class));
        }
    }
    // Other seeds draw other subsets of the 6-pixel class 0 of image 0 (20 possible).
    let draws: Vec<Vec<u32>> =
        (0..8).map(|s| sample_anchors(&t, &cfg(m, s)).map(|a| a[0].pixels.clone())).collect::<Result<_>>()?;
    assert!(draws.iter().any(|d| d != &draws[0]), "the seed changes the draw");
    Ok(())
}

/// `info_nce_grad == ∂(Σ_a ℓ_a)/∂x` with keys detached (reference by autograd), for all
/// anchors and for a subsample; zero off anchors, at the single-pixel class and on the
/// one-class image; and `info_nce_loss == Σ_a ℓ_a / #anchors with a loss`.
fn grad_matches_detached_reference(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    for (m, seed) in [(64, 0), (3, 5), (2, 9)] {
        let c = cfg(m, seed);
        let anchors = sample_anchors(&t, &c)?;
        let x = logits(seed + 1, dev)?;
        let var = Var::from_tensor(&x)?;
        let (sum, count) = reference(var.as_tensor(), &var.as_tensor().detach(), &anchors, c.tau)?;
        let want = to_vec(sum.backward()?.get(var.as_tensor()).expect("gradient"))?;
        let got = to_vec(&info_nce_grad(&x, &t, &c)?)?;
        assert_close(&got, &want, 1e-10, &format!("G_con M={m}"));
        let loss = info_nce_loss(&x, &t, &c)?.to_scalar::<f64>()?;
        assert_close(&[loss], &[sum.to_scalar::<f64>()? / count as f64], 1e-12, "info_nce_loss");
        // Image 1 has one class only, image 0's class 2 one pixel (flat index 9): zero.
        assert!(got[45..90].iter().all(|&g| g == 0.0), "one-class image has no gradient");
        assert!((0..3).all(|ci| got[ci * 15 + 9] == 0.0), "single-pixel class has no gradient");
        let labels: Vec<u32> = t.flatten_all()?.to_vec1()?;
        for b in 0..3 {
            for p in 0..15 {
                let is_anchor = anchors[b].pixels.contains(&(p as u32));
                if !is_anchor || labels[b * 15 + p] == IGN {
                    assert!((0..3).all(|ci| got[b * 45 + ci * 15 + p] == 0.0), "nonzero off anchors at {b},{p}");
                }
            }
        }
    }
    Ok(())
}

/// The detached-keys reference against central finite differences (keys fixed at x0), and
/// the autograd of `info_nce_loss` (keys not detached) against finite differences.
fn finite_differences(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    for (m, seed) in [(64, 0), (3, 5)] {
        let c = cfg(m, seed);
        let anchors = sample_anchors(&t, &c)?;
        let x0 = logits(seed + 11, dev)?;
        let g = to_vec(&info_nce_grad(&x0, &t, &c)?)?;
        // FD of x ↦ Σ_a ℓ_a(x; keys(x0)) at x0 is exactly G_con.
        let (b, ch, h, w) = x0.dims4()?;
        let v0 = to_vec(&x0)?;
        let hstep = 1e-6;
        let f = |v: &[f64]| -> Result<f64> {
            let x = Tensor::from_vec(v.to_vec(), (b, ch, h, w), dev)?;
            reference(&x, &x0, &anchors, c.tau)?.0.to_scalar::<f64>()
        };
        let mut fd = vec![0.0; v0.len()];
        let mut v = v0.clone();
        for i in 0..v0.len() {
            v[i] = v0[i] + hstep;
            let lp = f(&v)?;
            v[i] = v0[i] - hstep;
            let lm = f(&v)?;
            v[i] = v0[i];
            fd[i] = (lp - lm) / (2.0 * hstep);
        }
        assert_close(&g, &fd, 1e-6, &format!("G_con vs finite differences M={m}"));
        check_grad(|x| reference(x, &x0, &anchors, c.tau).map(|r| r.0), &x0, 1e-6)?;
        check_grad(|x| info_nce_loss(x, &t, &c), &x0, 1e-6)?;
    }
    Ok(())
}

/// No anchor with a loss (one class everywhere): the loss is 0 and G_con is 0.
fn no_anchor_with_loss(dev: &Device) -> Result<()> {
    let t = Tensor::full(1u32, (2, 3, 5), dev)?;
    let x = rand_tensor(&[2, 3, 3, 5], 21, dev)?;
    assert_eq!(info_nce_loss(&x, &t, &cfg(4, 0))?.to_scalar::<f64>()?, 0.0);
    assert!(to_vec(&info_nce_grad(&x, &t, &cfg(4, 0))?)?.iter().all(|&g| g == 0.0));
    let t = Tensor::full(IGN, (2, 3, 5), dev)?;
    assert_eq!(info_nce_loss(&x, &t, &cfg(4, 0))?.to_scalar::<f64>()?, 0.0);
    Ok(())
}

/// Logits ×1000: loss, G_con and the autograd of the loss stay finite, in f32 and f64.
fn large_logits_finite(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    for dt in [DType::F64, DType::F32] {
        let x = (rand_tensor(&[3, 3, 3, 5], 31, dev)? * 1000.0)?.to_dtype(dt)?;
        let c = cfg(4, 1);
        let loss = to_vec(&info_nce_loss(&x, &t, &c)?)?;
        let g = to_vec(&info_nce_grad(&x, &t, &c)?)?;
        let var = Var::from_tensor(&x)?;
        let grads = info_nce_loss(var.as_tensor(), &t, &c)?.backward()?;
        let auto = to_vec(grads.get(var.as_tensor()).expect("gradient"))?;
        assert!(loss.iter().chain(&g).chain(&auto).all(|v| v.is_finite()), "{dt:?}: non-finite value");
    }
    Ok(())
}

device_tests!(
    sampling_is_seeded,
    grad_matches_detached_reference,
    finite_differences,
    no_anchor_with_loss,
    large_logits_finite,
);
