//! The cost of a config's network, measured: parameters and GFLOPs (advent-models'
//! counting), inference frames per second (batch 1, evaluation mode, the whole output
//! including the unfolding, with the labels below standing in for a trained network's
//! predictions) and training images per second (forward, backward and
//! Adam step at `train.batch_size`), as medians over repeated runs on synthetic inputs. No
//! data set is read: the training step's labels are the built-in weather world's, rendered
//! on the fly, or uniformly random ([`BenchLabels`]); the first map also serves the timed
//! inference's unfolding as its labels. They matter only with the unfolding,
//! whose InfoNCE cost grows with the square of the anchors an image has (at most M for each
//! class present). [`compare`] times two configs in one process, alternating their runs, for
//! the cost of one change on a machine whose load drifts.

use std::time::Instant;

use advent_data::world::{RenderConfig, Scene};
use advent_nn::conv::with_frozen_weights;
use advent_nn::optim::{split_decay, Adam, AdamConfig};
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::{Config, EvalLabels};
use crate::error::Result;
use crate::network::Network;
use crate::predict::class_set;
use crate::train::device;

/// The labels of the timed training step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BenchLabels {
    /// Label maps of the built-in weather world at the config's size (frame 0 of scenes
    /// 0, 1, …, ClearNoon): what training on it sees, about 15 classes a frame. Tags the
    /// config's class set does not have are ignored.
    #[default]
    World,
    /// A uniformly random class at every pixel: every class in every image, so the most
    /// anchors the unfolding can have (the worst case).
    Random,
}

keywords!(BenchLabels {
    World => "world",
    Random => "random",
});

/// The labels (B, H, W) u32 for `labels` and the mean number of classes present an image.
fn bench_labels(
    labels: BenchLabels,
    b: usize,
    classes: usize,
    [h, w]: [usize; 2],
    dev: &Device,
) -> Result<(Tensor, f64)> {
    let host: Vec<u32> = match labels {
        BenchLabels::Random => {
            let t = (Tensor::rand(0f32, classes as f32, (b, h, w), dev)?.floor()?).to_dtype(DType::U32)?;
            t.clamp(0u32, classes as u32 - 1)?.flatten_all()?.to_vec1()?
        }
        BenchLabels::World => {
            let render = RenderConfig { height: h as u32, width: w as u32, ..RenderConfig::default() };
            let weather = advent_data::weather::preset("ClearNoon")
                .ok_or_else(|| candle_core::Error::Msg("bench: the ClearNoon weather preset is missing".into()))?;
            let frames: Vec<_> =
                (0..b as u64).map(|i| Scene::generate(0, i, 1, render.fps).render(0, &weather, &render, i)).collect();
            let tag = |t: u8| if (t as usize) < classes { t as u32 } else { advent_data::IGNORE as u32 };
            frames.iter().flat_map(|f| f.label.iter().map(|&t| tag(t))).collect()
        }
    };
    let present: usize = host
        .chunks(h * w)
        .map(|img| {
            let mut seen = vec![false; classes];
            img.iter().filter(|&&y| (y as usize) < classes).for_each(|&y| seen[y as usize] = true);
            seen.iter().filter(|&&s| s).count()
        })
        .sum();
    Ok((Tensor::from_vec(host, (b, h, w), dev)?, present as f64 / b.max(1) as f64))
}

/// What `advent-cli bench` prints and writes as JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// The device, in candle's words.
    pub device: String,
    /// On a CPU, the vector extension our kernels ran at (`portable`, `avx2`, `avx512`: the
    /// best the machine has, or the one `ADVENT_SIMD` forced; `native` off x86, pulp's pick;
    /// gemm's products pick their own); none on a GPU. Absent from reports written before it
    /// was recorded.
    #[serde(default)]
    pub simd: Option<String>,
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
    /// The training step's labels.
    pub labels: BenchLabels,
    /// Mean number of classes present in an image of those labels.
    pub classes_per_image: f64,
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

/// One config's network, optimiser and inputs, set up for timing.
struct Timed {
    net: Network,
    optim: Adam,
    /// A batch-1 window for inference and a training batch, (N, 3, H, W) per frame.
    one: Vec<Tensor>,
    frames: Vec<Tensor>,
    labels: Tensor,
    classes_per_image: f64,
    label_kind: BenchLabels,
    device: String,
    simd: Option<String>,
    size: [usize; 2],
    batch_size: usize,
    parameters: u64,
    gflops: f64,
    step: u64,
}

impl Timed {
    fn new(cfg: &Config, label_kind: BenchLabels) -> Result<Self> {
        let dev = device(cfg.train.device)?;
        let classes = class_set(cfg).len();
        let net = Network::new(cfg, classes, &dev)?;
        let [h, w] = cfg.data.size;
        let counts = net.model.counts((h, w));
        let depth = cfg.lsm_depth();
        let b = cfg.train.batch_size;
        let window = |n: usize| -> Result<Vec<Tensor>> {
            (0..=depth).map(|_| Ok(Tensor::randn(0f32, 1.0, (n, 3, h, w), &dev)?)).collect()
        };
        let (labels, classes_per_image) = bench_labels(label_kind, b, classes, [h, w], &dev)?;
        let groups = split_decay(net.vars.varmap(), cfg.train.weight_decay)?;
        let optim = Adam::new(groups.to_vec(), AdamConfig::adam(cfg.train.lr))?;
        Ok(Self {
            optim,
            one: window(1)?,
            frames: window(b)?,
            labels,
            classes_per_image,
            label_kind,
            device: format!("{:?}", dev.location()),
            simd: dev.is_cpu().then(|| advent_nn::simd::current_name().to_string()),
            size: [h, w],
            batch_size: b,
            parameters: counts.params,
            gflops: counts.flops as f64 / 1e9,
            net,
            step: 0,
        })
    }

    /// Seconds of one batch-1 inference, to the predicted classes on the host. The callers
    /// run the warm-up and the timed calls in one [`with_frozen_weights`] scope, as
    /// `predict` runs a sequence, so the weights' transforms are made in the warm-up.
    ///
    /// An unfolding is handed the first training label map as its labels ŷ (the oracle path:
    /// the same computation with ŷ given): predicting, it sees `argmax x⁽⁰⁾`, which for the
    /// untrained network timed here is a handful of classes, where a trained one predicts
    /// about as many as the frame has, and the InfoNCE term's cost grows with the square of
    /// the classes present. So the time is that of a network that predicts the labels.
    fn infer(&self) -> Result<f64> {
        let t = Instant::now();
        let y = if self.net.has_unfolding() {
            let truth = self.labels.narrow(0, 0, 1)?;
            self.net.eval_logits(&self.one, EvalLabels::Oracle, Some(&truth), &[0])?
        } else {
            self.net.eval_logits(&self.one, EvalLabels::LabelFree, None, &[0])?
        };
        let _ = advent_nn::argmax::argmax_channels(&y)?.to_device(&candle_core::Device::Cpu)?;
        Ok(t.elapsed().as_secs_f64())
    }

    /// Seconds of one training step: forward, backward, Adam, the loss read back.
    fn train(&mut self) -> Result<f64> {
        let t = Instant::now();
        let loss = self.net.train_loss(&self.frames, &self.labels, self.step)?;
        let grads = loss.backward()?;
        self.optim.step(&grads)?;
        let _ = loss.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        self.step += 1;
        Ok(t.elapsed().as_secs_f64())
    }

    /// The report from the timed runs (warm-ups already left out).
    fn report(&self, inference: Vec<f64>, train: Vec<f64>) -> BenchReport {
        let iterations = train.len();
        let (inference_s, train_step_s) = (median(inference), median(train));
        BenchReport {
            device: self.device.clone(),
            simd: self.simd.clone(),
            size: self.size,
            batch_size: self.batch_size,
            parameters: self.parameters,
            gflops: self.gflops,
            inference_s,
            inference_fps: 1.0 / inference_s,
            labels: self.label_kind,
            classes_per_image: self.classes_per_image,
            train_step_s,
            train_images_per_s: self.batch_size as f64 / train_step_s,
            iterations,
        }
    }
}

/// Measures `cfg`'s network with `iterations` timed runs (after one warm-up) of each, the
/// training step on `labels`.
pub fn bench(cfg: &Config, iterations: usize, labels: BenchLabels) -> Result<BenchReport> {
    check_iterations(iterations)?;
    let mut t = Timed::new(cfg, labels)?;
    let inference = with_frozen_weights(|| (0..=iterations).map(|_| t.infer()).collect::<Result<Vec<_>>>())?;
    let train = (0..=iterations).map(|_| t.train()).collect::<Result<Vec<_>>>()?;
    Ok(t.report(inference[1..].to_vec(), train[1..].to_vec()))
}

/// `run` on `a` and on `b`, one warm-up pair and then `iterations` timed pairs, which of the
/// two goes first alternating so that neither always follows the other; the times of `a` and
/// of `b`.
fn alternate(
    a: &mut Timed,
    b: &mut Timed,
    iterations: usize,
    run: impl Fn(&mut Timed) -> Result<f64>,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let (mut ta, mut tb) = (Vec::new(), Vec::new());
    for i in 0..=iterations {
        let (x, y) = if i % 2 == 0 {
            let x = run(a)?;
            (x, run(b)?)
        } else {
            let y = run(b)?;
            (run(a)?, y)
        };
        if i > 0 {
            ta.push(x);
            tb.push(y);
        }
    }
    Ok((ta, tb))
}

/// Two configs measured side by side ([`compare`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// The first config's report.
    pub base: BenchReport,
    /// The second config's report.
    pub other: BenchReport,
    /// The median over the alternated pairs of `other / base` inference time.
    pub inference_ratio: f64,
    /// The median over the alternated pairs of `other / base` training-step time.
    pub train_step_ratio: f64,
    /// The smallest and largest pair ratio of the inference times: how far a single pair can
    /// be off on this machine now.
    pub inference_ratio_range: [f64; 2],
    /// The same for the training steps.
    pub train_step_ratio_range: [f64; 2],
}

/// The ratios `y_i / x_i` of alternated pairs: their median and their smallest and largest.
fn pair_ratios(x: &[f64], y: &[f64]) -> (f64, [f64; 2]) {
    let r: Vec<f64> = x.iter().zip(y).map(|(x, y)| y / x).collect();
    let lo = r.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = r.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (median(r), [lo, hi])
}

/// Measures two configs in one process, their runs alternated (base then other, other then
/// base, …), each pair of runs giving a ratio: on a shared machine a change of load during the measurement
/// then falls on both alike, and the median ratio is steadier than the ratio of two
/// medians taken minutes apart. One warm-up run each, then `iterations` pairs of each kind.
pub fn compare(base: &Config, other: &Config, iterations: usize, labels: BenchLabels) -> Result<Comparison> {
    check_iterations(iterations)?;
    let mut a = Timed::new(base, labels)?;
    let mut b = Timed::new(other, labels)?;
    let (ia, ib) = with_frozen_weights(|| alternate(&mut a, &mut b, iterations, |t| t.infer()))?;
    let (ta, tb) = alternate(&mut a, &mut b, iterations, Timed::train)?;
    let (inference_ratio, inference_ratio_range) = pair_ratios(&ia, &ib);
    let (train_step_ratio, train_step_ratio_range) = pair_ratios(&ta, &tb);
    Ok(Comparison {
        inference_ratio,
        train_step_ratio,
        inference_ratio_range,
        train_step_ratio_range,
        base: a.report(ia, ta),
        other: b.report(ib, tb),
    })
}

/// The most timed repetitions a benchmark takes.
pub const MAX_ITERATIONS: usize = 1000;

fn check_iterations(iterations: usize) -> Result<()> {
    if !(1..=MAX_ITERATIONS).contains(&iterations) {
        return Err(crate::TrainError::config(
            "--iterations",
            format!("{iterations} is out of range: 1 ≤ iterations ≤ {MAX_ITERATIONS} (a median needs one run)"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{bench_labels, pair_ratios, BenchLabels};
    use candle_core::Device;

    /// By hand: pairs (2, 3), (4, 4), (1, 3), (5, 4) give ratios 1.5, 1, 3, 0.8, whose median
    /// (the upper middle of four, as [`super::median`] takes it) is 1.5, smallest 0.8, largest 3.
    #[test]
    fn pair_ratios_by_hand() {
        let (m, [lo, hi]) = pair_ratios(&[2.0, 4.0, 1.0, 5.0], &[3.0, 4.0, 3.0, 4.0]);
        assert_eq!((m, lo, hi), (1.5, 0.8, 3.0));
        assert_eq!(pair_ratios(&[2.0], &[1.0]), (0.5, [0.5, 0.5]));
    }

    /// Random labels hit every class of an image this large; the weather world's frames have
    /// fewer, every label is a class or ignored, and both kinds parse from their names.
    #[test]
    fn labels_and_their_classes() {
        let (t, k) = bench_labels(BenchLabels::Random, 2, 23, [32, 64], &Device::Cpu).unwrap();
        assert_eq!((t.dims(), k), (&[2usize, 32, 64][..], 23.0));
        let (t, k) = bench_labels(BenchLabels::World, 3, 23, [128, 256], &Device::Cpu).unwrap();
        assert!((5.0..23.0).contains(&k), "{k} classes an image");
        let host = t.flatten_all().unwrap().to_vec1::<u32>().unwrap();
        assert!(host.iter().all(|&y| y < 23 || y == advent_data::IGNORE as u32));
        assert_eq!("random".parse::<BenchLabels>(), Ok(BenchLabels::Random));
        assert!("all".parse::<BenchLabels>().unwrap_err().contains("world"));
    }
}
