//! The training loop and the run folder it fills (SPEC §7).
//!
//! A run folder holds `config.toml` (the merged config, written before the first step),
//! `checkpoint.safetensors` (see [`crate::checkpoint`]), `metrics.jsonl` (one [`EpochLog`]
//! a line), `curves.png` (those lines drawn, redrawn after every epoch) and, once training
//! ends, `eval-test.json` (and `eval-test-oracle.json` for URs).
//! `--resume` continues from the checkpoint: the loop position names the epoch and the batch
//! within it, every random choice is a pure function of (seed, epoch, step), so the resumed
//! run takes exactly the steps the uninterrupted one would have, and ends with its weights.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use advent_data::batch::Batcher;
use advent_data::window::segments;
use advent_data::{Dataset, OnBadInput, Split};
use advent_gsm::{Sampler, ShortBatch};
use advent_nn::optim::{split_decay, Adam, AdamConfig, LrSchedule};
use candle_core::{Device, Tensor};

use crate::checkpoint::{self, Geometry, LoopState};
use crate::config::{Config, DeviceKind, EvalLabels, OptimizerKind, ScheduleKind};
use crate::error::{Result, TrainError};
use crate::eval::{evaluate, EvalRecord};
use crate::network::{seed_of, Network, Stream};
use crate::observer::{EpochLog, Observer, StepReport};

/// The lock file of a run folder (see [`RunDir::lock`]).
pub const LOCK: &str = ".lock";

/// A run folder's exclusive lock, held while it lives: one training process a folder. The
/// operating system releases it when the process ends, however it ends (an advisory
/// `flock`), so a killed run never leaves its folder locked.
#[derive(Debug)]
pub struct RunLock {
    _file: std::fs::File,
}

/// The files of a run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    /// The folder.
    pub root: PathBuf,
}

impl RunDir {
    /// The run folder at `root`.
    pub fn new(root: impl Into<PathBuf>) -> Self {
        RunDir { root: root.into() }
    }
    /// `config.toml`.
    pub fn config(&self) -> PathBuf {
        self.root.join("config.toml")
    }
    /// `checkpoint.safetensors`.
    pub fn checkpoint(&self) -> PathBuf {
        self.root.join("checkpoint.safetensors")
    }
    /// `metrics.jsonl`.
    pub fn metrics(&self) -> PathBuf {
        self.root.join("metrics.jsonl")
    }
    /// `eval-SPLIT.json` or `eval-SPLIT-oracle.json`.
    pub fn eval(&self, split: Split, labels: EvalLabels) -> PathBuf {
        match labels {
            EvalLabels::LabelFree => self.root.join(format!("eval-{split}.json")),
            EvalLabels::Oracle => self.root.join(format!("eval-{split}-oracle.json")),
        }
    }

    /// Takes the folder's lock (creating the folder), writing this process's PID into it;
    /// [`TrainError::RunLocked`], naming the holder's PID, when another process has it.
    pub fn lock(&self) -> Result<RunLock> {
        use std::io::Write;
        std::fs::create_dir_all(&self.root).map_err(|e| TrainError::io(&self.root, e))?;
        let path = self.root.join(LOCK);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| TrainError::io(&path, e))?;
        match file.try_lock() {
            Ok(()) => {
                file.set_len(0).map_err(|e| TrainError::io(&path, e))?;
                write!(file, "{}", std::process::id()).map_err(|e| TrainError::io(&path, e))?;
                Ok(RunLock { _file: file })
            }
            Err(std::fs::TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(&path).unwrap_or_default().trim().to_string();
                let holder = if holder.is_empty() { "unknown".to_string() } else { holder };
                Err(TrainError::RunLocked { run: self.root.clone(), holder })
            }
            Err(std::fs::TryLockError::Error(e)) => Err(TrainError::io(&path, e)),
        }
    }

    /// Whether a new run can start here: the folder is missing (or unreadable: creating it
    /// will say why) or holds nothing but its lock file (a run killed before its config).
    pub fn is_fresh(&self) -> bool {
        std::fs::read_dir(&self.root).map_or(true, |d| d.flatten().all(|e| e.file_name() == LOCK))
    }

    /// The run's saved config.
    pub fn load_config(&self) -> Result<Config> {
        let p = self.config();
        if !p.is_file() {
            return Err(TrainError::checkpoint(&self.root, "is not a run folder (it has no config.toml)"));
        }
        Config::from_file(&p)
    }

    /// `class-weights.json`: SegNet's median-frequency class weights
    /// ([`crate::class_weights`]).
    pub fn class_weights(&self) -> PathBuf {
        self.root.join("class-weights.json")
    }

    /// `curves.png`: the run's training curves ([`crate::curves`]).
    pub fn curves(&self) -> PathBuf {
        self.root.join("curves.png")
    }

    /// The name of the run in a legend: its folder's name.
    pub fn name(&self) -> String {
        self.root.file_name().map_or_else(|| self.root.display().to_string(), |n| n.to_string_lossy().into_owned())
    }

    /// The legend names of several runs: each folder's [`RunDir::name`], or every run's
    /// whole path where two share a name (`a/quick`, `b/quick`).
    pub fn legend_names(runs: &[PathBuf]) -> Vec<String> {
        let names: Vec<String> = runs.iter().map(|r| RunDir::new(r).name()).collect();
        if (1..names.len()).any(|i| names[..i].contains(&names[i])) {
            return runs.iter().map(|r| r.display().to_string()).collect();
        }
        names
    }

    /// Redraws [`RunDir::curves`] from the epoch logs (atomically).
    pub fn write_curves(&self) -> Result<()> {
        let runs = [(self.name(), self.epoch_logs()?)];
        let header = format!("advent training curves of {}", self.root.display());
        let path = self.curves();
        let png = crate::curves::png(&runs, &header)
            .map_err(|e| TrainError::Output { path: path.clone(), message: e.to_string() })?;
        checkpoint::atomic_write(&path, &png)
    }

    /// The epoch logs written so far.
    pub fn epoch_logs(&self) -> Result<Vec<EpochLog>> {
        let p = self.metrics();
        let text = match std::fs::read_to_string(&p) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(TrainError::io(&p, e)),
        };
        text.lines()
            .filter(|l| !l.trim().is_empty())
            .enumerate()
            .map(|(i, l)| {
                serde_json::from_str(l)
                    .map_err(|e| TrainError::checkpoint(&p, format!("line {} is not an epoch log: {e}", i + 1)))
            })
            .collect()
    }
}

/// The device `kind` names.
pub fn device(kind: DeviceKind) -> Result<Device> {
    match kind {
        DeviceKind::Cpu => Ok(Device::Cpu),
        DeviceKind::Auto => Ok(Device::cuda_if_available(0)?),
        DeviceKind::Cuda => {
            Device::new_cuda(0).map_err(|e| TrainError::config("train.device", format!("no CUDA device: {e}")))
        }
    }
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// One line per epoch.
    pub epochs: Vec<EpochLog>,
    /// The final test evaluations (label-free first, then oracle for URs).
    pub evals: Vec<EvalRecord>,
}

/// Trains `cfg` into the run folder `run` (created; it must be new or empty unless
/// `resume`), then evaluates on the test split.
pub fn train(cfg: &Config, run: &Path, resume: bool, observer: &mut dyn Observer) -> Result<Outcome> {
    cfg.validate()?;
    let dir = RunDir::new(run);
    let _lock = dir.lock()?;
    for (path, bytes) in checkpoint::remove_stale_temporaries(&dir.root)? {
        observer.info(&format!(
            "removed {} ({:.1} MB), left by a writer that was killed",
            path.display(),
            bytes as f64 / 1e6
        ));
    }
    if let Some(init) = cfg.model.init.as_ref().filter(|p| !resume && !p.is_file()) {
        // Before the run folder is written, so that fixing the path needs no --resume.
        let message = "no such file".to_string();
        return Err(advent_models::pretrained::PretrainedError::Read { path: init.clone(), message }.into());
    }
    // The device too, so that a machine without the asked-for GPU leaves no run folder.
    let device = device(cfg.train.device)?;
    prepare(cfg, &dir, resume)?;
    let ds = crate::data::open(cfg, observer)?;
    let mut trainer = Trainer::new(cfg, &ds, &device)?;
    check_eval_splits(cfg, &ds, observer)?;
    if let Some(w) = &trainer.class_weights {
        let json = serde_json::to_string_pretty(w).expect("weights serialise") + "\n";
        checkpoint::atomic_write(&dir.class_weights(), json.as_bytes())?;
        observer.info(&format!(
            "median-frequency class weights of the training split in {}",
            dir.class_weights().display()
        ));
    }
    if resume && dir.checkpoint().is_file() {
        trainer.restore(&dir.checkpoint())?;
        observer.info(&format!(
            "resuming {} at epoch {}, batch {} (step {})",
            run.display(),
            trainer.state.epoch + 1,
            trainer.state.batch,
            trainer.state.step
        ));
    } else if let Some(init) = &cfg.model.init {
        let report = trainer.net.init_from(init)?;
        observer.info(&format!("model.init {}: {}", init.display(), report.summary()));
    }
    truncate_logs(&dir, trainer.state.epoch)?;
    trainer.run(&dir, observer)?;

    let mut evals = Vec::new();
    let mut modes = vec![EvalLabels::LabelFree];
    if trainer.net.has_unfolding() {
        modes.push(EvalLabels::Oracle);
    }
    for labels in modes {
        let ev = evaluate(&trainer.net, &ds, cfg, Split::Test, labels, &device, observer)?;
        let rec = ev.record(cfg.eval.absent);
        let json = serde_json::to_string_pretty(&rec).expect("records serialise");
        checkpoint::atomic_write(&dir.eval(Split::Test, labels), json.as_bytes())?;
        evals.push(rec);
    }
    Ok(Outcome { epochs: dir.epoch_logs()?, evals })
}

/// Checks, before the first step, the splits the run will evaluate on (val when it
/// validates and has one, test always) with the real LSM depth: a missing split or a
/// sequence too short for the window stops the run now, not after its last epoch.
fn check_eval_splits(cfg: &Config, ds: &Dataset, observer: &mut dyn Observer) -> Result<()> {
    let on_bad = if cfg.data.skip_bad { OnBadInput::Skip } else { OnBadInput::Error };
    let depth = cfg.lsm_depth();
    let mut splits = vec![Split::Test];
    if cfg.eval.every > 0 && ds.split(Split::Val).next().is_some() {
        splits.insert(0, Split::Val);
    }
    for split in splits {
        let (_, skipped) = advent_data::window::labelled_frames(ds, split, depth, on_bad)?;
        for w in skipped {
            observer.info(&format!("{split}: skipped {}: {}", w.path.display(), w.message));
        }
    }
    Ok(())
}

/// Checks the folder against `resume` and writes the config.
fn prepare(cfg: &Config, dir: &RunDir, resume: bool) -> Result<()> {
    if resume {
        let saved = dir.load_config()?;
        if let Some((key, requested, saved)) = cfg.computation_diff(&saved) {
            return Err(TrainError::ResumeMismatch { run: dir.root.clone(), key, requested, saved });
        }
    } else if !dir.is_fresh() {
        return Err(TrainError::checkpoint(
            &dir.root,
            "the run folder is not empty: pass --resume to continue it, or choose another --out",
        ));
    }
    std::fs::create_dir_all(&dir.root).map_err(|e| TrainError::io(&dir.root, e))?;
    checkpoint::atomic_write(&dir.config(), cfg.to_toml().as_bytes())
}

/// Drops log lines of epochs after the checkpoint's (they are redone).
fn truncate_logs(dir: &RunDir, completed: u64) -> Result<()> {
    let logs = dir.epoch_logs()?;
    if logs.iter().any(|l| l.epoch > completed) {
        let kept: String = logs
            .iter()
            .filter(|l| l.epoch <= completed)
            .map(|l| serde_json::to_string(l).expect("logs serialise") + "\n")
            .collect();
        checkpoint::atomic_write(&dir.metrics(), kept.as_bytes())?;
    }
    Ok(())
}

/// The loop's state between steps.
pub struct Trainer<'a> {
    cfg: &'a Config,
    ds: &'a Dataset,
    device: Device,
    /// The network being trained.
    pub net: Network,
    optim: Adam,
    sampler: Sampler,
    segments: Vec<advent_data::window::Segment>,
    batcher: Batcher,
    schedule: LrSchedule,
    /// Where the loop stands.
    pub state: LoopState,
    last_checkpoint: Option<PathBuf>,
    /// SegNet's median-frequency class weights, as the loss uses them.
    pub class_weights: Option<crate::class_weights::ClassWeights>,
}

impl<'a> Trainer<'a> {
    /// Builds the network, the optimiser and the sampler of `cfg` over the training split.
    pub fn new(cfg: &'a Config, ds: &'a Dataset, device: &Device) -> Result<Self> {
        let depth = cfg.lsm_depth();
        let on_bad = if cfg.data.skip_bad { OnBadInput::Skip } else { OnBadInput::Error };
        let (segments, _) = segments(ds, Split::Train, depth, on_bad)?;
        if cfg.train.batch_size > segments.len() {
            return Err(TrainError::config(
                "train.batch_size",
                format!("{} is larger than the {} training segments", cfg.train.batch_size, segments.len()),
            ));
        }
        let pairs = segments.iter().map(|s| (s.seq, s.t));
        let sampler = if cfg.gsm.enabled {
            Sampler::shuffled(pairs, cfg.train.batch_size, cfg.train.seed, ShortBatch::Drop)?
        } else {
            Sampler::sequential(pairs, cfg.train.batch_size, ShortBatch::Keep)?
        };
        // Sequential order keeps each sequence's short tail as its own batch (SPEC §2); a tail of
        // one segment cannot be trained on (BatchNorm's batch statistics need two values).
        if let Some(b) = sampler.epoch(0).iter().find(|b| b.len() < 2) {
            let seg = segments[b[0]];
            let seq = &ds.sequences[seg.seq];
            let n = segments.iter().filter(|s| s.seq == seg.seq).count();
            return Err(TrainError::config(
                "train.batch_size",
                format!(
                    "with gsm.enabled = false, sequence `{}` ({n} segments) ends in a batch of one segment at \
                     batch size {}, which BatchNorm cannot train on; choose a batch size that leaves no tail of 1",
                    seq.name, cfg.train.batch_size
                ),
            ));
        }
        let batcher = Batcher::new(cfg.batch_config(), depth)?;
        let mut net = Network::new(cfg, ds.classes.len(), device)?;
        let class_weights = match cfg.model.arch {
            crate::config::Arch::SegNet => {
                let w = crate::class_weights::of_training_split(ds)?;
                let t =
                    Tensor::from_vec(w.weight.iter().map(|&v| v as f32).collect::<Vec<_>>(), w.weight.len(), device)?;
                net.set_class_weights(Some(t));
                Some(w)
            }
            crate::config::Arch::DeepLabV3Plus
            | crate::config::Arch::BiSeNetV2
            | crate::config::Arch::AttaNet
            | crate::config::Arch::TopFormer
            | crate::config::Arch::SeaFormer
            | crate::config::Arch::BaSeg
            | crate::config::Arch::Hrda => None,
        };
        let groups = split_decay(net.vars.varmap(), cfg.train.weight_decay)?;
        let adam = match cfg.train.optimizer {
            OptimizerKind::Adam => AdamConfig::adam(cfg.train.lr),
            OptimizerKind::Adamw => AdamConfig::adamw(cfg.train.lr),
        };
        let optim = Adam::new(groups.to_vec(), adam)?;
        let total = cfg.train.epochs.checked_mul(sampler.batches_in_epoch() as u64).ok_or_else(|| {
            TrainError::config(
                "train.epochs",
                format!(
                    "{} epochs of {} batches overflow the step counter",
                    cfg.train.epochs,
                    sampler.batches_in_epoch()
                ),
            )
        })?;
        let schedule = match cfg.train.schedule {
            ScheduleKind::Constant => LrSchedule::Constant,
            ScheduleKind::Poly => LrSchedule::poly(total),
        };
        Ok(Trainer {
            cfg,
            ds,
            device: device.clone(),
            net,
            optim,
            sampler,
            segments,
            batcher,
            schedule,
            state: LoopState::default(),
            last_checkpoint: None,
            class_weights,
        })
    }

    /// Steps of the whole run.
    pub fn total_steps(&self) -> u64 {
        self.cfg.train.epochs * self.sampler.batches_in_epoch() as u64
    }

    /// The loop's shape: epochs and batches an epoch.
    pub fn geometry(&self) -> Geometry {
        Geometry { epochs: self.cfg.train.epochs, batches_per_epoch: self.sampler.batches_in_epoch() as u64 }
    }

    /// Continues from the checkpoint at `path`, which must have been written under this
    /// config's computation and loop geometry.
    pub fn restore(&mut self, path: &Path) -> Result<()> {
        let loaded = checkpoint::load(path, &self.device)?;
        checkpoint::check_config(path, &loaded, self.cfg)?;
        let now = self.geometry();
        loaded.geometry.unwrap_or(now).check(&now, &loaded.state, path)?;
        checkpoint::restore_vars(path, self.net.vars.varmap(), &loaded.model)?;
        self.optim.load_state(&loaded.optim).map_err(|e| TrainError::checkpoint(path, e.to_string()))?;
        self.state = loaded.state;
        self.last_checkpoint = Some(path.to_path_buf());
        Ok(())
    }

    /// Writes a checkpoint, unless a variable is no longer finite (then the previous
    /// checkpoint stays the last good one and the run stops).
    fn save(&mut self, dir: &RunDir) -> Result<()> {
        let vars: Vec<(String, Tensor)> = {
            let data =
                self.net.vars.varmap().data().lock().map_err(|_| TrainError::checkpoint(&dir.root, "lock poisoned"))?;
            data.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())).collect()
        };
        let mut bad: Vec<&String> = Vec::new();
        for (name, t) in &vars {
            let sum = t.to_dtype(candle_core::DType::F64)?.sum_all()?.to_scalar::<f64>()?;
            if !sum.is_finite() {
                bad.push(name);
            }
        }
        if let Some(name) = bad.into_iter().min() {
            return Err(TrainError::NonFiniteWeights {
                step: self.state.step,
                name: name.clone(),
                checkpoint: self.last_checkpoint.clone(),
            });
        }
        let p = dir.checkpoint();
        let geometry = self.geometry();
        checkpoint::save(&p, self.net.vars.varmap(), &self.optim, &self.state, &geometry, &self.cfg.to_toml())?;
        self.last_checkpoint = Some(p);
        Ok(())
    }

    /// Runs the remaining epochs, checkpointing and logging into `dir`.
    pub fn run(&mut self, dir: &RunDir, observer: &mut dyn Observer) -> Result<()> {
        let total = self.total_steps();
        let batches = self.sampler.batches_in_epoch() as u64;
        observer.train_start(self.state.step, total);
        let mut recent: std::collections::VecDeque<(Instant, usize)> = Default::default();
        while self.state.epoch < self.cfg.train.epochs {
            let e = self.state.epoch;
            let epoch_start = Instant::now();
            let seconds_before = self.state.seconds;
            let order: Vec<Vec<usize>> = self.sampler.remaining(e, self.state.batch as usize)?;
            let augment = seed_of(self.cfg.train.seed, Stream::Augment, e);
            let mut lr = self.optim.lr();
            let first = self.state.batch as usize;
            for (k, idx) in order.iter().enumerate() {
                let k = first + k;
                let segs: Vec<_> = idx.iter().map(|&i| self.segments[i]).collect();
                let batch = self.batcher.batch(self.ds, &segs, Some(augment), &self.device)?;
                lr = self.schedule.lr_at(self.cfg.train.lr, self.state.step);
                self.optim.set_lr(lr);
                let loss = self.net.train_loss(&batch.frames, &batch.labels, self.state.step)?;
                let value = loss.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
                if !value.is_finite() {
                    return Err(TrainError::NonFiniteLoss {
                        step: self.state.step,
                        epoch: e,
                        loss: value,
                        checkpoint: self.last_checkpoint.clone(),
                    });
                }
                let grads = loss.backward()?;
                self.optim.step(&grads)?;
                self.state.step += 1;
                self.state.batch = k as u64 + 1;
                self.state.loss_sum += value;
                self.state.seconds = seconds_before + epoch_start.elapsed().as_secs_f64();
                let now = Instant::now();
                recent.push_back((now, segs.len()));
                if recent.len() > 20 {
                    recent.pop_front();
                }
                let images_per_s = match (recent.front(), recent.len()) {
                    (Some((t0, _)), n) if n > 1 => {
                        let imgs: usize = recent.iter().skip(1).map(|r| r.1).sum();
                        imgs as f64 / now.duration_since(*t0).as_secs_f64().max(1e-9)
                    }
                    _ => 0.0,
                };
                observer.step(&StepReport {
                    epoch: e,
                    batch: self.state.batch,
                    batches,
                    step: self.state.step,
                    total_steps: total,
                    loss: value,
                    lr,
                    images_per_s,
                });
                let every = self.cfg.train.checkpoint_every;
                if every > 0 && self.state.step.is_multiple_of(every) && self.state.batch < batches {
                    self.save(dir)?;
                }
            }
            // The epoch is complete: validate, log, checkpoint.
            let mut log = EpochLog {
                epoch: e + 1,
                step: self.state.step,
                train_loss: self.state.loss_sum / batches.max(1) as f64,
                lr,
                seconds: 0.0,
                val_miou: None,
                val_labels: None,
                val_mpre: None,
                val_mrec: None,
                val_mf1: None,
                reg: self.net.reg_scalars()?,
            };
            let every = self.cfg.eval.every;
            let last = e + 1 == self.cfg.train.epochs;
            if every > 0 && ((e + 1).is_multiple_of(every) || last) && self.ds.split(Split::Val).next().is_some() {
                let ev = evaluate(
                    &self.net,
                    self.ds,
                    self.cfg,
                    Split::Val,
                    self.cfg.reg.eval_labels,
                    &self.device,
                    observer,
                )?;
                let r = ev.overall.report(self.cfg.eval.absent);
                log.val_labels = Some(self.cfg.reg.eval_labels.as_str().to_string());
                (log.val_miou, log.val_mpre, log.val_mrec, log.val_mf1) =
                    (Some(r.miou), Some(r.mpre), Some(r.mrec), Some(r.mf1));
            }
            log.seconds = seconds_before + epoch_start.elapsed().as_secs_f64();
            append_log(dir, &log)?;
            dir.write_curves()?;
            observer.epoch(&log);
            self.state = LoopState { epoch: e + 1, batch: 0, step: self.state.step, loss_sum: 0.0, seconds: 0.0 };
            self.save(dir)?;
        }
        Ok(())
    }
}

fn append_log(dir: &RunDir, log: &EpochLog) -> Result<()> {
    let p = dir.metrics();
    let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&p).map_err(|e| TrainError::io(&p, e))?;
    let line = serde_json::to_string(log).expect("logs serialise") + "\n";
    f.write_all(line.as_bytes()).and_then(|_| f.sync_all()).map_err(|e| TrainError::io(&p, e))
}
