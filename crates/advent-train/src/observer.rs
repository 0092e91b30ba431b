//! How long work reports progress without printing: the engine calls an [`Observer`] and
//! the front end (advent-cli's progress bar, a test's recorder) decides what to show.

use advent_data::Split;
use serde::{Deserialize, Serialize};

/// One line of a run's `metrics.jsonl`: an epoch's summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    /// 1-based epoch number.
    pub epoch: u64,
    /// Optimiser steps taken by the end of it.
    pub step: u64,
    /// Mean training loss over its batches.
    pub train_loss: f64,
    /// Learning rate of its last step.
    pub lr: f64,
    /// Wall-clock seconds it took (training and validation).
    pub seconds: f64,
    /// Validation mIoU in percent, when it was evaluated (`null` for an undefined mean), with
    /// the labels `reg.eval_labels` names (label-free unless the config says oracle).
    #[serde(rename = "val_mIoU", skip_serializing_if = "Option::is_none")]
    pub val_miou: Option<Option<f64>>,
    /// What the unfolding saw in that validation: `"label-free"` or `"oracle"`.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub val_labels: Option<String>,
    /// Validation mPre.
    #[serde(rename = "val_mPre", skip_serializing_if = "Option::is_none")]
    pub val_mpre: Option<Option<f64>>,
    /// Validation mRec.
    #[serde(rename = "val_mRec", skip_serializing_if = "Option::is_none")]
    pub val_mrec: Option<Option<f64>>,
    /// Validation mF1.
    #[serde(rename = "val_mF1", skip_serializing_if = "Option::is_none")]
    pub val_mf1: Option<Option<f64>>,
    /// `[α, γ, η]` of every unfolding layer at the end of the epoch (URs only).
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub reg: Vec<[f64; 3]>,
}

/// One optimiser step, as the progress display sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepReport {
    /// 0-based epoch.
    pub epoch: u64,
    /// Batches done in this epoch, this one included.
    pub batch: u64,
    /// Batches per epoch.
    pub batches: u64,
    /// Steps done in the run, this one included.
    pub step: u64,
    /// Steps of the whole run.
    pub total_steps: u64,
    /// This step's loss.
    pub loss: f64,
    /// Its learning rate.
    pub lr: f64,
    /// Training images per second over the recent steps.
    pub images_per_s: f64,
}

/// Receives progress; every method has a do-nothing default.
pub trait Observer {
    /// A line of information (data generated, run resumed, checkpoint written ...).
    fn info(&mut self, _message: &str) {}
    /// Weather-world generation: `done` of `total` frames.
    fn synth_progress(&mut self, _done: usize, _total: usize) {}
    /// Training starts (or resumes) at `step` of `total_steps`.
    fn train_start(&mut self, _step: u64, _total_steps: u64) {}
    /// After each optimiser step.
    fn step(&mut self, _report: &StepReport) {}
    /// After each epoch (the line also written to `metrics.jsonl`).
    fn epoch(&mut self, _log: &EpochLog) {}
    /// Evaluation of `split`: `done` of `total` frames.
    fn eval_progress(&mut self, _split: Split, _done: usize, _total: usize) {}
}

/// An observer that shows nothing.
#[derive(Debug, Default, Clone, Copy)]
pub struct Quiet;

impl Observer for Quiet {}
