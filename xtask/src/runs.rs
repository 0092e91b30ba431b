//! The grid's runs: one run folder per (row, seed), what state each is in (new, to resume,
//! finished, or refused because its saved config differs from what the grid asks), and
//! running them through the `advent-cli` binary, several at a time, with progress lines.
//!
//! Runs are identified by their merged config, so rows that two tables share (the base is
//! Depth-3, CE, GSM on and URs (2) at once) are one run folder, trained once. A folder is
//! named after the keys where its config differs from the base (`advent` for the base
//! itself): `lsm.depth-1/seed-0`.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use advent_data::Split;
use advent_train::config::{Config, ScheduleKind};
use advent_train::{EvalLabels, RunDir};
use anyhow::{bail, Context, Result};

use crate::grid::GridPreset;

/// One training run of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Run {
    /// The folder name of its config (`advent`, `lsm.depth-1`, ...).
    pub slug: String,
    /// Its seed (`train.seed`).
    pub seed: u64,
    /// Its run folder.
    pub dir: PathBuf,
    /// The `advent-cli` preset it starts from.
    pub preset: &'static str,
    /// Its `--set` overrides, in order (base, user, row, seed).
    pub sets: Vec<String>,
    /// The merged config they give.
    pub config: Config,
}

/// Where a run stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Nothing there yet.
    New,
    /// Started (or finished with fewer epochs than asked): continue it with `--resume`.
    Resume,
    /// Trained and evaluated: never trained again.
    Finished,
}

/// The `--set` overrides of one run, in the order they apply over `preset`'s advent-cli
/// preset: the grid's base, the user's `user`, the row's `row`, then `train.seed=seed`.
pub fn sets_for(preset: GridPreset, user: &[String], row: &[&str], seed: u64) -> Vec<String> {
    let mut sets = preset.base_sets();
    sets.extend(user.iter().cloned());
    sets.extend(row.iter().map(|s| s.to_string()));
    sets.push(format!("train.seed={seed}"));
    sets
}

/// Builds the run of `row` and `seed` under `runs`, named by its difference from `base`.
pub fn run(preset: GridPreset, user: &[String], row: &[&str], seed: u64, base: &Config, runs: &Path) -> Result<Run> {
    let sets = sets_for(preset, user, row, seed);
    let config = Config::load(Some(preset.cli_preset()), None, &sets)
        .with_context(|| format!("the grid's config {}", row.join(" ")))?;
    let slug = slug(&config, base);
    Ok(Run {
        dir: runs.join(&slug).join(format!("seed-{seed}")),
        slug,
        seed,
        preset: preset.cli_preset().name(),
        sets,
        config,
    })
}

/// The folder name of `cfg`: its keys that differ from `base` (the seed aside) as
/// `key-value`, joined by `_`; `advent` when there are none.
pub fn slug(cfg: &Config, base: &Config) -> String {
    let (a, b) = (cfg.flatten(), base.flatten());
    let parts: Vec<String> = a
        .iter()
        .filter(|(k, v)| k.as_str() != "train.seed" && b.get(*k) != Some(v))
        .map(|(k, v)| {
            let v = match v {
                toml::Value::String(s) => s.clone(),
                other => other.to_string(),
            };
            let v: String = v.chars().map(|c| if c.is_ascii_alphanumeric() || c == '.' { c } else { '-' }).collect();
            format!("{k}-{}", v.trim_matches('-'))
        })
        .collect();
    if parts.is_empty() {
        "advent".to_string()
    } else {
        parts.join("_")
    }
}

/// Keeps the first of runs with the same folder (rows shared between tables).
pub fn dedup(runs: Vec<Run>) -> Vec<Run> {
    let mut seen = std::collections::BTreeSet::new();
    runs.into_iter().filter(|r| seen.insert(r.dir.clone())).collect()
}

/// The state of `run`'s folder, or an error naming the key when the folder holds a run of
/// another config.
pub fn status(run: &Run) -> Result<Status> {
    let dir = RunDir::new(&run.dir);
    if !dir.config().is_file() {
        if !dir.is_fresh() {
            bail!(
                "{}: not empty and not a run folder (no config.toml); remove it or choose another --out",
                run.dir.display()
            );
        }
        return Ok(Status::New);
    }
    let saved = dir.load_config()?;
    if let Some((key, want, had)) = run.config.computation_diff(&saved) {
        bail!(
            "{}: this run folder was trained with {key} = {had}, but the grid now asks {key} = {want}; \
             remove the folder or choose another --out",
            run.dir.display()
        );
    }
    let done = dir.epoch_logs()?.last().map_or(0, |l| l.epoch);
    let want = run.config.train.epochs;
    if done > want || (saved.train.schedule != ScheduleKind::Constant && saved.train.epochs != want) {
        bail!(
            "{}: this run folder was trained for {} epochs (train.epochs = {}), but the grid now asks train.epochs = {want}; \
             remove the folder or choose another --out",
            run.dir.display(),
            done,
            saved.train.epochs
        );
    }
    let evaluated = dir.eval(Split::Test, EvalLabels::LabelFree).is_file()
        && (run.config.reg.kind != advent_train::RegKind::Urs || dir.eval(Split::Test, EvalLabels::Oracle).is_file());
    Ok(if done == want && evaluated { Status::Finished } else { Status::Resume })
}

/// The runs of `runs` that still need training, with their status; every folder is
/// checked first, so a refused one stops the grid before any work.
pub fn plan(runs: &[Run]) -> Result<Vec<(Run, Status)>> {
    let statuses: Vec<Status> = runs.iter().map(status).collect::<Result<_>>()?;
    Ok(runs.iter().cloned().zip(statuses).filter(|(_, s)| *s != Status::Finished).collect())
}

/// A shell word: as it is when it is plain, else in single quotes.
pub fn shell_quote(s: &str) -> String {
    if !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:,@+".contains(c)) {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

/// The `advent-cli train` arguments of `run` (start, or resume when `resume`).
pub fn train_args(run: &Run, resume: Resume) -> Vec<String> {
    let mut args = vec!["train".to_string(), "--preset".to_string(), run.preset.to_string()];
    for s in &run.sets {
        args.push("--set".to_string());
        args.push(s.clone());
    }
    args.push("--out".to_string());
    args.push(run.dir.display().to_string());
    match resume {
        Resume::No => {}
        Resume::Yes => args.push("--resume".to_string()),
        Resume::IfStarted => args.push("--resume-or-start".to_string()),
    }
    args
}

/// How a training command treats an existing run folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resume {
    /// Start a new run (the folder must be empty).
    No,
    /// Continue the run in the folder.
    Yes,
    /// Continue it if the folder holds one, else start (what a scheduler's retried line needs).
    IfStarted,
}

/// One command line of `runs`' shell form: the binary `bin`, then the words quoted.
pub fn command_line(bin: &str, args: &[String]) -> String {
    let mut words = vec![shell_quote(bin)];
    words.extend(args.iter().map(|a| shell_quote(a)));
    words.join(" ")
}

/// The `advent-cli data synth` arguments that generate the weather world of `cfg`, or
/// `None` when it names another data set.
pub fn synth_args(cfg: &Config) -> Option<Vec<String>> {
    if cfg.data.kind != advent_train::config::DataKind::WeatherWorld {
        return None;
    }
    let s = cfg.synth_config();
    Some(vec![
        "data".into(),
        "synth".into(),
        "--out".into(),
        cfg.data.root.display().to_string(),
        "--sequences".into(),
        s.sequences.to_string(),
        "--frames".into(),
        s.frames.to_string(),
        "--size".into(),
        format!("{}x{}", s.height, s.width),
        "--seed".into(),
        s.seed.to_string(),
    ])
}

/// Runs `advent-cli` with `args`, its output appended to `log`; `on_line` sees every line
/// of its standard error as it comes. An error names the command and the log.
pub fn run_cli(bin: &Path, args: &[String], threads: usize, log: &Path, on_line: &mut dyn FnMut(&str)) -> Result<()> {
    if let Some(parent) = log.parent() {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("opening {}", log.display()))?;
    writeln!(file, "$ {}", command_line(&bin.display().to_string(), args))?;
    let stdout = file.try_clone()?;
    let mut cmd = Command::new(bin);
    cmd.args(args).stdin(Stdio::null()).stdout(Stdio::from(stdout)).stderr(Stdio::piped());
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        cmd.env("RAYON_NUM_THREADS", threads.to_string());
    }
    let mut child = cmd.spawn().with_context(|| format!("starting {}", bin.display()))?;
    let stderr = child.stderr.take().expect("stderr is piped");
    for line in BufReader::new(stderr).lines() {
        let line = line?;
        writeln!(file, "{line}")?;
        on_line(&line);
    }
    let status = child.wait()?;
    if !status.success() {
        bail!("`{}` failed ({status}); its output is in {}", command_line("advent-cli", args), log.display());
    }
    Ok(())
}

/// Where one run's training stands, read from `advent-cli train`'s progress lines.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Position {
    /// Steps done and the run's total.
    pub step: u64,
    /// Steps of the whole run.
    pub total: u64,
    /// Epochs done.
    pub epoch: u64,
}

impl Position {
    /// Updates from one line of `advent-cli train`'s plain progress output.
    pub fn update(&mut self, line: &str) {
        // "training: 630 steps, starting at step 140"
        if let Some(rest) = line.strip_prefix("training: ") {
            let mut words = rest.split_whitespace();
            if let Some(total) = words.next().and_then(|w| w.parse().ok()) {
                self.total = total;
            }
            if let Some(step) = rest.rsplit(' ').next().and_then(|w| w.parse().ok()) {
                self.step = step;
            }
        // "step 140/630 epoch 2 batch 70/70 ..."
        } else if let Some(rest) = line.strip_prefix("step ") {
            if let Some((a, b)) = rest.split_whitespace().next().and_then(|w| w.split_once('/')) {
                if let (Ok(a), Ok(b)) = (a.parse(), b.parse()) {
                    self.step = a;
                    self.total = b;
                }
            }
        // "epoch 2 done: train loss ..."
        } else if let Some(rest) = line.strip_prefix("epoch ") {
            if let Some(n) = rest.split_once(" done").and_then(|(n, _)| n.parse().ok()) {
                self.epoch = n;
            }
        }
    }
}

/// Runs `todo` (with their statuses), `jobs` at a time, through the binary `bin`, printing
/// a progress line on every epoch and every 30 s: which run of how many, its epoch and
/// step, its ETA and the grid's. Returns when all have finished, or at the first failure
/// (the others finish their current run first).
pub fn execute(bin: &Path, todo: &[(Run, Status)], jobs: usize, log_name: &str) -> Result<()> {
    let total = todo.len();
    if total == 0 {
        return Ok(());
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let jobs = jobs.clamp(1, total);
    let threads = (cores / jobs).max(1);
    let start = Instant::now();
    let next = Mutex::new(0usize);
    let done = Mutex::new(0usize);
    let failed: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    let print = Mutex::new(());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| loop {
                if failed.lock().unwrap().is_some() {
                    return;
                }
                let i = {
                    let mut n = next.lock().unwrap();
                    if *n == total {
                        return;
                    }
                    *n += 1;
                    *n - 1
                };
                let (run, status) = &todo[i];
                let name = format!("{} seed {}", run.slug, run.seed);
                let resume = if *status == Status::Resume { Resume::Yes } else { Resume::No };
                let run_start = Instant::now();
                let mut pos = Position::default();
                let mut last = Instant::now();
                let epochs = run.config.train.epochs;
                let mut on_line = |line: &str| {
                    let epoch_before = pos.epoch;
                    pos.update(line);
                    // advent-cli reports steps every 10 s; an epoch's end is news too.
                    if pos.total > 0 {
                        pos.step = pos.step.max(pos.epoch * pos.total / epochs.max(1));
                    }
                    if pos.epoch != epoch_before || last.elapsed() >= Duration::from_secs(30) {
                        last = Instant::now();
                        let finished = *done.lock().unwrap();
                        let _g = print.lock().unwrap();
                        eprintln!(
                            "[{}/{total}] {name}: epoch {}/{}, step {}/{}, run ETA {}; grid ETA {}",
                            i + 1,
                            pos.epoch,
                            epochs,
                            pos.step,
                            pos.total,
                            eta(run_start.elapsed(), pos.step, pos.total),
                            grid_eta(
                                start.elapsed(),
                                finished,
                                total,
                                jobs.min(total - finished) as f64 * pos.step as f64 / pos.total.max(1) as f64
                            ),
                        );
                    }
                };
                {
                    let _g = print.lock().unwrap();
                    let what = if resume == Resume::Yes { "resuming" } else { "starting" };
                    eprintln!("[{}/{total}] {what} {name} in {} ({threads} threads)", i + 1, run.dir.display());
                }
                let log = run
                    .dir
                    .parent()
                    .expect("a run folder has a parent")
                    .join(format!("seed-{}.{log_name}.log", run.seed));
                let result = run_cli(bin, &train_args(run, resume), threads, &log, &mut on_line);
                let mut d = done.lock().unwrap();
                *d += 1;
                let _g = print.lock().unwrap();
                match result {
                    Ok(()) => eprintln!(
                        "[{}/{total}] finished {name} in {} ({} of {total} done, {} elapsed)",
                        i + 1,
                        hms(run_start.elapsed()),
                        *d,
                        hms(start.elapsed())
                    ),
                    Err(e) => {
                        eprintln!("[{}/{total}] FAILED {name}: {e:#}", i + 1);
                        failed.lock().unwrap().get_or_insert(e);
                    }
                }
            });
        }
    });
    match failed.into_inner().unwrap() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// The time left of a run `step` of `total` steps into `elapsed`.
fn eta(elapsed: Duration, step: u64, total: u64) -> String {
    if step == 0 || total == 0 {
        return "?".to_string();
    }
    hms(elapsed.mul_f64((total.saturating_sub(step)) as f64 / step as f64))
}

/// The grid's time left, assuming its runs cost alike: `finished` of `total` done and the
/// running ones `frac` runs' worth through (this run's progress times the runs under way),
/// `elapsed` since the grid started.
fn grid_eta(elapsed: Duration, finished: usize, total: usize, frac: f64) -> String {
    let done = finished as f64 + frac;
    if done <= 0.0 {
        return "?".to_string();
    }
    format!("~{}", hms(elapsed.mul_f64((total as f64 - done).max(0.0) / done)))
}

/// `1h 02m 03s`, `2m 03s` or `3s`.
pub fn hms(d: Duration) -> String {
    let s = d.as_secs();
    match (s / 3600, (s / 60) % 60, s % 60) {
        (0, 0, s) => format!("{s}s"),
        (0, m, s) => format!("{m}m {s:02}s"),
        (h, m, s) => format!("{h}h {m:02}m {s:02}s"),
    }
}
