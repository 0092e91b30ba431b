//! The grid tools for real, on the smoke preset: `ablate` trains its runs through the
//! advent-cli binary and writes the tables and figures; run again, it trains nothing; the
//! printed command lines, run one by one into another folder, give the same tables; and
//! `compare` writes its tables and the prediction grid.
//!
//! It uses the debug advent-cli that `cargo test --workspace` builds for advent-cli's own
//! tests (a nested `cargo build` could wait on the lock of the running one).

use std::path::{Path, PathBuf};
use std::process::Command;

use xtask::grid::GridPreset;
use xtask::{GridOptions, Mode};

fn advent_cli() -> PathBuf {
    let target =
        std::env::var_os("CARGO_TARGET_DIR").map_or_else(|| xtask::workspace_root().join("target"), PathBuf::from);
    let bin = target.join("debug").join(format!("advent-cli{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.is_file(),
        "{} is missing: run the workspace's tests (`cargo test --workspace`), which build it, or `cargo build -p advent-cli`",
        bin.display()
    );
    bin
}

fn options(out: &Path, world: &Path, mode: Mode) -> GridOptions {
    GridOptions {
        preset: GridPreset::Smoke,
        seeds: 2,
        sets: vec![format!("data.root={}", world.display())],
        out: out.to_path_buf(),
        jobs: 1,
        mode,
        advent_cli: Some(advent_cli()),
        command: "e2e".to_string(),
    }
}

/// A text output's body (its header stripped) or a figure's pixels.
fn content(p: &Path) -> Vec<u8> {
    if p.extension().is_some_and(|e| e == "png") {
        return image::open(p).unwrap().to_rgb8().into_raw();
    }
    let text = std::fs::read_to_string(p).unwrap();
    let body: String = match p.extension().and_then(|e| e.to_str()) {
        Some("md") => text[text.find("\n-->\n\n").unwrap()..].to_string(),
        Some("tex") => text.lines().filter(|l| !l.starts_with("%% ")).collect::<Vec<_>>().join("\n"),
        _ => text.lines().filter(|l| !l.starts_with("# ")).collect::<Vec<_>>().join("\n"),
    };
    body.into_bytes()
}

fn mtimes(dir: &Path) -> Vec<(PathBuf, std::time::SystemTime)> {
    let mut v = Vec::new();
    for e in walk(dir) {
        if e.file_name().is_some_and(|n| n == "checkpoint.safetensors") {
            v.push((e.clone(), std::fs::metadata(&e).unwrap().modified().unwrap()));
        }
    }
    v.sort();
    v
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn smoke_grid_end_to_end() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, world) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("world"));
    let only = vec!["gsm".to_string()];

    // Train and render the GSM table: 2 rows × 2 seeds.
    let opts = options(&a, &world, Mode::Run);
    xtask::ablate(&opts, &only).unwrap();
    for f in ["gsm.md", "gsm.tex", "gsm.csv", "gsm-val-miou.png", "gsm-val-mf1.png", "ablate.json"] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    let md = std::fs::read_to_string(a.join("gsm.md")).unwrap();
    assert!(md.contains("Finished runs per row: GSM off 2, GSM on 2."), "{md}");
    assert!(md.contains("Trained by: e2e"), "{md}");

    // Again: every run is finished, nothing is trained (no checkpoint is rewritten).
    let before = mtimes(&a.join("runs"));
    assert_eq!(before.len(), 4);
    xtask::ablate(&opts, &only).unwrap();
    assert_eq!(mtimes(&a.join("runs")), before);

    // The printed command lines, run one by one into another folder, give the same tables.
    let unique = xtask::ablation_grid(&options(&b, &world, Mode::PrintCommands), &only).unwrap().unique;
    let lines = xtask::command_lines(
        &options(&b, &world, Mode::PrintCommands),
        &options(&b, &world, Mode::Run).base().unwrap(),
        &unique,
    );
    assert_eq!(lines.len(), 1 + 4, "{lines:#?}");
    assert!(lines[0].contains(" data synth "), "{}", lines[0]);
    assert!(
        lines[1..].iter().all(|l| l.contains(" train --preset smoke ") && l.ends_with("--resume-or-start")),
        "{lines:#?}"
    );
    for line in &lines {
        let status = Command::new("sh").args(["-c", line]).env("RAYON_NUM_THREADS", "2").output().unwrap();
        assert!(status.status.success(), "{line}: {}", String::from_utf8_lossy(&status.stderr));
    }
    xtask::ablate(&options(&b, &world, Mode::RenderOnly), &only).unwrap();
    for f in ["gsm.md", "gsm.tex", "gsm.csv", "gsm-val-miou.png", "gsm-val-mf1.png"] {
        assert!(content(&a.join(f)) == content(&b.join(f)), "{f} differs between ablate and its printed commands");
    }
    // A line run again after its run finished changes nothing it reports.
    let status = Command::new("sh").args(["-c", &lines[1]]).env("RAYON_NUM_THREADS", "2").output().unwrap();
    assert!(status.status.success());
    xtask::ablate(&options(&b, &world, Mode::Check), &only).unwrap();

    // The comparison: every baseline is trained, Advent's runs are shared with the ablation.
    let names: Vec<&str> = xtask::grid::models().iter().map(|m| m.name).collect();
    assert_eq!(names.last(), Some(&"Advent"));
    xtask::compare_cmd(&opts).unwrap();
    for f in ["main.md", "main.tex", "main.csv", "complexity.md", "conditions.md", "predictions.png", "compare.json"] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    // The severity sweeps: a figure an axis, every model in the table at every level.
    for axis in ["fog", "rain", "snow", "night", "noise"] {
        assert!(a.join(format!("robustness-{axis}.png")).is_file(), "robustness-{axis}.png missing");
    }
    let rob = std::fs::read_to_string(a.join("robustness.md")).unwrap();
    assert!(rob.contains(&format!("## fog: test mIoU\n\n| level | {} |", names.join(" | "))), "{rob}");
    assert!(!rob.contains("| 1.00 | — |"), "a model without values at a level: {rob}");
    assert_eq!(mtimes(&a.join("runs")).len(), 4 + 2 * (names.len() - 1));
    let main = std::fs::read_to_string(a.join("main.md")).unwrap();
    let finished: Vec<String> = names.iter().map(|n| format!("{n} 2")).collect();
    assert!(main.contains(&format!("Finished runs: {}.", finished.join(", "))), "{main}");
    assert!(main.contains("| Method | mVC8 | mVC16 | runs |") && main.contains(" | 2 of 2 |"), "{main}");
    let cx = std::fs::read_to_string(a.join("complexity.md")).unwrap();
    assert!(cx.contains("| Advent | ") && !cx.contains("| Advent | — "), "{cx}");
    let grid = image::open(a.join("predictions.png")).unwrap();
    // 64×128 cells: a column each for the frame, the truth and every method, and a row per
    // test condition.
    let columns = 2 + names.len() as u32;
    assert!(grid.width() > columns * 128 && grid.height() > 64, "{}×{}", grid.width(), grid.height());
    xtask::compare_cmd(&options(&a, &world, Mode::Check)).unwrap();

    // As in a clean clone of committed results: no data set, no checkpoints. Both commands
    // find every run finished and every input of their outputs there, and need neither.
    std::fs::remove_dir_all(&world).unwrap();
    for (ckpt, _) in mtimes(&a.join("runs")) {
        std::fs::remove_file(ckpt).unwrap();
    }
    xtask::ablate(&opts, &only).unwrap();
    xtask::compare_cmd(&opts).unwrap();
    xtask::compare_cmd(&options(&a, &world, Mode::Check)).unwrap();
}

/// The kill-and-resume harness, CI-sized: one run killed twice, then compared with the
/// uninterrupted one; and a run that differs (another seed) is caught.
#[test]
fn kill_resume_harness_finds_resumed_runs_identical_and_a_changed_one_different() {
    let dir = tempfile::tempdir().unwrap();
    let opts = xtask::kill::KillOptions {
        runs: 1,
        kills: 2,
        seed: 5,
        out: dir.path().join("kr"),
        sets: vec!["train.epochs=1".into()],
        advent_cli: advent_cli(),
    };
    let (wall, runs) = xtask::kill::kill_resume(&opts, |_| {}).unwrap();
    assert_eq!(runs.len(), 1);
    assert_eq!(runs[0].difference, None, "{}", xtask::kill::render(&opts, wall, &runs));
    // A run of another seed is not the reference: the comparison can fail.
    let other = dir.path().join("other");
    let status = Command::new(advent_cli())
        .args(["train", "--preset", "smoke", "--set"])
        .arg(format!("data.root={}", opts.out.join("world").display()))
        .args(["--set", "train.epochs=1", "--set", "train.seed=1", "--out"])
        .arg(&other)
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let d = xtask::kill::compare_runs(&opts.out.join("reference"), &other).unwrap();
    assert!(d.is_some_and(|d| d.contains("differs")), "another seed compared equal");
    // A folder of something else is refused, not cleared.
    std::fs::write(dir.path().join("mine.txt"), b"keep").unwrap();
    let e = xtask::kill::kill_resume(&xtask::kill::KillOptions { out: dir.path().to_path_buf(), ..opts }, |_| {});
    assert!(e.unwrap_err().to_string().contains("not a kill-resume folder"));
    assert!(dir.path().join("mine.txt").is_file());
}
