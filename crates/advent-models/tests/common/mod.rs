//! Shared test helpers of advent-models: tiny model configurations and its deterministic
//! f32 inputs (the VarMap's names, shapes and counts and the per-device test macro are
//! advent-testkit's).
#![allow(dead_code)]

use advent_models::{Backbone, DeepLabV3PlusConfig};
use candle_core::{Device, Result, Tensor};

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
