//! Evaluation of a network on a split: one confusion matrix over every labelled frame of the
//! split (SPEC §5), plus one per weather condition where the data set names them.
//!
//! Every labelled frame is scored, whatever the LSM depth: a frame with fewer than D
//! predecessors gets the padded window a stream would give it (SPEC §1), so a plain model
//! and an LSM model of any depth are scored on exactly the same pixels (a sequence shorter
//! than the window is an error, or with `data.skip_bad` left out by name). Labels reach the
//! network only in oracle mode; label-free evaluation reads them after the forward pass,
//! for the confusion matrix alone.
//!
//! Beside the per-frame scores, the temporal consistency mVC_8 and mVC_16 of VSPW
//! ([`advent_metrics::Consistency`]) over the runs of consecutive labelled frames of each
//! sequence: a model whose prediction flickers where the scene does not scores lower. A data
//! set without 8 consecutive labelled frames (Cityscapes' sequences, one label a snippet)
//! gets no value, and says so.

use std::collections::btree_map::Entry;
use std::collections::BTreeMap;

use advent_data::batch::Batcher;
use advent_data::window::labelled_frames;
use advent_data::{Dataset, OnBadInput, Split, Warning};
use advent_metrics::{Absent, ConfusionMatrix, Consistency, Report};
use advent_nn::argmax::argmax_channels;
use candle_core::Device;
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
    /// mVC over [`WINDOWS`] frames, one accumulator a window length, every sequence a clip.
    pub consistency: Vec<Consistency>,
    /// The weather condition of each sequence index (the key of `by_weather`).
    pub weather_of: BTreeMap<usize, String>,
}

/// The window lengths of the temporal consistency mVC_k reported (VSPW's 8 and 16).
pub const WINDOWS: [usize; 2] = [8, 16];

/// Temporal consistency of a split or a condition: mVC_8 and mVC_16 in percent (`null`
/// where no sequence has that many consecutive labelled frames).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Temporal {
    /// mVC_8.
    #[serde(rename = "mVC8")]
    pub mvc8: Option<f64>,
    /// mVC_16.
    #[serde(rename = "mVC16")]
    pub mvc16: Option<f64>,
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
    /// Temporal consistency over the split (`None` in records written before it existed).
    #[serde(default)]
    pub temporal: Option<Temporal>,
    /// Temporal consistency per weather condition.
    #[serde(default)]
    pub temporal_by_weather: BTreeMap<String, Temporal>,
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
            temporal: Some(self.temporal(None)),
            temporal_by_weather: self.by_weather.keys().map(|k| (k.clone(), self.temporal(Some(k)))).collect(),
        }
    }

    /// mVC_8 and mVC_16 over every sequence, or over those of `weather`: the mean of the
    /// sequences' values.
    pub fn temporal(&self, weather: Option<&str>) -> Temporal {
        let value = |c: &Consistency| {
            let clips: Vec<f64> = c
                .clip_values()
                .into_iter()
                .filter(|(seq, _)| {
                    weather.is_none_or(|w| self.weather_of.get(&(*seq as usize)).map(String::as_str) == Some(w))
                })
                .map(|(_, v)| v)
                .collect();
            (!clips.is_empty()).then(|| clips.iter().sum::<f64>() / clips.len() as f64)
        };
        Temporal { mvc8: self.consistency.first().and_then(value), mvc16: self.consistency.get(1).and_then(value) }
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
    let mut consistency =
        WINDOWS.iter().map(|&k| Consistency::new(k, ignore)).collect::<std::result::Result<Vec<_>, _>>()?;
    let mut weather_of = BTreeMap::new();
    let mut done = 0;
    // No weight changes while scoring, so the convs keep what they derive from the weights.
    advent_nn::conv::with_frozen_weights(|| -> Result<()> {
        for chunk in segs.chunks(cfg.eval.batch_size) {
            let batch = batcher.batch(ds, chunk, None, device)?;
            let truth = (labels == EvalLabels::Oracle).then_some(&batch.labels);
            let keys: Vec<u64> = chunk.iter().map(|s| Network::frame_key(s.seq, s.t)).collect();
            let logits = net.eval_logits(&batch.frames, labels, truth, &keys)?;
            // (B, H, W)
            let pred = argmax_channels(&logits)?.to_device(&Device::Cpu)?;
            let (b, h, w) = pred.dims3()?;
            let pred = pred.flatten_all()?.to_vec1::<u32>()?;
            let gt = batch.labels.to_device(&Device::Cpu)?.flatten_all()?.to_vec1::<u32>()?;
            for (i, seg) in chunk.iter().enumerate().take(b) {
                let r = i * h * w..(i + 1) * h * w;
                overall.accumulate(&pred[r.clone()], &gt[r.clone()], ignore)?;
                for c in &mut consistency {
                    c.push(seg.seq as u64, seg.t as u64, &pred[r.clone()], &gt[r.clone()])?;
                }
                let weather = ds.sequences[seg.seq].weather.clone().unwrap_or_else(|| "unknown".to_string());
                weather_of.insert(seg.seq, weather.clone());
                let m = match by_weather.entry(weather) {
                    Entry::Occupied(e) => e.into_mut(),
                    Entry::Vacant(e) => e.insert(ConfusionMatrix::new(c)?),
                };
                m.accumulate(&pred[r.clone()], &gt[r], ignore)?;
            }
            done += chunk.len();
            observer.eval_progress(split, done, segs.len());
        }
        Ok(())
    })?;
    Ok(Evaluation { split, labels, frames: segs.len(), overall, by_weather, skipped, consistency, weather_of })
}
