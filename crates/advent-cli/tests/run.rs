//! `advent-cli train`, `eval`, `predict`, `bench` and `config` as a user runs them, on a tiny
//! weather world in a temporary folder: the tables printed, the run folder's files, the
//! pictures written, and bad input refused with the key named.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn cli(cwd: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_advent-cli")).current_dir(cwd).args(args).output().expect("advent-cli runs")
}

/// Starts advent-cli with `args` in `cwd`, its output discarded, and waits (two minutes at
/// most) until `file` exists.
fn spawn_until(cwd: &Path, args: &[&str], file: &Path) -> std::process::Child {
    let child = Command::new(env!("CARGO_BIN_EXE_advent-cli"))
        .current_dir(cwd)
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while !file.is_file() && start.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// The smoke preset shrunk to seconds: 32×64 frames, 6 short sequences, URs with 2 layers.
const TINY: &[&str] = &[
    "--preset",
    "smoke",
    "--set",
    "data.size=[32, 64]",
    "--set",
    "data.synth.sequences=6",
    "--set",
    "data.synth.frames=6",
    "--set",
    "lsm.depth=2",
    "--set",
    "reg.kind=urs",
    "--set",
    "reg.layers=2",
    "--set",
    "train.batch_size=4",
    "--set",
    "train.device=cpu",
];

#[test]
fn train_eval_predict_on_a_tiny_world() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let mut args = vec!["train"];
    args.extend_from_slice(TINY);
    args.extend_from_slice(&["--out", "runs/tiny"]);
    let o = cli(cwd, &args);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    for want in
        ["generating the weather world", "epoch 2 done", "(α, γ, η)", "| Road |", "| all |", "ORACLE", "(oracle)"]
    {
        assert!(t.contains(want), "`{want}` missing from:\n{t}");
    }
    let run = cwd.join("runs/tiny");
    for f in ["config.toml", "checkpoint.safetensors", "metrics.jsonl", "eval-test.json", "eval-test-oracle.json"] {
        assert!(run.join(f).is_file(), "{f} missing from the run folder");
    }
    // The curves, redrawn each epoch: loss, mIoU, mF1, and α, γ, η of URs (six 900×520
    // panels, three a row).
    let curves = image::open(run.join("curves.png")).unwrap();
    assert_eq!((curves.width(), curves.height()), (3 * 900, 2 * 520));
    let o = cli(cwd, &["plot", "--run", "runs/tiny", "--out", "tiny.png"]);
    assert!(o.status.success() && text(&o).contains("wrote tiny.png (1 runs, 2 epochs)"), "{}", text(&o));
    assert_eq!(image::open(cwd.join("tiny.png")).unwrap(), curves, "plot draws what train drew");
    let o = cli(cwd, &["plot", "--run", "data"]);
    assert!(!o.status.success() && text(&o).contains("metrics.jsonl"), "{}", text(&o));
    let lines = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(lines.lines().next().unwrap()).unwrap();
    for key in ["epoch", "train_loss", "lr", "seconds", "val_mIoU", "val_mPre", "val_mRec", "val_mF1", "reg"] {
        assert!(first.get(key).is_some(), "`{key}` missing from {first}");
    }

    // Evaluation, label-free and oracle, with JSON.
    for (mode, tag) in [("label-free", "labels label-free"), ("oracle", "ORACLE")] {
        let json = cwd.join(format!("{mode}.json"));
        let o = cli(cwd, &["eval", "--run", "runs/tiny", "--ur-labels", mode, "--json", json.to_str().unwrap()]);
        assert!(o.status.success() && text(&o).contains(tag), "{}", text(&o));
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(v["labels"], mode);
        assert!(v["overall"]["mIoU"].is_number(), "{v}");
    }
    let o = cli(cwd, &["eval", "--run", "runs/tiny", "--split", "val"]);
    assert!(o.status.success() && text(&o).contains("## val split"), "{}", text(&o));
    // Six-frame drives: no 8 consecutive labelled frames, so no mVC, and eval says so.
    assert!(text(&o).contains("none, no sequence of the split has 8 consecutive labelled frames"), "{}", text(&o));

    // Prediction over one sequence, side by side with the frames.
    let world = cwd.join("data/weather-world-smoke");
    let seq = std::fs::read_dir(&world).unwrap().map(|e| e.unwrap().path()).find(|p| p.join("rgb").is_dir()).unwrap();
    let o = cli(
        cwd,
        &["predict", "--run", "runs/tiny", "--input", seq.to_str().unwrap(), "--out", "pred", "--side-by-side"],
    );
    assert!(o.status.success(), "{}", text(&o));
    let frames = std::fs::read_dir(seq.join("rgb")).unwrap().count();
    let written: Vec<_> = std::fs::read_dir(cwd.join("pred"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    assert_eq!(written.len(), frames + 1, "one picture per frame, and the legend");
    assert!(cwd.join("pred/.advent-predict").is_file(), "the folder is marked as this run's prediction");
    let img = image::open(cwd.join("pred/000000.png")).unwrap().into_rgb8();
    assert_eq!((img.width(), img.height()), (3 * 64, 32), "frame | ground truth | prediction at the frame's size");
    // The middle panel is the sequence's own label (CARLA 0.9.13 tags in the red channel) in
    // the palette; the first is the frame.
    let label = image::open(seq.join("semantic/000000.png")).unwrap().into_rgb8();
    let frame = image::open(seq.join("rgb/000000.png")).unwrap().into_rgb8();
    for (x, y) in [(0, 0), (31, 16), (63, 31)] {
        assert_eq!(img.get_pixel(64 + x, y).0, advent_data::CARLA.color(label.get_pixel(x, y).0[0]));
        assert_eq!(img.get_pixel(x, y), frame.get_pixel(x, y));
    }
    assert!(text(&o).contains(&format!("scored {frames} frames against")) && text(&o).contains("| sequence |"));
    assert!(cwd.join("pred/legend.png").is_file(), "the class legend beside the colour predictions");

    // Nothing is lost: predicting again into the run's own earlier output is fine; into a
    // folder of other files, or into the frames' own folder, it is refused and the files
    // stay as they were; --overwrite allows the first, never the second.
    let again = ["predict", "--run", "runs/tiny", "--input", seq.to_str().unwrap(), "--out", "pred", "--side-by-side"];
    assert!(cli(cwd, &again).status.success());
    std::fs::create_dir_all(cwd.join("mine")).unwrap();
    std::fs::write(cwd.join("mine/000000.png"), b"my own file").unwrap();
    let into_mine = ["predict", "--run", "runs/tiny", "--input", seq.to_str().unwrap(), "--out", "mine"];
    let o = cli(cwd, &into_mine);
    assert!(
        !o.status.success() && text(&o).contains("mine: is not empty") && text(&o).contains("--overwrite"),
        "{}",
        text(&o)
    );
    assert_eq!(std::fs::read(cwd.join("mine/000000.png")).unwrap(), b"my own file");
    let mut forced = into_mine.to_vec();
    forced.push("--overwrite");
    assert!(cli(cwd, &forced).status.success());
    let rgb = seq.join("rgb");
    let before = std::fs::read(rgb.join("000000.png")).unwrap();
    for out in [rgb.to_str().unwrap(), seq.to_str().unwrap()] {
        let o =
            cli(cwd, &["predict", "--run", "runs/tiny", "--input", seq.to_str().unwrap(), "--out", out, "--overwrite"]);
        assert!(!o.status.success() && text(&o).contains("never written among the frames"), "{}", text(&o));
    }
    assert_eq!(std::fs::read(rgb.join("000000.png")).unwrap(), before);

    // Class ids instead of colours, scored by `metrics` against the sequence's own labels
    // (CARLA tags in the red channel): every frame of the sequence is scored.
    let o = cli(cwd, &["predict", "--run", "runs/tiny", "--input", seq.to_str().unwrap(), "--out", "ids", "--ids"]);
    assert!(o.status.success(), "{}", text(&o));
    // The mIoU predict prints for the sequence (frames at the model's size, so both score the
    // same pixels).
    let printed = text(&o);
    let row = printed.lines().find(|l| l.starts_with("| sequence |")).unwrap_or_else(|| panic!("{printed}"));
    let predict_miou: f64 = row.split('|').nth(2).unwrap().trim().parse().unwrap();
    let gt = seq.join("semantic");
    let json = cwd.join("seq-metrics.json");
    let o = cli(
        cwd,
        &[
            "metrics",
            "--pred",
            "ids",
            "--gt",
            gt.to_str().unwrap(),
            "--num-classes",
            "23",
            "--json",
            json.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["files"].as_u64(), Some(frames as u64), "{v}");
    let metrics_miou = v["mIoU"].as_f64().unwrap_or_else(|| panic!("{v}"));
    assert!((predict_miou - metrics_miou).abs() < 0.006, "predict {predict_miou}, metrics {metrics_miou}");
    // --gt names the labels; a frame without one is counted, not silently dropped.
    std::fs::create_dir_all(cwd.join("some-labels")).unwrap();
    std::fs::copy(gt.join("000000.png"), cwd.join("some-labels/000000.png")).unwrap();
    let o = cli(
        cwd,
        &["predict", "--run", "runs/tiny", "--input", seq.to_str().unwrap(), "--out", "p2", "--gt", "some-labels"],
    );
    let t = text(&o);
    assert!(
        t.contains("scored 1 frames against some-labels")
            && t.contains(&format!("{} frames have no label there", frames - 1)),
        "{t}"
    );
    let o = cli(
        cwd,
        &["predict", "--run", "runs/tiny", "--input", seq.to_str().unwrap(), "--out", "p3", "--gt", "nowhere"],
    );
    assert!(!o.status.success() && text(&o).contains("nowhere"), "{}", text(&o));

    // Resuming a finished run does no more steps and prints the same tables.
    let mut args = vec!["train", "--out", "runs/tiny", "--resume"];
    args.extend_from_slice(&["--set", "train.device=cpu"]);
    let o = cli(cwd, &args);
    assert!(o.status.success() && text(&o).contains("| all |"), "{}", text(&o));
}

#[test]
fn config_prints_the_merged_config_and_refuses_bad_keys() {
    let dir = tempfile::tempdir().unwrap();
    let o = cli(dir.path(), &["config", "--preset", "smoke", "--set", "lsm.depth=4"]);
    assert!(o.status.success(), "{}", text(&o));
    let t = String::from_utf8_lossy(&o.stdout).to_string();
    let v: toml::Table = toml::from_str(&t).unwrap();
    assert_eq!(v["lsm"]["depth"].as_integer(), Some(4));
    assert_eq!(v["model"]["arch"].as_str(), Some("deeplabv3plus"));
    for (set, key) in
        [("lsm.depth=0", "lsm.depth"), ("data.size=[100, 64]", "data.size"), ("train.epocs=2", "train.epocs")]
    {
        let o = cli(dir.path(), &["config", "--set", set]);
        assert!(!o.status.success() && text(&o).contains(key), "{set}: {}", text(&o));
    }
    let o = cli(dir.path(), &["train", "--out", "nothing-here", "--resume"]);
    assert!(!o.status.success() && text(&o).contains("no run to resume"), "{}", text(&o));
}

#[test]
fn bench_reports_the_cost_of_a_config() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    let mut args = vec!["bench", "--iterations", "1", "--json", json.to_str().unwrap()];
    args.extend_from_slice(TINY);
    // Held to the portable kernels, which every machine has: the report says so.
    let o = Command::new(env!("CARGO_BIN_EXE_advent-cli"))
        .current_dir(dir.path())
        .args(&args)
        .env("ADVENT_SIMD", "portable")
        .output()
        .expect("advent-cli runs");
    assert!(o.status.success() && text(&o).contains("GFLOPs"), "{}", text(&o));
    assert!(text(&o).contains("our kernels at portable"), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in ["parameters", "gflops", "inference_fps", "train_images_per_s", "classes_per_image"] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0), "{key} in {v}");
    }
    assert_eq!(v["labels"], "world", "{v}");
    assert_eq!(v["simd"], "portable", "{v}");
    // Two configs side by side: both reports and the ratios of their times.
    let mut pair = vec!["bench", "--iterations", "2", "--against", "reg.kind=urs", "--json", json.to_str().unwrap()];
    pair.extend_from_slice(TINY);
    let o = cli(dir.path(), &pair);
    assert!(o.status.success() && text(&o).contains("ratio") && text(&o).contains("reg.kind=urs"), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in ["inference_ratio", "train_step_ratio"] {
        assert!(v[key].as_f64().is_some_and(|x| x > 0.0), "{key} in {v}");
        let range = &v[format!("{key}_range")];
        let (lo, hi) = (range[0].as_f64().unwrap_or(f64::NAN), range[1].as_f64().unwrap_or(f64::NAN));
        assert!(0.0 < lo && lo <= v[key].as_f64().unwrap() && v[key].as_f64().unwrap() <= hi, "{key}_range in {v}");
    }
    assert_eq!((v["base"]["iterations"].as_u64(), v["other"]["iterations"].as_u64()), (Some(2), Some(2)), "{v}");
    // Not forced here, the kernels ran at the level this process would: the best there is, or
    // the one an inherited ADVENT_SIMD names.
    let level = advent_nn::simd::current_name();
    assert_eq!((v["base"]["simd"].as_str(), v["other"]["simd"].as_str()), (Some(level), Some(level)), "{v}");
    let mut bad = vec!["bench", "--iterations", "1", "--against", "reg.kind=most"];
    bad.extend_from_slice(TINY);
    let o = cli(dir.path(), &bad);
    assert!(!o.status.success() && text(&o).contains("reg.kind"), "{}", text(&o));
    let mut bad = vec!["bench", "--iterations", "1", "--labels", "pixels"];
    bad.extend_from_slice(TINY);
    let o = cli(dir.path(), &bad);
    assert!(!o.status.success() && text(&o).contains("--labels") && text(&o).contains("random"), "{}", text(&o));
}

/// The model tensors of a run's checkpoint, by name.
fn weights(run: &Path) -> std::collections::BTreeMap<String, Vec<f32>> {
    let ckpt = advent_train::checkpoint::load(&run.join("checkpoint.safetensors"), &candle_core::Device::Cpu).unwrap();
    ckpt.model
        .into_iter()
        .map(|(k, t)| (k, t.to_dtype(candle_core::DType::F32).unwrap().flatten_all().unwrap().to_vec1().unwrap()))
        .collect()
}

#[test]
fn a_process_killed_mid_run_resumes_to_the_uninterrupted_weights() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    // Two epochs of 4 steps each (6 sequences: 3 train × 4 segments of depth 2 = 12, batch 3),
    // a checkpoint every step.
    let mut base: Vec<&str> = vec!["train"];
    base.extend_from_slice(TINY);
    base.extend_from_slice(&[
        "--set",
        "train.batch_size=3",
        "--set",
        "train.checkpoint_every=1",
        "--set",
        "eval.every=0",
    ]);
    let mut full = base.clone();
    full.extend_from_slice(&["--out", "runs/full"]);
    let o = cli(cwd, &full);
    assert!(o.status.success(), "{}", text(&o));

    // The same run, SIGKILLed once its first checkpoint is on disk, then resumed.
    let mut killed = base.clone();
    killed.extend_from_slice(&["--out", "runs/killed"]);
    let ckpt = cwd.join("runs/killed/checkpoint.safetensors");
    let mut child = spawn_until(cwd, &killed, &ckpt);
    child.kill().unwrap(); // SIGKILL: no destructor, no flush
    let status = child.wait().unwrap();
    assert!(ckpt.is_file(), "no checkpoint was written before the kill");
    let log = std::fs::read_to_string(cwd.join("runs/killed/metrics.jsonl")).unwrap_or_default();
    assert!(!status.success() && log.lines().count() < 2, "the run finished before it could be killed");
    let o = cli(cwd, &["train", "--out", "runs/killed", "--resume"]);
    assert!(o.status.success() && text(&o).contains("resuming"), "{}", text(&o));

    let (a, b) = (weights(&cwd.join("runs/full")), weights(&cwd.join("runs/killed")));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, va) in &a {
        let d = va.iter().zip(&b[k]).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(d <= 1e-6, "{k} differs by {d} after kill and resume");
    }
}

#[test]
fn resume_or_start_starts_an_empty_folder_and_resumes_a_started_one() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let mut args: Vec<&str> = vec!["train"];
    args.extend_from_slice(TINY);
    args.extend_from_slice(&[
        "--set",
        "train.epochs=1",
        "--set",
        "eval.every=0",
        "--out",
        "runs/r",
        "--resume-or-start",
    ]);
    let o = cli(cwd, &args);
    assert!(o.status.success() && !text(&o).contains("resuming"), "{}", text(&o));
    // The same line again: the run folder holds a run, so it is resumed (no step left).
    let o = cli(cwd, &args);
    assert!(o.status.success() && text(&o).contains("resuming"), "{}", text(&o));
    // A line of another config is refused like --resume refuses it, naming the key.
    let mut other = args.clone();
    other.extend_from_slice(&["--set", "lsm.depth=1"]);
    let o = cli(cwd, &other);
    assert!(!o.status.success() && text(&o).contains("lsm.depth"), "{}", text(&o));
    // The two flags exclude each other.
    let mut both = args.clone();
    both.push("--resume");
    let o = cli(cwd, &both);
    assert!(!o.status.success() && text(&o).contains("cannot be used with"), "{}", text(&o));
}

#[test]
fn one_training_process_per_run_folder() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let mut args: Vec<&str> = vec!["train"];
    args.extend_from_slice(TINY);
    args.extend_from_slice(&["--set", "train.epochs=500", "--set", "eval.every=0", "--out", "runs/busy"]);
    let mut child = spawn_until(cwd, &args, &cwd.join("runs/busy/config.toml"));
    // A second training process on the same folder is refused, naming the first's PID, and
    // writes nothing there.
    let o = cli(cwd, &["train", "--out", "runs/busy", "--resume", "--set", "train.device=cpu"]);
    let t = text(&o);
    assert!(!o.status.success() && t.contains(&format!("another training process (PID {})", child.id())), "{t}");
    assert!(child.try_wait().unwrap().is_none(), "the first run ended before the check");
    child.kill().unwrap(); // SIGKILL: no destructor runs
    child.wait().unwrap();
    // The kernel released the lock with the process.
    let lock = std::fs::File::options().read(true).write(true).open(cwd.join("runs/busy/.lock")).unwrap();
    lock.try_lock().expect("a dead run leaves no lock held");
}

fn init_fixture(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data-fixtures/init").join(name).to_str().unwrap().to_string()
}

/// `model.init`: a torchvision resnet18 written by `torch.save` loads by name (LSM-CE's
/// 9-channel stem widened, the head left at its seeded value, both said) and trains; a
/// checkpoint of ours loads whole; `--resume` refuses another `model.init`; a missing file
/// is named before any step.
#[test]
fn model_init_loads_pytorch_weights_and_our_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let resnet = format!("model.init={}", init_fixture("resnet18_w8.pth"));
    let train = |out: &str, extra: &[&str]| {
        let mut args = vec!["train"];
        args.extend_from_slice(TINY);
        args.extend_from_slice(&["--set", "train.epochs=1", "--out", out]);
        args.extend_from_slice(extra);
        cli(cwd, &args)
    };
    let o = train("runs/a", &["--set", &resnet]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    for want in [
        "loaded 100 tensors (torchvision ResNet names, put under `encoder.`)",
        "widened encoder.conv1.weight from 3 to 9 input channels",
        "left at their initial value: decoder.aspp",
        "ignored from the file: *.num_batches_tracked (20), fc.bias (1), fc.weight (1)",
        "epoch 1 done",
    ] {
        assert!(t.contains(want), "`{want}` missing from:\n{t}");
    }
    assert!(std::fs::read_to_string(cwd.join("runs/a/config.toml")).unwrap().contains("resnet18_w8.pth"));

    // FI: the file's encoder in each of the three backbones.
    let o = train("runs/fi", &["--set", &resnet, "--set", "lsm.policy=fi"]);
    let t = text(&o);
    assert!(o.status.success() && t.contains("copied 200 into the extra encoders"), "{t}");

    // Our own checkpoint: every variable, under the model's own names.
    let own = format!("model.init={}", cwd.join("runs/a/checkpoint.safetensors").display());
    let o = train("runs/b", &["--set", &own]);
    let t = text(&o);
    assert!(o.status.success(), "{t}");
    assert!(t.contains("(the model's own names)") && !t.contains("left at their initial value"), "{t}");

    // Both runs in one figure: a line each.
    let o = cli(cwd, &["plot", "--run", "runs/a", "--run", "runs/b", "--out", "ab.png"]);
    assert!(o.status.success() && text(&o).contains("wrote ab.png (2 runs, 2 epochs)"), "{}", text(&o));

    // --resume compares model.init like any key.
    let o = train("runs/a", &["--resume", "--set", &own]);
    assert!(!o.status.success() && text(&o).contains("model.init"), "{}", text(&o));

    let o = train("runs/c", &["--set", "model.init=missing/resnet18.pth"]);
    let t = text(&o);
    assert!(!o.status.success() && t.contains("missing/resnet18.pth") && !t.contains("epoch 1"), "{t}");
}

/// Temporal consistency and the severity sweep on a tiny world of 9-frame drives: `eval`
/// reports mVC_8 per condition (none for mVC_16: no 16 consecutive frames), equal to mVC_8
/// computed here from `predict --ids` over each test drive (a plain model, so prediction and
/// evaluation see the same windows); `robustness` writes its table, JSON and figure, and its
/// rendered levels are reused by a second call.
#[test]
fn temporal_consistency_and_robustness_sweep() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let mut args = vec!["train"];
    args.extend_from_slice(TINY);
    args.extend_from_slice(&[
        "--set",
        "data.synth.frames=9",
        "--set",
        "reg.kind=none",
        "--set",
        "train.epochs=1",
        "--out",
        "runs/t",
    ]);
    let o = cli(cwd, &args);
    assert!(o.status.success(), "{}", text(&o));
    let o = cli(cwd, &["eval", "--run", "runs/t", "--json", "ev.json"]);
    let t = text(&o);
    assert!(o.status.success() && t.contains("| Condition | mVC8 | mVC16 |"), "{t}");
    let ev: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(cwd.join("ev.json")).unwrap()).unwrap();
    assert!(ev["temporal"]["mVC8"].is_number() && ev["temporal"]["mVC16"].is_null(), "{}", ev["temporal"]);

    let world = cwd.join("data/weather-world-smoke");
    let manifest: toml::Value = toml::from_str(&std::fs::read_to_string(world.join("manifest.toml")).unwrap()).unwrap();
    let mut checked = 0;
    for s in manifest["sequence"].as_array().unwrap().iter().filter(|s| s["split"].as_str() == Some("test")) {
        let (name, weather) = (s["name"].as_str().unwrap(), s["weather"].as_str().unwrap());
        let out = format!("ids-{name}");
        let seq = world.join(name);
        let o = cli(cwd, &["predict", "--run", "runs/t", "--input", seq.to_str().unwrap(), "--out", &out, "--ids"]);
        assert!(o.status.success(), "{}", text(&o));
        let mut vc = advent_metrics::Consistency::new(8, 255).unwrap();
        for f in 0..9 {
            let pred = image::open(cwd.join(&out).join(format!("{f:06}.png"))).unwrap().into_luma8().into_raw();
            // CARLA 0.9.13 tags in the red channel are the class ids of the weather world.
            let gt: Vec<u8> = image::open(seq.join(format!("semantic/{f:06}.png")))
                .unwrap()
                .into_rgb8()
                .pixels()
                .map(|p| p.0[0])
                .collect();
            vc.push(0, f, &pred, &gt).unwrap();
        }
        let reported = ev["temporal_by_weather"][weather]["mVC8"].as_f64().unwrap();
        assert!((vc.value().unwrap() - reported).abs() < 1e-9, "{name}: {:?} against {reported}", vc.value());
        checked += 1;
    }
    assert!(checked > 0);

    let sweep =
        ["robustness", "--run", "runs/t", "--axis", "fog", "--levels", "0,1", "--sequences", "1", "--out", "rob"];
    let o = cli(cwd, &sweep);
    let t = text(&o);
    assert!(o.status.success() && t.contains("| fog level | t mIoU (mF1) |") && t.contains("rendered 1 drives"), "{t}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cwd.join("rob/fog.json")).unwrap()).unwrap();
    assert_eq!(j["levels"], serde_json::json!([0.0, 1.0]));
    assert_eq!(j["runs"][0]["levels"].as_array().unwrap().len(), 2);
    assert!(j["runs"][0]["levels"][1]["mIoU"].is_number());
    let png = image::open(cwd.join("rob/fog.png")).unwrap();
    assert_eq!((png.width(), png.height()), (900, 520));
    // The rendered levels are kept: a second call renders nothing.
    let o = cli(cwd, &sweep);
    assert!(o.status.success() && !text(&o).contains("rendered"), "{}", text(&o));
    let o = cli(cwd, &["robustness", "--run", "runs/t", "--axis", "fog", "--levels", "1.5"]);
    assert!(!o.status.success() && text(&o).contains("1.5"), "{}", text(&o));
}

/// A baseline `arch` through the same engine: with LSM-CE and URs on top (TINY's), and
/// plain; evaluated; benched; another backbone refused by key, and FI refused by key too
/// unless the model has a ResNet encoder (`fi`), where it trains. Returns the folder of the
/// LSM-CE + URs run and what its `train` printed.
fn baseline_trains_and_evaluates(cwd: &Path, arch: &str, fi: bool) -> (PathBuf, String) {
    let train = |out: &str, extra: &[&str]| {
        let mut args = vec!["train"];
        args.extend_from_slice(TINY);
        let arch = format!("model.arch={arch}");
        args.extend_from_slice(&["--set", &arch, "--set", "train.epochs=1", "--out", out]);
        args.extend_from_slice(extra);
        cli(cwd, &args)
    };
    let advent = format!("runs/advent-{arch}");
    let o = train(&advent, &[]);
    let printed = text(&o);
    assert!(o.status.success() && printed.contains("(α, γ, η)"), "{printed}");
    let o = cli(cwd, &["eval", "--run", &advent]);
    assert!(o.status.success() && text(&o).contains("| all |"), "{}", text(&o));
    let o = train(&format!("runs/{arch}"), &["--set", "lsm.enabled=false", "--set", "reg.kind=none"]);
    assert!(o.status.success(), "{}", text(&o));
    let set = format!("model.arch={arch}");
    let o = cli(cwd, &["bench", "--preset", "smoke", "--set", &set, "--iterations", "1"]);
    assert!(o.status.success(), "{}", text(&o));
    let o = train("runs/bad", &["--set", "model.backbone=resnet34"]);
    assert!(!o.status.success() && text(&o).contains("model.backbone") && text(&o).contains(arch), "{}", text(&o));
    let o = train(&format!("runs/fi-{arch}"), &["--set", "lsm.policy=fi"]);
    if fi {
        assert!(o.status.success(), "{}", text(&o));
    } else {
        assert!(!o.status.success() && text(&o).contains("lsm.policy") && text(&o).contains(arch), "{}", text(&o));
    }
    (cwd.join(advent), printed)
}

/// SegNet: [`baseline_trains_and_evaluates`], its median-frequency weights written beside the
/// run and announced; an unknown arch is refused with the valid names.
#[test]
fn segnet_trains_and_evaluates_with_and_without_advents_parts() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let (run, printed) = baseline_trains_and_evaluates(cwd, "segnet", false);
    assert!(printed.contains("median-frequency class weights"), "{printed}");
    let w: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("class-weights.json")).unwrap()).unwrap();
    assert_eq!(w["weight"].as_array().unwrap().len(), 23);
    let mut args = vec!["train"];
    args.extend_from_slice(TINY);
    args.extend_from_slice(&["--set", "model.arch=unet", "--out", "runs/bad"]);
    let o = cli(cwd, &args);
    let t = text(&o);
    assert!(
        !o.status.success()
            && ["deeplabv3plus", "segnet", "bisenetv2", "attanet", "topformer", "seaformer", "baseg", "hrda"]
                .iter()
                .all(|a| t.contains(a)),
        "{t}"
    );
}

/// BiSeNetV2: [`baseline_trains_and_evaluates`], without class weights (plain cross-entropy,
/// its auxiliary heads in the loss).
#[test]
fn bisenetv2_trains_and_evaluates_with_and_without_advents_parts() {
    let dir = tempfile::tempdir().unwrap();
    let (run, printed) = baseline_trains_and_evaluates(dir.path(), "bisenetv2", false);
    assert!(!run.join("class-weights.json").exists() && !printed.contains("class weights"), "{printed}");
}

/// AttaNet: [`baseline_trains_and_evaluates`] with FI too (three ResNet-18 encoders), its
/// OHEM loss needing no class weights.
#[test]
fn attanet_trains_and_evaluates_with_and_without_advents_parts() {
    let dir = tempfile::tempdir().unwrap();
    let (run, _) = baseline_trains_and_evaluates(dir.path(), "attanet", true);
    assert!(!run.join("class-weights.json").exists());
}

/// TopFormer: [`baseline_trains_and_evaluates`] (plain cross-entropy, no auxiliary heads,
/// FI refused), then `predict` of its LSM-CE + URs run on a test drive writes one label image
/// per frame at the data size.
#[test]
fn topformer_trains_evaluates_and_predicts() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let (run, _) = baseline_trains_and_evaluates(cwd, "topformer", false);
    assert!(!run.join("class-weights.json").exists());
    let world = cwd.join("data/weather-world-smoke");
    let seq = std::fs::read_dir(&world).unwrap().map(|e| e.unwrap().path()).find(|p| p.join("rgb").is_dir()).unwrap();
    let o = cli(
        cwd,
        &["predict", "--run", run.to_str().unwrap(), "--input", seq.to_str().unwrap(), "--out", "pred", "--ids"],
    );
    assert!(o.status.success(), "{}", text(&o));
    let mut written: Vec<PathBuf> = std::fs::read_dir(cwd.join("pred"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    written.sort();
    assert_eq!(written.len(), std::fs::read_dir(seq.join("rgb")).unwrap().count(), "one label image per frame");
    let first = image::open(&written[0]).unwrap();
    assert_eq!((first.width(), first.height()), (64, 32));
}

/// BASeg: [`baseline_trains_and_evaluates`] (its edge and auxiliary losses, Canny edges of the
/// current frame, FI refused), then `predict` of its LSM-CE + URs run on a test drive, where
/// the streaming path computes the edges of each frame.
#[test]
fn baseg_trains_evaluates_and_predicts() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let (run, _) = baseline_trains_and_evaluates(cwd, "baseg", false);
    let world = cwd.join("data/weather-world-smoke");
    let seq = std::fs::read_dir(&world).unwrap().map(|e| e.unwrap().path()).find(|p| p.join("rgb").is_dir()).unwrap();
    let o = cli(cwd, &["predict", "--run", run.to_str().unwrap(), "--input", seq.to_str().unwrap(), "--out", "pred"]);
    assert!(o.status.success(), "{}", text(&o));
    let frames = std::fs::read_dir(seq.join("rgb")).unwrap().count();
    let written = std::fs::read_dir(cwd.join("pred"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|e| e == "png"))
        .count();
    assert_eq!(written, frames + 1, "one image per frame and the legend");
}

/// HRDA: with its MiT-B0 encoder at 64×128 (its context pass at half size must fit MiT), LSM-CE
/// and URs on top: trains, evaluates (sliding detail crops), benches and predicts; plain, and
/// with the project's ResNet as its encoder by `model.encoder` (at the tiny size); FI and
/// another model's `model.encoder` refused by key; a MiT encoder on 32×64 refused by `data.size`
/// before the run folder is written.
#[test]
fn hrda_trains_evaluates_and_predicts() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let train = |out: &str, extra: &[&str]| {
        let mut args = vec!["train"];
        args.extend_from_slice(TINY);
        args.extend_from_slice(&["--set", "model.arch=hrda", "--set", "train.epochs=1", "--out", out]);
        args.extend_from_slice(extra);
        cli(cwd, &args)
    };
    let size = ["--set", "data.size=[64, 128]", "--set", "data.root=data/ww64"];
    let o = train("runs/advent-hrda", &size);
    assert!(o.status.success() && text(&o).contains("(α, γ, η)"), "{}", text(&o));
    let o = cli(cwd, &["eval", "--run", "runs/advent-hrda"]);
    assert!(o.status.success() && text(&o).contains("| all |"), "{}", text(&o));
    let resnet = ["--set", "model.encoder=resnet", "--set", "lsm.enabled=false", "--set", "reg.kind=none"];
    let o = train("runs/hrda-resnet", &resnet);
    assert!(o.status.success(), "{}", text(&o));
    let o = cli(
        cwd,
        &[
            "bench",
            "--preset",
            "smoke",
            "--set",
            "model.arch=hrda",
            "--set",
            "data.size=[64, 128]",
            "--iterations",
            "1",
        ],
    );
    assert!(o.status.success(), "{}", text(&o));
    let o = train("runs/fi", &["--set", "data.size=[64, 128]", "--set", "lsm.policy=fi"]);
    assert!(!o.status.success() && text(&o).contains("lsm.policy") && text(&o).contains("hrda"), "{}", text(&o));
    let o = train("runs/small", &[]);
    assert!(!o.status.success() && text(&o).contains("data.size") && text(&o).contains("at least 64"), "{}", text(&o));
    assert!(!cwd.join("runs/small/config.toml").exists(), "refused before the run folder is written");
    let world = cwd.join("data/ww64");
    let seq = std::fs::read_dir(&world).unwrap().map(|e| e.unwrap().path()).find(|p| p.join("rgb").is_dir()).unwrap();
    let run = cwd.join("runs/advent-hrda");
    let o = cli(
        cwd,
        &["predict", "--run", run.to_str().unwrap(), "--input", seq.to_str().unwrap(), "--out", "pred", "--ids"],
    );
    assert!(o.status.success(), "{}", text(&o));
    let mut args = vec!["train"];
    args.extend_from_slice(TINY);
    args.extend_from_slice(&["--set", "model.encoder=mit-b0", "--out", "runs/bad"]);
    let o = cli(cwd, &args);
    assert!(!o.status.success() && text(&o).contains("model.encoder"), "{}", text(&o));
}

/// SeaFormer: [`baseline_trains_and_evaluates`] (Base, plain cross-entropy, FI refused), then
/// the Small variant by `model.variant` trains, with fewer parameters in its checkpoint.
#[test]
fn seaformer_base_and_small_train_and_evaluate() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    baseline_trains_and_evaluates(cwd, "seaformer", false);
    let mut args = vec!["train"];
    args.extend_from_slice(TINY);
    let small = ["--set", "model.arch=seaformer", "--set", "model.variant=small", "--set", "train.epochs=1"];
    args.extend_from_slice(&small);
    args.extend_from_slice(&["--out", "runs/small"]);
    let o = cli(cwd, &args);
    assert!(o.status.success(), "{}", text(&o));
    let size = |run: &str| std::fs::metadata(cwd.join(run).join("checkpoint.safetensors")).unwrap().len();
    assert!(size("runs/small") < size("runs/advent-seaformer"), "Small is smaller");
}

/// A device the machine does not have (CUDA, on a CPU build or without a GPU) is an error
/// naming `train.device` before the run folder is written, so the same command with another
/// device needs no `--resume`.
#[test]
fn a_missing_device_leaves_no_run_folder() {
    let dir = tempfile::tempdir().unwrap();
    let cwd = dir.path();
    let mut args = vec!["train"];
    args.extend_from_slice(TINY);
    args.extend_from_slice(&["--set", "train.epochs=1", "--out", "runs/d", "--set", "train.device=cuda"]);
    let o = cli(cwd, &args);
    assert!(!o.status.success() && text(&o).contains("train.device"), "{}", text(&o));
    assert!(!cwd.join("runs/d/config.toml").exists(), "the failed start wrote the run folder");
    args.pop();
    args.pop();
    let o = cli(cwd, &args);
    assert!(o.status.success(), "{}", text(&o));
}
