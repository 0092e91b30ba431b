//! `advent-cli`: the command-line front of Advent. A thin layer: it parses arguments,
//! shows progress and prints results; the work is done by the library crates.
//!
//! Subcommands: `train`, `eval`, `predict`, `bench`, `config`, `plot`, `robustness` (over
//! advent-train), `metrics`
//! (score label maps against ground truth), `data synth` (generate the weather world) and
//! `data check` (validate and summarise any supported data set).

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

mod metrics_cmd;
mod progress;
mod run_cmd;

#[derive(Parser)]
#[command(name = "advent-cli", version, about = "Adverse-weather semantic segmentation with temporal context (Advent)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate, validate and summarise data sets.
    Data {
        #[command(subcommand)]
        command: DataCommand,
    },
    /// Train Advent or a plain model into a run folder, then evaluate it on the test split.
    Train(run_cmd::TrainArgs),
    /// Evaluate a run on a split (per-class table, means, a row per weather condition).
    Eval(run_cmd::EvalArgs),
    /// Predict a sequence with a run (streaming LSM), writing colour PNGs.
    Predict(run_cmd::PredictArgs),
    /// Measure a config's parameters, GFLOPs, inference frames/s and training images/s.
    Bench(run_cmd::BenchArgs),
    /// Print the fully merged config (preset, file, --set).
    Config(run_cmd::ConfigCmdArgs),
    /// Draw the training curves of runs (loss, validation mIoU and mF1, URs' α, γ, η) as a PNG.
    Plot(run_cmd::PlotArgs),
    /// Re-render test drives of the weather world at rising severity of one weather axis and
    /// score runs at each level (table, JSON, figure).
    Robustness(run_cmd::RobustnessArgs),
    /// Score predicted label maps against ground truth (SPEC §5).
    Metrics(metrics_cmd::MetricsArgs),
}

#[derive(Subcommand)]
enum DataCommand {
    /// Generate the built-in weather world in the CARLA layout.
    Synth {
        /// Output folder (must not exist, or be empty).
        #[arg(long)]
        out: PathBuf,
        /// Number of sequences.
        #[arg(long, default_value_t = 24)]
        sequences: usize,
        /// Frames per sequence.
        #[arg(long, default_value_t = 40)]
        frames: usize,
        /// Frame size as HxW.
        #[arg(long, default_value = "128x256", value_parser = parse_size)]
        size: (u32, u32),
        /// Seed: the same seed and arguments give byte-identical files.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Weathers, comma separated: presets (ClearNoon, HardRainNight, FogNoon, SnowNoon, ...)
        /// or mixtures joined by `+` (FogNoon+ClearNight). Mixtures and held-out presets go to
        /// the test split. Default: the built-in plan of seen and held-out conditions.
        #[arg(long, value_delimiter = ',')]
        weathers: Vec<String>,
        /// Frames per second of the simulated recording.
        #[arg(long, default_value_t = 10.0)]
        fps: f64,
    },
    /// Validate a data set (weather world, CARLA, ApolloScape, Cityscapes) and print
    /// sequences, frames and labelled pixels per split and per weather.
    Check {
        /// The data set's root folder.
        dir: PathBuf,
        /// Skip bad frames (each counted as a warning) instead of stopping at the first.
        #[arg(long)]
        skip_bad: bool,
    },
}

fn parse_size(s: &str) -> std::result::Result<(u32, u32), String> {
    let (h, w) = s.split_once('x').ok_or_else(|| format!("`{s}` is not HxW (for example 128x256)"))?;
    let h: u32 = h.trim().parse().map_err(|_| format!("height `{h}` is not a number"))?;
    let w: u32 = w.trim().parse().map_err(|_| format!("width `{w}` is not a number"))?;
    Ok((h, w))
}

fn main() -> Result<()> {
    advent_nn::process::tune();
    let cli = Cli::parse();
    match cli.command {
        Command::Data { command } => match command {
            DataCommand::Synth { out, sequences, frames, size, seed, weathers, fps } => {
                let cfg = advent_data::synth::SynthConfig {
                    sequences,
                    frames,
                    height: size.0,
                    width: size.1,
                    seed,
                    weathers,
                    fps,
                };
                synth(&out, &cfg)
            }
            DataCommand::Check { dir, skip_bad } => check(&dir, skip_bad),
        },
        Command::Metrics(args) => metrics_cmd::run(&args),
        Command::Train(args) => run_cmd::train(&args),
        Command::Eval(args) => run_cmd::eval(&args),
        Command::Predict(args) => run_cmd::predict(&args),
        Command::Bench(args) => run_cmd::bench(&args),
        Command::Config(args) => run_cmd::config(&args),
        Command::Plot(args) => run_cmd::plot(&args),
        Command::Robustness(args) => run_cmd::robustness(&args),
    }
}

fn synth(out: &std::path::Path, cfg: &advent_data::synth::SynthConfig) -> Result<()> {
    let plan = cfg.plan()?;
    if advent_data::synth::is_generated(out, cfg) {
        // Same generator version, seed and arguments: the files would be byte-identical.
        println!(
            "{} already holds this weather world (same generator, seed and arguments); nothing to do",
            out.display()
        );
        return Ok(());
    }
    let total = plan.len() * cfg.frames;
    let bar = progress::Progress::new(total as u64, "frames", std::io::stderr().is_terminal());
    let start = Instant::now();
    let manifest = advent_data::synth::synthesize(out, cfg, &|done, _| bar.set(done as u64))
        .with_context(|| format!("generating the weather world into {}", out.display()))?;
    bar.finish();
    let secs = start.elapsed().as_secs_f64();
    println!(
        "wrote {} sequences x {} frames ({}x{}) to {} in {:.1} s ({:.0} frames/s)",
        manifest.sequences.len(),
        cfg.frames,
        cfg.height,
        cfg.width,
        out.display(),
        secs,
        total as f64 / secs
    );
    for s in &manifest.sequences {
        println!(
            "  {:<8} {:<5} {:<40} {}",
            s.name,
            s.split.as_str(),
            s.weather.as_deref().unwrap_or("-"),
            s.reason.as_deref().unwrap_or("")
        );
    }
    Ok(())
}

fn check(dir: &std::path::Path, skip_bad: bool) -> Result<()> {
    if !dir.exists() {
        bail!("{}: no such folder", dir.display());
    }
    let opts = advent_data::LoadOptions {
        on_bad_input: if skip_bad { advent_data::OnBadInput::Skip } else { advent_data::OnBadInput::Error },
        verify: true,
    };
    let ds = advent_data::Dataset::open(dir, &opts)?;
    println!("{}: {:?} layout, classes {} ({})", dir.display(), ds.layout, ds.classes.name, ds.classes.len());
    for w in &ds.warnings {
        eprintln!("warning: {}: {}", w.path.display(), w.message);
    }
    let summary = advent_data::check::summarize(&ds)?;
    print!("{summary}");
    Ok(())
}
