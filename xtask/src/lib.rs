//! `cargo xtask`: project automation that is not part of any library.
//!
//! - `ablate`: the paper's four ablation tables (LSM depth, CE against FI, GSM, the
//!   regularizers) with their figures, regenerated from a grid of runs, one run folder per
//!   (row, seed), trained through the `advent-cli` binary ([`runs`]), rendered from the run
//!   folders ([`report`], [`plot`]), with verdicts on the paper's claims.
//! - `compare`: Advent against the baselines the project can train: the main, complexity
//!   and per-condition tables and the qualitative grid ([`compare`]).
//! - `kill-resume`: the kill-and-resume harness ([`kill`]): smoke runs killed at random
//!   moments and resumed must end byte-identical to an uninterrupted one.
//! - `cuda-build`: the `cuda` feature built without a GPU or a CUDA toolkit, from NVIDIA's
//!   PyPI wheels ([`cuda`]).
//! - `test-avx512`: the SIMD level tests on an emulated AVX-512 CPU (Bochs), for machines
//!   without one ([`avx512`]).
//! - `ci`: what `.ci/run` runs.
//!
//! What the grid is (presets, rows, the paper's numbers and claims) is written once, in
//! [`grid`]. xtask holds no model or training code: training runs in the release
//! `advent-cli`, never in this process, and this crate reads configs and run folders
//! through advent-train's own types.

pub mod avx512;
pub mod compare;
pub mod cuda;
pub mod grid;
pub mod kill;
pub mod report;
pub mod runs;

use std::path::{Path, PathBuf};
use std::time::Instant;

use advent_train::config::Config;
use anyhow::{bail, Context, Result};

use crate::grid::{GridPreset, Table};
use crate::report::{Output, Provenance};
use crate::runs::{Resume, Run};

/// The options `ablate` and `compare` share.
#[derive(Debug, Clone)]
pub struct GridOptions {
    /// The preset.
    pub preset: GridPreset,
    /// Seeds 0..seeds.
    pub seeds: u64,
    /// The user's `--set` overrides (with `--data` as `data.root=`), applied over the base.
    pub sets: Vec<String>,
    /// The output folder (tables, figures; the run folders under `runs/`).
    pub out: PathBuf,
    /// Runs trained at once.
    pub jobs: usize,
    /// What to do.
    pub mode: Mode,
    /// The advent-cli binary; `None`: build the workspace's in release and use it.
    pub advent_cli: Option<PathBuf>,
    /// The command line, for the headers.
    pub command: String,
}

/// What a grid command does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Train what is missing, then render.
    Run,
    /// Print one command line per run and stop.
    PrintCommands,
    /// Render from the run folders, training nothing.
    RenderOnly,
    /// Render in memory and fail where the files on disk differ.
    Check,
}

impl GridOptions {
    /// The folder of the run folders.
    pub fn runs_root(&self) -> PathBuf {
        self.out.join("runs")
    }

    /// The base config (seed 0).
    pub fn base(&self) -> Result<Config> {
        let sets = runs::sets_for(self.preset, &self.sets, &[], 0);
        Config::load(Some(self.preset.cli_preset()), None, &sets).context("the grid's base config")
    }

    /// The runs of `row` over the seeds.
    pub fn row_runs(&self, row: &[&str], base: &Config) -> Result<Vec<Run>> {
        (0..self.seeds).map(|s| runs::run(self.preset, &self.sets, row, s, base, &self.runs_root())).collect()
    }

    /// The command's header introduction: the base config and the evaluation.
    pub fn intro(&self, base: &Config) -> String {
        format!(
            "Preset `{}`, seeds 0–{}, data `{}`. Base config (Advent): {}.",
            self.preset.name(),
            self.seeds.saturating_sub(1),
            base.data.root.display(),
            grid::describe(base)
        )
    }
}

/// The advent-cli binary: `opts.advent_cli`, else `$ADVENT_CLI`, else the workspace's,
/// built in release first.
pub fn advent_cli(opts: &GridOptions) -> Result<PathBuf> {
    advent_cli_binary(opts.advent_cli.clone())
}

/// The advent-cli binary: `explicit`, else `$ADVENT_CLI`, else the workspace's, built in
/// release first.
pub fn advent_cli_binary(explicit: Option<PathBuf>) -> Result<PathBuf> {
    if let Some(p) = explicit.or_else(|| std::env::var_os("ADVENT_CLI").map(PathBuf::from)) {
        return Ok(p);
    }
    let root = workspace_root();
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    eprintln!("building advent-cli (cargo build --release -p advent-cli)");
    run_command(
        std::process::Command::new(cargo)
            .args(["build", "--release", "--locked", "-p", "advent-cli"])
            .current_dir(&root),
        "cargo build --release -p advent-cli",
    )?;
    let target = std::env::var_os("CARGO_TARGET_DIR").map_or_else(|| root.join("target"), PathBuf::from);
    Ok(target.join("release").join(format!("advent-cli{}", std::env::consts::EXE_SUFFIX)))
}

/// Runs `cmd`, failing with its description `what` unless it starts and succeeds.
pub(crate) fn run_command(cmd: &mut std::process::Command, what: &str) -> Result<()> {
    let status = cmd.status().with_context(|| format!("could not start {what}"))?;
    if !status.success() {
        bail!("{what} failed ({status})");
    }
    Ok(())
}

/// The workspace's root folder.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("xtask sits in the workspace").to_path_buf()
}

/// Trains what `runs` still need (all statuses checked before anything starts, so a
/// refused folder stops the grid before any work), then writes the provenance record
/// `prov_name`. Prints the command lines instead under [`Mode::PrintCommands`].
fn train_all(opts: &GridOptions, base: &Config, runs: &[Run], prov_name: &str) -> Result<Option<PathBuf>> {
    if opts.mode == Mode::PrintCommands {
        for line in command_lines(opts, base, runs) {
            println!("{line}");
        }
        return Ok(None);
    }
    let todo = runs::plan(runs)?;
    let finished = runs.len() - todo.len();
    eprintln!(
        "{} runs: {finished} finished (never trained again), {} to resume, {} new",
        runs.len(),
        todo.iter().filter(|t| t.1 == runs::Status::Resume).count(),
        todo.iter().filter(|t| t.1 == runs::Status::New).count()
    );
    let bin = advent_cli(opts)?;
    let threads = (std::thread::available_parallelism().map_or(1, |n| n.get()) / opts.jobs.max(1)).max(1);
    if todo.is_empty() && Provenance::read(&opts.out, prov_name)?.is_some() {
        return Ok(Some(bin));
    }
    let start = Instant::now();
    // The tree the binary was built from, not the one at the end of a long grid.
    let commit = report::commit();
    if let Some(args) = runs::synth_args(base) {
        // Once, before the runs, so that parallel runs never generate one world together.
        runs::run_cli(&bin, &args, threads, &opts.runs_root().join("data-synth.log"), &mut |_| {})?;
    }
    runs::execute(&bin, &todo, opts.jobs, "train")?;
    let train_s = runs
        .iter()
        .map(|r| Ok(advent_train::RunDir::new(&r.dir).epoch_logs()?.iter().map(|l| l.seconds).sum::<f64>()))
        .sum::<Result<f64>>()?;
    let prov = Provenance {
        command: opts.command.clone(),
        commit,
        device: report::device(threads),
        date: report::today(),
        preset: opts.preset.name().to_string(),
        seeds: opts.seeds,
        wall_s: start.elapsed().as_secs_f64(),
        trained: todo.len(),
        runs: runs.len(),
        train_s,
    };
    std::fs::create_dir_all(&opts.out)?;
    std::fs::write(opts.out.join(prov_name), serde_json::to_string_pretty(&prov)? + "\n")?;
    Ok(Some(bin))
}

/// The grid as shell command lines: the data's generation first (when it is the weather
/// world), then one `advent-cli train ... --resume-or-start` per run, with its run folder.
pub fn command_lines(opts: &GridOptions, base: &Config, runs: &[Run]) -> Vec<String> {
    let bin = opts.advent_cli.as_ref().map_or_else(|| "advent-cli".to_string(), |p| p.display().to_string());
    let mut lines: Vec<String> = runs::synth_args(base).map(|a| runs::command_line(&bin, &a)).into_iter().collect();
    lines.extend(runs.iter().map(|r| runs::command_line(&bin, &runs::train_args(r, Resume::IfStarted))));
    lines
}

/// An ablation grid: its tables, their runs, and the distinct runs among them.
#[derive(Debug, Clone)]
pub struct AblationGrid {
    /// The tables.
    pub tables: Vec<Table>,
    /// `runs[table][row][seed]`.
    pub runs: Vec<Vec<Vec<Run>>>,
    /// The distinct runs, in order of first use (rows shared between tables are one run).
    pub unique: Vec<Run>,
}

/// The ablation grid of the tables `only` names (all when empty).
pub fn ablation_grid(opts: &GridOptions, only: &[String]) -> Result<AblationGrid> {
    let all = grid::ablation_tables();
    let named = |o: &str, t: &Table| o == t.id || (o == "reg" && t.id == "regularizers");
    for o in only {
        if !all.iter().any(|t| named(o, t)) {
            bail!("--only: `{o}` is not one of depth, policy, gsm, reg");
        }
    }
    let tables: Vec<Table> = all.into_iter().filter(|t| only.is_empty() || only.iter().any(|o| named(o, t))).collect();
    let base = opts.base()?;
    let per_table: Vec<Vec<Vec<Run>>> = tables
        .iter()
        .map(|t| t.rows.iter().map(|r| opts.row_runs(r.sets, &base)).collect::<Result<_>>())
        .collect::<Result<_>>()?;
    let unique = runs::dedup(per_table.iter().flatten().flatten().cloned().collect());
    Ok(AblationGrid { tables, runs: per_table, unique })
}

/// Writes `outputs` (or checks them under [`Mode::Check`]).
fn finish(opts: &GridOptions, outputs: &[Output], prov_name: &str) -> Result<()> {
    if opts.mode == Mode::Check {
        report::check(&opts.out, outputs)?;
        eprintln!("{} files in {} are up to date", outputs.len(), opts.out.display());
        return Ok(());
    }
    let prov = Provenance::read(&opts.out, prov_name)?;
    let header = Provenance::header(prov.as_ref(), &opts.command);
    report::write(&opts.out, outputs, &header)?;
    for o in outputs {
        eprintln!("wrote {}", opts.out.join(&o.name).display());
    }
    Ok(())
}

/// `cargo xtask ablate`: the tables `only` names (all when empty).
pub fn ablate(opts: &GridOptions, only: &[String]) -> Result<()> {
    let AblationGrid { tables, runs: per_table, unique } = ablation_grid(opts, only)?;
    let base = opts.base()?;
    if (opts.mode == Mode::Run || opts.mode == Mode::PrintCommands)
        && train_all(opts, &base, &unique, "ablate.json")?.is_none()
    {
        return Ok(());
    }
    let intro = opts.intro(&base);
    let mut outputs = Vec::new();
    for (t, rows) in tables.iter().zip(&per_table) {
        let results = compare::results(rows)?;
        outputs.extend(report::table_outputs(t, &results, &intro, opts.preset.name())?);
    }
    finish(opts, &outputs, "ablate.json")
}

/// `cargo xtask compare`.
pub fn compare_cmd(opts: &GridOptions) -> Result<()> {
    let base = opts.base()?;
    let models = grid::models();
    let per_model: Vec<Vec<Run>> = models.iter().map(|m| opts.row_runs(m.sets, &base)).collect::<Result<_>>()?;
    let unique = runs::dedup(per_model.iter().flatten().cloned().collect());
    let seed0: Vec<(grid::Model, Run)> = models.iter().cloned().zip(per_model.iter().map(|r| r[0].clone())).collect();
    if opts.mode == Mode::Run || opts.mode == Mode::PrintCommands {
        let Some(bin) = train_all(opts, &base, &unique, "compare.json")? else { return Ok(()) };
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        compare::bench(&bin, opts.preset.cli_preset().name(), &seed0, 5, threads)?;
        if !compare::grid_complete(&seed0, &opts.runs_root()) {
            let rows = compare::prepare_grid(&base, &opts.runs_root())?;
            for (_, run) in &seed0 {
                compare::predict_grid(&bin, run, &rows, threads)?;
            }
        }
        compare::reevaluate(&bin, &unique, threads)?;
        if base.data.kind == advent_train::config::DataKind::WeatherWorld {
            compare::robustness(&bin, &per_model, &opts.runs_root(), threads)?;
        }
    }
    let data_name = match base.data.kind {
        advent_train::config::DataKind::WeatherWorld => format!("the weather world ({})", base.data.root.display()),
        other => format!("{other:?} ({})", base.data.root.display()),
    };
    let results = compare::results(&per_model)?;
    let mut outputs = compare::outputs(&seed0, &results, &opts.runs_root(), &data_name, &opts.intro(&base))?;
    outputs.extend(compare::robustness_outputs(&models, &per_model, &opts.runs_root(), &opts.intro(&base))?);
    let grid = opts.out.join("predictions.png");
    if opts.mode == Mode::Check && grid.is_file() && !outputs.iter().any(|o| o.name == "predictions.png") {
        bail!(
            "{}: cannot be checked, its inputs are missing ({} and each model's runs/*/grid)",
            grid.display(),
            opts.runs_root().join(compare::FRAMES).display()
        );
    }
    finish(opts, &outputs, "compare.json")
}
