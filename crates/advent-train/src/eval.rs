//! Evaluation of a network on a split: one confusion matrix over every labelled frame of the
//! split (SPEC §5), plus one per weather condition where the data set names them.
//!
//! Every labelled frame is scored, whatever the LSM depth: a frame with fewer than D
//! predecessors gets the padded window a stream would give it (SPEC §1), so a plain model
//! and an LSM model of any depth are scored on exactly the same pixels (a sequence shorter
//! than the window is an error, or with `data.skip_bad` left out by name). Labels reach the
//! network only in oracle mode; label-free evaluation reads them after the forward pass,
//! for the confusion matrix alone.

use std::collections::btree_map::Entry;
use std::collections::BTreeMap;

use advent_data::batch::Batcher;
use advent_data::window::labelled_frames;
use advent_data::{Dataset, OnBadInput, Split, Warning};
use advent_metrics::{Absent, ConfusionMatrix, Report};
use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};

use crate::config::{Config, EvalLabels};
use crate::error::Result;
use crate::network::Network;
use crate::observer::Observer;

/// The scores of one split.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// The split.
    pub split: Split,
    /// What the regularizers saw.
    pub labels: EvalLabels,
    /// Frames scored.
    pub frames: usize,
    /// Over the whole split.
    pub overall: ConfusionMatrix,
    /// Per weather condition (sequences without one are under `"unknown"`).
    pub by_weather: BTreeMap<String, ConfusionMatrix>,
    /// Sequences left out (shorter than the LSM window, under `data.skip_bad`).
    pub skipped: Vec<Warning>,
}

/// An evaluation as written to a run folder and read by the report tools.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    /// `"val"` or `"test"`.
    pub split: String,
    /// `"label-free"` or `"oracle"`.
    pub labels: String,
    /// Frames scored.
    pub frames: usize,
    /// Scores over the split.
    pub overall: Report,
    /// Scores per weather condition.
    pub by_weather: BTreeMap<String, Report>,
    /// The confusion matrix, row-major (ground truth × prediction).
    pub confusion: Vec<u64>,
    /// Sequences left out and why (under `data.skip_bad`; absent when none was).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub skipped: Vec<String>,
}

impl Evaluation {
    /// The reports under `absent`.
    pub fn record(&self, absent: Absent) -> EvalRecord {
        EvalRecord {
            split: self.split.as_str().to_string(),
            labels: self.labels.as_str().to_string(),
            frames: self.frames,
            overall: self.overall.report(absent),
            by_weather: self.by_weather.iter().map(|(k, m)| (k.clone(), m.report(absent))).collect(),
            confusion: self.overall.counts().to_vec(),
            skipped: self.skipped.iter().map(|w| format!("{}: {}", w.path.display(), w.message)).collect(),
        }
    }
}

/// Scores `net` on `split` of `ds`. `labels` is what the unfolding sees (ignored by networks
/// without one). A sequence shorter than the network's LSM window is an error, or with
/// `data.skip_bad` left out and listed in [`Evaluation::skipped`].
pub fn evaluate(
    net: &Network,
    ds: &Dataset,
    cfg: &Config,
    split: Split,
    labels: EvalLabels,
    device: &Device,
    observer: &mut dyn Observer,
) -> Result<Evaluation> {
    let on_bad = if cfg.data.skip_bad { OnBadInput::Skip } else { OnBadInput::Error };
    let (segs, skipped) = labelled_frames(ds, split, cfg.lsm_depth(), on_bad)?;
    let batcher = Batcher::new(cfg.batch_config(), cfg.lsm_depth())?.padded();
    let c = net.num_classes();
    let mut overall = ConfusionMatrix::new(c)?;
    let mut by_weather: BTreeMap<String, ConfusionMatrix> = BTreeMap::new();
    let ignore = advent_data::IGNORE as u32;
    let mut done = 0;
    for chunk in segs.chunks(cfg.eval.batch_size) {
        let batch = batcher.batch(ds, chunk, None, device)?;
        let truth = (labels == EvalLabels::Oracle).then_some(&batch.labels);
        let keys: Vec<u64> = chunk.iter().map(|s| Network::frame_key(s.seq, s.t)).collect();
        let logits = net.eval_logits(&batch.frames, labels, truth, &keys)?;
        // (B, H, W)
        let pred = logits.argmax(1)?.to_dtype(DType::U32)?.to_device(&Device::Cpu)?;
        let (b, h, w) = pred.dims3()?;
        let pred = pred.flatten_all()?.to_vec1::<u32>()?;
        let gt = batch.labels.to_device(&Device::Cpu)?.flatten_all()?.to_vec1::<u32>()?;
        for (i, seg) in chunk.iter().enumerate().take(b) {
            let r = i * h * w..(i + 1) * h * w;
            overall.accumulate(&pred[r.clone()], &gt[r.clone()], ignore)?;
            let weather = ds.sequences[seg.seq].weather.clone().unwrap_or_else(|| "unknown".to_string());
            let m = match by_weather.entry(weather) {
                Entry::Occupied(e) => e.into_mut(),
                Entry::Vacant(e) => e.insert(ConfusionMatrix::new(c)?),
            };
            m.accumulate(&pred[r.clone()], &gt[r], ignore)?;
        }
        done += chunk.len();
        observer.eval_progress(split, done, segs.len());
    }
    Ok(Evaluation { split, labels, frames: segs.len(), overall, by_weather, skipped })
}
