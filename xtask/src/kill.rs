//! `cargo xtask kill-resume`: the kill-and-resume harness. It trains one smoke run without
//! interruption, then trains the same config again `runs` times, each time killing the
//! process (SIGKILL on Unix: no destructor, no flush) `kills` times at random moments and
//! resuming it with `--resume-or-start` until it finishes, and compares every resumed run
//! with the uninterrupted one byte for byte: every tensor of the checkpoint (weights,
//! BatchNorm statistics, Adam's moments and step counts), the loop position, the epoch logs
//! (seconds aside) and the final evaluation. It also checks that no temporary file is left
//! behind. The moments are drawn from a seed, as fractions of the uninterrupted run's wall
//! time, so they fall anywhere: at start-up, between steps, inside a checkpoint write or
//! its rename, during validation and the final evaluation.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use advent_data::rng::SplitMix64;
use advent_train::checkpoint::LoopState;
use anyhow::{bail, Context, Result};

/// What the harness does.
#[derive(Debug, Clone)]
pub struct KillOptions {
    /// Killed runs.
    pub runs: usize,
    /// Kills a run.
    pub kills: usize,
    /// Seed of the kill moments.
    pub seed: u64,
    /// The working folder (its `reference/`, `run-N/` and `world/`); refused when it holds
    /// anything else.
    pub out: PathBuf,
    /// `--set` overrides of the smoke preset.
    pub sets: Vec<String>,
    /// The advent-cli binary.
    pub advent_cli: PathBuf,
}

/// One killed run.
#[derive(Debug, Clone)]
pub struct KilledRun {
    /// Its folder.
    pub dir: PathBuf,
    /// Seconds after its start each process was killed, and the step of the checkpoint it
    /// left (`None`: none yet).
    pub kills: Vec<(f64, Option<u64>)>,
    /// Processes that finished before their kill came.
    pub finished_early: usize,
    /// `None` when it matched the reference byte for byte, else the first difference.
    pub difference: Option<String>,
}

/// The marker that makes `out` the harness's own folder.
const MARKER: &str = ".kill-resume";

/// Runs the harness; the report holds one row per killed run.
pub fn kill_resume(opts: &KillOptions, mut progress: impl FnMut(&str)) -> Result<(f64, Vec<KilledRun>)> {
    prepare(&opts.out)?;
    let world = opts.out.join("world");
    let mut base: Vec<String> = vec!["train".into(), "--preset".into(), "smoke".into()];
    // A checkpoint every second step, so that kills often land inside a write or a rename.
    let ours = [format!("data.root={}", world.display()), "train.checkpoint_every=2".to_string()];
    for s in ours.into_iter().chain(opts.sets.iter().cloned()) {
        base.push("--set".into());
        base.push(s);
    }
    // The world is generated once, outside the timed reference run.
    let gen = base.iter().cloned().chain(["--set".into(), "train.epochs=1".into()]);
    run_to_end(&opts.advent_cli, gen, &opts.out.join("warm-up"))?;
    let reference = opts.out.join("reference");
    let t0 = Instant::now();
    run_to_end(&opts.advent_cli, base.iter().cloned(), &reference)?;
    let wall = t0.elapsed().as_secs_f64();
    progress(&format!("reference run: {wall:.1} s"));
    let mut rng = SplitMix64::new(&[opts.seed, 0x4b11]);
    let mut out = Vec::new();
    for i in 0..opts.runs {
        let dir = opts.out.join(format!("run-{i}"));
        let mut run = KilledRun { dir: dir.clone(), kills: Vec::new(), finished_early: 0, difference: None };
        for k in 0..opts.kills {
            // A resumed process has less left to do: the k-th kill is drawn from a window that
            // shrinks, so that most kills land before the run ends.
            let at = rng.range(0.02, 1.0) * wall * (opts.kills - k) as f64 / opts.kills as f64;
            let mut child = spawn(&opts.advent_cli, base.iter().cloned(), &dir)?;
            let start = Instant::now();
            let deadline = start + Duration::from_secs_f64(at);
            let mut finished = false;
            while Instant::now() < deadline {
                if child.try_wait()?.is_some() {
                    finished = true;
                    break;
                }
                std::thread::sleep(Duration::from_millis(2));
            }
            if finished {
                run.finished_early += 1;
                break;
            }
            child.kill().context("killing advent-cli")?;
            child.wait()?;
            run.kills.push((start.elapsed().as_secs_f64(), checkpoint_step(&dir)));
        }
        run_to_end(&opts.advent_cli, base.iter().cloned(), &dir)?;
        run.difference = compare_runs(&reference, &dir)?;
        progress(&format!(
            "{}: {} kills, {}",
            dir.display(),
            run.kills.len(),
            run.difference.as_deref().unwrap_or("identical")
        ));
        out.push(run);
    }
    Ok((wall, out))
}

/// The report as Markdown.
pub fn render(opts: &KillOptions, wall: f64, runs: &[KilledRun]) -> String {
    let same = runs.iter().filter(|r| r.difference.is_none()).count();
    let killed: usize = runs.iter().map(|r| r.kills.len()).sum();
    let mut s = format!(
        "{same} of {} killed runs ended byte-identical to the uninterrupted one (smoke preset with a checkpoint \
         every 2 steps{}, {killed} kills in all, at most {} a run, seed {}, uninterrupted wall time {wall:.1} s).\n\n\
         | run | killed at (s) → step of the checkpoint left | result |\n|---|---|---|\n",
        runs.len(),
        if opts.sets.is_empty() { String::new() } else { format!(", --set {}", opts.sets.join(" --set ")) },
        opts.kills,
        opts.seed
    );
    for r in runs {
        let kills: Vec<String> = r
            .kills
            .iter()
            .map(|(t, step)| format!("{t:.2} → {}", step.map_or("none".to_string(), |s| s.to_string())))
            .collect();
        let early = if r.finished_early > 0 { " (then it finished before the next kill)" } else { "" };
        let name = r.dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        s.push_str(&format!(
            "| {name} | {}{early} | {} |\n",
            kills.join(", "),
            r.difference.as_deref().unwrap_or("identical")
        ));
    }
    s
}

fn prepare(out: &Path) -> Result<()> {
    if out.exists() {
        let ours = out.join(MARKER).is_file();
        let empty = std::fs::read_dir(out)?.next().is_none();
        if !ours && !empty {
            bail!("{} is not empty and is not a kill-resume folder; choose another --out", out.display());
        }
        if ours {
            std::fs::remove_dir_all(out).with_context(|| format!("clearing {}", out.display()))?;
        }
    }
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join(MARKER), b"made by cargo xtask kill-resume; cleared by its next run\n")?;
    Ok(())
}

/// `advent-cli train ARGS --out DIR --resume-or-start`.
fn train_command(cli: &Path, args: impl Iterator<Item = String>, dir: &Path) -> Command {
    let mut c = Command::new(cli);
    c.args(args).args(["--out".as_ref(), dir.as_os_str(), "--resume-or-start".as_ref()]);
    c
}

fn spawn(cli: &Path, args: impl Iterator<Item = String>, dir: &Path) -> Result<std::process::Child> {
    train_command(cli, args, dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .with_context(|| format!("starting {}", cli.display()))
}

fn run_to_end(cli: &Path, args: impl Iterator<Item = String>, dir: &Path) -> Result<()> {
    let out = train_command(cli, args, dir).output().with_context(|| format!("starting {}", cli.display()))?;
    if !out.status.success() {
        bail!("training into {} failed:\n{}", dir.display(), String::from_utf8_lossy(&out.stderr));
    }
    Ok(())
}

/// The loop position in a checkpoint's metadata (`None` when it has none); an error when
/// the header or the position does not parse.
fn loop_state(bytes: &[u8]) -> Result<Option<LoopState>> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)?;
    match header.metadata().as_ref().and_then(|m| m.get("loop")) {
        Some(s) => Ok(Some(serde_json::from_str(s)?)),
        None => Ok(None),
    }
}

/// The step of the run's checkpoint, if it has a readable one.
fn checkpoint_step(dir: &Path) -> Option<u64> {
    let bytes = std::fs::read(dir.join("checkpoint.safetensors")).ok()?;
    Some(loop_state(&bytes).ok()??.step)
}

/// The first difference between two finished run folders, `None` when they match.
pub fn compare_runs(a: &Path, b: &Path) -> Result<Option<String>> {
    let read = |p: PathBuf| std::fs::read(&p).with_context(|| format!("reading {}", p.display()));
    let (ca, cb) = (read(a.join("checkpoint.safetensors"))?, read(b.join("checkpoint.safetensors"))?);
    let (ta, tb) = (safetensors::SafeTensors::deserialize(&ca)?, safetensors::SafeTensors::deserialize(&cb)?);
    let (mut na, mut nb) = (ta.names(), tb.names());
    na.sort();
    nb.sort();
    if na != nb {
        return Ok(Some("the checkpoints hold different tensors".to_string()));
    }
    for name in na {
        let (x, y) = (ta.tensor(name)?, tb.tensor(name)?);
        if x.shape() != y.shape() || x.dtype() != y.dtype() || x.data() != y.data() {
            return Ok(Some(format!("tensor `{name}` differs")));
        }
    }
    // Wall-clock seconds aside.
    let position =
        |bytes: &[u8]| -> Result<Option<LoopState>> { Ok(loop_state(bytes)?.map(|l| LoopState { seconds: 0.0, ..l })) };
    if position(&ca)? != position(&cb)? {
        return Ok(Some("the loop positions differ".to_string()));
    }
    let logs = |p: &Path| -> Result<Vec<advent_train::EpochLog>> {
        Ok(advent_train::RunDir::new(p)
            .epoch_logs()?
            .into_iter()
            .map(|l| advent_train::EpochLog { seconds: 0.0, ..l })
            .collect())
    };
    let (ea, eb) = (logs(a)?, logs(b)?);
    if ea != eb {
        return Ok(Some(format!("the epoch logs differ ({} and {} lines)", ea.len(), eb.len())));
    }
    for name in ["eval-test.json", "eval-test-oracle.json"] {
        let (x, y) = (std::fs::read(a.join(name)).ok(), std::fs::read(b.join(name)).ok());
        if x != y {
            return Ok(Some(format!("{name} differs")));
        }
    }
    if let Some(tmp) = std::fs::read_dir(b)?.flatten().find(|e| e.file_name().to_string_lossy().contains(".tmp-")) {
        return Ok(Some(format!("a temporary file is left: {}", tmp.file_name().to_string_lossy())));
    }
    Ok(None)
}
