//! Mean ± sample standard deviation over runs (SPEC.md §5: n − 1 in the denominator). This
//! module must not know what the values are; it does not round.

use crate::MetricsError;

/// The mean and sample standard deviation of some values (one per run).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeanStd {
    /// Arithmetic mean.
    pub mean: f64,
    /// Sample standard deviation, √(Σ(x − mean)²/(n − 1)); `None` for a single value
    /// (undefined; tables then show the mean alone).
    pub std: Option<f64>,
    /// Number of values.
    pub n: usize,
}

impl MeanStd {
    /// The statistics of `values`: at least one, all finite. Two passes (mean, then squared
    /// deviations), which keeps the std accurate when it is tiny against the mean.
    pub fn of(values: &[f64]) -> Result<Self, MetricsError> {
        if values.is_empty() {
            return Err(MetricsError::Empty("a mean over runs"));
        }
        if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(MetricsError::NotFinite { index, value });
        }
        let n = values.len();
        let mean = values.iter().sum::<f64>() / n as f64;
        let std = (n > 1).then(|| (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
        Ok(MeanStd { mean, std, n })
    }
}

/// Welch's two-sample t-test of `a > b` on the statistics of two groups of runs (unequal
/// variances; the Welch–Satterthwaite degrees of freedom), the test the ablation verdicts
/// use to tell a difference from seed noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Welch {
    /// `a.mean − b.mean`.
    pub diff: f64,
    /// Standard error of the difference, √(s_a²/n_a + s_b²/n_b).
    pub se: f64,
    /// `diff / se`.
    pub t: f64,
    /// Welch–Satterthwaite degrees of freedom.
    pub df: f64,
    /// One-sided p-value of `a > b`: P(T ≥ t) under the null of equal means.
    pub p_greater: f64,
    /// One-sided p-value of `a < b`: P(T ≤ t).
    pub p_less: f64,
}

impl Welch {
    /// The test of `a > b`. `None` when either group has a single run (no std), or when both
    /// stds are 0 (the t statistic is undefined; compare the means directly).
    pub fn test(a: &MeanStd, b: &MeanStd) -> Option<Welch> {
        use statrs::distribution::{ContinuousCDF, StudentsT};
        let (sa, sb) = (a.std?, b.std?);
        let (va, vb) = (sa * sa / a.n as f64, sb * sb / b.n as f64);
        let se = (va + vb).sqrt();
        if se == 0.0 {
            return None;
        }
        let diff = a.mean - b.mean;
        let t = diff / se;
        let df = (va + vb).powi(2) / (va * va / (a.n - 1) as f64 + vb * vb / (b.n - 1) as f64);
        let dist = StudentsT::new(0.0, 1.0, df).ok()?;
        Some(Welch { diff, se, t, df, p_greater: dist.sf(t), p_less: dist.cdf(t) })
    }
}
