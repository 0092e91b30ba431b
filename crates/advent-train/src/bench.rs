//! The cost of a config's network, measured: parameters and GFLOPs (advent-models'
//! counting), inference frames per second (batch 1, evaluation mode, the whole output
//! including a label-free unfolding) and training images per second (forward, backward and
//! Adam step at `train.batch_size`), as medians over repeated runs on synthetic inputs. No
//! data set is read.

use std::time::Instant;

use advent_nn::optim::{split_decay, Adam, AdamConfig};
use candle_core::{DType, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::{Config, EvalLabels};
use crate::error::Result;
use crate::network::Network;
use crate::predict::class_set;
use crate::train::device;

/// What `advent-cli bench` prints and writes as JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// The device, in candle's words.
    pub device: String,
    /// `[height, width]`.
    pub size: [usize; 2],
    /// Training batch size.
    pub batch_size: usize,
    /// Trainable parameters (the model's; the unfolding adds 3 per layer).
    pub parameters: u64,
    /// GFLOPs of one forward pass of one image (2 × multiply-adds; the unfolding is not
    /// counted).
    pub gflops: f64,
    /// Median seconds of one batch-1 inference.
    pub inference_s: f64,
    /// 1 / `inference_s`.
    pub inference_fps: f64,
    /// Median seconds of one training step.
    pub train_step_s: f64,
    /// `batch_size / train_step_s`.
    pub train_images_per_s: f64,
    /// Repetitions behind each median.
    pub iterations: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Measures `cfg`'s network with `iterations` timed runs (after one warm-up) of each.
pub fn bench(cfg: &Config, iterations: usize) -> Result<BenchReport> {
    let iterations = iterations.max(1);
    let dev = device(cfg.train.device)?;
    let classes = class_set(cfg).len();
    let net = Network::new(cfg, classes, &dev)?;
    let [h, w] = cfg.data.size;
    let counts = net.model.counts((h, w));
    let depth = net.depth();
    let b = cfg.train.batch_size;
    let window = |n: usize| -> Result<Vec<Tensor>> {
        (0..=depth).map(|_| Ok(Tensor::randn(0f32, 1.0, (n, 3, h, w), &dev)?)).collect()
    };
    let labels = (Tensor::rand(0f32, classes as f32, (b, h, w), &dev)?.floor()?).to_dtype(DType::U32)?;

    let one = window(1)?;
    let mut times = Vec::new();
    for i in 0..=iterations {
        let t = Instant::now();
        let y = net.eval_logits(&one, EvalLabels::LabelFree, None, &[0])?;
        let _ = y.argmax(1)?.to_device(&candle_core::Device::Cpu)?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    let inference_s = median(times);

    let groups = split_decay(net.vars.varmap(), cfg.train.weight_decay)?;
    let mut optim = Adam::new(groups.to_vec(), AdamConfig::adam(cfg.train.lr))?;
    let frames = window(b)?;
    let mut times = Vec::new();
    for i in 0..=iterations {
        let t = Instant::now();
        let loss = net.train_loss(&frames, &labels, i as u64)?;
        let grads = loss.backward()?;
        optim.step(&grads)?;
        let _ = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        if i > 0 {
            times.push(t.elapsed().as_secs_f64());
        }
    }
    let train_step_s = median(times);
    Ok(BenchReport {
        device: format!("{:?}", dev.location()),
        size: [h, w],
        batch_size: b,
        parameters: counts.params,
        gflops: counts.flops as f64 / 1e9,
        inference_s,
        inference_fps: 1.0 / inference_s,
        train_step_s,
        train_images_per_s: b as f64 / train_step_s,
        iterations,
    })
}
