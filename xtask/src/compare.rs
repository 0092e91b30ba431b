//! `cargo xtask compare`: Advent against every model the project can train, on the data at
//! hand: the main table (with the paper's beside it), the complexity table (parameters,
//! GFLOPs and MACs, frames/s measured here by `advent-cli bench`), mIoU per test condition,
//! and the qualitative grid (frame, ground truth, each method's prediction, one row per
//! condition).
//!
//! The inputs of every output live under the runs folder (evaluations, `bench.json`, the
//! grid's frames and predictions as small PNGs), so `--render-only` and `--check` need
//! neither the checkpoints nor the data set.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use advent_metrics::table::{summary_best, SummaryRow};
use advent_metrics::{Format, MeanStd};
use advent_train::bench::BenchReport;
use advent_train::config::Config;
use anyhow::{Context, Result};

use crate::grid::{self, Model};
use crate::report::{self, cell, row_of, Body, Output, RunResult};
use crate::runs::Run;

/// The name of the qualitative grid's folder under the runs folder.
pub const FRAMES: &str = "grid-frames";

/// Measures each model's cost with `advent-cli bench` into `RUNS/SLUG/bench.json`, unless
/// it is there already.
pub fn bench(bin: &Path, preset: &str, models: &[(Model, Run)], iterations: usize, threads: usize) -> Result<()> {
    for (m, run) in models {
        let path = bench_path(run);
        if path.is_file() {
            continue;
        }
        eprintln!("measuring the cost of {} (advent-cli bench, {iterations} iterations)", m.name);
        let mut args = vec!["bench".to_string(), "--preset".into(), preset.to_string()];
        for s in run.sets.iter().filter(|s| !s.starts_with("train.seed=")) {
            args.push("--set".into());
            args.push(s.clone());
        }
        args.extend(["--iterations".into(), iterations.to_string(), "--json".into(), path.display().to_string()]);
        let log = path.with_extension("log");
        crate::runs::run_cli(bin, &args, threads, &log, &mut |_| {})?;
    }
    Ok(())
}

fn bench_path(run: &Run) -> PathBuf {
    run.dir.parent().expect("a run folder has a parent").join("bench.json")
}

/// One row of the qualitative grid: a test condition, its sequence and frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GridRow {
    /// The condition (weather) name.
    pub condition: String,
    /// The sequence's folder of frames.
    pub frames_dir: PathBuf,
    /// File stem of the chosen frame.
    pub stem: String,
    /// A file-name-safe name of the sequence.
    pub key: String,
}

/// The qualitative grid's rows: the first test sequence of each condition, at its last
/// frame (the one with the most temporal context), whose frame and coloured ground truth
/// are copied to `RUNS/grid-frames/KEY-rgb.png` and `KEY-gt.png`.
pub fn prepare_grid(cfg: &Config, runs: &Path) -> Result<Vec<GridRow>> {
    let ds = advent_data::Dataset::open(&cfg.data.root, &advent_data::LoadOptions::default())
        .with_context(|| format!("opening {} for the prediction grid", cfg.data.root.display()))?;
    let dir = runs.join(FRAMES);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut rows = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for (si, seq) in ds.sequences.iter().enumerate() {
        let condition = seq.weather.clone().unwrap_or_else(|| "unknown".to_string());
        if seq.split != advent_data::Split::Test || seq.frames.is_empty() || !seen.insert(condition.clone()) {
            continue;
        }
        let t = seq.frames.len() - 1;
        let frame = &seq.frames[t];
        let key: String = seq.name.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).collect();
        let stem = frame.image.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let [rgb_file, gt_file] = frame_files(runs, &key);
        let rgb = ds.read_rgb(si, t)?;
        image::RgbImage::from_raw(rgb.width, rgb.height, rgb.data)
            .expect("a frame holds width × height × 3 bytes")
            .save(&rgb_file)?;
        let label = ds.read_label(si, t)?;
        let gt = image::RgbImage::from_fn(label.width, label.height, |x, y| {
            let id = label.data[(y * label.width + x) as usize];
            image::Rgb(if id == advent_data::classes::IGNORE { [0, 0, 0] } else { ds.classes.color(id) })
        });
        gt.save(&gt_file)?;
        let frames_dir = frame.image.parent().expect("a frame has a folder").to_path_buf();
        rows.push(GridRow { condition, frames_dir, stem, key });
    }
    let list: String = rows.iter().map(|r| format!("{}\t{}\n", r.key, r.condition)).collect();
    std::fs::write(dir.join("rows.tsv"), list)
        .with_context(|| format!("writing {}", dir.join("rows.tsv").display()))?;
    Ok(rows)
}

/// Predicts each grid row's sequence with `run` (streaming, so LSM sees the frames before)
/// and keeps the chosen frame as `RUN_PARENT/grid/KEY.png`.
pub fn predict_grid(bin: &Path, run: &Run, rows: &[GridRow], threads: usize) -> Result<()> {
    let keep = grid_dir(run);
    for r in rows {
        let target = keep.join(format!("{}.png", r.key));
        if target.is_file() {
            continue;
        }
        let tmp = keep.join(format!(".predict-{}", r.key));
        let _ = std::fs::remove_dir_all(&tmp);
        let args: Vec<String> = vec![
            "predict".into(),
            "--run".into(),
            run.dir.display().to_string(),
            "--input".into(),
            r.frames_dir.display().to_string(),
            "--out".into(),
            tmp.display().to_string(),
        ];
        crate::runs::run_cli(bin, &args, threads, &keep.join("predict.log"), &mut |_| {})?;
        std::fs::rename(tmp.join(format!("{}.png", r.stem)), &target)
            .with_context(|| format!("keeping the prediction of {} as {}", r.key, target.display()))?;
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    Ok(())
}

/// The comparison's outputs: `main.{md,tex,csv}`, `complexity.md`, `conditions.md` and,
/// when its inputs are there, `predictions.png`. `results[m]` holds model `m`'s finished
/// runs; `data_name` names the data set of the column group.
pub fn outputs(
    models: &[(Model, Run)],
    results: &[Vec<RunResult>],
    runs_root: &Path,
    data_name: &str,
    intro: &str,
) -> Result<Vec<Output>> {
    let ours: Vec<SummaryRow> = models
        .iter()
        .zip(results)
        .map(|((m, _), rs)| row_of(m.name, rs, |r| Some(&r.test.overall)))
        .collect::<Result<_>>()?;
    let counts: Vec<String> =
        models.iter().zip(results).map(|((m, _), rs)| format!("{} {}", m.name, rs.len())).collect();

    // The main table.
    let mut md = format!("# Advent against the baselines\n\n{intro}\n\n");
    md += &format!(
        "## Ours: {data_name}, test split\n\nLabel-free evaluation; mean ± sample std over seeds, the best mean of each column in \
         bold. Finished runs: {}.\n\n",
        counts.join(", ")
    );
    md += &summary_best(&ours, "Method", Format::Markdown);
    md += "\nTemporal consistency, test split (VSPW's mVC_k, k = 8 and 16: of the pixels whose true class stays the same \
           over k consecutive frames, the share whose predicted class stays the same too; the paper reports none):\n\n";
    md += &temporal_table(models, results)?;
    md += "\n## The paper's Table \"perf_comp\"\n\nIts numbers, for reference (its data, full-size models, 200 epochs on GPUs; \
           its HRDA has the MiT-B5 encoder).\n\n";
    let all: Vec<(String, grid::PaperPerf)> = models.iter().map(|(m, _)| (m.name.to_string(), m.paper)).collect();
    for (g, name) in ["Apolloscape", "CARLA_ADV"].iter().enumerate() {
        let rows: Vec<SummaryRow> = all.iter().map(|(n, p)| grid::paper_row(n, &p[g])).collect();
        md += &format!("\n{name}:\n\n");
        md += &summary_best(&rows, "Method", Format::Markdown);
    }
    let tex = format!("% ours: {data_name}, test split, label-free\n{}", summary_best(&ours, "Method", Format::Latex));
    let csv = summary_best(&ours, "Method", Format::Csv);

    // The complexity table.
    let mut cx = format!(
        "# Complexity\n\n{intro}\n\nMeasured here by `advent-cli bench` (the code behind every number below; FLOPs = 2 × \
         multiply-adds of one forward pass of one image, the unfolding not counted; frames/s of batch-1 inference, median of \
         its runs) at the preset's input size. The paper's Table \"flops_and_fps\" beside it (its input size and GPUs).\n\n"
    );
    cx += "| Model | Parameters (M) | GFLOPs | GMACs | frames/s | device | input | paper GFLOPs | paper FPS |\n";
    cx += "|:--|--:|--:|--:|--:|:--|:--|--:|--:|\n";
    for (m, run) in models {
        let path = bench_path(run);
        let (params, gflops, gmacs, fps, device, input) = match std::fs::read_to_string(&path) {
            Ok(t) => {
                let b: BenchReport =
                    serde_json::from_str(&t).with_context(|| format!("{} is not a bench report", path.display()))?;
                (
                    format!("{:.3}", b.parameters as f64 / 1e6),
                    format!("{:.3}", b.gflops),
                    format!("{:.3}", b.gflops / 2.0),
                    format!("{:.1}", b.inference_fps),
                    b.device.clone(),
                    format!("{}×{}", b.size[0], b.size[1]),
                )
            }
            Err(_) => ("—".into(), "—".into(), "—".into(), "—".into(), "not measured".into(), "—".into()),
        };
        cx += &format!(
            "| {} | {params} | {gflops} | {gmacs} | {fps} | {device} | {input} | {:.2} | {:.2} |\n",
            m.name, m.paper_cost.0, m.paper_cost.1
        );
    }

    // mIoU per test condition.
    let mut conditions: BTreeMap<String, Vec<Option<MeanStd>>> = BTreeMap::new();
    for (k, rs) in results.iter().enumerate() {
        let names: std::collections::BTreeSet<&String> = rs.iter().flat_map(|r| r.test.by_weather.keys()).collect();
        for name in names {
            let v: Vec<f64> = rs.iter().filter_map(|r| r.test.by_weather.get(name).and_then(|x| x.miou)).collect();
            let e = conditions.entry(name.clone()).or_insert_with(|| vec![None; models.len()]);
            e[k] = if v.is_empty() { None } else { Some(MeanStd::of(&v)?) };
        }
    }
    let mut cond = format!(
        "# mIoU per test condition\n\n{intro}\n\nTest split, label-free, mean ± sample std over seeds; one row per held-out \
         weather or mixture, so a reader sees where temporal context helps.\n\n| Condition |"
    );
    for (m, _) in models {
        cond += &format!(" {} |", m.name);
    }
    cond += "\n|:--|";
    cond += &"--:|".repeat(models.len());
    cond += "\n";
    for (name, cells) in &conditions {
        cond += &format!("| {} |", name.replace('|', "\\|"));
        for c in cells {
            cond += &format!(" {} |", cell(*c));
        }
        cond += "\n";
    }

    let mut out = vec![
        Output { name: "main.md".into(), body: Body::Text(md) },
        Output { name: "main.tex".into(), body: Body::Text(tex) },
        Output { name: "main.csv".into(), body: Body::Text(csv) },
        Output { name: "complexity.md".into(), body: Body::Text(cx) },
        Output { name: "conditions.md".into(), body: Body::Text(cond) },
    ];
    if let Some(img) = prediction_grid(models, runs_root)? {
        out.push(Output { name: "predictions.png".into(), body: Body::Png(img) });
    }
    Ok(out)
}

/// `RUNS/grid-frames/KEY-rgb.png` and `KEY-gt.png`: the frame and ground truth of a grid row.
fn frame_files(runs: &Path, key: &str) -> [PathBuf; 2] {
    let dir = runs.join(FRAMES);
    [dir.join(format!("{key}-rgb.png")), dir.join(format!("{key}-gt.png"))]
}

/// Where [`predict_grid`] keeps `run`'s predictions: `RUN_PARENT/grid`.
fn grid_dir(run: &Run) -> PathBuf {
    run.dir.parent().expect("a run folder has a parent").join("grid")
}

/// The grid's rows as `rows.tsv` lists them: the condition and the files of its cells in
/// column order (frame, ground truth, each model's prediction); `None` without the list.
fn grid_files(models: &[(Model, Run)], runs: &Path) -> Option<Vec<(String, Vec<PathBuf>)>> {
    let list = std::fs::read_to_string(runs.join(FRAMES).join("rows.tsv")).ok()?;
    let rows = list.lines().filter_map(|l| l.split_once('\t')).map(|(key, condition)| {
        let mut files = frame_files(runs, key).to_vec();
        files.extend(models.iter().map(|(_, r)| grid_dir(r).join(format!("{key}.png"))));
        (condition.to_string(), files)
    });
    Some(rows.collect())
}

/// The qualitative grid from the files [`prepare_grid`] and [`predict_grid`] left, or
/// `None` when they are not there (the grid has not been predicted yet).
fn prediction_grid(models: &[(Model, Run)], runs: &Path) -> Result<Option<image::RgbImage>> {
    let Some(files) = grid_files(models, runs) else { return Ok(None) };
    let mut columns = vec!["frame".to_string(), "ground truth".to_string()];
    columns.extend(models.iter().map(|(m, _)| m.name.to_string()));
    let mut rows = Vec::new();
    for (condition, paths) in files {
        let mut cells = Vec::new();
        for p in &paths {
            match image::open(p) {
                Ok(i) => cells.push(i.to_rgb8()),
                Err(_) => return Ok(None),
            }
        }
        rows.push((condition, cells));
    }
    if rows.is_empty() {
        return Ok(None);
    }
    let title = "Predictions on the test split, one row per condition (seed 0, label-free, CARLA palette)";
    Ok(Some(advent_plot::image_grid(title, &columns, &rows)?))
}

/// Whether the grid's files are all there already (then neither the data set nor the
/// checkpoints are needed again, as in a clean clone of committed results).
pub fn grid_complete(models: &[(Model, Run)], runs: &Path) -> bool {
    grid_files(models, runs).is_some_and(|rows| rows.iter().flat_map(|(_, f)| f).all(|p| p.is_file()))
}

/// The name of the severity sweeps' folder under the runs folder.
pub const ROBUSTNESS: &str = "robustness";

/// The test drives each sweep re-renders.
pub const SWEEP_DRIVES: usize = 4;

/// Sweeps every run of every model along each weather axis with `advent-cli robustness`
/// into `RUNS/robustness/AXIS.json`: the runs that file does not hold yet, all of them when
/// there is no such file, none when it holds them all (the rendered levels are cached beside
/// the data, not here). A partial sweep goes to `RUNS/robustness/.partial` and is merged in.
pub fn robustness(bin: &Path, per_model: &[Vec<Run>], runs_root: &Path, threads: usize) -> Result<()> {
    use advent_train::robustness::Sweep;
    let out = runs_root.join(ROBUSTNESS);
    let want: Vec<PathBuf> = per_model.iter().flatten().map(|r| r.dir.clone()).collect();
    for axis in advent_data::sweep::Axis::ALL {
        // Runs of the grid missing from an axis's sweep (a model added to the grid) are swept
        // alone and merged into it; an axis without a readable sweep is swept whole.
        let path = out.join(format!("{}.json", axis.as_str()));
        let earlier: Option<Sweep> = std::fs::read_to_string(&path).ok().and_then(|t| serde_json::from_str(&t).ok());
        let has = |w: &PathBuf| earlier.as_ref().is_some_and(|s| s.runs.iter().any(|r| r.run == *w));
        let missing: Vec<PathBuf> = want.iter().filter(|w| !has(w)).cloned().collect();
        if missing.is_empty() {
            continue;
        }
        let partial = earlier.is_some() && missing.len() < want.len();
        let dest = if partial { out.join(".partial") } else { out.clone() };
        eprintln!(
            "sweeping {} severity over {} runs (advent-cli robustness){}",
            axis.as_str(),
            missing.len(),
            if partial { ", merged into the earlier sweep of the others" } else { "" }
        );
        let mut args = vec!["robustness".to_string()];
        for r in &missing {
            args.extend(["--run".to_string(), r.display().to_string()]);
        }
        args.extend([
            "--axis".into(),
            axis.as_str().into(),
            "--sequences".into(),
            SWEEP_DRIVES.to_string(),
            "--out".into(),
            dest.display().to_string(),
        ]);
        crate::runs::run_cli(bin, &args, threads, &out.join(format!("{}.log", axis.as_str())), &mut |_| {})?;
        if let (true, Some(earlier)) = (partial, earlier) {
            let new_path = dest.join(format!("{}.json", axis.as_str()));
            let new: Sweep = serde_json::from_str(&std::fs::read_to_string(&new_path)?)
                .with_context(|| format!("reading {}", new_path.display()))?;
            let merged = earlier
                .merge(new, &want)
                .with_context(|| format!("merging into {} (delete it to sweep every run again)", path.display()))?;
            merged.write(&out)?;
            std::fs::remove_dir_all(&dest).with_context(|| format!("removing {}", dest.display()))?;
        }
    }
    Ok(())
}

/// Evaluates again, with `advent-cli eval`, every run whose `eval-test.json` predates the
/// temporal consistency (its record has no `temporal`), rewriting that file: the same
/// scores, now with mVC.
pub fn reevaluate(bin: &Path, runs: &[Run], threads: usize) -> Result<()> {
    for run in runs {
        let Some(r) = report::load(run)? else { continue };
        if r.test.temporal.is_some() {
            continue;
        }
        eprintln!("evaluating {} again for its temporal consistency", run.dir.display());
        let path = run.dir.join("eval-test.json");
        let args: Vec<String> = vec![
            "eval".into(),
            "--run".into(),
            run.dir.display().to_string(),
            "--ur-labels".into(),
            "label-free".into(),
            "--json".into(),
            path.display().to_string(),
        ];
        let log = run.dir.parent().expect("a run folder has a parent").join(format!("seed-{}.eval.log", run.seed));
        crate::runs::run_cli(bin, &args, threads, &log, &mut |_| {})?;
    }
    Ok(())
}

/// The sweeps' outputs: `robustness.md` (per axis, mIoU and mVC_8 per level, mean ± std over
/// each model's seeds) and `robustness-AXIS.png` (mIoU against severity, a line and a ±1 std
/// band a model), from the `RUNS/robustness/AXIS.json` files there are.
pub fn robustness_outputs(
    models: &[Model],
    per_model: &[Vec<Run>],
    runs_root: &Path,
    intro: &str,
) -> Result<Vec<Output>> {
    use advent_train::robustness::Sweep;
    let mut md = format!(
        "# Robustness to weather severity\n\n{intro}\n\nThe same {SWEEP_DRIVES} test drives of the weather world, \
         re-rendered at each severity level of one axis with everything but the weather fixed (level 0 is ClearNoon on \
         every axis; the mapping of a level to CARLA's parameters is in advent-data's `sweep` module), each run evaluated \
         at each level label-free (`advent-cli robustness`). Cells: mean ± sample std over seeds.\n"
    );
    let mut out = Vec::new();
    for axis in advent_data::sweep::Axis::ALL {
        let path = runs_root.join(ROBUSTNESS).join(format!("{}.json", axis.as_str()));
        let Ok(text) = std::fs::read_to_string(&path) else { continue };
        let sweep: Sweep = serde_json::from_str(&text).with_context(|| format!("{} is not a sweep", path.display()))?;
        // For each model, each level: the values of its seeds.
        let values = |get: fn(&advent_train::robustness::LevelScore) -> Option<f64>| -> Vec<Vec<Vec<f64>>> {
            per_model
                .iter()
                .map(|runs| {
                    (0..sweep.levels.len())
                        .map(|i| {
                            sweep
                                .runs
                                .iter()
                                .filter(|r| runs.iter().any(|run| same_run(&run.dir, &r.run)))
                                .filter_map(|r| get(&r.levels[i]))
                                .collect()
                        })
                        .collect()
                })
                .collect()
        };
        let (miou, mvc) = (values(|s| s.miou), values(|s| s.mvc8));
        for (what, v) in [("mIoU", &miou), ("mVC8", &mvc)] {
            md += &format!("\n## {}: test {what}\n\n| level |", axis.as_str());
            for m in models {
                md += &format!(" {} |", m.name);
            }
            md += &format!("\n|:--|{}\n", "--:|".repeat(models.len()));
            for (i, level) in sweep.levels.iter().enumerate() {
                md += &format!("| {level:.2} |");
                for per_level in v {
                    let c = if per_level[i].is_empty() { None } else { Some(MeanStd::of(&per_level[i])?) };
                    md += &format!(" {} |", cell(c));
                }
                md += "\n";
            }
        }
        let series: Vec<advent_plot::Series> = models
            .iter()
            .zip(&miou)
            .map(|(m, per_level)| {
                let mut points = Vec::new();
                let mut seeds = 0;
                for (level, v) in sweep.levels.iter().zip(per_level) {
                    if let Ok(ms) = MeanStd::of(v) {
                        points.push((*level, ms.mean, ms.std.unwrap_or(0.0)));
                        seeds = seeds.max(v.len());
                    }
                }
                advent_plot::Series { name: m.name.to_string(), points, seeds }
            })
            .collect();
        let title = format!(
            "Test mIoU against {} severity (mean, band ±1 std over seeds; the same drives at every level)",
            axis.as_str()
        );
        let x = format!("{} level (0 = ClearNoon)", axis.as_str());
        let img = advent_plot::lines(&title, &x, "test mIoU (%)", &series, advent_plot::Axis::Percent)?;
        out.push(Output { name: format!("robustness-{}.png", axis.as_str()), body: Body::Png(img) });
    }
    if !out.is_empty() {
        out.insert(0, Output { name: "robustness.md".into(), body: Body::Text(md) });
    }
    Ok(out)
}

/// Whether two paths name one run folder of a runs root: the same `SLUG/seed-N` (a sweep's
/// JSON keeps the path it was given, relative to where compare ran).
fn same_run(a: &Path, b: &Path) -> bool {
    let tail = |p: &Path| p.components().rev().take(2).map(|c| c.as_os_str().to_owned()).collect::<Vec<_>>();
    tail(a) == tail(b)
}

/// The temporal consistency table: mVC_8 and mVC_16 of each model's test evaluations, mean
/// ± std over seeds (runs whose records predate mVC are left out, and counted).
pub fn temporal_table(models: &[(Model, Run)], results: &[Vec<RunResult>]) -> Result<String> {
    let mut md = String::from("| Method | mVC8 | mVC16 | runs |\n|:--|--:|--:|--:|\n");
    for ((m, _), rs) in models.iter().zip(results) {
        let with: Vec<_> = rs.iter().filter_map(|r| r.test.temporal).collect();
        let ms = |get: fn(&advent_train::eval::Temporal) -> Option<f64>| -> Result<Option<MeanStd>> {
            let v: Vec<f64> = with.iter().filter_map(get).collect();
            Ok(if v.is_empty() { None } else { Some(MeanStd::of(&v)?) })
        };
        md += &format!(
            "| {} | {} | {} | {} of {} |\n",
            m.name,
            cell(ms(|t| t.mvc8)?),
            cell(ms(|t| t.mvc16)?),
            with.len(),
            rs.len()
        );
    }
    Ok(md)
}

/// `report::load` for each seed of each model's runs.
pub fn results(runs: &[Vec<Run>]) -> Result<Vec<Vec<RunResult>>> {
    runs.iter().map(|rs| rs.iter().filter_map(|r| report::load(r).transpose()).collect()).collect()
}
