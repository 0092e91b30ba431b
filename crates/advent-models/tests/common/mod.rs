//! Shared test helpers: tiny model configurations, deterministic inputs, the VarMap's names
//! and shapes (the per-device test macro is advent-testkit's).
#![allow(dead_code)]

use std::collections::BTreeMap;

use advent_models::{Backbone, DeepLabV3PlusConfig};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarMap;

/// A DeepLabv3+ configuration.
pub fn deeplab(backbone: Backbone, in_channels: usize, num_classes: usize, width: f64) -> DeepLabV3PlusConfig {
    DeepLabV3PlusConfig { backbone, in_channels, num_classes, width }
}

/// A deterministic pseudo-random f32 tensor with values in [-1, 1) (a 64-bit LCG).
pub fn rand_tensor(shape: &[usize], seed: u64, dev: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let data: Vec<f32> = (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0) as f32
        })
        .collect();
    Tensor::from_vec(data, shape, dev)
}

/// Every VarMap entry with its shape, sorted by name.
pub fn names_and_shapes(varmap: &VarMap) -> BTreeMap<String, Vec<usize>> {
    let data = varmap.data().lock().expect("VarMap lock");
    data.iter().map(|(n, v)| (n.clone(), v.dims().to_vec())).collect()
}

/// Whether a VarMap entry is a BatchNorm running statistic (a PyTorch buffer, not a parameter).
pub fn is_buffer(name: &str) -> bool {
    name.ends_with("running_mean") || name.ends_with("running_var")
}

/// Trainable parameters in a VarMap (running statistics left out), as PyTorch's
/// `sum(p.numel() for p in model.parameters())`.
pub fn trainable_params(varmap: &VarMap) -> u64 {
    names_and_shapes(varmap)
        .iter()
        .filter(|(n, _)| !is_buffer(n))
        .map(|(_, s)| s.iter().product::<usize>() as u64)
        .sum()
}

/// Max |a − b| over two tensors of one shape.
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f64> {
    (a.to_dtype(DType::F64)? - b.to_dtype(DType::F64)?)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()
}
