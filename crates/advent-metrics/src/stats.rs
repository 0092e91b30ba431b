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
