//! Shared test helpers of advent-models: tiny model configurations and its deterministic
//! f32 inputs (the VarMap's names, shapes and counts and the per-device test macro are
//! advent-testkit's).
#![allow(dead_code)]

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

/// Replaces every randomly initialised variable by seeded values of the same standard
/// deviation (uniform, so scaled by √3), because candle's CPU generator cannot be seeded:
/// the start of training is then the same on every run. Constant tensors (BatchNorm weights
/// and biases, running statistics) are left as they are.
pub fn reseed(vm: &VarMap, dev: &Device) -> Result<()> {
    let data = vm.data().lock().expect("VarMap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for (k, name) in names.into_iter().enumerate() {
        let var = &data[name];
        let t = var.as_tensor().to_dtype(DType::F64)?;
        let n = t.elem_count() as f64;
        let mean = t.sum_all()?.to_scalar::<f64>()? / n;
        let std = ((t.sqr()?.sum_all()?.to_scalar::<f64>()? / n) - mean * mean).max(0.0).sqrt();
        if std > 0.0 {
            let fresh = (rand_tensor(t.dims(), 1000 + k as u64, dev)? * (std * 3f64.sqrt()))?;
            var.set(&fresh.to_dtype(var.dtype())?)?;
        }
    }
    Ok(())
}
