//! `cargo xtask <task>`: argument parsing over the xtask library (see its crate doc).

use std::path::PathBuf;
use std::process::Command;

use anyhow::Result;
use clap::{Parser, Subcommand};
use xtask::grid::GridPreset;
use xtask::{GridOptions, Mode};

#[derive(Parser)]
#[command(name = "cargo xtask", about = "Project automation for Advent")]
struct Cli {
    #[command(subcommand)]
    task: Task,
}

#[derive(Subcommand)]
enum Task {
    /// Run the test suite as CI does.
    Ci,
    /// Train the paper's ablation grid (LSM depth, CE/FI, GSM, regularizers) and write its
    /// tables, verdicts and figures.
    Ablate {
        #[command(flatten)]
        grid: GridArgs,
        /// Only these tables, comma separated: depth, policy, gsm, reg.
        #[arg(long, value_delimiter = ',')]
        only: Vec<String>,
    },
    /// Train Advent and every baseline the project can train, and write the main,
    /// complexity and per-condition tables and the prediction grid.
    Compare {
        #[command(flatten)]
        grid: GridArgs,
    },
    /// Build advent-cli and the test binaries with `--features cuda` on a machine without a
    /// GPU or a CUDA toolkit (nvcc and the libraries from NVIDIA's PyPI wheels, cached in a
    /// virtual environment under target/).
    CudaBuild {
        /// The virtual environment with the CUDA wheels (made when missing).
        #[arg(long, default_value = "target/cuda-venv")]
        venv: PathBuf,
        /// The target folder of the CUDA build (apart from the CPU build's).
        #[arg(long, default_value = "target/cuda")]
        target_dir: PathBuf,
        /// The GPU's compute capability (90: Hopper, H100/H200).
        #[arg(long, default_value_t = 90)]
        compute_cap: u32,
        /// Only advent-cli, not the test binaries.
        #[arg(long)]
        no_tests: bool,
    },
    /// Run the tests that hold our kernels to each vector level on an emulated AVX-512 CPU
    /// (Bochs as a Skylake-X, booting Debian's kernel), for machines without AVX-512. Needs
    /// Debian's bochs, bochsbios, vgabios, xorriso, isolinux, syslinux-common and
    /// busybox-static; minutes of emulation on one core.
    TestAvx512 {
        /// The working folder (kernel, initramfs, ISO image, Bochs' log, the guest's console).
        #[arg(long, default_value = "target/test-avx512")]
        work: PathBuf,
        /// The Linux kernel image to boot (default: Debian's, by apt-get download).
        #[arg(long, value_name = "PATH")]
        kernel: Option<PathBuf>,
        /// Bochs' CPU model (an AVX-512 one).
        #[arg(long, default_value = "corei7_skylake_x")]
        cpu: String,
        /// The longest the emulation may run, in seconds.
        #[arg(long, default_value_t = 3600)]
        timeout_s: u64,
    },
    /// Kill smoke runs at random moments, resume them, and check that each ends
    /// byte-identical to an uninterrupted run (docs/RELIABILITY.md).
    KillResume {
        /// Killed runs.
        #[arg(long, default_value_t = 10)]
        runs: usize,
        /// Kills a run before it is let finish.
        #[arg(long, default_value_t = 3)]
        kills: usize,
        /// Seed of the kill moments.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The working folder (cleared when it is one of this command's).
        #[arg(long, default_value = "target/kill-resume")]
        out: PathBuf,
        /// Override a key of the smoke preset (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// The advent-cli binary (default: $ADVENT_CLI, else the workspace's, built in release).
        #[arg(long, value_name = "PATH")]
        advent_cli: Option<PathBuf>,
    },
}

#[derive(clap::Args)]
struct GridArgs {
    /// smoke (minutes, proves the plumbing), quick (the committed docs/results/quick, about
    /// 90 minutes on two cores), paper (the paper's settings, a GPU job).
    #[arg(long, default_value = "quick")]
    preset: GridPreset,
    /// Seeds 0..N (default: 2 for smoke, 3 otherwise).
    #[arg(long)]
    seeds: Option<u64>,
    /// Override a key of the base config of every run (repeatable), e.g. `--set model.width=0.5`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// The data set's root (`data.root`; other layouts also need `--set data.kind=carla|apollo|cityscapes`).
    #[arg(long, value_name = "DIR")]
    data: Option<PathBuf>,
    /// Where the tables and figures go (default docs/results/<preset>); the run folders go in
    /// its `runs/`.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Runs trained at once (each gets cores / jobs threads).
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Print one self-contained command line per run (after the data's, when it is
    /// generated) and stop, for a scheduler; then render with --render-only.
    #[arg(long, conflicts_with_all = ["render_only", "check"])]
    print_commands: bool,
    /// Rebuild every table and figure from the run folders without training.
    #[arg(long, conflicts_with = "check")]
    render_only: bool,
    /// Fail, naming the file, when a table or figure on disk is stale against its run
    /// folders or this code.
    #[arg(long)]
    check: bool,
    /// The advent-cli binary to run (default: $ADVENT_CLI, else the workspace's, built in
    /// release).
    #[arg(long, value_name = "PATH")]
    advent_cli: Option<PathBuf>,
}

impl GridArgs {
    fn options(self) -> GridOptions {
        let mut sets = self.sets;
        if let Some(d) = &self.data {
            sets.push(format!("data.root={}", d.display()));
        }
        let mode = if self.print_commands {
            Mode::PrintCommands
        } else if self.render_only {
            Mode::RenderOnly
        } else if self.check {
            Mode::Check
        } else {
            Mode::Run
        };
        let words: Vec<String> = std::env::args().skip(1).map(|a| xtask::runs::shell_quote(&a)).collect();
        GridOptions {
            preset: self.preset,
            seeds: self.seeds.unwrap_or_else(|| self.preset.default_seeds()),
            sets,
            out: self.out.unwrap_or_else(|| xtask::report::default_out(self.preset.name())),
            jobs: self.jobs.max(1),
            mode,
            advent_cli: self.advent_cli,
            command: format!("cargo xtask {}", words.join(" ")),
        }
    }
}

fn main() -> Result<()> {
    match Cli::parse().task {
        Task::Ci => {
            let status = Command::new(env!("CARGO")).args(["test", "--workspace", "--locked"]).status()?;
            anyhow::ensure!(status.success(), "cargo test failed");
            Ok(())
        }
        Task::Ablate { grid, only } => xtask::ablate(&grid.options(), &only),
        Task::Compare { grid } => xtask::compare_cmd(&grid.options()),
        Task::CudaBuild { venv, target_dir, compute_cap, no_tests } => {
            xtask::cuda::cuda_build(&xtask::cuda::CudaOptions { venv, target_dir, compute_cap, tests: !no_tests })
        }
        Task::TestAvx512 { work, kernel, cpu, timeout_s } => {
            xtask::avx512::test_avx512(&xtask::avx512::Avx512Options { work, kernel, cpu, timeout_s })
        }
        Task::KillResume { runs, kills, seed, out, sets, advent_cli } => {
            let opts = xtask::kill::KillOptions {
                runs,
                kills,
                seed,
                out,
                sets,
                advent_cli: xtask::advent_cli_binary(advent_cli)?,
            };
            let (wall, report) = xtask::kill::kill_resume(&opts, |m| eprintln!("{m}"))?;
            let text = xtask::kill::render(&opts, wall, &report);
            std::fs::write(opts.out.join("report.md"), &text)?;
            print!("{text}");
            let bad = report.iter().filter(|r| r.difference.is_some()).count();
            anyhow::ensure!(bad == 0, "{bad} killed run(s) did not end as the uninterrupted one");
            Ok(())
        }
    }
}
