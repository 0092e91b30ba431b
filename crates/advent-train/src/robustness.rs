//! Severity sweeps of trained runs (`advent-cli robustness`): the same test drives of each
//! run's weather world re-rendered at every level of one axis (advent-data's `sweep`: fog,
//! rain, snow, night or sensor noise, everything but the weather fixed), each run evaluated
//! at each level as `eval` evaluates (label-free, its own LSM window), and the results as
//! JSON, a Markdown table and a figure of mIoU against severity, one line a run. A sweep of
//! some runs merges into an earlier one of others ([`Sweep::merge`]), so that adding runs to a
//! comparison sweeps only them.

use std::path::{Path, PathBuf};

use advent_data::sweep::{self, Axis};
use advent_data::{Dataset, LoadOptions, Split};
use advent_plot::Series;
use serde::{Deserialize, Serialize};

use crate::config::{DataKind, EvalLabels};
use crate::error::{Result, TrainError};
use crate::eval::evaluate;
use crate::observer::Observer;
use crate::predict::load_run;
use crate::train::RunDir;

/// One run at one level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LevelScore {
    /// The severity, 0..=1.
    pub level: f64,
    /// Frames scored.
    pub frames: usize,
    /// mIoU in percent.
    #[serde(rename = "mIoU")]
    pub miou: Option<f64>,
    /// mF1 in percent.
    #[serde(rename = "mF1")]
    pub mf1: Option<f64>,
    /// mVC_8 in percent.
    #[serde(rename = "mVC8")]
    pub mvc8: Option<f64>,
    /// mVC_16 in percent.
    #[serde(rename = "mVC16")]
    pub mvc16: Option<f64>,
}

/// One run over the levels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSweep {
    /// The run's name (its folder's, or its path where two share one).
    pub name: String,
    /// The run folder.
    pub run: PathBuf,
    /// Its scores, one a level, in the order of the levels.
    pub levels: Vec<LevelScore>,
}

/// A sweep of several runs along one axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sweep {
    /// `fog`, `rain`, `snow`, `night` or `noise`.
    pub axis: String,
    /// The levels.
    pub levels: Vec<f64>,
    /// The drives re-rendered (sequence names of the world), per run in order.
    pub drives: Vec<Vec<String>>,
    /// What the evaluation's regularizers saw (always label-free).
    pub labels: String,
    /// The runs.
    pub runs: Vec<RunSweep>,
}

/// Sweeps every run of `runs` along `axis` at `levels` on `sequences` test drives of its
/// world, rendering into (or reusing) `cache`, or beside each run's `data.root` when `None`.
pub fn sweep(
    runs: &[PathBuf],
    axis: Axis,
    levels: &[f64],
    sequences: usize,
    cache: Option<&Path>,
    observer: &mut dyn Observer,
) -> Result<Sweep> {
    if levels.is_empty() || sequences == 0 {
        return Err(TrainError::config("robustness", "needs at least one level and one sequence"));
    }
    for &l in levels {
        sweep::weather(axis, l)?;
    }
    let mut out = Sweep {
        axis: axis.as_str().to_string(),
        levels: levels.to_vec(),
        drives: Vec::new(),
        labels: EvalLabels::LabelFree.as_str().to_string(),
        runs: Vec::new(),
    };
    for (run, name) in runs.iter().zip(RunDir::legend_names(runs)) {
        let (cfg, net, device) = load_run(run)?;
        if cfg.data.kind != DataKind::WeatherWorld {
            return Err(TrainError::config(
                "data.kind",
                format!(
                    "{}: robustness re-renders the weather world, but this run was trained on {:?} data",
                    run.display(),
                    cfg.data.kind
                ),
            ));
        }
        let synth = cfg.synth_config();
        let drives = sweep::test_drives(&synth, sequences)?;
        let plan = synth.plan()?;
        out.drives.push(drives.iter().map(|&i| plan[i].name.clone()).collect());
        let cache = cache.map_or_else(|| cfg.data.root.with_file_name("robustness"), Path::to_path_buf);
        let mut scores = Vec::new();
        for &level in levels {
            let dir = sweep::level_dir(&cache, &synth, axis, level);
            let label = sweep::level_name(axis, level);
            let rendered = sweep::render(&synth, axis, level, &drives, &dir, &|_, _| {})?;
            if rendered > 0 {
                observer.info(&format!("{label}: rendered {rendered} drives into {}", dir.display()));
            }
            let ds = Dataset::open(&dir, &LoadOptions::default())?;
            let ev = evaluate(&net, &ds, &cfg, Split::Test, EvalLabels::LabelFree, &device, observer)?;
            let rec = ev.record(cfg.eval.absent);
            observer.info(&format!(
                "{name}: {label}: mIoU {}",
                rec.overall.miou.map_or("undefined".to_string(), |v| format!("{v:.2}"))
            ));
            scores.push(LevelScore {
                level,
                frames: rec.frames,
                miou: rec.overall.miou,
                mf1: rec.overall.mf1,
                mvc8: rec.temporal.and_then(|t| t.mvc8),
                mvc16: rec.temporal.and_then(|t| t.mvc16),
            });
        }
        out.runs.push(RunSweep { name, run: run.clone(), levels: scores });
    }
    Ok(out)
}

fn cell(v: Option<f64>) -> String {
    v.map_or("—".to_string(), |v| format!("{v:.2}"))
}

impl Sweep {
    /// Two Markdown tables, rows the levels and columns the runs: mIoU with mF1 beside it,
    /// then mVC_8 with mVC_16.
    pub fn markdown(&self) -> String {
        let mut md = String::new();
        for (what, a, b) in [
            (
                "mIoU (mF1)",
                (|s: &LevelScore| s.miou) as fn(&LevelScore) -> Option<f64>,
                (|s: &LevelScore| s.mf1) as fn(&LevelScore) -> Option<f64>,
            ),
            ("mVC8 (mVC16)", |s: &LevelScore| s.mvc8, |s: &LevelScore| s.mvc16),
        ] {
            md += &format!(
                "| {} level | {} |\n",
                self.axis,
                self.runs.iter().map(|r| format!("{} {what}", r.name)).collect::<Vec<_>>().join(" | ")
            );
            md += &format!("|:--|{}\n", "--:|".repeat(self.runs.len()));
            for (i, level) in self.levels.iter().enumerate() {
                let cells: Vec<String> = self
                    .runs
                    .iter()
                    .map(|r| format!("{} ({})", cell(a(&r.levels[i])), cell(b(&r.levels[i]))))
                    .collect();
                md += &format!("| {level:.2} | {} |\n", cells.join(" | "));
            }
            md += "\n";
        }
        md
    }

    /// mIoU against severity, one line a run.
    pub fn figure(&self) -> advent_plot::Result<image::RgbImage> {
        let series: Vec<Series> = self
            .runs
            .iter()
            .map(|r| Series {
                name: r.name.clone(),
                points: r.levels.iter().filter_map(|s| Some((s.level, s.miou?, 0.0))).collect(),
                seeds: 1,
            })
            .collect();
        let title = format!("Test mIoU against {} severity (label-free; the same drives at every level)", self.axis);
        advent_plot::lines(
            &title,
            &format!("{} level (0 = ClearNoon)", self.axis),
            "mIoU (%)",
            &series,
            advent_plot::Axis::Percent,
        )
    }

    /// [`Sweep::figure`] as PNG bytes with `header` in its text chunk.
    pub fn png(&self, header: &str) -> advent_plot::Result<Vec<u8>> {
        advent_plot::encode_png(&self.figure()?, header)
    }

    /// The sweep of exactly the runs of `order`, in that order, from this one and `other`
    /// (each run taken from whichever has it, this one first), with the runs' names as a
    /// sweep of `order` gives them. An error unless both sweep the same axis at the same
    /// levels with the same labels and every run of `order` is in one of them.
    pub fn merge(self, other: Sweep, order: &[PathBuf]) -> Result<Sweep> {
        if (self.axis.as_str(), &self.levels, self.labels.as_str())
            != (other.axis.as_str(), &other.levels, other.labels.as_str())
        {
            return Err(TrainError::config(
                "robustness",
                format!(
                    "cannot merge a {} sweep at levels {:?} ({}) with a {} sweep at levels {:?} ({})",
                    self.axis, self.levels, self.labels, other.axis, other.levels, other.labels
                ),
            ));
        }
        let pool: Vec<(RunSweep, Vec<String>)> =
            (self.runs.into_iter().zip(self.drives)).chain(other.runs.into_iter().zip(other.drives)).collect();
        let mut runs = Vec::with_capacity(order.len());
        let mut drives = Vec::with_capacity(order.len());
        for (path, name) in order.iter().zip(RunDir::legend_names(order)) {
            let Some((r, d)) = pool.iter().find(|(r, _)| r.run == *path) else {
                return Err(TrainError::config("robustness", format!("{}: in neither sweep", path.display())));
            };
            runs.push(RunSweep { name, ..r.clone() });
            drives.push(d.clone());
        }
        Ok(Sweep { axis: self.axis, levels: self.levels, drives, labels: self.labels, runs })
    }

    /// Writes `{axis}.json`, `.md` and `.png` into `out` (atomically, the figure's header
    /// naming the runs as given), as `advent-cli robustness` does; returns `out/{axis}`.
    pub fn write(&self, out: &Path) -> Result<PathBuf> {
        std::fs::create_dir_all(out)
            .map_err(|e| TrainError::Output { path: out.to_path_buf(), message: e.to_string() })?;
        let base = out.join(&self.axis);
        let json = serde_json::to_string_pretty(self)
            .map_err(|e| TrainError::Output { path: base.with_extension("json"), message: e.to_string() })?;
        crate::checkpoint::atomic_write(&base.with_extension("json"), (json + "\n").as_bytes())?;
        crate::checkpoint::atomic_write(&base.with_extension("md"), self.markdown().as_bytes())?;
        let shown: Vec<String> = self.runs.iter().map(|r| r.run.display().to_string()).collect();
        let header = format!("advent robustness: {} sweep of {}", self.axis, shown.join(", "));
        let png = self
            .png(&header)
            .map_err(|e| TrainError::Output { path: base.with_extension("png"), message: e.to_string() })?;
        crate::checkpoint::atomic_write(&base.with_extension("png"), &png)?;
        Ok(base)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(path: &str, miou: f64) -> RunSweep {
        let score =
            |level| LevelScore { level, frames: 4, miou: Some(miou + level), mf1: None, mvc8: None, mvc16: None };
        RunSweep { name: String::new(), run: PathBuf::from(path), levels: vec![score(0.0), score(1.0)] }
    }

    fn sweep(runs: Vec<RunSweep>) -> Sweep {
        let drives = runs.iter().map(|r| vec![format!("drive of {}", r.run.display())]).collect();
        Sweep { axis: "fog".into(), levels: vec![0.0, 1.0], drives, labels: "label-free".into(), runs }
    }

    /// The merge holds the runs of the order, in it, each with its own scores and drives, named
    /// as a sweep of that order names them (by path, since two share a folder name); it is the
    /// same as the sweep a single call over those runs would have written.
    #[test]
    fn merge_orders_names_and_keeps_each_runs_scores() {
        let earlier = sweep(vec![run("x/seed-0", 10.0), run("gone/seed-0", 99.0)]);
        let new = sweep(vec![run("y/seed-0", 20.0)]);
        let order = [PathBuf::from("y/seed-0"), PathBuf::from("x/seed-0")];
        let m = earlier.clone().merge(new.clone(), &order).unwrap();
        let names: Vec<&str> = m.runs.iter().map(|r| r.name.as_str()).collect();
        assert_eq!(names, ["y/seed-0", "x/seed-0"]);
        assert_eq!(m.runs[0].levels[1].miou, Some(21.0));
        assert_eq!(m.runs[1].levels[0].miou, Some(10.0));
        assert_eq!(m.drives, [vec!["drive of y/seed-0".to_string()], vec!["drive of x/seed-0".to_string()]]);
        assert_eq!(m.markdown().lines().next().unwrap(), "| fog level | y/seed-0 mIoU (mF1) | x/seed-0 mIoU (mF1) |");
        // One run alone keeps its folder name.
        let one = earlier.clone().merge(new.clone(), &order[1..]).unwrap();
        assert_eq!(one.runs[0].name, "seed-0");
        // A run in neither, or another axis or levels, is an error naming it.
        let err = earlier.clone().merge(new.clone(), &[PathBuf::from("z/seed-1")]).unwrap_err().to_string();
        assert!(err.contains("z/seed-1"), "{err}");
        let other = Sweep { levels: vec![0.0, 0.5], ..new };
        let err = earlier.merge(other, &order).unwrap_err().to_string();
        assert!(err.contains("[0.0, 0.5]"), "{err}");
    }

    /// `write` puts the three files where `advent-cli robustness` does, the JSON reading back
    /// as the sweep.
    #[test]
    fn write_gives_json_markdown_and_figure() {
        let dir = tempfile::tempdir().unwrap();
        let s = sweep(vec![run("x/seed-0", 10.0)]).merge(sweep(vec![]), &[PathBuf::from("x/seed-0")]).unwrap();
        let base = s.write(dir.path()).unwrap();
        assert_eq!(base, dir.path().join("fog"));
        let back: Sweep = serde_json::from_str(&std::fs::read_to_string(base.with_extension("json")).unwrap()).unwrap();
        assert_eq!(back, s);
        assert_eq!(std::fs::read_to_string(base.with_extension("md")).unwrap(), s.markdown());
        assert!(image::open(base.with_extension("png")).is_ok());
    }
}
