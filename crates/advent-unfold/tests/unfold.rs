//! The K-layer unfolding (SPEC §3.3) and the VRs penalty: layers by hand from the tested
//! `bd_grad` / `info_nce_grad`, gradients reaching every learnable scalar, finite
//! differences through the whole unfolding (logits, η, α) in both label modes, the
//! label-free mode against the ground-truth mode fed `argmax x⁽⁰⁾`, seeding, large logits,
//! the parameter naming and the errors.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_unfold::{
    bd_grad, bd_loss, info_nce_grad, info_nce_loss, layer_seed, vrs_penalty, ContrastConfig, RegLabels, UnfoldConfig,
    Unfolding, VrsConfig,
};
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use common::{assert_close, check_grad, rand_tensor, to_vec};

const IGN: u32 = 255;
const B: usize = 2;
const C: usize = 4;
const H: usize = 6;
const W: usize = 7;

fn ucfg(layers: usize, m: usize, base_seed: u64) -> UnfoldConfig {
    UnfoldConfig {
        layers,
        alpha: 0.7,
        gamma: 1.3,
        eta: 0.2,
        contrast: ContrastConfig { tau: 0.1, anchors_per_class: m, ignore_index: IGN, seed: base_seed },
    }
}

/// Labels (2, 6, 7): blocks of the four classes with a few ignored pixels in image 0;
/// image 1 has three classes (class 3 absent) and no ignored pixel.
fn target(dev: &Device) -> Result<Tensor> {
    let mut data = Vec::with_capacity(B * H * W);
    for b in 0..B {
        for y in 0..H {
            for x in 0..W {
                let v = if b == 0 {
                    if (y + x) % 9 == 4 {
                        IGN
                    } else {
                        ((y / 3) * 2 + x / 4) as u32
                    }
                } else {
                    ((x + y / 2) % 3) as u32
                };
                data.push(v);
            }
        }
    }
    Tensor::from_vec(data, (B, H, W), dev)
}

fn logits(seed: u64, dev: &Device) -> Result<Tensor> {
    rand_tensor(&[B, C, H, W], seed, dev)? * 2.0
}

/// A fresh unfolding over its own VarMap (f64), scalars under the prefix "unfold".
fn build(cfg: &UnfoldConfig, dev: &Device) -> Result<(VarMap, Unfolding)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, dev);
    let u = Unfolding::new(cfg, vb.pp("unfold"))?;
    Ok((vm, u))
}

fn var(vm: &VarMap, name: &str) -> Var {
    vm.data().lock().expect("varmap lock").get(name).unwrap_or_else(|| panic!("no variable {name}")).clone()
}

/// One layer by hand from the existing closed forms:
/// `x − η (α bd_grad(x, t) + γ info_nce_grad(x, t))`, anchors of layer k.
fn layer_by_hand(x: &Tensor, t: &Tensor, cfg: &UnfoldConfig, seed: u64, k: usize, ign: u32) -> Result<Tensor> {
    let ccfg =
        ContrastConfig { seed: layer_seed(cfg.contrast.seed, seed, k), ignore_index: ign, ..cfg.contrast.clone() };
    let g = ((bd_grad(x, t, ign)? * cfg.alpha)? + (info_nce_grad(x, t, &ccfg)? * cfg.gamma)?)?;
    x - (g * cfg.eta)?
}

/// K = 1 and K = 2 against the hand-written layers, in Truth mode (with ignored pixels),
/// with all anchors (M = 64) and with subsampled anchors (M = 3).
fn layers_by_hand(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    for (m, seed) in [(64, 0u64), (3, 17)] {
        let x0 = logits(seed + 1, dev)?;
        let cfg1 = ucfg(1, m, 5);
        let (_, u) = build(&cfg1, dev)?;
        let want = (&x0 + layer_by_hand(&x0, &t, &cfg1, seed, 0, IGN)?)?;
        let got = u.forward(&x0, RegLabels::Truth(&t), seed)?;
        assert_eq!(got.dims(), x0.dims());
        assert_close(&to_vec(&got)?, &to_vec(&want)?, 1e-12, &format!("K=1 M={m}"));
        let cfg2 = ucfg(2, m, 5);
        let (_, u) = build(&cfg2, dev)?;
        let x1 = layer_by_hand(&x0, &t, &cfg2, seed, 0, IGN)?;
        let want = (&x0 + layer_by_hand(&x1, &t, &cfg2, seed, 1, IGN)?)?;
        let got = u.forward(&x0, RegLabels::Truth(&t), seed)?;
        assert_close(&to_vec(&got)?, &to_vec(&want)?, 1e-12, &format!("K=2 M={m}"));
    }
    Ok(())
}

/// A backward pass of `Σ out · R` reaches the logits and every α_k, γ_k, η_k (non-zero).
fn gradients_reach_every_scalar(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let cfg = ucfg(3, 64, 0);
    let (vm, u) = build(&cfg, dev)?;
    let x = Var::from_tensor(&logits(3, dev)?)?;
    for labels in [RegLabels::Truth(&t), RegLabels::Predicted] {
        let out = u.forward(x.as_tensor(), labels, 7)?;
        let r = rand_tensor(out.dims(), 99, dev)?;
        let grads = (out * r)?.sum_all()?.backward()?;
        let gx = to_vec(grads.get(x.as_tensor()).expect("logits gradient"))?;
        assert!(gx.iter().any(|&g| g != 0.0) && gx.iter().all(|g| g.is_finite()));
        for k in 0..3 {
            for name in ["alpha", "gamma", "eta"] {
                let v = var(&vm, &format!("unfold.{k}.{name}"));
                let g = grads.get(v.as_tensor()).map(|g| g.to_scalar::<f64>()).transpose()?;
                assert!(matches!(g, Some(g) if g != 0.0 && g.is_finite()), "{labels:?} {k}.{name}: {g:?}");
            }
        }
    }
    Ok(())
}

/// Finite differences of the whole unfolded output w.r.t. the logits in Truth mode (the
/// anchors depend on the labels and the seed only).
fn finite_differences_truth(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    for (m, seed) in [(64, 1u64), (3, 2)] {
        let (_, u) = build(&ucfg(3, m, 0), dev)?;
        check_grad(|x| u.forward(x, RegLabels::Truth(&t), seed), &logits(seed + 20, dev)?, 1e-6)?;
    }
    Ok(())
}

/// Finite differences in Predicted mode at logits whose argmax has a margin of about 2, so
/// that no ±1e-6 step changes ŷ (and hence the anchors).
fn finite_differences_predicted(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let y = t.ne(IGN)?.where_cond(&t, &t.zeros_like()?)?; // ignored → class 0
    let classes = Tensor::arange(0u32, C as u32, dev)?.reshape((1, C, 1, 1))?;
    let onehot = y.unsqueeze(1)?.broadcast_eq(&classes)?.to_dtype(DType::F64)?;
    let x0 = ((rand_tensor(&[B, C, H, W], 31, dev)? * 0.5)? + (onehot * 3.0)?)?;
    let (_, u) = build(&ucfg(2, 3, 0), dev)?;
    check_grad(|x| u.forward(x, RegLabels::Predicted, 4), &x0, 1e-6)?;
    Ok(())
}

/// Finite differences of `Σ out · R` w.r.t. η_1 and α_0 (set through the VarMap).
fn finite_differences_scalars(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let x0 = logits(41, dev)?;
    let (vm, u) = build(&ucfg(2, 3, 0), dev)?;
    let r = rand_tensor(&[B, C, H, W], 5, dev)?;
    let loss = |u: &Unfolding| -> Result<Tensor> { (u.forward(&x0, RegLabels::Truth(&t), 9)? * &r)?.sum_all() };
    let grads = loss(&u)?.backward()?;
    for name in ["unfold.1.eta", "unfold.0.alpha", "unfold.0.gamma"] {
        let v = var(&vm, name);
        let analytic = grads.get(v.as_tensor()).expect("scalar gradient").to_scalar::<f64>()?;
        let v0 = v.as_tensor().to_scalar::<f64>()?;
        let hstep = 1e-6;
        v.set(&Tensor::new(v0 + hstep, dev)?)?;
        let lp = loss(&u)?.to_scalar::<f64>()?;
        v.set(&Tensor::new(v0 - hstep, dev)?)?;
        let lm = loss(&u)?.to_scalar::<f64>()?;
        v.set(&Tensor::new(v0, dev)?)?;
        let numeric = (lp - lm) / (2.0 * hstep);
        assert_close(&[analytic], &[numeric], 1e-6, name);
    }
    Ok(())
}

/// Label-free mode equals Truth mode fed the host-computed `argmax_C x⁽⁰⁾` with nothing
/// ignored (the ignore index is set to a label that cannot occur either way).
fn predicted_is_truth_of_argmax(dev: &Device) -> Result<()> {
    let x0 = logits(51, dev)?;
    let v = to_vec(&x0)?;
    let p = H * W;
    let mut argmax = vec![0u32; B * p];
    for b in 0..B {
        for i in 0..p {
            let col: Vec<f64> = (0..C).map(|c| v[b * C * p + c * p + i]).collect();
            let best = (0..C).max_by(|&a, &c| col[a].total_cmp(&col[c])).expect("C > 0");
            argmax[b * p + i] = best as u32;
        }
    }
    let y = Tensor::from_vec(argmax, (B, H, W), dev)?;
    for m in [64, 2] {
        let (_, u) = build(&ucfg(2, m, 3), dev)?;
        let pred = to_vec(&u.forward(&x0, RegLabels::Predicted, 11)?)?;
        let truth = to_vec(&u.forward(&x0, RegLabels::Truth(&y), 11)?)?;
        assert_close(&pred, &truth, 0.0, &format!("Predicted vs Truth(argmax) M={m}"));
        // And a layer by hand on those labels.
        let cfg1 = ucfg(1, m, 3);
        let (_, u1) = build(&cfg1, dev)?;
        let want = (&x0 + layer_by_hand(&x0, &y, &cfg1, 11, 0, IGN)?)?;
        assert_close(&to_vec(&u1.forward(&x0, RegLabels::Predicted, 11)?)?, &to_vec(&want)?, 1e-12, "Predicted K=1");
    }
    Ok(())
}

/// Same seed ⇒ same output; with subsampled anchors another seed (or base seed) differs.
fn seeding(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let x0 = logits(61, dev)?;
    let (_, u) = build(&ucfg(2, 2, 0), dev)?;
    let a = to_vec(&u.forward(&x0, RegLabels::Truth(&t), 5)?)?;
    assert_eq!(a, to_vec(&u.forward(&x0, RegLabels::Truth(&t), 5)?)?, "same seed, same output");
    assert_ne!(a, to_vec(&u.forward(&x0, RegLabels::Truth(&t), 6)?)?, "the seed changes the anchors");
    let (_, u_base) = build(&ucfg(2, 2, 1), dev)?;
    assert_ne!(a, to_vec(&u_base.forward(&x0, RegLabels::Truth(&t), 5)?)?, "the base seed counts");
    let seeds: Vec<u64> = (0..4).map(|k| layer_seed(0, 5, k)).collect();
    assert!(seeds.iter().enumerate().all(|(i, s)| !seeds[..i].contains(s)), "layers draw different seeds");
    Ok(())
}

/// A module's later calls give what a fresh module gives, after calls on other logits (the
/// CPU op's layer outputs reuse the buffers of dropped ops, which hold those logits' layers).
fn reused_buffers(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let (_, fresh) = build(&ucfg(3, 2, 0), dev)?;
    let (_, used) = build(&ucfg(3, 2, 0), dev)?;
    let x0 = logits(63, dev)?;
    let want = to_vec(&fresh.forward(&x0, RegLabels::Truth(&t), 5)?)?;
    for seed in 64..67 {
        let other = (logits(seed, dev)? * 7.0)?;
        let _ = to_vec(&used.forward(&other, RegLabels::Truth(&t), seed)?)?;
    }
    assert_eq!(want, to_vec(&used.forward(&x0, RegLabels::Truth(&t), 5)?)?);
    Ok(())
}

/// `vrs_penalty == α·bd_loss + γ·info_nce_loss` (anchors of `layer_seed(base, seed, 0)`),
/// and its autograd against finite differences.
fn vrs(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let contrast = ContrastConfig { tau: 0.1, anchors_per_class: 3, ignore_index: IGN, seed: 2 };
    let cfg = VrsConfig { alpha: 0.4, gamma: 2.5, contrast: contrast.clone() };
    let x0 = logits(71, dev)?;
    let got = vrs_penalty(&x0, &t, &cfg, 8)?;
    assert_eq!(got.dims(), &[] as &[usize]);
    let ccfg = ContrastConfig { seed: layer_seed(2, 8, 0), ..contrast };
    let want =
        0.4 * bd_loss(&x0, &t, IGN)?.to_scalar::<f64>()? + 2.5 * info_nce_loss(&x0, &t, &ccfg)?.to_scalar::<f64>()?;
    assert_close(&[got.to_scalar::<f64>()?], &[want], 1e-12, "vrs_penalty");
    check_grad(|x| vrs_penalty(x, &t, &cfg, 8), &x0, 1e-6)?;
    Ok(())
}

/// Logits ×1000: outputs and gradients stay finite, f32 and f64, both label modes, and
/// with f32 logits through f64 scalars.
fn large_logits_finite(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let (_, u) = build(&ucfg(5, 64, 0), dev)?;
    for dt in [DType::F64, DType::F32] {
        let x = Var::from_tensor(&(logits(81, dev)? * 1000.0)?.to_dtype(dt)?)?;
        for labels in [RegLabels::Truth(&t), RegLabels::Predicted] {
            let out = u.forward(x.as_tensor(), labels, 1)?;
            assert_eq!(out.dtype(), dt);
            let v = to_vec(&out)?;
            let grads = out.sum_all()?.backward()?;
            let g = to_vec(grads.get(x.as_tensor()).expect("gradient"))?;
            assert!(v.iter().chain(&g).all(|v| v.is_finite()), "{dt:?} {labels:?}: non-finite value");
        }
        let pen = to_vec(&vrs_penalty(x.as_tensor(), &t, &VrsConfig::default(), 0)?)?;
        assert!(pen[0].is_finite(), "{dt:?}: vrs_penalty {pen:?}");
    }
    Ok(())
}

/// `forward` (on the CPU: the one fused op) against `forward_portable` (candle ops) for the
/// logits `x`: outputs and the gradients of `Σ out · R` for the logits and
/// every scalar, both label modes, within `tol`.
fn assert_matches_portable(
    u: &Unfolding,
    vm: &VarMap,
    x: &Var,
    r: &Tensor,
    t: &Tensor,
    seed: u64,
    tol: f64,
) -> Result<()> {
    let dt = x.dtype();
    for labels in [RegLabels::Truth(t), RegLabels::Predicted] {
        let a = u.forward(x.as_tensor(), labels, seed)?;
        let b = u.forward_portable(x.as_tensor(), labels, seed)?;
        assert_close(&to_vec(&a)?, &to_vec(&b)?, tol, &format!("{dt:?} {labels:?} output"));
        let ga = (a * r)?.sum_all()?.backward()?;
        let gb = (b * r)?.sum_all()?.backward()?;
        let mut vars = vec![("logits".to_string(), x.as_tensor().clone())];
        for k in 0..u.layers() {
            for n in ["alpha", "gamma", "eta"] {
                let name = format!("unfold.{k}.{n}");
                vars.push((name.clone(), var(vm, &name).as_tensor().clone()));
            }
        }
        for (name, v) in &vars {
            let want = to_vec(gb.get(v).expect("portable gradient"))?;
            assert_close(&to_vec(ga.get(v).expect("gradient"))?, &want, tol, &format!("{dt:?} {labels:?} {name}"));
        }
    }
    Ok(())
}

/// `forward` (on the CPU: the fused `G_BD` kernel) against `forward_portable` (candle ops),
/// outputs and the gradients of `Σ out · R` for the logits and the scalars, both label modes,
/// f64 and f32; and finite differences through the portable path.
fn portable_matches_forward(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let (vm, u) = build(&ucfg(3, 3, 0), dev)?;
    for dt in [DType::F64, DType::F32] {
        let tol = if dt == DType::F64 { 1e-10 } else { 1e-4 };
        let x = Var::from_tensor(&logits(91, dev)?.to_dtype(dt)?)?;
        let r = rand_tensor(&[B, C, H, W], 92, dev)?.to_dtype(dt)?;
        assert_matches_portable(&u, &vm, &x, &r, &t, 3, tol)?;
    }
    check_grad(|x| u.forward_portable(x, RegLabels::Truth(&t), 2), &logits(93, dev)?, 1e-6)?;
    Ok(())
}

/// Images of several kernel tiles (1024 pixels each; 36 × 71 = 2556 pixels, the last tile of
/// 508), with anchors spread over all of them: `forward` (the one CPU op) against
/// `forward_portable`, outputs and the gradients of `Σ out · R` for the logits and every
/// scalar, both label modes, f64 and f32.
fn many_tiles_match_portable(dev: &Device) -> Result<()> {
    let (h, w) = (36, 71);
    let mut data = Vec::with_capacity(B * h * w);
    for img in 0..B {
        for y in 0..h {
            for x in 0..w {
                let ignored = img == 0 && (x * 3 + y) % 17 == 0;
                data.push(if ignored { IGN } else { ((y / 9 + x / 18 + img) % C) as u32 });
            }
        }
    }
    let t = Tensor::from_vec(data, (B, h, w), dev)?;
    let (vm, u) = build(&ucfg(3, 12, 0), dev)?;
    for (dt, tol) in [(DType::F64, 1e-10), (DType::F32, 2e-4)] {
        let x = Var::from_tensor(&(rand_tensor(&[B, C, h, w], 94, dev)? * 2.0)?.to_dtype(dt)?)?;
        let r = rand_tensor(&[B, C, h, w], 95, dev)?.to_dtype(dt)?;
        assert_matches_portable(&u, &vm, &x, &r, &t, 4, tol)?;
    }
    Ok(())
}

/// Scalars: rank 0, named "{prefix}.{k}.{alpha,gamma,eta}", initialised from the config,
/// reported by `scalars()` and `vars()`.
fn parameters(dev: &Device) -> Result<()> {
    let cfg = ucfg(2, 64, 0);
    let (vm, u) = build(&cfg, dev)?;
    assert_eq!(u.layers(), 2);
    assert_eq!(u.scalars()?, vec![[0.7, 1.3, 0.2], [0.7, 1.3, 0.2]]);
    let mut names: Vec<String> = vm.data().lock().expect("lock").keys().cloned().collect();
    names.sort();
    let want = ["unfold.0.alpha", "unfold.0.eta", "unfold.0.gamma", "unfold.1.alpha", "unfold.1.eta", "unfold.1.gamma"];
    assert_eq!(names, want);
    let vars = u.vars();
    assert_eq!(vars.len(), 6);
    assert_eq!(vars[2].0, "unfold.0.eta");
    assert!(vars.iter().all(|(n, v)| v.dims().is_empty() && v.as_tensor().id() == var(&vm, n).as_tensor().id()));
    var(&vm, "unfold.1.gamma").set(&Tensor::new(4.0f64, dev)?)?;
    assert_eq!(u.scalars()?[1], [0.7, 4.0, 0.2]);
    let d = UnfoldConfig::default();
    assert_eq!((d.layers, d.alpha, d.gamma, d.eta, d.contrast), (5, 1.0, 1.0, 0.1, ContrastConfig::default()));
    Ok(())
}

/// Every error names what is wrong.
fn errors(dev: &Device) -> Result<()> {
    let check = |r: Result<Tensor>, needle: &str| {
        let e = r.expect_err(needle).to_string();
        assert!(e.contains(needle), "error {e:?} lacks {needle:?}");
    };
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F64, dev);
    let e = Unfolding::new(&ucfg(0, 64, 0), vb.clone()).expect_err("layers 0").to_string();
    assert!(e.contains("layers"), "{e}");
    let bad = UnfoldConfig { eta: f64::NAN, ..ucfg(1, 64, 0) };
    assert!(Unfolding::new(&bad, vb.clone()).expect_err("nan").to_string().contains("eta"));
    let bad = UnfoldConfig { contrast: ContrastConfig { tau: 0.0, ..ContrastConfig::default() }, ..ucfg(1, 64, 0) };
    assert!(Unfolding::new(&bad, vb.clone()).expect_err("tau").to_string().contains("tau"));
    let (_, u) = build(&ucfg(1, 64, 0), dev)?;
    let x = logits(1, dev)?;
    let t = target(dev)?;
    check(u.forward(&t.to_dtype(DType::F32)?, RegLabels::Truth(&t), 0), "logits");
    check(u.forward(&x.to_dtype(DType::U32)?, RegLabels::Predicted, 0), "f32 or f64");
    check(u.forward(&x, RegLabels::Truth(&t.to_dtype(DType::F32)?), 0), "u32");
    check(u.forward(&x, RegLabels::Truth(&t.narrow(2, 0, 3)?), 0), "target shape");
    check(vrs_penalty(&x, &t.narrow(0, 0, 1)?, &VrsConfig::default(), 0), "target shape");
    Ok(())
}

/// Two backward passes through one forward give the same gradients, for the logits and
/// every scalar (the CPU op keeps what its backward needs instead of consuming it).
fn backward_twice(dev: &Device) -> Result<()> {
    let t = target(dev)?;
    let (vm, u) = build(&ucfg(3, 3, 0), dev)?;
    let x = Var::from_tensor(&logits(95, dev)?)?;
    let r = rand_tensor(&[B, C, H, W], 96, dev)?;
    let loss = (u.forward(x.as_tensor(), RegLabels::Truth(&t), 4)? * &r)?.sum_all()?;
    let (g1, g2) = (loss.backward()?, loss.backward()?);
    let mut tensors = vec![x.as_tensor().clone()];
    for k in 0..3 {
        for n in ["alpha", "gamma", "eta"] {
            tensors.push(var(&vm, &format!("unfold.{k}.{n}")).as_tensor().clone());
        }
    }
    for v in &tensors {
        assert_eq!(to_vec(g1.get(v).expect("gradient"))?, to_vec(g2.get(v).expect("gradient"))?);
    }
    Ok(())
}

device_tests!(
    backward_twice,
    layers_by_hand,
    gradients_reach_every_scalar,
    finite_differences_truth,
    finite_differences_predicted,
    finite_differences_scalars,
    predicted_is_truth_of_argmax,
    seeding,
    reused_buffers,
    vrs,
    large_logits_finite,
    portable_matches_forward,
    many_tiles_match_portable,
    parameters,
    errors,
);
