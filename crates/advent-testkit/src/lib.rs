//! Test helpers shared by the tensor crates (advent-nn, advent-unfold, advent-models,
//! advent-lsm): deterministic inputs, closeness checks, the one finite-difference gradient
//! check that every op and closed-form gradient goes through, the per-device test macro, a
//! VarMap's names, shapes and parameter count, and a safetensors fixture's metadata. A
//! dev-dependency only; nothing here is used outside tests.

pub use candle_core;
use candle_core::{DType, Device, Result, Tensor, Var};

/// A deterministic pseudo-random tensor in f64 with values in [-1, 1) (a 64-bit LCG, so the
/// tests need no RNG crate and draw the same numbers on every machine).
pub fn rand_tensor(shape: &[usize], seed: u64, dev: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let data: Vec<f64> = (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(data, shape, dev)
}

/// A permutation of 0..n scaled to [-1, 1): distinct values at least 2/n apart, so that a
/// max over any window has a unique winner and survives a finite-difference step.
pub fn distinct_tensor(shape: &[usize], seed: u64, dev: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut order: Vec<usize> = (0..n).collect();
    let mut s = seed.wrapping_add(17);
    for i in (1..n).rev() {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let j = ((s >> 33) as usize) % (i + 1);
        order.swap(i, j);
    }
    let data: Vec<f64> = order.iter().map(|&k| 2.0 * k as f64 / n as f64 - 1.0).collect();
    Tensor::from_vec(data, shape, dev)
}

/// Flattens any tensor to a `Vec<f64>`.
pub fn to_vec(t: &Tensor) -> Result<Vec<f64>> {
    t.to_dtype(DType::F64)?.flatten_all()?.to_vec1::<f64>()
}

/// Asserts that two slices agree elementwise within `tol` (absolute, plus `tol` relative).
pub fn assert_close(got: &[f64], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length {} vs {}", got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= tol * (1.0 + w.abs()), "{what}: element {i}: got {g}, want {w} (tol {tol})");
    }
}

/// Asserts that the root mean square of `t`'s values (a freshly initialised weight drawn with
/// mean 0) is `want` to within sampling error: 10 %, or six standard errors of a normal
/// sample's RMS, `6 / sqrt(2n)`, where `n` values make that wider (a 160-value depthwise
/// weight: 34 %), so that the check does not fail by chance on small weights.
pub fn assert_rms_near(t: &Tensor, want: f64, what: &str) -> Result<()> {
    let v = to_vec(t)?;
    let n = v.len().max(1) as f64;
    let got = (v.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    let tol = (6.0 / (2.0 * n).sqrt()).max(0.1);
    assert!((got / want - 1.0).abs() < tol, "{what}: RMS {got} of {n} values, want {want} (± {:.0} %)", 100.0 * tol);
    Ok(())
}

/// The largest disagreement `|a − n| / (1 + |n|)` between candle's autograd `a` of
/// `L(x) = sum(f(x) · R)`, for a fixed pseudo-random `R` of the output's shape, and central
/// finite differences `n = (L(x + h·e_i) − L(x − h·e_i)) / 2h` over every element `i` of `x`
/// (f64, h = 1e-6). `x` must be f64. A missing gradient counts as zero.
pub fn grad_error(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Tensor) -> Result<f64> {
    assert_eq!(x.dtype(), DType::F64, "finite differences want f64 inputs");
    let dev = x.device();
    let var = Var::from_tensor(x)?;
    let y = f(var.as_tensor())?;
    let r = rand_tensor(y.dims(), 0x5eed, dev)?;
    let loss = (&y * &r)?.sum_all()?;
    let grads = loss.backward()?;
    let analytic = match grads.get(var.as_tensor()) {
        Some(g) => to_vec(g)?,
        None => vec![0.0; x.elem_count()],
    };
    let x0 = to_vec(x)?;
    let h = 1e-6;
    let eval = |v: &[f64]| -> Result<f64> {
        let t = Tensor::from_vec(v.to_vec(), x.dims(), dev)?;
        (f(&t)? * &r)?.sum_all()?.to_scalar::<f64>()
    };
    let mut worst = 0f64;
    let mut xp = x0.clone();
    for i in 0..x0.len() {
        xp[i] = x0[i] + h;
        let lp = eval(&xp)?;
        xp[i] = x0[i] - h;
        let lm = eval(&xp)?;
        xp[i] = x0[i];
        let numeric = (lp - lm) / (2.0 * h);
        worst = worst.max((analytic[i] - numeric).abs() / (1.0 + numeric.abs()));
    }
    Ok(worst)
}

/// Asserts that [`grad_error`] of `f` at `x` is at most `tol`.
pub fn check_grad(f: impl Fn(&Tensor) -> Result<Tensor>, x: &Tensor, tol: f64) -> Result<()> {
    let err = grad_error(f, x)?;
    assert!(err <= tol, "gradient at shape {:?} is off by {err:e} (tol {tol:e})", x.dims());
    Ok(())
}

/// Expands `case(dev: &Device) -> Result<()>` functions of the enclosing module into one
/// `#[test]` each on `Device::Cpu`, and with the calling crate's `cuda` feature one more
/// each on CUDA device 0.
#[macro_export]
macro_rules! device_tests {
    ($($case:ident),* $(,)?) => {
        mod cpu {
            $(
                #[test]
                fn $case() -> $crate::candle_core::Result<()> {
                    super::$case(&$crate::candle_core::Device::Cpu)
                }
            )*
        }
        #[cfg(feature = "cuda")]
        mod cuda {
            $(
                #[test]
                fn $case() -> $crate::candle_core::Result<()> {
                    super::$case(&$crate::candle_core::Device::new_cuda(0)?)
                }
            )*
        }
    };
}

/// Every VarMap entry with its shape, sorted by name.
pub fn names_and_shapes(varmap: &candle_nn::VarMap) -> std::collections::BTreeMap<String, Vec<usize>> {
    let data = varmap.data().lock().expect("VarMap lock");
    data.iter().map(|(n, v)| (n.clone(), v.dims().to_vec())).collect()
}

/// Whether a VarMap entry is a BatchNorm running statistic (a PyTorch buffer, not a parameter).
pub fn is_buffer(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var")
}

/// Trainable parameters in a VarMap (running statistics left out), as PyTorch's
/// `sum(p.numel() for p in model.parameters())`.
pub fn trainable_params(varmap: &candle_nn::VarMap) -> u64 {
    names_and_shapes(varmap)
        .iter()
        .filter(|(n, _)| !is_buffer(n))
        .map(|(_, s)| s.iter().product::<usize>() as u64)
        .sum()
}

/// Max |a − b| over two tensors of one shape, in f64.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
    (a.to_dtype(DType::F64)? - b.to_dtype(DType::F64)?)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()
}

/// The `__metadata__` of a safetensors file (a fixture written by PyTorch keeps its
/// provenance and lists there); panics naming the file when it cannot be read.
pub fn safetensors_metadata(path: &std::path::Path) -> std::collections::BTreeMap<String, String> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .unwrap_or_else(|e| panic!("{}: not a safetensors file: {e}", path.display()));
    header.metadata().clone().unwrap_or_default().into_iter().collect()
}
