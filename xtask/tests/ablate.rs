//! The ablation tooling against hand-made run folders: the tables' means, sample stds,
//! bold cells and verdicts (expected values computed by hand and with SciPy), which runs a
//! grid trains again (none that finished), the refusal of a folder of another config, and
//! `--check` catching a stale table. No training happens here; `e2e.rs` trains for real.

use std::collections::BTreeMap;
use std::path::Path;

use advent_metrics::{Absent, Report};
use advent_train::config::Config;
use advent_train::{EpochLog, EvalRecord, RegKind};
use xtask::grid::GridPreset;
use xtask::runs::{self, Status};
use xtask::{GridOptions, Mode};

fn options(out: &Path, seeds: u64, mode: Mode) -> GridOptions {
    GridOptions {
        preset: GridPreset::Smoke,
        seeds,
        sets: vec![format!("data.root={}", out.join("world").display())],
        out: out.to_path_buf(),
        jobs: 1,
        mode,
        // Never started by these tests: every run they need is finished by hand.
        advent_cli: Some(out.join("no-such-advent-cli")),
        command: "test".to_string(),
    }
}

fn report(miou: f64) -> Report {
    Report {
        miou: Some(miou),
        mpre: Some(miou + 10.0),
        mrec: Some(miou + 5.0),
        mf1: Some(miou + 2.0),
        absent: Absent::Skip,
        per_class: vec![],
    }
}

/// Writes a finished run of `row` and `seed` with test mIoU `miou` (oracle: `miou + 1`),
/// and validation mIoU `miou - epochs + e` at epoch e.
fn finished_run(opts: &GridOptions, row: &[&str], seed: u64, miou: f64) {
    let base = opts.base().unwrap();
    let run = runs::run(opts.preset, &opts.sets, row, seed, &base, &opts.runs_root()).unwrap();
    std::fs::create_dir_all(&run.dir).unwrap();
    std::fs::write(run.dir.join("config.toml"), run.config.to_toml()).unwrap();
    let epochs = run.config.train.epochs;
    let logs: String = (1..=epochs)
        .map(|e| {
            let v = miou - (epochs - e) as f64;
            let log = EpochLog {
                epoch: e,
                step: 10 * e,
                train_loss: 1.0,
                lr: 1e-3,
                seconds: 1.5,
                val_miou: Some(Some(v)),
                val_labels: Some("label-free".into()),
                val_mpre: Some(Some(v)),
                val_mrec: Some(Some(v)),
                val_mf1: Some(Some(v + 2.0)),
                reg: vec![],
            };
            serde_json::to_string(&log).unwrap() + "\n"
        })
        .collect();
    std::fs::write(run.dir.join("metrics.jsonl"), logs).unwrap();
    let record = |labels: &str, m: f64| EvalRecord {
        split: "test".into(),
        labels: labels.into(),
        frames: 10,
        overall: report(m),
        by_weather: BTreeMap::from([("FogNoon".to_string(), report(m - 1.0))]),
        confusion: vec![],
        skipped: vec![],
        temporal: Some(advent_train::eval::Temporal { mvc8: Some(m + 50.0), mvc16: None }),
        temporal_by_weather: BTreeMap::new(),
    };
    std::fs::write(run.dir.join("eval-test.json"), serde_json::to_string(&record("label-free", miou)).unwrap())
        .unwrap();
    if run.config.reg.kind == RegKind::Urs {
        std::fs::write(
            run.dir.join("eval-test-oracle.json"),
            serde_json::to_string(&record("oracle", miou + 1.0)).unwrap(),
        )
        .unwrap();
    }
}

/// The grid of the module doc of `tables_from_run_folders`, three seeds a row.
fn hand_made_grid(opts: &GridOptions) {
    let rows: [(&[&str], [f64; 3]); 9] = [
        (&[], [44.0, 45.0, 46.0]),
        (&["gsm.enabled=false"], [40.0, 41.0, 42.0]),
        (&["lsm.policy=fi"], [44.0, 46.0, 48.0]),
        (&["lsm.depth=1"], [47.0, 48.0, 49.0]),
        (&["lsm.depth=2"], [40.0, 41.0, 42.0]),
        (&["lsm.depth=4"], [40.0, 41.0, 42.0]),
        (&["reg.kind=none"], [30.0, 31.0, 32.0]),
        (&["reg.kind=vrs"], [35.0, 36.0, 37.0]),
        (&["reg.layers=5"], [44.0, 45.0, 46.0]),
    ];
    for (row, values) in rows {
        for (seed, v) in values.into_iter().enumerate() {
            finished_run(opts, row, seed as u64, v);
        }
    }
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn tables_from_run_folders() {
    // Base (Depth-3 = CE = GSM on = URs (2)): 44, 45, 46 → 45.00 ± 1.00.
    // GSM off 40, 41, 42 → 41.00 ± 1.00: Welch t = 4/√(2/3) = 4.90, df 4, p = 0.0040
    //   (SciPy) → "GSM helps" confirmed.
    // FI 44, 46, 48 → 46.00 ± 2.00: t = 0.77, df 2.9, p = 0.248 (SciPy) → not confirmed.
    // Depth-1 47, 48, 49 beats Depth-3 with p = 0.0107 < 0.05/3 → "depth 3 is best" reversed.
    // URs (5) = URs (2) exactly → not confirmed; URs (2) > VRs 36 > CE 31 → confirmed.
    let tmp = tempfile::tempdir().unwrap();
    let opts = options(tmp.path(), 3, Mode::RenderOnly);
    hand_made_grid(&opts);
    xtask::ablate(&opts, &[]).unwrap();

    let gsm = read(&tmp.path().join("gsm.md"));
    assert!(gsm.contains("| GSM off | 41.00 ± 1.00 | 51.00 ± 1.00 | 46.00 ± 1.00 | 43.00 ± 1.00 |"), "{gsm}");
    assert!(
        gsm.contains("| GSM on | **45.00 ± 1.00** | **55.00 ± 1.00** | **50.00 ± 1.00** | **47.00 ± 1.00** |"),
        "{gsm}"
    );
    assert!(
        gsm.contains(
            "- **GSM helps**: confirmed. GSM on − GSM off: difference +4.00 mIoU (SE 0.82; Welch t = 4.90, df 4.0, \
             one-sided p = 0.004). Paper: GSM on − GSM off: +14.40 mIoU."
        ),
        "{gsm}"
    );
    // The paper's block, with its own bold.
    assert!(
        gsm.contains("| GSM on | **41.52 ± 0.77** | **57.83 ± 0.92** | **46.90 ± 0.67** | **49.96 ± 0.78** |"),
        "{gsm}"
    );
    assert!(gsm.starts_with("<!--\nTrained by: unknown"), "{gsm}");

    let policy = read(&tmp.path().join("policy.md"));
    assert!(policy.contains("| FI | **46.00 ± 2.00** |"), "{policy}");
    assert!(
        policy.contains("- **FI beats CE**: not confirmed (inside the seed noise). FI − CE: difference +1.00 mIoU (SE 1.29; Welch t = 0.77, df 2.9, one-sided p = 0.248)"),
        "{policy}"
    );

    let depth = read(&tmp.path().join("depth.md"));
    assert!(depth.contains("- **LSM depth 3 is best**: reversed."), "{depth}");
    assert!(depth.contains("each at α = 0.017"), "{depth}");
    assert!(depth.contains("| Depth-1 | **48.00 ± 1.00** |"), "{depth}");

    let reg = read(&tmp.path().join("regularizers.md"));
    assert!(reg.contains("- **URs (5) beat URs (2)**: not confirmed (inside the seed noise)."), "{reg}");
    assert!(reg.contains("- **URs (2) beat VRs**: confirmed."), "{reg}");
    assert!(reg.contains("- **VRs beat CE**: confirmed."), "{reg}");
    // Label-free against oracle: only the URs rows have an oracle evaluation (+1 each).
    assert!(reg.contains("| URs (2) | 45.00 ± 1.00 | 46.00 ± 1.00 | +1.00 |"), "{reg}");
    assert!(!reg.contains("| CE | 31.00 ± 1.00 | 32.00"), "{reg}");

    // LaTeX and CSV carry the same cells.
    let tex = read(&tmp.path().join("gsm.tex"));
    assert!(tex.contains("GSM on & \\textbf{45.00 $\\pm$ 1.00}"), "{tex}");
    let csv = read(&tmp.path().join("gsm.csv"));
    assert!(csv.contains("source,gsm,mIoU,mIoU_std") || csv.contains("source,GSM,mIoU,mIoU_std"), "{csv}");
    assert!(csv.contains("ours-label-free,GSM off,41.00,1.00,51.00,1.00,46.00,1.00,43.00,1.00"), "{csv}");
    assert!(csv.contains("paper,GSM off,27.12,1.84"), "{csv}");

    // Eight figures, each a real picture (not blank), with the header in its text chunk.
    for t in ["depth", "policy", "gsm", "regularizers"] {
        for m in ["miou", "mf1"] {
            let p = tmp.path().join(format!("{t}-val-{m}.png"));
            let img = image::open(&p).unwrap().to_rgb8();
            let dark = img.pixels().filter(|px| px.0.iter().all(|&c| c < 100)).count();
            assert!(dark > 1000, "{}: {dark} dark pixels", p.display());
            let bytes = std::fs::read(&p).unwrap();
            assert!(bytes.windows(11).any(|w| w == b"Description"), "{}", p.display());
        }
    }
}

#[test]
fn single_seed_is_untested() {
    let tmp = tempfile::tempdir().unwrap();
    let opts = options(tmp.path(), 1, Mode::RenderOnly);
    finished_run(&opts, &[], 0, 45.0);
    finished_run(&opts, &["gsm.enabled=false"], 0, 40.0);
    xtask::ablate(&opts, &["gsm".to_string()]).unwrap();
    let gsm = read(&tmp.path().join("gsm.md"));
    assert!(gsm.contains("- **GSM helps**: untested (needs at least 2 seeds a row)."), "{gsm}");
    assert!(gsm.contains("| GSM on | **45.00** |"), "{gsm}");
    // Only the tables asked for.
    assert!(!tmp.path().join("depth.md").exists());
}

#[test]
fn finished_runs_are_not_trained_again() {
    let tmp = tempfile::tempdir().unwrap();
    let opts = options(tmp.path(), 3, Mode::Run);
    hand_made_grid(&opts);
    // With a provenance record and every run finished, the grid starts nothing: the
    // advent-cli it was given does not exist, so any attempt would fail.
    std::fs::write(
        tmp.path().join("ablate.json"),
        r#"{"command":"c","commit":"x","device":"d","date":"2026-01-01","preset":"smoke","seeds":3,"wall_s":1.0,"trained":27,"runs":27,"train_s":2.0}"#,
    )
    .unwrap();
    xtask::ablate(&opts, &[]).unwrap();
    assert!(read(&tmp.path().join("depth.md")).contains("Trained by: c"));

    // Remove one run's test evaluation: it is resumed, and only it.
    let base = opts.base().unwrap();
    let run = runs::run(opts.preset, &opts.sets, &["lsm.depth=2"], 1, &base, &opts.runs_root()).unwrap();
    assert_eq!(runs::status(&run).unwrap(), Status::Finished);
    std::fs::remove_file(run.dir.join("eval-test.json")).unwrap();
    let unique = xtask::ablation_grid(&opts, &[]).unwrap().unique;
    assert_eq!(unique.len(), 27);
    let todo = runs::plan(&unique).unwrap();
    assert_eq!(todo, vec![(run.clone(), Status::Resume)]);
    assert_eq!(runs::train_args(&run, runs::Resume::Yes).last().unwrap(), "--resume");
    // ... so the grid now tries to start advent-cli, and says which.
    let err = format!("{:#}", xtask::ablate(&opts, &[]).unwrap_err());
    assert!(err.contains("no-such-advent-cli"), "{err}");
}

#[test]
fn statuses_and_refusals() {
    let tmp = tempfile::tempdir().unwrap();
    let opts = options(tmp.path(), 1, Mode::Run);
    let base = opts.base().unwrap();
    let run = runs::run(opts.preset, &opts.sets, &["lsm.depth=1"], 0, &base, &opts.runs_root()).unwrap();
    assert!(run.dir.ends_with("runs/lsm.depth-1/seed-0"), "{}", run.dir.display());
    assert_eq!(runs::status(&run).unwrap(), Status::New);

    // Started: a config and one epoch of two.
    std::fs::create_dir_all(&run.dir).unwrap();
    std::fs::write(run.dir.join("config.toml"), run.config.to_toml()).unwrap();
    assert_eq!(runs::status(&run).unwrap(), Status::Resume);

    // A folder of another config is refused, naming the key and both values.
    let mut other: Config = run.config.clone();
    other.lsm.depth = 2;
    std::fs::write(run.dir.join("config.toml"), other.to_toml()).unwrap();
    let err = runs::status(&run).unwrap_err().to_string();
    assert!(err.contains("lsm.depth = 2") && err.contains("lsm.depth = 1"), "{err}");
    // ... and the grid stops before training anything.
    let err = format!("{:#}", xtask::ablate(&opts, &["depth".to_string()]).unwrap_err());
    assert!(err.contains("lsm.depth"), "{err}");
    assert!(!tmp.path().join("runs/advent/seed-0.train.log").exists());

    // A non-empty folder that is no run folder is refused too.
    std::fs::remove_file(run.dir.join("config.toml")).unwrap();
    std::fs::write(run.dir.join("notes.txt"), "mine").unwrap();
    assert!(runs::status(&run).unwrap_err().to_string().contains("not a run folder"));
}

#[test]
fn shared_rows_are_one_run() {
    // Depth-3, CE, GSM on and URs (2) are the base: the whole grid is 9 runs a seed.
    let tmp = tempfile::tempdir().unwrap();
    let opts = options(tmp.path(), 2, Mode::PrintCommands);
    let base = opts.base().unwrap();
    let all: Vec<runs::Run> = xtask::grid::ablation_tables()
        .iter()
        .flat_map(|t| t.rows.iter().map(|r| opts.row_runs(r.sets, &base).unwrap()).collect::<Vec<_>>())
        .flatten()
        .collect();
    assert_eq!(all.len(), 2 * (4 + 2 + 2 + 4));
    let unique = runs::dedup(all);
    assert_eq!(unique.len(), 2 * 9);
    let slugs: std::collections::BTreeSet<&str> = unique.iter().map(|r| r.slug.as_str()).collect();
    let expected = [
        "advent",
        "gsm.enabled-false",
        "lsm.depth-1",
        "lsm.depth-2",
        "lsm.depth-4",
        "lsm.policy-fi",
        "reg.kind-none",
        "reg.kind-vrs",
        "reg.layers-5",
    ];
    assert_eq!(slugs.into_iter().collect::<Vec<_>>(), expected);
}

#[test]
fn check_catches_stale_files() {
    let tmp = tempfile::tempdir().unwrap();
    let opts = options(tmp.path(), 3, Mode::RenderOnly);
    hand_made_grid(&opts);
    xtask::ablate(&opts, &[]).unwrap();
    let check = options(tmp.path(), 3, Mode::Check);
    xtask::ablate(&check, &[]).unwrap();

    // A header edit is not staleness.
    let p = tmp.path().join("gsm.md");
    let text = read(&p);
    std::fs::write(&p, text.replacen("Rendered by: test", "Rendered by: someone else", 1)).unwrap();
    xtask::ablate(&check, &[]).unwrap();

    // A run whose result changed makes its tables and figures stale, named.
    let base = opts.base().unwrap();
    let run = runs::run(opts.preset, &opts.sets, &["gsm.enabled=false"], 2, &base, &opts.runs_root()).unwrap();
    finished_run(&opts, &["gsm.enabled=false"], 2, 39.0);
    assert!(run.dir.join("eval-test.json").is_file());
    let err = xtask::ablate(&check, &[]).unwrap_err().to_string();
    assert!(err.contains("gsm.md") && err.contains("gsm.csv") && err.contains("gsm-val-miou.png"), "{err}");
    assert!(!err.contains("depth.md"), "{err}");

    // A hand-edited body is stale too; rendering again makes it fresh.
    xtask::ablate(&opts, &[]).unwrap();
    let p = tmp.path().join("depth.tex");
    std::fs::write(&p, read(&p) + "% an edit\n").unwrap();
    let err = xtask::ablate(&check, &[]).unwrap_err().to_string();
    assert!(err.contains("depth.tex") && !err.contains("gsm.md"), "{err}");
    xtask::ablate(&opts, &[]).unwrap();
    xtask::ablate(&check, &[]).unwrap();
    // A missing figure is stale.
    std::fs::remove_file(tmp.path().join("policy-val-mf1.png")).unwrap();
    let err = xtask::ablate(&check, &[]).unwrap_err().to_string();
    assert!(err.contains("policy-val-mf1.png"), "{err}");
}

#[test]
fn plateau_line_reads_the_last_quarter() {
    // 8 epochs, validation 11, 12, ..., 18 with std 0.5: the last quarter is epoch 6 (16)
    // to 8 (18), +2.00; with 3 epochs there is no quarter to speak of.
    let points = (1..=8).map(|e| (e as f64, 10.0 + e as f64, 0.5)).collect();
    let s = advent_plot::Series { name: "A".into(), points, seeds: 3 };
    let line = xtask::report::plateau(std::slice::from_ref(&s)).unwrap();
    assert!(line.contains("from epoch 6 to 8") && line.contains("A +2.00 (seed std 0.50)"), "{line}");
    let short = advent_plot::Series { name: "B".into(), points: s.points[..3].to_vec(), seeds: 3 };
    assert!(xtask::report::plateau(&[short]).is_none());
    let one = advent_plot::Series { name: "C".into(), points: s.points.clone(), seeds: 1 };
    assert!(xtask::report::plateau(&[one]).unwrap().contains("C +2.00 (1 seed)"));
}

#[test]
fn committed_quick_results_are_fresh() {
    // docs/results/quick as committed is what this code renders from the run records
    // committed beside it: a change to the renderer or to a record without rendering again
    // fails here, naming the file.
    let out = xtask::workspace_root().join("docs/results/quick");
    let opts = GridOptions {
        preset: GridPreset::Quick,
        seeds: 3,
        sets: vec![],
        out,
        jobs: 1,
        mode: Mode::Check,
        advent_cli: None,
        command: "test".to_string(),
    };
    xtask::ablate(&opts, &[]).unwrap();
    xtask::compare_cmd(&opts).unwrap();
}

#[test]
fn figures_compare_with_a_slack_of_a_thousandth() {
    // 100 × 100 pixels: 10 different pixels are the same figure, 11 are not; another size
    // never is.
    let a = image::RgbImage::new(100, 100);
    let mut b = a.clone();
    for x in 0..10 {
        b.put_pixel(x, 0, image::Rgb([1, 0, 0]));
    }
    assert!(xtask::report::same_figure(&a, &b));
    b.put_pixel(10, 0, image::Rgb([1, 0, 0]));
    assert!(!xtask::report::same_figure(&a, &b));
    assert!(!xtask::report::same_figure(&a, &image::RgbImage::new(100, 99)));
}
