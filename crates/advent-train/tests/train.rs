//! The engine end to end on a tiny weather world (6 sequences × 7 frames of 32×64, a
//! width-0.125 model): a run folder with its files, kill-and-resume ending with the same
//! weights as an uninterrupted run, a refused resume, a non-finite loss that stops the run,
//! and label-free evaluation that the ground truth cannot change.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use advent_train::checkpoint;
use advent_train::config::{Config, Preset};
use advent_train::{EvalLabels, Observer, Quiet, RunDir, StepReport, TrainError};
use candle_core::{Device, Tensor};

/// The weather world every test shares, generated once.
fn world() -> &'static Path {
    static WORLD: OnceLock<tempfile::TempDir> = OnceLock::new();
    WORLD
        .get_or_init(|| {
            let dir = tempfile::tempdir().unwrap();
            let cfg = base(&dir.path().join("ww"), &[]);
            advent_train::data::open(&cfg, &mut Quiet).unwrap();
            dir
        })
        .path()
}

fn base(root: &Path, sets: &[&str]) -> Config {
    let mut all: Vec<String> = vec![
        format!("data.root={:?}", root.display().to_string()),
        "data.size=[32, 64]".into(),
        "data.synth.sequences=6".into(),
        "data.synth.frames=7".into(),
        "model.width=0.125".into(),
        "lsm.depth=2".into(),
        "train.epochs=2".into(),
        "train.batch_size=2".into(),
        "train.checkpoint_every=2".into(),
        "train.device=cpu".into(),
        "eval.batch_size=4".into(),
    ];
    all.extend(sets.iter().map(|s| s.to_string()));
    Config::load(Some(Preset::Smoke), None, &all).unwrap()
}

fn config(sets: &[&str]) -> Config {
    base(&world().join("ww"), sets)
}

fn weights(run: &Path) -> HashMap<String, Vec<f32>> {
    let l = checkpoint::load(&RunDir::new(run).checkpoint(), &Device::Cpu).unwrap();
    l.model
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_dtype(candle_core::DType::F32).unwrap().to_vec1().unwrap()))
        .collect()
}

/// A window of three random (2, 3, h, w) f32 frames.
fn window(h: usize, w: usize) -> Vec<Tensor> {
    (0..3)
        .map(|i| {
            advent_testkit::rand_tensor(&[2, 3, h, w], i, &Device::Cpu)
                .unwrap()
                .to_dtype(candle_core::DType::F32)
                .unwrap()
        })
        .collect()
}

fn max_diff(a: &HashMap<String, Vec<f32>>, b: &HashMap<String, Vec<f32>>) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().map(|(k, va)| va.iter().zip(&b[k]).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max)).fold(0f32, f32::max)
}

/// Panics (a stand-in for a kill) when step `at` has run, before anything else happens.
struct KillAt(u64);

impl Observer for KillAt {
    fn step(&mut self, r: &StepReport) {
        if r.step == self.0 {
            panic!("killed at step {}", r.step);
        }
    }
}

fn runs() -> PathBuf {
    let p = world().join("runs");
    std::fs::create_dir_all(&p).unwrap();
    p
}

#[test]
fn a_run_fills_its_folder_and_resumes_to_the_same_weights() {
    let cfg = config(&["reg.kind=urs", "reg.layers=2", "reg.anchors_per_class=8"]);
    let full = runs().join("full");
    let out = advent_train::train(&cfg, &full, false, &mut Quiet).unwrap();

    let dir = RunDir::new(&full);
    assert_eq!(Config::from_file(&dir.config()).unwrap(), cfg, "the saved config is the merged one");
    assert_eq!(out.epochs.len(), 2);
    for (i, log) in out.epochs.iter().enumerate() {
        assert_eq!(log.epoch, i as u64 + 1);
        assert!(log.train_loss.is_finite() && log.train_loss > 0.0);
        assert!(log.val_miou.is_some(), "validated every epoch");
        assert_eq!(log.reg.len(), 2, "α, γ, η of both layers are logged");
    }
    assert_ne!(out.epochs[1].reg, vec![[1.0, 1.0, 0.1]; 2], "the scalars are trained");
    assert_eq!(out.evals.len(), 2, "URs are evaluated label-free and oracle");
    assert_eq!((out.evals[0].labels.as_str(), out.evals[1].labels.as_str()), ("label-free", "oracle"));
    assert!(dir.eval(advent_data::Split::Test, EvalLabels::LabelFree).is_file());
    assert!(dir.eval(advent_data::Split::Test, EvalLabels::Oracle).is_file());
    assert!(!out.evals[0].by_weather.is_empty(), "a row per weather condition");

    // Kill at steps 3 (between checkpoints) and 5 (in the second epoch), resume each time.
    let killed = runs().join("killed");
    for at in [3, 5] {
        let resume = killed.exists();
        let r = catch_unwind(AssertUnwindSafe(|| advent_train::train(&cfg, &killed, resume, &mut KillAt(at))));
        assert!(r.is_err(), "the run was killed at step {at}");
    }
    let resumed = advent_train::train(&cfg, &killed, true, &mut Quiet).unwrap();
    let d = max_diff(&weights(&full), &weights(&killed));
    assert!(d <= 1e-6, "resumed weights differ from the uninterrupted run's by {d}");
    assert_eq!(resumed.epochs.len(), 2, "no epoch logged twice");
    assert_eq!(resumed.epochs[1].step, out.epochs[1].step);
    assert!((resumed.epochs[1].train_loss - out.epochs[1].train_loss).abs() < 1e-9);
}

#[test]
fn two_runs_of_one_seed_are_identical() {
    let cfg = config(&["train.epochs=1"]);
    advent_train::train(&cfg, &runs().join("twin-a"), false, &mut Quiet).unwrap();
    advent_train::train(&cfg, &runs().join("twin-b"), false, &mut Quiet).unwrap();
    let (a, b) = (weights(&runs().join("twin-a")), weights(&runs().join("twin-b")));
    assert_eq!(max_diff(&a, &b), 0.0, "same seed, same machine, same threads: the same weights");
}

#[test]
fn resume_refuses_a_changed_config_and_a_fresh_run_refuses_a_used_folder() {
    let cfg = config(&["train.epochs=1"]);
    let run = runs().join("refuse");
    advent_train::train(&cfg, &run, false, &mut Quiet).unwrap();
    let e = advent_train::train(&cfg, &run, false, &mut Quiet).unwrap_err().to_string();
    assert!(e.contains("--resume"), "{e}");
    let changed = config(&["train.epochs=1", "lsm.depth=1"]);
    match advent_train::train(&changed, &run, true, &mut Quiet) {
        Err(TrainError::ResumeMismatch { key, .. }) => assert_eq!(key, "lsm.depth"),
        other => panic!("expected a resume mismatch, got {other:?}"),
    }
    // A corrupt checkpoint is an error naming it.
    std::fs::write(RunDir::new(&run).checkpoint(), b"not a checkpoint").unwrap();
    let e = advent_train::train(&cfg, &run, true, &mut Quiet).unwrap_err().to_string();
    assert!(e.contains("checkpoint.safetensors"), "{e}");
    let e = advent_train::train(&cfg, &runs().join("no-such-run"), true, &mut Quiet).unwrap_err().to_string();
    assert!(e.contains("config.toml"), "{e}");
}

#[test]
fn a_batch_larger_than_the_data_is_refused_before_training() {
    let cfg = config(&["train.batch_size=500"]);
    let e = advent_train::train(&cfg, &runs().join("big-batch"), false, &mut Quiet).unwrap_err().to_string();
    assert!(e.contains("train.batch_size"), "{e}");
    // GSM off with 5 segments a sequence and batch 2: each sequence would end in a batch of 1.
    let cfg = config(&["gsm.enabled=false"]);
    let e = advent_train::train(&cfg, &runs().join("tail-of-one"), false, &mut Quiet).unwrap_err().to_string();
    assert!(e.contains("train.batch_size") && e.contains("batch of one"), "{e}");
}

#[test]
fn a_diverging_run_stops_naming_the_step_and_a_good_checkpoint() {
    // lr 1e15: the first step leaves huge but finite weights (checkpointed); a later step's
    // loss or weights overflow. Either way the run stops, names the step, and the checkpoint
    // it names holds finite values only.
    let cfg = config(&["train.lr=1e15", "train.epochs=3", "train.checkpoint_every=1"]);
    let (step, checkpoint, msg) = match advent_train::train(&cfg, &runs().join("nan"), false, &mut Quiet) {
        Err(e @ TrainError::NonFiniteLoss { .. }) | Err(e @ TrainError::NonFiniteWeights { .. }) => {
            let msg = e.to_string();
            match e {
                TrainError::NonFiniteLoss { step, checkpoint, .. }
                | TrainError::NonFiniteWeights { step, checkpoint, .. } => (step, checkpoint, msg),
                _ => unreachable!(),
            }
        }
        other => panic!("expected the run to stop on non-finite values, got {other:?}"),
    };
    assert!(step >= 1, "step 0 starts from finite weights");
    assert!(msg.contains(&format!("step {step}")), "{msg}");
    let checkpoint = checkpoint.expect("a checkpoint was written after the first step");
    assert!(msg.contains(&checkpoint.display().to_string()), "{msg}");
    for (name, t) in checkpoint::load(&checkpoint, &Device::Cpu).unwrap().model {
        let sum = t.to_dtype(candle_core::DType::F64).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap();
        assert!(sum.is_finite(), "the named checkpoint holds a non-finite `{name}`");
    }
}

#[test]
fn non_finite_weights_are_never_checkpointed() {
    // lr 3e38: the first step pushes some weights past f32's range while its loss was finite.
    let cfg = config(&["train.lr=3e38", "train.epochs=3", "train.checkpoint_every=1"]);
    let run = runs().join("inf-weights");
    match advent_train::train(&cfg, &run, false, &mut Quiet) {
        Err(e @ TrainError::NonFiniteWeights { step: 1, checkpoint: None, .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("after step 1") && msg.contains("none yet"), "{msg}");
            assert!(!RunDir::new(&run).checkpoint().exists(), "no checkpoint holds the broken weights");
        }
        other => panic!("expected non-finite weights at the first checkpoint, got {other:?}"),
    }
}

#[test]
fn label_free_evaluation_ignores_the_ground_truth_and_oracle_reads_it() {
    let cfg = config(&["reg.kind=urs", "reg.layers=2", "reg.eta=5"]);
    let net = advent_train::Network::new(&cfg, 23, &Device::Cpu).unwrap();
    let dev = Device::Cpu;
    let frames = window(32, 64);
    let labels = |seed: u64| {
        let v: Vec<u32> = (0..2 * 32 * 64).map(|i| ((i as u64 * 2654435761 + seed * 97) >> 7) as u32 % 23).collect();
        Tensor::from_vec(v, (2, 32, 64), &dev).unwrap()
    };
    let (a, b) = (labels(1), labels(2));
    let out = |mode, t: &Tensor| -> Vec<f32> {
        net.eval_logits(&frames, mode, Some(t), &[1, 2]).unwrap().flatten_all().unwrap().to_vec1().unwrap()
    };
    assert_eq!(
        out(EvalLabels::LabelFree, &a),
        out(EvalLabels::LabelFree, &b),
        "label-free output moved with the labels"
    );
    assert_ne!(out(EvalLabels::Oracle, &a), out(EvalLabels::Oracle, &b), "oracle output must depend on the labels");
}

#[test]
fn vrs_trains_with_fixed_weights_and_logs_no_scalars() {
    let cfg = config(&["reg.kind=vrs", "reg.anchors_per_class=8", "train.epochs=1"]);
    let out = advent_train::train(&cfg, &runs().join("vrs"), false, &mut Quiet).unwrap();
    assert!(out.epochs[0].train_loss.is_finite());
    assert!(out.epochs[0].reg.is_empty(), "VRs have no learnable scalars");
    assert_eq!(out.evals.len(), 1, "without an unfolding there is no oracle evaluation");
    // The VRs loss is CE plus the regularizers: larger than plain CE from the same start.
    let net = advent_train::Network::new(&cfg, 23, &Device::Cpu).unwrap();
    let plain = advent_train::Network::new(&config(&["train.epochs=1"]), 23, &Device::Cpu).unwrap();
    let dev = Device::Cpu;
    let frames = window(32, 64);
    let labels =
        Tensor::from_vec((0..2 * 32 * 64).map(|i| (i as u32 / 97) % 5).collect::<Vec<_>>(), (2, 32, 64), &dev).unwrap();
    let l = |n: &advent_train::Network| n.train_loss(&frames, &labels, 0).unwrap().to_scalar::<f32>().unwrap();
    assert!(l(&net) > l(&plain), "VRs {} vs CE {}", l(&net), l(&plain));
}

/// The boundary map of BASeg's reference by its definition: a pixel is on a boundary when a
/// pixel of another class (the ignore index and the outside of the image counting as no class)
/// lies within Euclidean distance 2 (so two ignored pixels never make one).
fn boundaries_by_definition(labels: &[u32], h: usize, w: usize, classes: u32) -> Vec<f32> {
    let class = |y: i64, x: i64| -> Option<u32> {
        if y < 0 || x < 0 || y >= h as i64 || x >= w as i64 {
            return None;
        }
        Some(labels[y as usize * w + x as usize]).filter(|&c| c < classes)
    };
    let mut out = vec![0.0; h * w];
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let me = class(y, x);
            let near = (-2i64..=2).flat_map(|dy| (-2i64..=2).map(move |dx| (dy, dx)));
            let edge = near.filter(|(dy, dx)| dy * dy + dx * dx <= 4).any(|(dy, dx)| class(y + dy, x + dx) != me);
            out[y as usize * w + x as usize] = f32::from(u8::from(edge));
        }
    }
    out
}

/// BASeg's training loss is its reference's sum: the per-image class-weighted cross-entropy of
/// the logits summed over the images, 0.4 × the plain cross-entropy of the auxiliary output and
/// 8 · 20 × the class-balanced BCE of the edge logits against the labels' boundaries (made
/// here from their definition), from the same forward pass.
#[test]
fn baseg_trains_on_its_references_loss() {
    use advent_models::Mode;
    use advent_train::network::{seed_of, Stream};
    let cfg = config(&["model.arch=baseg", "reg.kind=none"]);
    let net = advent_train::Network::new(&cfg, 5, &Device::Cpu).unwrap();
    let dev = Device::Cpu;
    let (h, w) = (32, 64);
    let frames = window(h, w);
    // Vertical bands of classes 0..4, one image shifted, every 53rd pixel ignored.
    let ids: Vec<u32> =
        (0..2 * h * w).map(|i| if i % 53 == 0 { 255 } else { ((i % w + 7 * (i / (h * w))) / 13 % 5) as u32 }).collect();
    let labels = Tensor::from_vec(ids.clone(), (2, h, w), &dev).unwrap();
    let step = 7;
    let mode = Mode::Train { dropout_seed: seed_of(cfg.train.seed, Stream::Dropout, step) };
    let out = net.model.forward_outputs(&frames, mode, true).unwrap();
    let bounds: Vec<f32> = ids.chunks(h * w).flat_map(|l| boundaries_by_definition(l, h, w, 5)).collect();
    let on = bounds.iter().filter(|&&b| b == 1.0).count();
    assert!(on > 0 && on < bounds.len(), "{on} of {} boundary pixels", bounds.len());
    let bounds = Tensor::from_vec(bounds, (2, 1, h, w), &dev).unwrap();
    let s = |t: Tensor| f64::from(t.to_scalar::<f32>().unwrap());
    let main = s(advent_nn::loss::image_weighted_cross_entropy2d(&out.logits, &labels, 255).unwrap());
    let aux = s(advent_nn::loss::cross_entropy2d(&out.aux[0], &labels, 255, None).unwrap());
    let edge = s(advent_nn::loss::balanced_bce_with_logits(out.edge.as_ref().unwrap(), &bounds).unwrap());
    let want = main + 0.4 * aux + 160.0 * edge;
    let got = s(net.train_loss(&frames, &labels, step).unwrap());
    assert!((got - want).abs() <= 1e-5 * want.abs(), "loss {got}, by its parts {want}");
}

/// HRDA's training loss is its reference's: 0.9 × the cross-entropy of the fused logits (at
/// the input's size) plus 0.1 × that of the detail logits, resized to the crop, against the
/// crop's labels, from the same forward pass (the crop drawn from the step's seed).
#[test]
fn hrda_trains_on_its_references_loss() {
    use advent_models::Mode;
    use advent_nn::loss::cross_entropy2d;
    use advent_nn::resize::resize_bilinear;
    use advent_train::network::{seed_of, Stream};
    let cfg = config(&["model.arch=hrda", "reg.kind=none", "data.size=[64, 128]"]);
    let net = advent_train::Network::new(&cfg, 5, &Device::Cpu).unwrap();
    let dev = Device::Cpu;
    let (h, w) = (64, 128);
    let frames = window(h, w);
    let ids: Vec<u32> = (0..2 * h * w).map(|i| if i % 53 == 0 { 255 } else { ((i % w) / 29 % 5) as u32 }).collect();
    let labels = Tensor::from_vec(ids, (2, h, w), &dev).unwrap();
    let step = 3;
    let mode = Mode::Train { dropout_seed: seed_of(cfg.train.seed, Stream::Dropout, step) };
    let out = net.model.forward_outputs(&frames, mode, true).unwrap();
    let (detail, crop) = out.detail.unwrap();
    assert_eq!((crop.y2 - crop.y1, crop.x2 - crop.x1), (32, 64));
    let s = |t: Tensor| f64::from(t.to_scalar::<f32>().unwrap());
    let fused = s(cross_entropy2d(&out.logits, &labels, 255, None).unwrap());
    let crop_labels = crop.crop(&labels).unwrap();
    let detail =
        s(cross_entropy2d(&resize_bilinear(&detail, (32, 64), false).unwrap(), &crop_labels, 255, None).unwrap());
    let want = 0.9 * fused + 0.1 * detail;
    let got = s(net.train_loss(&frames, &labels, step).unwrap());
    assert!((got - want).abs() <= 1e-5 * want.abs(), "loss {got}, by its parts {want}");
}

#[test]
fn fi_sequential_backward_difference_and_no_lsm_runs_train() {
    for sets in [
        &[
            "lsm.policy=fi",
            "lsm.derivative=backward-difference",
            "gsm.enabled=false",
            "train.batch_size=3",
            "train.epochs=1",
        ][..],
        &["lsm.enabled=false", "train.schedule=poly", "train.optimizer=adamw", "data.fit=crop", "train.epochs=1"][..],
    ] {
        let cfg = config(sets);
        let name = sets.join("_").replace(['=', '.'], "-");
        let out = advent_train::train(&cfg, &runs().join(name), false, &mut Quiet).unwrap();
        assert!(out.epochs[0].train_loss.is_finite(), "{sets:?}");
        assert!(out.evals[0].overall.miou.is_some(), "{sets:?}");
    }
}

#[test]
fn a_frame_scores_the_same_in_any_evaluation_batch() {
    let cfg = config(&["reg.kind=urs", "reg.layers=2", "reg.anchors_per_class=4", "train.epochs=1", "eval.every=0"]);
    let run = runs().join("batching");
    advent_train::train(&cfg, &run, false, &mut Quiet).unwrap();
    let (_, net, dev) = advent_train::predict::load_run(&run).unwrap();
    let ds = advent_train::data::open(&cfg, &mut Quiet).unwrap();
    let confusion = |batch: usize, labels| {
        let mut c = cfg.clone();
        c.eval.batch_size = batch;
        let ev = advent_train::evaluate(&net, &ds, &c, advent_data::Split::Test, labels, &dev, &mut Quiet).unwrap();
        ev.overall.counts().to_vec()
    };
    for labels in [EvalLabels::LabelFree, EvalLabels::Oracle] {
        assert_eq!(confusion(1, labels), confusion(5, labels), "{labels:?}: batch 1 and batch 5 disagree");
    }
}

#[test]
fn a_checkpoint_of_another_config_or_with_flipped_bytes_is_refused() {
    let run = runs().join("depth-2");
    let other = runs().join("depth-1");
    advent_train::train(&config(&["train.epochs=1"]), &run, false, &mut Quiet).unwrap();
    advent_train::train(&config(&["train.epochs=1", "lsm.depth=1"]), &other, false, &mut Quiet).unwrap();
    let (a, b) = (RunDir::new(&run), RunDir::new(&other));

    // Another run's checkpoint in this folder: resume, eval and predict all refuse it by key.
    let saved = std::fs::read(a.checkpoint()).unwrap();
    std::fs::copy(b.checkpoint(), a.checkpoint()).unwrap();
    let mismatch = |r: Result<(), TrainError>| match r {
        Err(TrainError::CheckpointMismatch { key, config, checkpoint, .. }) => {
            assert_eq!((key.as_str(), config.as_str(), checkpoint.as_str()), ("lsm.depth", "2", "1"))
        }
        other => panic!("expected a checkpoint mismatch on lsm.depth, got {other:?}"),
    };
    mismatch(advent_train::train(&config(&["train.epochs=1"]), &run, true, &mut Quiet).map(|_| ()));
    mismatch(advent_train::predict::load_run(&run).map(|_| ()));

    // A hand-edited config.toml under the run's own checkpoint.
    std::fs::write(a.checkpoint(), &saved).unwrap();
    let text = std::fs::read_to_string(a.config()).unwrap();
    std::fs::write(a.config(), text.replace("depth = 2", "depth = 1")).unwrap();
    match advent_train::predict::load_run(&run) {
        Err(TrainError::CheckpointMismatch { key, .. }) => assert_eq!(key, "lsm.depth"),
        other => panic!("expected a checkpoint mismatch, got {:?}", other.map(|_| ())),
    }
    std::fs::write(a.config(), text).unwrap();
    advent_train::predict::load_run(&run).expect("the restored pair loads");

    // One flipped bit in the tensor data (the file's last byte) is an error naming the file.
    let mut flipped = saved.clone();
    *flipped.last_mut().unwrap() ^= 0x10;
    std::fs::write(a.checkpoint(), &flipped).unwrap();
    let e = checkpoint::load(&a.checkpoint(), &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("checkpoint.safetensors") && e.contains("checksum"), "{e}");
    let e = advent_train::predict::load_run(&run).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("checksum"), "{e}");
}

#[test]
fn resume_removes_the_temporaries_of_killed_writers_only() {
    let cfg = config(&["train.epochs=1"]);
    let run = runs().join("leftovers");
    advent_train::train(&cfg, &run, false, &mut Quiet).unwrap();
    // A killed writer's temporary (no process has PID 4194399: Linux's pid_max is 4194304),
    // and files that are not temporaries of ours.
    let stale = run.join(".checkpoint.safetensors.tmp-4194399");
    std::fs::write(&stale, vec![0u8; 4096]).unwrap();
    let keep = [run.join("notes.tmp-12"), run.join(".notes.tmp-"), run.join("results.csv")];
    for k in &keep {
        std::fs::write(k, b"mine").unwrap();
    }
    advent_train::train(&cfg, &run, true, &mut Quiet).unwrap();
    assert!(!stale.exists(), "the stale temporary is still there");
    for k in &keep {
        assert!(k.exists(), "{} was removed", k.display());
    }
}

/// Records the observer's messages and counts the steps.
#[derive(Default)]
struct Record {
    info: Vec<String>,
    steps: u64,
}

impl Observer for Record {
    fn info(&mut self, message: &str) {
        self.info.push(message.to_string());
    }
    fn step(&mut self, _: &StepReport) {
        self.steps += 1;
    }
}

/// A copy of the shared weather world at `to`, as a CARLA data set (splits from its
/// manifest; without `manifest`, every sequence is train).
fn copy_world(to: &Path, manifest: bool) {
    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            let target = to.join(e.file_name());
            if e.file_type().unwrap().is_dir() {
                copy(&e.path(), &target);
            } else {
                std::fs::copy(e.path(), target).unwrap();
            }
        }
    }
    copy(&world().join("ww"), to);
    if !manifest {
        std::fs::remove_file(to.join("manifest.toml")).unwrap();
    }
}

fn carla(root: &Path, sets: &[&str]) -> Config {
    let mut all = vec!["data.kind=carla", "train.epochs=1"];
    all.extend_from_slice(sets);
    base(root, &all)
}

#[test]
fn skip_bad_training_skips_exactly_what_data_check_reports() {
    use advent_fixtures::{damage, Damage};
    let root = runs().join("broken-data");
    copy_world(&root, true);
    // Train sequences seq0000..seq0002 (7 frames each): an undecodable frame, a label of
    // another size, a label value outside the class map.
    damage(&root.join("seq0000/rgb/000003.png"), Damage::Corrupt).unwrap();
    damage(&root.join("seq0001/semantic/000004.png"), Damage::Resize).unwrap();
    damage(&root.join("seq0002/semantic/000002.png"), Damage::Value(200)).unwrap();

    let stop = advent_train::train(&carla(&root, &[]), &runs().join("broken-stop"), false, &mut Quiet);
    assert!(matches!(stop, Err(TrainError::Data(_))), "without skip_bad the bad data stops the run: {stop:?}");

    let cfg = carla(&root, &["data.skip_bad=true"]);
    let mut rec = Record::default();
    advent_train::train(&cfg, &runs().join("broken-skip"), false, &mut rec).expect("skip_bad trains past bad frames");
    let check = advent_data::Dataset::open(
        &root,
        &advent_data::LoadOptions { on_bad_input: advent_data::OnBadInput::Skip, verify: true },
    )
    .unwrap();
    let opened = advent_train::data::open(&cfg, &mut Quiet).unwrap();
    assert_eq!(check.warnings.len(), 3, "{:?}", check.warnings);
    assert_eq!(opened.warnings, check.warnings, "training and data check skip the same files");
    assert_eq!(opened.sequences, check.sequences);
    for w in &check.warnings {
        assert!(
            rec.info.iter().any(|m| m.contains(&w.path.display().to_string())),
            "{} not reported",
            w.path.display()
        );
    }
}

#[test]
fn a_missing_test_split_or_a_short_sequence_stops_before_the_first_step() {
    // No manifest and no split folders: every sequence is train, and there is no test split.
    let flat = runs().join("flat-data");
    copy_world(&flat, false);
    let mut rec = Record::default();
    let e = advent_train::train(&carla(&flat, &[]), &runs().join("flat-run"), false, &mut rec).unwrap_err();
    assert!(e.to_string().contains("split `test` has no sequences"), "{e}");
    assert_eq!(rec.steps, 0, "the run stopped before training, not after it");

    // A test sequence shorter than the LSM window (depth 2: 3 frames): an error before the
    // first step, or with skip_bad a counted warning and a test score without it.
    let short = runs().join("short-test");
    copy_world(&short, true);
    for t in 2..7 {
        for sub in ["rgb", "semantic"] {
            std::fs::remove_file(short.join(format!("seq0005/{sub}/{t:06}.png"))).unwrap();
        }
    }
    let mut rec = Record::default();
    match advent_train::train(&carla(&short, &[]), &runs().join("short-stop"), false, &mut rec) {
        Err(TrainError::Data(advent_data::DataError::ShortSequence { path, frames: 2, needed: 3, .. })) => {
            assert_eq!(path, short.join("seq0005"))
        }
        other => panic!("expected the short test sequence to stop the run, got {other:?}"),
    }
    assert_eq!(rec.steps, 0);
    let mut rec = Record::default();
    let out = advent_train::train(&carla(&short, &["data.skip_bad=true"]), &runs().join("short-skip"), false, &mut rec)
        .unwrap();
    assert!(rec.info.iter().any(|m| m.starts_with("test: skipped") && m.contains("seq0005")), "{:?}", rec.info);
    assert_eq!(out.evals[0].frames, 7, "only seq0004's 7 frames are scored");
    assert!(out.evals[0].skipped.iter().any(|s| s.contains("seq0005")), "{:?}", out.evals[0].skipped);
}

#[test]
fn a_run_whose_weather_world_is_gone_regenerates_it_only_saying_where() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = base(&dir.path().join("gone"), &["data.synth.frames=3"]);
    let mut rec = Record::default();
    advent_train::data::open_for_run(&cfg, &mut rec).unwrap();
    let abs = std::path::absolute(dir.path().join("gone")).unwrap();
    assert!(
        rec.info.iter().any(|m| m.contains("is not at") && m.contains(&abs.display().to_string())),
        "{:?}",
        rec.info
    );
}

#[test]
fn a_data_root_holding_something_else_is_refused_never_overwritten() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("photos");
    std::fs::create_dir_all(&root).unwrap();
    std::fs::write(root.join("holiday.jpg"), b"mine").unwrap();
    let e = advent_train::train(&base(&root, &[]), &dir.path().join("run"), false, &mut Quiet).unwrap_err();
    assert!(matches!(&e, TrainError::Config { key, .. } if key == "data.root"), "{e}");
    let names: Vec<_> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(names, ["holiday.jpg"], "nothing was written into the folder");
    assert_eq!(std::fs::read(root.join("holiday.jpg")).unwrap(), b"mine");
}
