//! `advent-fuzz`: runs the fuzz targets for a number of iterations or seconds each and
//! writes every finding's input under `--out` (see the crate docs and docs/RELIABILITY.md).

use std::path::PathBuf;
use std::time::Duration;

use advent_fuzz::{fuzz, targets, Budget};
use clap::Parser;

/// Seeded mutation fuzzing of the parsers of outside input.
#[derive(Parser, Debug)]
#[command(name = "advent-fuzz")]
struct Args {
    /// Targets to run (repeatable), or `all`.
    #[arg(long, default_value = "all")]
    target: Vec<String>,
    /// Seconds per target.
    #[arg(long, conflicts_with = "iterations")]
    seconds: Option<u64>,
    /// Inputs per target (default 10000 unless --seconds).
    #[arg(long)]
    iterations: Option<u64>,
    /// The seed of every random choice.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where findings are written, as `<target>/<iteration>.bin`.
    #[arg(long, default_value = "target/fuzz-findings")]
    out: PathBuf,
    /// List the targets and stop.
    #[arg(long)]
    list: bool,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if args.list {
        for t in targets::ALL {
            println!("{:<11} {}", t.name, t.about);
        }
        return Ok(());
    }
    let chosen: Vec<_> = if args.target.iter().any(|t| t == "all") {
        targets::ALL.iter().collect()
    } else {
        args.target
            .iter()
            .map(|n| targets::by_name(n).ok_or_else(|| anyhow::anyhow!("no target `{n}` (see --list)")))
            .collect::<anyhow::Result<_>>()?
    };
    let budget = match (args.seconds, args.iterations) {
        (Some(s), _) => Budget::Time(Duration::from_secs(s)),
        (None, Some(n)) => Budget::Iterations(n),
        (None, None) => Budget::Iterations(10_000),
    };
    println!("| target | seconds | iterations | inputs/s | accepted | outcomes | slowest (ms) | findings |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut total = 0;
    for t in chosen {
        let r = fuzz(t, budget, args.seed, |r| {
            eprintln!(
                "{}: {} inputs, {} findings, {:.0} s",
                r.target,
                r.iterations,
                r.findings.len(),
                r.elapsed.as_secs_f64()
            )
        });
        for f in &r.findings {
            let dir = args.out.join(t.name);
            std::fs::create_dir_all(&dir)?;
            let p = dir.join(format!("{}.bin", f.iteration));
            std::fs::write(&p, &f.input)?;
            eprintln!("{}: iteration {}: {} (input in {})", t.name, f.iteration, f.message, p.display());
        }
        println!(
            "| {} | {:.0} | {} | {:.0} | {} | {} | {:.1} | {} |",
            r.target,
            r.elapsed.as_secs_f64(),
            r.iterations,
            r.iterations as f64 / r.elapsed.as_secs_f64().max(1e-9),
            r.accepted,
            r.outcomes,
            r.slowest.as_secs_f64() * 1e3,
            r.findings.len()
        );
        total += r.findings.len();
    }
    if total > 0 {
        anyhow::bail!("{total} finding(s); their inputs are under {}", args.out.display());
    }
    Ok(())
}
