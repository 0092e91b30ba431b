//! Tests of `advent_nn::optim`: Adam and AdamW against updates computed by hand on a scalar,
//! parameter groups, the decay split of a VarMap, exact resumption through a saved state, and
//! the learning-rate schedules.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_nn::optim::{split_decay, wants_decay, Adam, AdamConfig, LrSchedule, ParamGroup};
use candle_core::{DType, Device, Result, Tensor, Var};
use common::{assert_close, rand_tensor, to_vec};

fn scalar_var(v: f64, dev: &Device) -> Result<Var> {
    Var::from_tensor(&Tensor::new(&[v], dev)?)
}

/// Two steps on loss = p², p₀ = 1 (so g = 2p), lr 0.1, λ 0.1, betas (0.9, 0.999), eps 1e-8.
/// Step 1 by hand: m̂ = g, v̂ = g², so the step is lr·g/(|g| + eps).
/// Adam: g = 2 + 0.1 = 2.1, p₁ = 1 − 0.1·2.1/(2.1 + 1e-8) = 0.9000000004761904.
/// AdamW: p ← 0.99 first, g = 2, p₁ = 0.99 − 0.1·2/(2 + 1e-8) = 0.8900000005.
/// Step 2 from torch.optim's formulas transcribed to plain floats (m = 0.9·0.21 + 0.1·g₂,
/// v = 0.999·0.00441 + 0.001·g₂², bias corrections 0.19 and 0.001999).
fn case_two_steps_by_hand(dev: &Device) -> Result<()> {
    for (cfg, want) in [
        (AdamConfig::adam(0.1), [0.9000000004761904, 0.8004122286431954]),
        (AdamConfig::adamw(0.1), [0.8900000004999999, 0.7815718559365047]),
    ] {
        let p = scalar_var(1.0, dev)?;
        let mut opt = Adam::new(vec![ParamGroup::new(vec![("p".into(), p.clone())], 0.1)], cfg.clone())?;
        for w in want {
            opt.backward_step(&p.as_tensor().sqr()?.sum_all()?)?;
            assert_close(&to_vec(p.as_tensor())?, &[w], 1e-14, &format!("{:?}", cfg.decay));
        }
        assert_eq!(opt.steps(), 2);
    }
    Ok(())
}

/// λ = 0 groups are untouched by decay, lr_scale scales the step (0 freezes), and a variable
/// without a gradient keeps its value and its step count.
fn case_groups(dev: &Device) -> Result<()> {
    let a = scalar_var(1.0, dev)?; // decays
    let b = scalar_var(1.0, dev)?; // no decay
    let c = scalar_var(1.0, dev)?; // lr_scale 0
    let d = scalar_var(1.0, dev)?; // no gradient
    let groups = vec![
        ParamGroup::new(vec![("a".into(), a.clone()), ("d".into(), d.clone())], 0.5),
        ParamGroup::new(vec![("b".into(), b.clone())], 0.0),
        ParamGroup { vars: vec![("c".into(), c.clone())], weight_decay: 0.5, lr_scale: 0.0 },
    ];
    let mut opt = Adam::new(groups, AdamConfig::adamw(0.1))?;
    // loss = 3(a + b + c): g = 3 for each, so the Adam step is 0.1·3/(3 + 1e-8).
    let loss = ((a.as_tensor() + b.as_tensor())? + c.as_tensor())?.affine(3.0, 0.0)?.sum_all()?;
    opt.backward_step(&loss)?;
    let step = 0.1 * 3.0 / (3.0 + 1e-8);
    assert_close(&to_vec(a.as_tensor())?, &[(1.0 - 0.1 * 0.5) - step], 1e-15, "a");
    assert_close(&to_vec(b.as_tensor())?, &[1.0 - step], 1e-15, "b");
    assert_close(&to_vec(c.as_tensor())?, &[1.0], 0.0, "c");
    assert_close(&to_vec(d.as_tensor())?, &[1.0], 0.0, "d");
    let state = opt.state()?;
    assert_eq!(state["step/d"].to_vec1::<i64>()?, vec![0]);
    assert_eq!(state["step/a"].to_vec1::<i64>()?, vec![1]);
    assert!(Adam::new(
        vec![ParamGroup::new(vec![("a".into(), a.clone()), ("a".into(), b)], 0.0)],
        AdamConfig::adam(0.1)
    )
    .is_err());
    Ok(())
}

/// BatchNorm weights/biases (rank 1), biases and scalars get no decay; running statistics are
/// no parameters at all.
fn case_split_decay(dev: &Device) -> Result<()> {
    let vm = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&vm, DType::F32, dev);
    let _ = candle_nn::conv2d(3, 4, 3, Default::default(), vb.pp("conv1"))?;
    let _ = candle_nn::batch_norm(4, 1e-5, vb.pp("bn1"))?;
    let _ = candle_nn::linear(4, 2, vb.pp("fc"))?;
    let _ = vb.get((1, 1), "gamma")?;
    let [decay, no_decay] = split_decay(&vm, 1e-4)?;
    let names = |g: &ParamGroup| g.vars.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&decay), vec!["conv1.weight", "fc.weight"]);
    assert_eq!(names(&no_decay), vec!["bn1.bias", "bn1.weight", "conv1.bias", "fc.bias", "gamma"]);
    assert_eq!((decay.weight_decay, no_decay.weight_decay), (1e-4, 0.0));
    assert!(wants_decay("layer1.0.conv1.weight", &[64, 64, 3, 3]));
    assert!(!wants_decay("layer1.0.downsample.1.weight", &[64]));
    Ok(())
}

/// A small regression model with two parameter groups, trained on fixed data.
struct Toy {
    w: Var, // (4, 3)
    b: Var, // (4,)
    x: Tensor,
    y: Tensor,
}

impl Toy {
    fn new(dev: &Device) -> Result<Self> {
        let f32 = |t: Tensor| t.to_dtype(DType::F32);
        Ok(Self {
            w: Var::from_tensor(&f32(rand_tensor(&[4, 3], 1, dev)?)?)?,
            b: Var::from_tensor(&f32(rand_tensor(&[4], 2, dev)?)?)?,
            x: f32(rand_tensor(&[8, 3], 3, dev)?)?,
            y: f32(rand_tensor(&[8, 4], 4, dev)?)?,
        })
    }

    /// A copy with fresh variables holding the same values (as if reloaded from weights).
    fn reloaded(&self) -> Result<Self> {
        Ok(Self {
            w: Var::from_tensor(&self.w.as_tensor().copy()?)?,
            b: Var::from_tensor(&self.b.as_tensor().copy()?)?,
            x: self.x.clone(),
            y: self.y.clone(),
        })
    }

    fn optimiser(&self, cfg: &AdamConfig) -> Result<Adam> {
        let decay = ParamGroup::new(vec![("w".into(), self.w.clone())], 0.05);
        let rest = ParamGroup { vars: vec![("b".into(), self.b.clone())], weight_decay: 0.0, lr_scale: 2.0 };
        Adam::new(vec![decay, rest], cfg.clone())
    }

    fn steps(&self, opt: &mut Adam, from: u64, to: u64, schedule: LrSchedule) -> Result<()> {
        for step in from..to {
            opt.set_lr(schedule.lr_at(0.05, step));
            let pred = self.x.matmul(&self.w.as_tensor().t()?)?.broadcast_add(self.b.as_tensor())?;
            opt.backward_step(&(pred - &self.y)?.sqr()?.mean_all()?)?;
        }
        Ok(())
    }

    fn bits(&self) -> Result<Vec<u32>> {
        let w = self.w.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        let b = self.b.as_tensor().to_vec1::<f32>()?;
        Ok(w.iter().chain(&b).map(|v| v.to_bits()).collect())
    }
}

/// N steps in one go equal k steps, a save, a load into a fresh optimiser over reloaded
/// variables, and N − k more steps, bit for bit; without the load they differ.
fn case_resume_is_exact(dev: &Device) -> Result<()> {
    let (n, k) = (7, 3);
    let schedule = LrSchedule::poly(n);
    let dir = tempfile::tempdir().map_err(candle_core::Error::wrap)?;
    for cfg in [AdamConfig::adam(0.05), AdamConfig::adamw(0.05)] {
        let straight = Toy::new(dev)?;
        let mut opt = straight.optimiser(&cfg)?;
        straight.steps(&mut opt, 0, n, schedule)?;

        let first = Toy::new(dev)?;
        let mut opt = first.optimiser(&cfg)?;
        first.steps(&mut opt, 0, k, schedule)?;
        let path = dir.path().join("optimiser.safetensors");
        opt.save(&path)?;
        let resumed = first.reloaded()?;
        let cold = first.reloaded()?;
        drop(opt);
        let mut opt = resumed.optimiser(&cfg)?;
        opt.load(&path)?;
        assert_eq!(opt.steps(), k);
        resumed.steps(&mut opt, k, n, schedule)?;
        assert_eq!(resumed.bits()?, straight.bits()?, "{:?}: resumed run differs", cfg.decay);

        let mut opt = cold.optimiser(&cfg)?;
        cold.steps(&mut opt, k, n, schedule)?;
        assert_ne!(cold.bits()?, straight.bits()?, "the test cannot tell a lost state");
    }
    Ok(())
}

/// A state that does not fit the optimiser is an error, not a silent restart.
fn case_load_mismatch(dev: &Device) -> Result<()> {
    let toy = Toy::new(dev)?;
    let opt = toy.optimiser(&AdamConfig::adam(0.1))?;
    let state = opt.state()?;
    let mut other = toy.optimiser(&AdamConfig::adam(0.1))?;
    let mut missing = state.clone();
    missing.remove("exp_avg/b");
    assert!(other.load_state(&missing).is_err(), "missing moment");
    let mut extra = state.clone();
    extra.insert("exp_avg/zzz".into(), Tensor::zeros(1, DType::F32, dev)?);
    assert!(other.load_state(&extra).is_err(), "unknown variable");
    let mut shape = state.clone();
    shape.insert("exp_avg/b".into(), Tensor::zeros(5, DType::F32, dev)?);
    assert!(other.load_state(&shape).is_err(), "wrong shape");
    other.load_state(&state)?;
    Ok(())
}

/// Poly: lr·(1 − s/T)^0.9; 0.5^0.9 = 0.5358867312681466, 0.75^0.9 = 0.7718895067235705.
fn case_schedules(_dev: &Device) -> Result<()> {
    let p = LrSchedule::poly(100);
    let got: Vec<f64> = [0, 25, 50, 100, 150].iter().map(|&s| p.lr_at(0.01, s)).collect();
    assert_close(&got, &[0.01, 0.01 * 0.7718895067235705, 0.01 * 0.5358867312681466, 0.0, 0.0], 1e-15, "poly");
    let lin = LrSchedule::Poly { total_steps: 10, power: 1.0 };
    assert_close(&[lin.lr_at(1.0, 3)], &[0.7], 1e-15, "linear");
    assert_eq!(LrSchedule::Constant.lr_at(0.3, 12345), 0.3);
    Ok(())
}

/// The in-place kernels of `step` against `step_portable`'s candle ops: five steps of a
/// quadratic loss on two tensors in f32 and f64, Adam and AdamW, a frozen group among them;
/// and a state taken mid-run does not move with later (in-place) steps.
fn case_fused_matches_portable(dev: &Device) -> Result<()> {
    for dtype in [DType::F64, DType::F32] {
        for cfg in [AdamConfig::adam(0.05), AdamConfig::adamw(0.05)] {
            let make = || -> Result<(Var, Var, Adam)> {
                let a = Var::from_tensor(&rand_tensor(&[3, 5, 7], 1, dev)?.to_dtype(dtype)?)?;
                let b = Var::from_tensor(&rand_tensor(&[40_000], 2, dev)?.to_dtype(dtype)?)?;
                let groups = vec![
                    ParamGroup::new(vec![("a".into(), a.clone())], 0.1),
                    ParamGroup::new(vec![("b".into(), b.clone())], 0.0),
                ];
                Ok((a.clone(), b.clone(), Adam::new(groups, cfg.clone())?))
            };
            let (a1, b1, mut fused) = make()?;
            let (a2, b2, mut portable) = make()?;
            let target = rand_tensor(&[3, 5, 7], 3, dev)?.to_dtype(dtype)?;
            let loss = |a: &Var, b: &Var| -> Result<Tensor> {
                let la = (a.as_tensor() - &target)?.sqr()?.sum_all()?;
                la + (b.as_tensor().sqr()?.sum_all()? * 1e-3)?
            };
            let mut snapshot = None;
            for k in 0..5 {
                fused.step(&loss(&a1, &b1)?.backward()?)?;
                portable.step_portable(&loss(&a2, &b2)?.backward()?)?;
                if k == 1 {
                    snapshot = Some((fused.state()?, to_vec(&fused.state()?["exp_avg/a"])?));
                }
            }
            let tol = if dtype == DType::F64 { 1e-13 } else { 2e-6 };
            let what = format!("{dtype:?} {:?}", cfg.decay);
            assert_close(&to_vec(a1.as_tensor())?, &to_vec(a2.as_tensor())?, tol, &format!("a {what}"));
            assert_close(&to_vec(b1.as_tensor())?, &to_vec(b2.as_tensor())?, tol, &format!("b {what}"));
            let (sf, sp) = (fused.state()?, portable.state()?);
            for k in ["exp_avg/a", "exp_avg_sq/a", "exp_avg/b", "exp_avg_sq/b"] {
                assert_close(&to_vec(&sf[k])?, &to_vec(&sp[k])?, tol, &format!("{k} {what}"));
            }
            let (old, old_m) = snapshot.unwrap();
            assert_eq!(to_vec(&old["exp_avg/a"])?, old_m, "a saved state changed under later steps");
            assert_ne!(old_m, to_vec(&sf["exp_avg/a"])?, "the moments did move");
        }
    }
    Ok(())
}

device_tests!(
    case_fused_matches_portable,
    case_two_steps_by_hand,
    case_groups,
    case_split_decay,
    case_resume_is_exact,
    case_load_mismatch,
    case_schedules,
);
