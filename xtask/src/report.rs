//! From run folders to what a reader sees: each run's results read back, the ablation
//! tables as Markdown, LaTeX and CSV with the best cells in bold, the paper's numbers
//! beside them and a verdict line per claim, and the files written with a header saying
//! what made them, or checked against what is on disk (`--check`).
//!
//! Rendering is a pure function of the run folders and this code: everything that varies
//! between two renderings of the same runs (date, commit, wall time) is in the header,
//! which `--check` ignores.

use std::path::{Path, PathBuf};

use advent_data::Split;
use advent_metrics::table::{summary_best, SummaryRow};
use advent_metrics::{Format, MeanStd, Report, Welch};
use advent_train::{EpochLog, EvalLabels, EvalRecord, RunDir};
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::grid::{Claim, Table};
use crate::runs::Run;

/// The significance level of the one-sided tests behind the verdicts.
pub const ALPHA: f64 = 0.05;

/// What one finished run left in its folder.
#[derive(Debug, Clone)]
pub struct RunResult {
    /// Its seed.
    pub seed: u64,
    /// The label-free test evaluation.
    pub test: EvalRecord,
    /// The oracle test evaluation (URs runs).
    pub oracle: Option<EvalRecord>,
    /// Its per-epoch logs.
    pub epochs: Vec<EpochLog>,
}

/// Reads `run`'s results; `None` when it has not been evaluated on the test split yet.
pub fn load(run: &Run) -> Result<Option<RunResult>> {
    let dir = RunDir::new(&run.dir);
    let read = |labels| -> Result<Option<EvalRecord>> {
        let p = dir.eval(Split::Test, labels);
        match std::fs::read_to_string(&p) {
            Ok(t) => {
                Ok(Some(serde_json::from_str(&t).with_context(|| format!("{} is not an evaluation", p.display()))?))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e).with_context(|| format!("reading {}", p.display())),
        }
    };
    let Some(test) = read(EvalLabels::LabelFree)? else { return Ok(None) };
    Ok(Some(RunResult { seed: run.seed, test, oracle: read(EvalLabels::Oracle)?, epochs: dir.epoch_logs()? }))
}

/// The summary row `name` of the reports `f` picks from `runs`; every cell undefined when
/// there are none.
pub fn row_of(name: &str, runs: &[RunResult], f: impl Fn(&RunResult) -> Option<&Report>) -> Result<SummaryRow> {
    let reports: Vec<Report> = runs.iter().filter_map(|r| f(r).cloned()).collect();
    if reports.is_empty() {
        return Ok(SummaryRow { name: name.to_string(), miou: None, mpre: None, mrec: None, mf1: None });
    }
    Ok(SummaryRow::from_reports(name, &reports)?)
}

/// How a claim fares on our runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The difference has the claimed sign and is significant.
    Confirmed,
    /// No significant difference either way (inside the seed noise).
    NotConfirmed,
    /// A significant difference of the opposite sign.
    Reversed,
    /// Too few seeds to test (fewer than 2 in a row).
    Untested,
}

impl Outcome {
    /// The verdict's word.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Confirmed => "confirmed",
            Outcome::NotConfirmed => "not confirmed (inside the seed noise)",
            Outcome::Reversed => "reversed",
            Outcome::Untested => "untested (needs at least 2 seeds a row)",
        }
    }
}

/// One pairwise test of "`a` beats `b`" on mIoU at level `alpha`.
fn pairwise(a: Option<MeanStd>, b: Option<MeanStd>, alpha: f64) -> (Outcome, String) {
    let (Some(a), Some(b)) = (a, b) else { return (Outcome::Untested, "a row has no finished run".to_string()) };
    if a.n < 2 || b.n < 2 {
        return (Outcome::Untested, format!("difference {:+.2} mIoU over {} and {} seeds", a.mean - b.mean, a.n, b.n));
    }
    match Welch::test(&a, &b) {
        Some(w) => {
            let outcome = if w.p_greater < alpha {
                Outcome::Confirmed
            } else if w.p_less < alpha {
                Outcome::Reversed
            } else {
                Outcome::NotConfirmed
            };
            let detail = format!(
                "difference {:+.2} mIoU (SE {:.2}; Welch t = {:.2}, df {:.1}, one-sided p = {:.3})",
                w.diff, w.se, w.t, w.df, w.p_greater
            );
            (outcome, detail)
        }
        None => {
            // Both rows without any spread over seeds: the means are the whole story.
            let d = a.mean - b.mean;
            let outcome = if d > 0.0 {
                Outcome::Confirmed
            } else if d < 0.0 {
                Outcome::Reversed
            } else {
                Outcome::NotConfirmed
            };
            (outcome, format!("difference {d:+.2} mIoU, no spread over seeds"))
        }
    }
}

/// The verdict of `claim` over `rows` (ours) with the paper's rows beside: the outcome and
/// its line. "Best" tests the row against each other one at level α/(rows − 1)
/// (Bonferroni), confirmed only if it beats all, reversed if any beats it.
pub fn verdict(claim: Claim, statement: &str, rows: &[SummaryRow], paper: &[SummaryRow]) -> (Outcome, String) {
    let miou = |rs: &[SummaryRow], i: usize| rs[i].miou;
    let (outcome, detail, paper_note) = match claim {
        Claim::Beats { a, b } => {
            let (o, d) = pairwise(miou(rows, a), miou(rows, b), ALPHA);
            let p = paper_diff(paper, a, b);
            (
                o,
                format!("{} − {}: {d}", rows[a].name, rows[b].name),
                format!("{} − {}: {p}", paper[a].name, paper[b].name),
            )
        }
        Claim::Best { a } => {
            let others: Vec<usize> = (0..rows.len()).filter(|&i| i != a).collect();
            let alpha = ALPHA / others.len() as f64;
            let tests: Vec<(usize, Outcome, String)> = others
                .iter()
                .map(|&b| (b, pairwise(miou(rows, a), miou(rows, b), alpha)))
                .map(|(b, (o, d))| (b, o, d))
                .collect();
            let outcome = if tests.iter().any(|t| t.1 == Outcome::Untested) {
                Outcome::Untested
            } else if tests.iter().any(|t| t.1 == Outcome::Reversed) {
                Outcome::Reversed
            } else if tests.iter().all(|t| t.1 == Outcome::Confirmed) {
                Outcome::Confirmed
            } else {
                Outcome::NotConfirmed
            };
            let detail: Vec<String> =
                tests.iter().map(|(b, _, d)| format!("{} − {}: {d}", rows[a].name, rows[*b].name)).collect();
            let best_paper = (0..paper.len())
                .max_by(|&i, &j| paper_mean(paper, i).total_cmp(&paper_mean(paper, j)))
                .expect("a table has rows");
            let note = format!("highest mIoU is {} ({:.2})", paper[best_paper].name, paper_mean(paper, best_paper));
            (outcome, format!("{}; each at α = {alpha:.3}", detail.join("; ")), note)
        }
    };
    (outcome, format!("- **{statement}**: {}. {detail}. Paper: {paper_note}.", outcome.as_str()))
}

fn paper_mean(paper: &[SummaryRow], i: usize) -> f64 {
    paper[i].miou.map_or(f64::NAN, |m| m.mean)
}

fn paper_diff(paper: &[SummaryRow], a: usize, b: usize) -> String {
    format!("{:+.2} mIoU", paper_mean(paper, a) - paper_mean(paper, b))
}

/// What produced a set of outputs, for their headers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// The command line that trained the grid.
    pub command: String,
    /// `git describe`-style commit of the tree that trained it.
    pub commit: String,
    /// The machine it trained on.
    pub device: String,
    /// The date it finished (UTC, YYYY-MM-DD).
    pub date: String,
    /// The preset.
    pub preset: String,
    /// The seeds, 0..seeds.
    pub seeds: u64,
    /// Wall-clock seconds of that command (it may have resumed runs that earlier ones began).
    pub wall_s: f64,
    /// Runs it trained (or resumed), and runs it found finished.
    pub trained: usize,
    /// Runs of the grid.
    pub runs: usize,
    /// The sum over the grid's runs of their logged epoch times, in seconds.
    pub train_s: f64,
}

impl Provenance {
    /// The provenance file `name` in `out`, if any.
    pub fn read(out: &Path, name: &str) -> Result<Option<Provenance>> {
        let p = out.join(name);
        match std::fs::read_to_string(&p) {
            Ok(t) => Ok(Some(
                serde_json::from_str(&t).with_context(|| format!("{} is not a provenance record", p.display()))?,
            )),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e).with_context(|| format!("reading {}", p.display())),
        }
    }

    /// The header lines of a file made from this grid.
    pub fn header(prov: Option<&Provenance>, render_command: &str) -> Vec<String> {
        let mut lines = Vec::new();
        match prov {
            Some(p) => {
                lines.push(format!("Trained by: {}", p.command));
                lines.push(format!("Commit: {}; device: {}; date: {}", p.commit, p.device, p.date));
                lines.push(format!(
                    "Preset {}, seeds 0..{} ({} runs); grid wall time {} (that command trained {} of the {} runs; the runs' own epoch times add up to {})",
                    p.preset,
                    p.seeds,
                    p.runs,
                    crate::runs::hms(std::time::Duration::from_secs_f64(p.wall_s)),
                    p.trained,
                    p.runs,
                    crate::runs::hms(std::time::Duration::from_secs_f64(p.train_s)),
                ));
            }
            None => lines.push("Trained by: unknown (no provenance record beside the outputs)".to_string()),
        }
        lines.push(format!("Rendered by: {render_command} at commit {} on {}", commit(), today()));
        lines
    }
}

/// One file to write.
#[derive(Debug, Clone)]
pub struct Output {
    /// Its file name in the output folder.
    pub name: String,
    /// What goes in it after the header.
    pub body: Body,
}

/// A file's content.
#[derive(Debug, Clone)]
pub enum Body {
    /// Text (Markdown, LaTeX or CSV, by the name's extension).
    Text(String),
    /// An RGB figure.
    Png(image::RgbImage),
}

/// `body` with `header` in the comment syntax of `name`'s format.
fn with_header(name: &str, header: &[String], body: &str) -> String {
    let ext = Path::new(name).extension().and_then(|e| e.to_str()).unwrap_or("");
    let mut out = String::new();
    match ext {
        "md" => {
            out += "<!--\n";
            for l in header {
                out += &format!("{l}\n");
            }
            out += "-->\n\n";
        }
        // `%%`, so that the body's own `%` comments are not taken for the header.
        "tex" => header.iter().for_each(|l| out += &format!("%% {l}\n")),
        _ => header.iter().for_each(|l| out += &format!("# {l}\n")),
    }
    out + body
}

/// The body of a text file written by [`write`]: what follows its header.
fn strip_header(name: &str, text: &str) -> String {
    let ext = Path::new(name).extension().and_then(|e| e.to_str()).unwrap_or("");
    match ext {
        "md" => match (text.starts_with("<!--\n"), text.find("\n-->\n\n")) {
            (true, Some(i)) => text[i + 6..].to_string(),
            _ => text.to_string(),
        },
        "tex" => text.lines().skip_while(|l| l.starts_with("%% ")).map(|l| format!("{l}\n")).collect(),
        _ => text.lines().skip_while(|l| l.starts_with("# ")).map(|l| format!("{l}\n")).collect(),
    }
}

/// Writes `outputs` into `out` with `header`, each file atomically (a temporary file in the
/// same folder renamed over it).
pub fn write(out: &Path, outputs: &[Output], header: &[String]) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    for o in outputs {
        let path = out.join(&o.name);
        let bytes = match &o.body {
            Body::Text(t) => with_header(&o.name, header, t).into_bytes(),
            Body::Png(img) => advent_plot::encode_png(img, &header.join("\n"))?,
        };
        let tmp = out.join(format!(".{}.tmp", o.name));
        std::fs::write(&tmp, &bytes).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    }
    Ok(())
}

/// Fails, naming every file, where what is on disk in `out` differs from `outputs` (headers
/// aside; figures compared pixel by pixel, see [`same_figure`]) or is missing.
pub fn check(out: &Path, outputs: &[Output]) -> Result<()> {
    let mut stale: Vec<String> = Vec::new();
    for o in outputs {
        let path = out.join(&o.name);
        let same = match &o.body {
            Body::Text(t) => match std::fs::read_to_string(&path) {
                Ok(disk) => strip_header(&o.name, &disk) == *t,
                Err(_) => false,
            },
            Body::Png(img) => match image::open(&path) {
                Ok(disk) => same_figure(&disk.to_rgb8(), img),
                Err(_) => false,
            },
        };
        if !same {
            stale.push(path.display().to_string());
        }
    }
    if !stale.is_empty() {
        bail!("stale against the run folders or the code (rerun with --render-only to update): {}", stale.join(", "));
    }
    Ok(())
}

/// Whether two renderings are the same figure: equal sizes and at most 0.1% of the pixels
/// different. The slack is for the system's libm (plotters places ticks with `log10` and
/// `powf`, which glibc may round differently on another processor); a changed number or
/// label moves far more pixels than that.
pub fn same_figure(a: &image::RgbImage, b: &image::RgbImage) -> bool {
    if a.dimensions() != b.dimensions() {
        return false;
    }
    let differ = a.pixels().zip(b.pixels()).filter(|(p, q)| p != q).count();
    differ * 1000 <= (a.width() * a.height()) as usize
}

/// The outputs of one ablation table: `ID.md`, `ID.tex`, `ID.csv` and the curves
/// `ID-val-miou.png`, `ID-val-mf1.png`. `results[r]` holds row `r`'s finished runs;
/// `intro` describes the base config and the evaluation.
pub fn table_outputs(table: &Table, results: &[Vec<RunResult>], intro: &str, preset: &str) -> Result<Vec<Output>> {
    let ours: Vec<SummaryRow> = table
        .rows
        .iter()
        .zip(results)
        .map(|(row, runs)| row_of(row.label, runs, |r| Some(&r.test.overall)))
        .collect::<Result<_>>()?;
    let paper: Vec<SummaryRow> = table.rows.iter().map(|r| crate::grid::paper_row(r.label, &r.paper)).collect();
    let verdicts: Vec<String> = table.claims.iter().map(|(c, s)| verdict(*c, s, &ours, &paper).1).collect();
    let seeds: Vec<String> =
        table.rows.iter().zip(results).map(|(row, runs)| format!("{} {}", row.label, runs.len())).collect();

    let mut md = format!(
        "# {}\n\n{intro} This table varies only {}; every other key is the base's.\n\n",
        table.title, table.varies
    );
    md += "Ours: test split, label-free evaluation; mean ± sample std over seeds, the best mean of each column in bold.\n\n";
    md += &summary_best(&ours, table.first, Format::Markdown);
    md += &format!("\nFinished runs per row: {}.\n", seeds.join(", "));
    // Validation curves over the seeds, per row: mIoU and mF1; the mIoU ones also say
    // whether training ran long enough.
    let curves: Vec<(&str, &str, Vec<advent_plot::Series>)> = [
        ("mIoU", "miou", (|l: &EpochLog| l.val_miou.flatten()) as fn(&EpochLog) -> Option<f64>),
        ("mF1", "mf1", |l: &EpochLog| l.val_mf1.flatten()),
    ]
    .into_iter()
    .map(|(metric, file, get)| {
        let series = table
            .rows
            .iter()
            .zip(results)
            .map(|(row, runs)| {
                advent_plot::Series::over_seeds(
                    row.label,
                    runs.iter().map(|r| r.epochs.iter().filter_map(move |l| Some((l.epoch, get(l)?)))),
                )
            })
            .collect();
        (metric, file, series)
    })
    .collect();
    let val = &curves[0].2;
    if let Some(line) = plateau(val) {
        md += &format!("\n{line}\n");
    }
    md += &format!(
        "\n## Verdicts\n\nOn test mIoU, Welch's one-sided t-test over seeds at α = {ALPHA} (a claim is confirmed only when the \
         difference is significant in its direction, reversed when significant the other way).\n\n{}\n",
        verdicts.join("\n")
    );
    let mut tex = format!("% {}: ours (test split, label-free; mean $\\pm$ sample std over seeds)\n", table.title);
    tex += &summary_best(&ours, table.first, Format::Latex);
    let mut csv = prefixed_csv("ours-label-free", &summary_best(&ours, table.first, Format::Csv), true);

    if table.oracle {
        let oracle_rows: Vec<(usize, SummaryRow)> = table
            .rows
            .iter()
            .zip(results)
            .enumerate()
            .filter(|(_, (_, runs))| runs.iter().any(|r| r.oracle.is_some()))
            .map(|(i, (row, runs))| Ok((i, row_of(row.label, runs, |r| r.oracle.as_ref().map(|o| &o.overall))?)))
            .collect::<Result<_>>()?;
        md += "\n## Label-free against oracle evaluation\n\nThe same runs, scored with the unfolding fed the ground truth \
               (oracle, label leakage) and the network's own argmax (label-free, what a deployed model can do).\n\n";
        md += "| Loss | mIoU label-free | mIoU oracle | oracle − label-free |\n|:--|--:|--:|--:|\n";
        for (i, o) in &oracle_rows {
            let lf = ours[*i].miou;
            let diff = match (lf, o.miou) {
                (Some(a), Some(b)) => format!("{:+.2}", b.mean - a.mean),
                _ => "—".to_string(),
            };
            md += &format!("| {} | {} | {} | {diff} |\n", o.name, cell(lf), cell(o.miou));
        }
        let rows: Vec<SummaryRow> = oracle_rows.into_iter().map(|(_, r)| r).collect();
        tex += "% the same runs, oracle evaluation (the unfolding saw the ground truth)\n";
        tex += &summary_best(&rows, table.first, Format::Latex);
        csv += &prefixed_csv("ours-oracle", &summary_best(&rows, table.first, Format::Csv), false);
    }

    md += &format!(
        "\n## The paper's numbers\n\nFrom {} of the paper (its CARLA_ADV data, ResNet DeepLabv3+, 200 epochs on GPUs; \
         the number of seeds is not stated). For reference only: their data, model size and schedule are not ours.\n\n",
        table.paper_ref
    );
    md += &summary_best(&paper, table.first, Format::Markdown);
    tex += "% the paper's numbers\n";
    tex += &summary_best(&paper, table.first, Format::Latex);
    csv += &prefixed_csv("paper", &summary_best(&paper, table.first, Format::Csv), false);

    let mut outputs = vec![
        Output { name: format!("{}.md", table.id), body: Body::Text(md) },
        Output { name: format!("{}.tex", table.id), body: Body::Text(tex) },
        Output { name: format!("{}.csv", table.id), body: Body::Text(csv) },
    ];
    for (metric, file, series) in &curves {
        let title = format!("{}: validation {metric} by epoch ({preset}; mean, band ±1 std over seeds)", table.figure);
        let img = advent_plot::curves(&title, &format!("validation {metric} (%)"), series, advent_plot::Axis::Percent)?;
        outputs.push(Output { name: format!("{}-val-{file}.png", table.id), body: Body::Png(img) });
    }
    Ok(outputs)
}

/// Whether training ran long enough to compare: each row's change in mean validation mIoU
/// over the last quarter of its epochs, beside its seed std at the end. `None` without
/// curves of at least 4 epochs.
pub fn plateau(series: &[advent_plot::Series]) -> Option<String> {
    let parts: Vec<String> = series
        .iter()
        .filter_map(|s| {
            let last = s.points.last()?;
            let from_epoch = (last.0 - (last.0 / 4.0).floor()).max(1.0);
            let from = s.points.iter().find(|p| p.0 == from_epoch)?;
            let spread = if s.seeds < 2 { "1 seed".to_string() } else { format!("seed std {:.2}", last.2) };
            (last.0 >= 4.0).then(|| format!("{} {:+.2} ({spread})", s.name, last.1 - from.1))
        })
        .collect();
    let epochs = series.iter().filter_map(|s| s.points.last()).map(|p| p.0).fold(0.0, f64::max);
    (!parts.is_empty()).then(|| {
        format!(
            "Did training run long enough? Mean validation mIoU over the last quarter of the epochs (from epoch {} to {}): {}.",
            epochs - (epochs / 4.0).floor(),
            epochs,
            parts.join(", ")
        )
    })
}

/// `mean ± std`, the mean alone, or `—`.
pub fn cell(c: Option<MeanStd>) -> String {
    match c {
        None => "—".to_string(),
        Some(MeanStd { mean, std: None, .. }) => format!("{mean:.2}"),
        Some(MeanStd { mean, std: Some(s), .. }) => format!("{mean:.2} ± {s:.2}"),
    }
}

/// `csv` with a first column `source` = `source`; the header row kept when `header`.
fn prefixed_csv(source: &str, csv: &str, header: bool) -> String {
    csv.lines()
        .enumerate()
        .filter(|(i, _)| header || *i > 0)
        .map(|(i, l)| if i == 0 { format!("source,{l}\n") } else { format!("{source},{l}\n") })
        .collect()
}

/// The commit of the working tree (`abc1234`, with `-dirty` when tracked files changed).
pub fn commit() -> String {
    let run = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match run(&["rev-parse", "--short=7", "HEAD"]) {
        Some(c) => {
            let dirty = run(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{c}-dirty")
            } else {
                c
            }
        }
        None => "unknown".to_string(),
    }
}

/// The machine, in words: the CPU model and the threads the runs used.
pub fn device(threads: usize) -> String {
    let model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, m)| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let s = if threads == 1 { "" } else { "s" };
    format!("CPU {model}, {cores} cores, {threads} thread{s} a run")
}

/// Today's date, UTC, as YYYY-MM-DD.
pub fn today() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let (y, m, d) = civil_from_days((secs / 86_400) as i64);
    format!("{y:04}-{m:02}-{d:02}")
}

/// The proleptic Gregorian date of `days` since 1970-01-01 (H. Hinnant's algorithm).
pub fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// The default output folder of a preset.
pub fn default_out(preset: &str) -> PathBuf {
    PathBuf::from("docs/results").join(preset)
}
