//! Tests of `advent_nn::dropout`: the mask against the documented SplitMix64 rule written again
//! here, reproducibility per seed, the kept fraction, the 1/(1 − p) scale, the gradient by hand
//! and by central finite differences, and the errors.

use advent_testkit as common;
use advent_testkit::device_tests;

use advent_nn::dropout::{dropout, dropout2d, keep_mask};
use candle_core::{DType, Device, Result, Tensor, Var};
use common::{assert_close, check_grad, rand_tensor, to_vec};

/// The module docs' rule, implemented independently: SplitMix64 started at `mix(seed + γ)`,
/// element i kept when its (i+1)-th output, as a 53-bit fraction, is at least p.
fn reference_keep(n: usize, p: f64, seed: u64) -> Vec<bool> {
    fn mix(z: u64) -> u64 {
        let z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        let z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        z ^ (z >> 31)
    }
    let mut state = mix(seed.wrapping_add(0x9E3779B97F4A7C15));
    (0..n)
        .map(|_| {
            state = state.wrapping_add(0x9E3779B97F4A7C15);
            ((mix(state) >> 11) as f64 / (1u64 << 53) as f64) >= p
        })
        .collect()
}

fn mask_of(y: &Tensor) -> Result<Vec<bool>> {
    Ok(to_vec(y)?.iter().map(|&v| v != 0.0).collect())
}

/// Ones in, so the output is the mask over (1 − p): kept where the reference keeps.
fn check_rule(n: usize, p: f32, seed: u64, dev: &Device) -> Result<()> {
    let y = dropout(&Tensor::ones(n, DType::F64, dev)?, p, seed)?;
    let want = reference_keep(n, p as f64, seed);
    assert_eq!(mask_of(&y)?, want, "mask of n={n} p={p} seed={seed}");
    assert_eq!(keep_mask(n, p, seed), want, "keep_mask n={n} p={p} seed={seed}");
    Ok(())
}

fn mask_follows_rule(dev: &Device) -> Result<()> {
    check_rule(1, 0.5, 0, dev)?;
    check_rule(257, 0.5, 1, dev)?;
    check_rule(1000, 0.1, 42, dev)?;
    check_rule(1000, 0.9, u64::MAX, dev)?;
    check_rule(64, 0.999, 7, dev)
}

fn same_seed_same_output(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[2, 8, 5, 7], 3, dev)?;
    let a = to_vec(&dropout(&x, 0.5, 1234)?)?;
    let b = to_vec(&dropout(&x, 0.5, 1234)?)?;
    assert_eq!(a, b);
    Ok(())
}

fn different_seed_different_mask(dev: &Device) -> Result<()> {
    let x = Tensor::ones((4, 16, 8, 8), DType::F32, dev)?;
    let masks: Vec<Vec<bool>> =
        [0u64, 1, 2, 0x9E3779B97F4A7C15].iter().map(|&s| mask_of(&dropout(&x, 0.5, s)?)).collect::<Result<_>>()?;
    for i in 0..masks.len() {
        for j in i + 1..masks.len() {
            let differ = masks[i].iter().zip(&masks[j]).filter(|(a, b)| a != b).count();
            // Independent masks at p = 0.5 differ in about half of 4096 elements.
            assert!(differ > 1500, "seeds {i} and {j}: masks differ in {differ} of 4096 elements only");
        }
    }
    Ok(())
}

/// The kept fraction of 200 000 elements within 6 standard deviations sqrt(p(1−p)/n) of 1 − p.
fn kept_fraction(dev: &Device) -> Result<()> {
    let n = 200_000;
    let x = Tensor::ones(n, DType::F32, dev)?;
    for (p, seed) in [(0.1f32, 5u64), (0.5, 6), (0.9, 7)] {
        let kept = mask_of(&dropout(&x, p, seed)?)?.iter().filter(|&&k| k).count() as f64 / n as f64;
        let want = 1.0 - p as f64;
        let sd = (p as f64 * want / n as f64).sqrt();
        assert!((kept - want).abs() < 6.0 * sd, "p={p}: kept {kept}, want {want} ± {}", 6.0 * sd);
    }
    Ok(())
}

/// Every output is 0 or x/(1 − p), and the non-zero ones are exactly the reference's kept ones.
fn kept_values_scaled(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[3, 4, 9, 11], 11, dev)?;
    let xs = to_vec(&x)?;
    for (p, seed) in [(0.25f32, 9u64), (0.5, 10), (0.75, 11)] {
        let y = to_vec(&dropout(&x, p, seed)?)?;
        let keep = reference_keep(xs.len(), p as f64, seed);
        let want: Vec<f64> = xs.iter().zip(&keep).map(|(&v, &k)| if k { v / (1.0 - p as f64) } else { 0.0 }).collect();
        assert_close(&y, &want, 1e-15, &format!("dropout values at p={p}"));
    }
    // f32 as well: the same decisions, the scale rounded to f32.
    let y = to_vec(&dropout(&x.to_dtype(DType::F32)?, 0.5, 10)?)?;
    let keep = reference_keep(xs.len(), 0.5, 10);
    let xs32 = to_vec(&x.to_dtype(DType::F32)?)?;
    let want: Vec<f64> = xs32.iter().zip(&keep).map(|(&v, &k)| if k { 2.0 * v } else { 0.0 }).collect();
    assert_close(&y, &want, 1e-7, "f32 dropout values");
    Ok(())
}

/// d sum(dropout(x)) / dx = keep / (1 − p), by hand from the reference mask; and the
/// gradient of a weighted sum against central finite differences (f64).
fn gradient(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[2, 3, 4, 5], 21, dev)?;
    let (p, seed) = (0.3f32, 77u64);
    let var = Var::from_tensor(&x)?;
    let grads = dropout(var.as_tensor(), p, seed)?.sum_all()?.backward()?;
    let g = to_vec(grads.get(var.as_tensor()).expect("gradient of x"))?;
    let want: Vec<f64> = reference_keep(x.elem_count(), p as f64, seed)
        .iter()
        .map(|&k| if k { 1.0 / (1.0 - p as f64) } else { 0.0 })
        .collect();
    assert_close(&g, &want, 1e-15, "gradient of the sum");
    check_grad(|t| dropout(t, p, seed), &x, 1e-7)
}

fn zero_p_is_identity(dev: &Device) -> Result<()> {
    let x = rand_tensor(&[2, 3, 4], 1, dev)?;
    assert_eq!(to_vec(&dropout(&x, 0.0, 99)?)?, to_vec(&x)?);
    Ok(())
}

fn bad_p_is_error(dev: &Device) -> Result<()> {
    let x = Tensor::ones((2, 2), DType::F32, dev)?;
    for p in [1.0f32, 1.5, -0.1, f32::NAN, f32::INFINITY] {
        let err = dropout(&x, p, 0).expect_err("p outside [0, 1)").to_string();
        assert!(err.contains("drop probability"), "p={p}: {err}");
    }
    let ints = Tensor::ones((2, 2), DType::U32, dev)?;
    let err = dropout(&ints, 0.5, 0).expect_err("integer tensor").to_string();
    assert!(err.contains("float"), "{err}");
    Ok(())
}

/// Channel dropout: each (b, c) plane is all kept (scaled by 1/(1 − p)) or all zero, as the
/// reference rule says for B·C draws in (b, c) order; its gradient against finite
/// differences; p = 0 is the identity and a rank other than 4 is refused.
fn channel_dropout(dev: &Device) -> Result<()> {
    let (b, c, h, w) = (3, 7, 2, 5);
    let x = rand_tensor(&[b, c, h, w], 5, dev)?;
    let (p, seed) = (0.4f32, 2024u64);
    let y = to_vec(&dropout2d(&x, p, seed)?)?;
    let xv = to_vec(&x)?;
    let keep = reference_keep(b * c, p as f64, seed);
    assert!(keep.iter().any(|&k| k) && keep.iter().any(|&k| !k), "the draw keeps some planes and drops some");
    let want: Vec<f64> =
        (0..b * c * h * w).map(|i| if keep[i / (h * w)] { xv[i] / (1.0 - p as f64) } else { 0.0 }).collect();
    assert_close(&y, &want, 1e-12, "dropout2d values");
    check_grad(|t| dropout2d(t, p, seed), &x, 1e-7)?;
    assert_eq!(to_vec(&dropout2d(&x, 0.0, seed)?)?, xv);
    assert!(dropout2d(&x.flatten_from(2)?, p, seed).is_err());
    Ok(())
}

device_tests!(
    channel_dropout,
    mask_follows_rule,
    same_seed_same_output,
    different_seed_different_mask,
    kept_fraction,
    kept_values_scaled,
    gradient,
    zero_p_is_identity,
    bad_p_is_error,
);
