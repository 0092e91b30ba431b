//! `advent-cli train | eval | predict | bench | config`: argument parsing, progress and the
//! printed tables over advent-train, which does the work.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use advent_data::Split;
use advent_metrics::table::{class_rows, per_class, summary, SummaryRow};
use advent_metrics::Format;
use advent_train::config::{Config, Preset};
use advent_train::predict::class_set;
use advent_train::{EpochLog, EvalLabels, EvalRecord, Observer, RunDir, StepReport};
use anyhow::{bail, Context, Result};

use crate::progress::Progress;

/// Where a config comes from: a preset, a file over a preset, and `--set` overrides.
#[derive(clap::Args, Debug, Clone)]
pub struct ConfigArgs {
    /// A TOML config file, merged over the preset (`--preset`, default `quick`).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The built-in starting point: smoke (seconds), quick (the default, 6 to 12 minutes
    /// on two cores), paper (the paper's setting, a GPU job).
    #[arg(long, value_name = "P", value_parser = ["smoke", "quick", "paper"])]
    pub preset: Option<String>,
    /// Override one key, e.g. `--set lsm.depth=2 --set reg.kind=urs` (repeatable; applied
    /// after the file, in order).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

impl ConfigArgs {
    fn preset(&self) -> Result<Option<Preset>> {
        Ok(self.preset.as_deref().map(str::parse).transpose()?)
    }

    fn load(&self) -> Result<Config> {
        Ok(Config::load(self.preset()?, self.config.as_deref(), &self.sets)?)
    }

    fn given(&self) -> bool {
        self.config.is_some() || self.preset.is_some()
    }

    /// The name a run folder gets by default: the config file's stem or the preset.
    fn run_name(&self) -> String {
        match (&self.config, &self.preset) {
            (Some(f), _) => f.file_stem().map_or("run".into(), |s| s.to_string_lossy().into_owned()),
            (None, Some(p)) => p.clone(),
            (None, None) => "quick".into(),
        }
    }
}

/// `advent-cli train`.
#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// The run folder (default `runs/<preset or config name>`).
    #[arg(long, value_name = "RUN_DIR")]
    out: Option<PathBuf>,
    /// Continue the run in `--out` from its last checkpoint. Without --config/--preset the
    /// run's own saved config is used (with any --set over it).
    #[arg(long)]
    resume: bool,
    /// Resume when `--out` holds a run (a `config.toml`), start one when it is missing or
    /// empty: a command line that a scheduler can run again after a kill or a preemption
    /// (what `cargo xtask ablate --print-commands` prints).
    #[arg(long, conflicts_with = "resume")]
    resume_or_start: bool,
}

/// `advent-cli eval`.
#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// The run folder.
    #[arg(long, value_name = "RUN_DIR")]
    run: PathBuf,
    /// Which split to score.
    #[arg(long, default_value = "test", value_parser = ["val", "test"])]
    split: String,
    /// What the unfolded regularizers see: `label-free` (ŷ = argmax) or `oracle` (the ground
    /// truth; every number so made is marked "oracle"). Default: the run's
    /// `reg.eval_labels`, which is label-free unless its config says otherwise.
    #[arg(long, value_name = "MODE", value_parser = ["label-free", "oracle"])]
    ur_labels: Option<String>,
    /// Also write the evaluation as JSON here.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

/// `advent-cli predict`.
#[derive(clap::Args, Debug)]
pub struct PredictArgs {
    /// The run folder.
    #[arg(long, value_name = "RUN_DIR")]
    run: PathBuf,
    /// A sequence folder: frames (PNG/JPEG) in name order, or a CARLA sequence with `rgb/`.
    #[arg(long, value_name = "SEQUENCE_DIR")]
    input: PathBuf,
    /// Output folder for the PNGs (created). An existing non-empty folder is refused unless it
    /// holds an earlier prediction of the same run; the input's own folder always is.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Write into a non-empty --out even when it holds other files (they may be overwritten).
    #[arg(long)]
    overwrite: bool,
    /// Put each frame to the left of its prediction, with the ground truth between them
    /// when the sequence has labels (its `semantic/` folder, or --gt).
    #[arg(long, conflicts_with = "ids")]
    side_by_side: bool,
    /// The ground-truth labels of the sequence (default: its `semantic/` folder, when it
    /// has one): each frame's prediction is scored, and the sequence's mIoU printed. A frame
    /// `NAME` has the label `NAME.png`, `NAME_bin.png` (ApolloScape) or, for Cityscapes'
    /// `..._leftImg8bit`, `..._gtFine_labelIds.png`.
    #[arg(long, value_name = "DIR")]
    gt: Option<PathBuf>,
    /// Write 8-bit grey PNGs of the class ids instead of colours (what `advent-cli metrics`
    /// reads).
    #[arg(long)]
    ids: bool,
}

/// `advent-cli bench`.
#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Timed repetitions of each measurement (their median is reported).
    #[arg(long, default_value_t = 5)]
    iterations: usize,
    /// Labels of the training step, and the labels an unfolding sees in the timed inference
    /// (standing in for a trained network's predictions): `world` (the built-in weather
    /// world's, about 15 classes a frame) or `random` (every class in every image: the
    /// unfolding's worst case).
    #[arg(long, default_value = "world")]
    labels: advent_train::bench::BenchLabels,
    /// Also time the config with this key overridden, e.g. `--against reg.kind=urs`
    /// (repeatable): both run in one process, their runs alternated, and the report adds the
    /// median ratio of their times (steadier than two separate runs on a shared machine) and
    /// the smallest and largest ratio of a single pair (how noisy the machine is now).
    #[arg(long, value_name = "KEY=VALUE")]
    against: Vec<String>,
    /// Also write the report as JSON here.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

/// `advent-cli config`.
#[derive(clap::Args, Debug)]
pub struct ConfigCmdArgs {
    #[command(flatten)]
    config: ConfigArgs,
}

/// `advent-cli plot`.
#[derive(clap::Args, Debug)]
pub struct PlotArgs {
    /// A run folder (repeatable: one line a run in every panel).
    #[arg(long = "run", value_name = "RUN_DIR", required = true)]
    runs: Vec<PathBuf>,
    /// The PNG to write. Default: `curves.png` in the run folder for one run, in the
    /// working directory for several.
    #[arg(long, value_name = "FILE.png")]
    out: Option<PathBuf>,
}

/// `advent-cli robustness`.
#[derive(clap::Args, Debug)]
pub struct RobustnessArgs {
    /// A run folder trained on the weather world (repeatable: a column and a line a run).
    #[arg(long = "run", value_name = "RUN_DIR", required = true)]
    runs: Vec<PathBuf>,
    /// The weather axis (the mapping of a level to CARLA's parameters is in advent-data's
    /// `sweep` module and the README).
    #[arg(long, value_parser = ["fog", "rain", "snow", "night", "noise"])]
    axis: String,
    /// Severity levels in 0..=1, comma separated (0 is ClearNoon on every axis).
    #[arg(long, value_delimiter = ',', default_value = "0,0.2,0.4,0.6,0.8,1")]
    levels: Vec<f64>,
    /// Test drives of the world to re-render at each level.
    #[arg(long, default_value_t = 4)]
    sequences: usize,
    /// Where to write `AXIS.json`, `AXIS.md` and `AXIS.png`.
    #[arg(long, value_name = "DIR", default_value = "robustness")]
    out: PathBuf,
    /// Where the rendered levels are kept and reused (default: `robustness/` beside each
    /// run's `data.root`).
    #[arg(long, value_name = "DIR")]
    cache: Option<PathBuf>,
}

/// What the engine reports, shown on stderr: a [`Progress`] for the weather world's
/// frames, the training steps and the evaluated frames, and the engine's messages above it.
struct Console {
    terminal: bool,
    synth: Option<Progress>,
    train: Option<Progress>,
    eval: Option<Progress>,
}

impl Console {
    fn new() -> Self {
        Console { terminal: std::io::stderr().is_terminal(), synth: None, train: None, eval: None }
    }

    fn println(&self, s: &str) {
        match self.train.as_ref().or(self.synth.as_ref()) {
            Some(p) => p.println(s),
            None => eprintln!("{s}"),
        }
    }

    /// Removes whatever bar is left.
    fn finish(&self) {
        for p in [&self.synth, &self.train, &self.eval].into_iter().flatten() {
            p.finish();
        }
    }
}

impl Observer for Console {
    fn info(&mut self, message: &str) {
        self.println(message);
    }

    fn synth_progress(&mut self, done: usize, total: usize) {
        let terminal = self.terminal;
        let p = self
            .synth
            .get_or_insert_with(|| Progress::new(total as u64, "frames", terminal).with_prefix("weather world:"));
        p.update(done as u64, "frames");
        if done == total {
            p.finish();
            self.synth = None;
        }
    }

    fn train_start(&mut self, step: u64, total: u64) {
        if !self.terminal {
            eprintln!("training: {total} steps, starting at step {step}");
        }
        let p = Progress::new(total, "steps", self.terminal).with_prefix("step");
        p.update(step, "");
        self.train = Some(p);
    }

    fn step(&mut self, r: &StepReport) {
        let msg = format!(
            "epoch {} batch {}/{} loss {:.4} lr {:.2e} {:.1} img/s",
            r.epoch + 1,
            r.batch,
            r.batches,
            r.loss,
            r.lr,
            r.images_per_s
        );
        if let Some(p) = &self.train {
            p.update(r.step, &msg);
        }
    }

    fn epoch(&mut self, log: &EpochLog) {
        let val = match log.val_miou {
            Some(Some(m)) if log.val_labels.as_deref() == Some("oracle") => format!(" val mIoU {m:.2} (ORACLE)"),
            Some(Some(m)) => format!(" val mIoU {m:.2}"),
            Some(None) => " val mIoU undefined".to_string(),
            None => String::new(),
        };
        let reg = if log.reg.is_empty() {
            String::new()
        } else {
            let s: Vec<String> = log.reg.iter().map(|[a, g, e]| format!("({a:.3}, {g:.3}, {e:.3})")).collect();
            format!(" (α, γ, η) {}", s.join(" "))
        };
        self.println(&format!(
            "epoch {} done: train loss {:.4}{val}{reg} [{:.1} s]",
            log.epoch, log.train_loss, log.seconds
        ));
    }

    fn eval_progress(&mut self, split: Split, done: usize, total: usize) {
        // Below a training bar, a second bar would fight it for the line: evaluation during
        // training shows as the epoch's line instead.
        if !self.terminal || self.train.is_some() {
            return;
        }
        let p = self.eval.get_or_insert_with(|| Progress::new(total as u64, "frames", true));
        p.update(done as u64, split.as_str());
        if done >= total {
            p.finish();
            self.eval = None;
        }
    }
}

/// Runs `advent-cli train`.
pub fn train(args: &TrainArgs) -> Result<()> {
    let out = args.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(args.config.run_name()));
    let resume = args.resume || (args.resume_or_start && RunDir::new(&out).config().is_file());
    let cfg = if resume && !args.config.given() {
        let saved = RunDir::new(&out).config();
        if !saved.is_file() {
            bail!("{}: no run to resume (it has no config.toml)", out.display());
        }
        Config::load(None, Some(&saved), &args.config.sets)?
    } else {
        args.config.load()?
    };
    let mut console = Console::new();
    console.println(&format!("run folder: {}", out.display()));
    let outcome = advent_train::train(&cfg, &out, resume, &mut console);
    console.finish();
    let outcome = outcome.with_context(|| format!("training into {}", out.display()))?;
    let names = class_names(&cfg);
    for rec in &outcome.evals {
        print_eval(rec, &names)?;
    }
    println!("run folder: {}", out.display());
    Ok(())
}

/// Runs `advent-cli eval`.
pub fn eval(args: &EvalArgs) -> Result<()> {
    let split = if args.split == "val" { Split::Val } else { Split::Test };
    let (cfg, net, device) = advent_train::predict::load_run(&args.run)?;
    let labels: EvalLabels = match &args.ur_labels {
        Some(l) => l.parse().map_err(anyhow::Error::msg)?,
        None => cfg.reg.eval_labels,
    };
    if labels == EvalLabels::Oracle && !net.has_unfolding() {
        eprintln!("note: this run has no unfolded regularizers; oracle and label-free are the same");
    }
    let mut console = Console::new();
    let ds = advent_train::data::open_for_run(&cfg, &mut console)?;
    let ev = advent_train::evaluate(&net, &ds, &cfg, split, labels, &device, &mut console)?;
    console.finish();
    for w in &ev.skipped {
        eprintln!("warning: skipped {}: {}", w.path.display(), w.message);
    }
    let rec = ev.record(cfg.eval.absent);
    print_eval(&rec, &class_names(&cfg))?;
    if let Some(p) = &args.json {
        write_json(p, &rec)?;
    }
    Ok(())
}

/// Runs `advent-cli predict`.
pub fn predict(args: &PredictArgs) -> Result<()> {
    let mut console = Console::new();
    let output = match (args.ids, args.side_by_side) {
        (true, _) => advent_train::predict::Output::Ids,
        (false, true) => advent_train::predict::Output::SideBySide,
        (false, false) => advent_train::predict::Output::Colour,
    };
    let truth = args.gt.clone().map_or(advent_train::predict::Truth::Auto, advent_train::predict::Truth::Dir);
    let p = advent_train::predict::predict(
        &args.run,
        &args.input,
        &args.out,
        output,
        args.overwrite,
        &truth,
        &mut console,
    )?;
    let legend = p.legend.as_ref().map_or(String::new(), |l| format!(", the class legend in {}", l.display()));
    println!("wrote {} predictions to {}{legend}", p.frames, args.out.display());
    if let (Some(dir), Some(m)) = (&p.truth, &p.confusion) {
        let cfg = RunDir::new(&args.run).load_config()?;
        let report = m.report(cfg.eval.absent);
        let unscored = p.frames - p.scored;
        let missing = if unscored > 0 { format!("; {unscored} frames have no label there") } else { String::new() };
        println!(
            "\nscored {} frames against {} (label-free, at the model's input size{missing})\n",
            p.scored,
            dir.display()
        );
        let rows = class_rows(std::slice::from_ref(&report))?;
        let names = class_names(&cfg);
        if names.len() == rows.len() {
            println!("{}", per_class(&rows, &names, Format::Markdown)?);
        }
        let row = SummaryRow::from_reports("sequence".to_string(), std::slice::from_ref(&report))?;
        println!("{}", summary(&[row], Format::Markdown));
    }
    Ok(())
}

/// The device of a bench report, with the vector extension our CPU kernels ran at.
fn device_line(r: &advent_train::bench::BenchReport) -> String {
    match &r.simd {
        Some(level) => format!("{} (our kernels at {level})", r.device),
        None => r.device.clone(),
    }
}

/// Runs `advent-cli bench`.
pub fn bench(args: &BenchArgs) -> Result<()> {
    let cfg = args.config.load()?;
    if !args.against.is_empty() {
        let mut sets = args.config.sets.clone();
        sets.extend(args.against.iter().cloned());
        let other = Config::load(args.config.preset()?, args.config.config.as_deref(), &sets)
            .with_context(|| format!("the config of --against {}", args.against.join(" ")))?;
        let c = advent_train::bench::compare(&cfg, &other, args.iterations, args.labels)?;
        let (a, b) = (&c.base, &c.other);
        println!("device            {}", device_line(a));
        println!("input             {}×{}, batch {}", a.size[0], a.size[1], a.batch_size);
        println!("                  {:>12}  {:>12}  {:>8}  {:>12}", "base", args.against.join(" "), "ratio", "pairs");
        println!("parameters        {:>10.3} M  {:>10.3} M", a.parameters as f64 / 1e6, b.parameters as f64 / 1e6);
        let [ilo, ihi] = c.inference_ratio_range;
        println!(
            "inference         {:>9.1} ms  {:>9.1} ms  {:>8.3}  {ilo:>6.3}–{ihi:.3}",
            1e3 * a.inference_s,
            1e3 * b.inference_s,
            c.inference_ratio
        );
        let [tlo, thi] = c.train_step_ratio_range;
        println!(
            "training step     {:>10.3} s  {:>10.3} s  {:>8.3}  {tlo:>6.3}–{thi:.3}",
            a.train_step_s, b.train_step_s, c.train_step_ratio
        );
        println!(
            "(medians of {} alternated pairs after a warm-up; ratio: median over the pairs, pairs: their smallest and largest; {} labels, {:.1} classes an image)",
            a.iterations,
            a.labels.as_str(),
            a.classes_per_image
        );
        if let Some(p) = &args.json {
            write_json(p, &c)?;
        }
        return Ok(());
    }
    let r = advent_train::bench::bench(&cfg, args.iterations, args.labels)?;
    println!("device            {}", device_line(&r));
    println!("input             {}×{}, batch {}", r.size[0], r.size[1], r.batch_size);
    println!("parameters        {:.3} M", r.parameters as f64 / 1e6);
    println!("GFLOPs / image    {:.3}", r.gflops);
    println!("inference         {:.1} ms ({:.1} frames/s, batch 1)", 1e3 * r.inference_s, r.inference_fps);
    println!(
        "training step     {:.3} s ({:.1} images/s; {} labels, {:.1} classes an image)",
        r.train_step_s,
        r.train_images_per_s,
        r.labels.as_str(),
        r.classes_per_image
    );
    println!("(medians of {} runs after a warm-up)", r.iterations);
    if let Some(p) = &args.json {
        write_json(p, &r)?;
    }
    Ok(())
}

/// Runs `advent-cli config`.
pub fn config(args: &ConfigCmdArgs) -> Result<()> {
    print!("{}", args.config.load()?.to_toml());
    Ok(())
}

pub fn plot(args: &PlotArgs) -> Result<()> {
    let mut runs = Vec::new();
    for (run, name) in args.runs.iter().zip(RunDir::legend_names(&args.runs)) {
        let dir = RunDir::new(run);
        let logs = dir.epoch_logs()?;
        if logs.is_empty() {
            bail!("{}: no epoch in its metrics.jsonl yet (is it a run folder?)", dir.metrics().display());
        }
        runs.push((name, logs));
    }
    let out = match (&args.out, args.runs.as_slice()) {
        (Some(out), _) => out.clone(),
        (None, [one]) => RunDir::new(one).curves(),
        (None, _) => PathBuf::from("curves.png"),
    };
    let shown: Vec<String> = args.runs.iter().map(|r| r.display().to_string()).collect();
    let png = advent_train::curves::png(&runs, &format!("advent training curves of {}", shown.join(", ")))?;
    advent_train::checkpoint::atomic_write(&out, &png)?;
    let epochs: usize = runs.iter().map(|r| r.1.len()).sum();
    println!("wrote {} ({} runs, {epochs} epochs)", out.display(), runs.len());
    Ok(())
}

pub fn robustness(args: &RobustnessArgs) -> Result<()> {
    let axis: advent_data::sweep::Axis = args.axis.parse()?;
    let mut console = Console::new();
    let sweep = advent_train::robustness::sweep(
        &args.runs,
        axis,
        &args.levels,
        args.sequences,
        args.cache.as_deref(),
        &mut console,
    )?;
    let base = sweep.write(&args.out)?;
    println!("\n## {} severity, {} test drives a run, label-free\n", axis.as_str(), args.sequences);
    print!("{}", sweep.markdown());
    println!("wrote {}.json, .md and .png", base.display());
    Ok(())
}

fn class_names(cfg: &Config) -> Vec<String> {
    class_set(cfg).classes.iter().map(|c| c.name.to_string()).collect()
}

fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    // Atomic: `cargo xtask compare` rewrites a run's own eval-test.json this way.
    Ok(advent_train::checkpoint::atomic_write(path, text.as_bytes())?)
}

/// The per-class table, then the means over the split and per weather condition.
fn print_eval(rec: &EvalRecord, names: &[String]) -> Result<()> {
    let oracle = rec.labels == EvalLabels::Oracle.as_str();
    let tag = if oracle { " — ORACLE (the regularizers saw the ground truth)" } else { "" };
    println!("\n## {} split, {} frames, labels {}{tag}\n", rec.split, rec.frames, rec.labels);
    let rows = class_rows(std::slice::from_ref(&rec.overall))?;
    if names.len() == rows.len() {
        println!("{}", per_class(&rows, names, Format::Markdown)?);
    }
    let suffix = if oracle { " (oracle)" } else { "" };
    let mut summary_rows = vec![SummaryRow::from_reports(format!("all{suffix}"), std::slice::from_ref(&rec.overall))?];
    for (weather, r) in &rec.by_weather {
        summary_rows.push(SummaryRow::from_reports(format!("{weather}{suffix}"), std::slice::from_ref(r))?);
    }
    println!("{}", summary(&summary_rows, Format::Markdown));
    print_temporal(rec);
    Ok(())
}

/// The temporal consistency of an evaluation: mVC_8 and mVC_16 over the split and per
/// condition, or why there is none.
fn print_temporal(rec: &EvalRecord) {
    let cell = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.2}"));
    let all = rec.temporal.unwrap_or_default();
    if all.mvc8.is_none() {
        println!(
            "Temporal consistency (VSPW's mVC): none, no sequence of the split has 8 consecutive labelled frames.\n"
        );
        return;
    }
    println!("Temporal consistency (VSPW's mVC_k: of the pixels whose true class stays the same over k consecutive");
    println!("frames, the share whose predicted class stays the same too; mean over sequences):\n");
    println!("| Condition | mVC8 | mVC16 |\n|:--|--:|--:|");
    println!("| all | {} | {} |", cell(all.mvc8), cell(all.mvc16));
    for (weather, t) in &rec.temporal_by_weather {
        println!("| {weather} | {} | {} |", cell(t.mvc8), cell(t.mvc16));
    }
    println!();
}
