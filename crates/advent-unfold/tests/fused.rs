//! The fused CPU kernel of `G_BD` (SPEC §3.1) and its analytic backward: the forward
//! against the portable composition of candle ops, the backward against central finite
//! differences and against candle's autograd of the portable path, on several shapes with
//! ignored pixels, an all-ignored image, a one-class image and a class absent from the
//! target, with the floors of `P_X` and `BC` reached, in f32 and f64; and the dispatch of
//! `bd_grad` on every device.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_unfold::{bd_grad, bd_grad_fused, bd_grad_portable};
use candle_core::{DType, Device, Result, Tensor, Var};
use common::{assert_close, check_grad, rand_tensor, to_vec};

const IGN: u32 = 255;

/// Deterministic labels (B, H, W) in `0..classes`, every `ignore_every`-th pixel ignored
/// (none when 0), with the per-image twists below: image 1 all ignored when `empty_second`,
/// the last image one class only (class 1).
fn labels(b: usize, h: usize, w: usize, classes: u32, ignore_every: usize, empty_second: bool) -> Vec<u32> {
    let mut out = Vec::with_capacity(b * h * w);
    for img in 0..b {
        for i in 0..h * w {
            let ignored = (empty_second && img == 1) || (ignore_every > 0 && (i * 7 + img) % ignore_every == 0);
            let v = if ignored {
                IGN
            } else if img == b - 1 {
                1
            } else {
                ((i * 5 + img * 3 + i / w) as u32) % classes
            };
            out.push(v);
        }
    }
    out
}

/// The test shapes: (B, C, H, W, labels). Classes used < C, so at least one class is absent.
fn cases(dev: &Device) -> Result<Vec<(Tensor, Tensor)>> {
    let specs: [(usize, usize, usize, usize, u32, usize, bool); 5] = [
        (2, 3, 3, 5, 2, 4, false),
        (3, 4, 5, 3, 3, 3, true),
        (3, 5, 7, 5, 4, 0, false),
        (2, 5, 1, 9, 3, 5, true),
        (3, 3, 9, 1, 2, 2, false),
    ];
    let mut out = Vec::new();
    for (k, &(b, c, h, w, classes, every, empty)) in specs.iter().enumerate() {
        let x = (rand_tensor(&[b, c, h, w], 100 + k as u64, dev)? * 2.5)?;
        let t = Tensor::from_vec(labels(b, h, w, classes, every, empty), (b, h, w), dev)?;
        out.push((x, t));
    }
    Ok(out)
}

/// `(∂ Σ R · f(x) / ∂x)` by candle's autograd for a fixed R.
fn vjp(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Tensor, r: &Tensor) -> Result<Vec<f64>> {
    let var = Var::from_tensor(x)?;
    let grads = (f(var.as_tensor())? * r)?.sum_all()?.backward()?;
    to_vec(grads.get(var.as_tensor()).expect("gradient"))
}

#[test]
fn forward_matches_portable() -> Result<()> {
    let dev = Device::Cpu;
    for (i, (x, t)) in cases(&dev)?.into_iter().enumerate() {
        let want = to_vec(&bd_grad_portable(&x, &t, IGN)?)?;
        let got = to_vec(&bd_grad_fused(&x, &t, IGN)?)?;
        assert_close(&got, &want, 1e-12, &format!("case {i} f64"));
        let x32 = x.to_dtype(DType::F32)?;
        let want = to_vec(&bd_grad_portable(&x32, &t, IGN)?)?;
        let got = bd_grad_fused(&x32, &t, IGN)?;
        assert_eq!(got.dtype(), DType::F32);
        assert_close(&to_vec(&got)?, &want, 1e-5, &format!("case {i} f32"));
    }
    Ok(())
}

/// A non-contiguous input (a transposed view) gives the same result as its contiguous copy.
#[test]
fn forward_non_contiguous() -> Result<()> {
    let dev = Device::Cpu;
    let (x, t) = cases(&dev)?.swap_remove(2); // H = 7, W = 5
    let xt = x.transpose(2, 3)?.contiguous()?.transpose(2, 3)?;
    assert!(!xt.is_contiguous());
    assert_eq!(to_vec(&bd_grad_fused(&xt, &t, IGN)?)?, to_vec(&bd_grad_fused(&x, &t, IGN)?)?);
    Ok(())
}

#[test]
fn backward_finite_differences() -> Result<()> {
    let dev = Device::Cpu;
    for (x, t) in cases(&dev)? {
        check_grad(|x| bd_grad_fused(x, &t, IGN), &x, 1e-6)?;
    }
    Ok(())
}

#[test]
fn backward_matches_portable_autograd() -> Result<()> {
    let dev = Device::Cpu;
    for (i, (x, t)) in cases(&dev)?.into_iter().enumerate() {
        let r = rand_tensor(x.dims(), 7 + i as u64, &dev)?;
        let want = vjp(|x| bd_grad_portable(x, &t, IGN), &x, &r)?;
        let got = vjp(|x| bd_grad_fused(x, &t, IGN), &x, &r)?;
        assert_close(&got, &want, 1e-10, &format!("case {i} f64"));
        let (x32, r32) = (x.to_dtype(DType::F32)?, r.to_dtype(DType::F32)?);
        let want = vjp(|x| bd_grad_portable(x, &t, IGN), &x32, &r32)?;
        let got = vjp(|x| bd_grad_fused(x, &t, IGN), &x32, &r32)?;
        assert_close(&got, &want, 1e-4, &format!("case {i} f32"));
    }
    Ok(())
}

/// Images of several kernel tiles (1024 pixels each; 40 × 61 = 2440 pixels, the last tile
/// of 392, not a whole number of vectors): forward and backward against the portable path.
#[test]
fn many_tiles_match_portable() -> Result<()> {
    let dev = Device::Cpu;
    let (b, c, h, w) = (2, 3, 40, 61);
    let x = (rand_tensor(&[b, c, h, w], 17, &dev)? * 2.5)?;
    let t = Tensor::from_vec(labels(b, h, w, 3, 5, false), (b, h, w), &dev)?;
    let r = rand_tensor(x.dims(), 18, &dev)?;
    for (dt, tol) in [(DType::F64, 1e-10), (DType::F32, 1e-4)] {
        let (x, r) = (x.to_dtype(dt)?, r.to_dtype(dt)?);
        let want = to_vec(&bd_grad_portable(&x, &t, IGN)?)?;
        assert_close(&to_vec(&bd_grad_fused(&x, &t, IGN)?)?, &want, tol, &format!("{dt:?} forward"));
        let want = vjp(|x| bd_grad_portable(x, &t, IGN), &x, &r)?;
        let got = vjp(|x| bd_grad_fused(x, &t, IGN), &x, &r)?;
        assert_close(&got, &want, tol, &format!("{dt:?} backward"));
    }
    Ok(())
}

/// The floors: every pixel labelled 0 while the logits favour class 1 by `gap`. At gap 60,
/// `P_X(0) ≈ e^-60` and `BC ≈ e^-30 < 1e-12` (BC floored); at gap 80, `P_X(0) ≈ e^-80 <
/// 1e-30` (both floored); ×1000 logits (exp underflows to 0). Forward and backward agree with
/// the portable path and stay finite.
#[test]
fn floors_match_portable() -> Result<()> {
    let dev = Device::Cpu;
    let (b, c, h, w) = (2, 3, 3, 5);
    let t = Tensor::from_vec(labels(b, h, w, 1, 4, false), (b, h, w), &dev)?;
    let t = t.ne(IGN)?.where_cond(&Tensor::zeros((b, h, w), DType::U32, &dev)?, &t)?; // class 0 or ignored
    let noise = (rand_tensor(&[b, c, h, w], 3, &dev)? * 0.1)?;
    let onehot1 = Tensor::from_vec(vec![0.0f64, 1.0, 0.0], (1, c, 1, 1), &dev)?;
    let mut inputs = Vec::new();
    for gap in [60.0, 80.0] {
        inputs.push(noise.broadcast_add(&(&onehot1 * gap)?)?);
    }
    inputs.push((rand_tensor(&[b, c, h, w], 9, &dev)? * 1000.0)?);
    for (i, x) in inputs.iter().enumerate() {
        let r = rand_tensor(x.dims(), 11, &dev)?;
        for dt in [DType::F64, DType::F32] {
            let (x, r) = (x.to_dtype(dt)?, r.to_dtype(dt)?);
            let tol = if dt == DType::F64 { 1e-10 } else { 1e-4 };
            let want = to_vec(&bd_grad_portable(&x, &t, IGN)?)?;
            let got = to_vec(&bd_grad_fused(&x, &t, IGN)?)?;
            assert!(got.iter().all(|v| v.is_finite()), "input {i} {dt:?}: non-finite G_BD");
            let scale = want.iter().fold(1f64, |m, v| m.max(v.abs()));
            let rel = |v: &[f64]| v.iter().map(|g| g / scale).collect::<Vec<_>>();
            assert_close(&rel(&got), &rel(&want), tol, &format!("input {i} {dt:?} forward"));
            let want = vjp(|x| bd_grad_portable(x, &t, IGN), &x, &r)?;
            let got = vjp(|x| bd_grad_fused(x, &t, IGN), &x, &r)?;
            assert!(got.iter().all(|v| v.is_finite()), "input {i} {dt:?}: non-finite backward");
            if want.iter().all(|v| v.is_finite()) {
                let scale = want.iter().fold(1f64, |m, v| m.max(v.abs()));
                let rel = |v: &[f64]| v.iter().map(|g| g / scale).collect::<Vec<_>>();
                assert_close(&rel(&got), &rel(&want), tol, &format!("input {i} {dt:?} backward"));
            }
        }
    }
    Ok(())
}

/// A second backward through the same graph (the forward's cached softmax is used up by the
/// first) gives the same gradient.
#[test]
fn backward_twice() -> Result<()> {
    let dev = Device::Cpu;
    let (x, t) = cases(&dev)?.swap_remove(1);
    let var = Var::from_tensor(&x)?;
    let r = rand_tensor(x.dims(), 3, &dev)?;
    let loss = (bd_grad_fused(var.as_tensor(), &t, IGN)? * &r)?.sum_all()?;
    let g1 = to_vec(loss.backward()?.get(var.as_tensor()).expect("gradient"))?;
    let g2 = to_vec(loss.backward()?.get(var.as_tensor()).expect("gradient"))?;
    assert_close(&g2, &g1, 1e-14, "recomputed backward");
    Ok(())
}

/// Zeros where they must be: ignored pixels, the all-ignored image (forward and backward).
#[test]
fn zeros_on_ignored() -> Result<()> {
    let dev = Device::Cpu;
    let (x, t) = cases(&dev)?.swap_remove(1); // image 1 all ignored
    let (b, c, h, w) = x.dims4()?;
    let lab: Vec<u32> = t.flatten_all()?.to_vec1()?;
    let g = to_vec(&bd_grad_fused(&x, &t, IGN)?)?;
    let back = vjp(|x| bd_grad_fused(x, &t, IGN), &x, &rand_tensor(x.dims(), 5, &dev)?)?;
    let p = h * w;
    for img in 0..b {
        for ch in 0..c {
            for i in 0..p {
                let k = img * c * p + ch * p + i;
                if lab[img * p + i] == IGN {
                    assert_eq!(g[k], 0.0, "G_BD at ignored pixel {img},{ch},{i}");
                }
                if img == 1 {
                    assert_eq!(back[k], 0.0, "backward on the all-ignored image");
                }
            }
        }
    }
    Ok(())
}

#[test]
fn errors() -> Result<()> {
    let dev = Device::Cpu;
    let (x, t) = cases(&dev)?.swap_remove(0);
    let check = |r: Result<Tensor>, needle: &str| {
        let e = r.expect_err(needle).to_string();
        assert!(e.contains(needle), "error {e:?} lacks {needle:?}");
    };
    check(bd_grad_fused(&x.to_dtype(DType::U32)?, &t, IGN), "f32 or f64");
    check(bd_grad_fused(&x, &t.narrow(2, 0, 2)?, IGN), "target shape");
    check(bd_grad_fused(&x, &t.to_dtype(DType::F32)?, IGN), "u32");
    check(bd_grad_fused(&x.flatten_from(2)?, &t, IGN), "(B, C, H, W)");
    Ok(())
}

/// `bd_grad` on every device equals the portable path (CPU: the fused kernel, forward and
/// backward); on a non-CPU device `bd_grad_fused` refuses with a clear error.
fn dispatch(dev: &Device) -> Result<()> {
    for (i, (x, t)) in cases(dev)?.into_iter().enumerate() {
        let want = to_vec(&bd_grad_portable(&x, &t, IGN)?)?;
        assert_close(&to_vec(&bd_grad(&x, &t, IGN)?)?, &want, 1e-12, &format!("case {i}"));
        let r = rand_tensor(x.dims(), 13, dev)?;
        let want = vjp(|x| bd_grad_portable(x, &t, IGN), &x, &r)?;
        assert_close(&vjp(|x| bd_grad(x, &t, IGN), &x, &r)?, &want, 1e-10, &format!("case {i} backward"));
        if !dev.is_cpu() {
            let e = bd_grad_fused(&x, &t, IGN).expect_err("non-CPU").to_string();
            assert!(e.contains("CPU"), "{e}");
        }
    }
    Ok(())
}

device_tests!(dispatch);
