//! The config layers and their errors: presets, files merged over them, `--set`, and the
//! values serde cannot check, each rejected with its key named.

use advent_train::config::{Config, Preset, RegKind};
use advent_train::TrainError;

fn sets(s: &[&str]) -> Vec<String> {
    s.iter().map(|x| x.to_string()).collect()
}

/// `Config::load` of the quick preset with `overrides` fails, and the message names `key`.
fn check_rejected(overrides: &[&str], key: &str) {
    match Config::load(Some(Preset::Quick), None, &sets(overrides)) {
        Ok(_) => panic!("{overrides:?} was accepted"),
        Err(e) => assert!(e.to_string().contains(key), "{overrides:?}: `{e}` does not name `{key}`"),
    }
}

#[test]
fn impossible_values_name_their_key() {
    check_rejected(&["lsm.depth=0"], "lsm.depth");
    check_rejected(&["data.size=[100, 256]"], "data.size");
    check_rejected(&["data.size=[128, 0]"], "data.size");
    check_rejected(&["model.width=0"], "model.width");
    check_rejected(&["model.width=-1.5"], "model.width");
    check_rejected(&["train.epochs=0"], "train.epochs");
    check_rejected(&["train.batch_size=1"], "train.batch_size");
    check_rejected(&["train.lr=-1"], "train.lr");
    check_rejected(&["reg.kind=urs", "reg.layers=0"], "reg.layers");
    check_rejected(&["reg.kind=vrs", "reg.tau=0"], "reg.tau");
    check_rejected(&["eval.batch_size=0"], "eval.batch_size");
    check_rejected(&["data.synth.sequences=2"], "data.synth.sequences");
    check_rejected(&["model.variant=small"], "model.variant");
    check_rejected(&["model.arch=topformer", "model.variant=small"], "model.variant");
    check_rejected(&["model.variant=tiny"], "model.variant");
    let small =
        Config::load(Some(Preset::Quick), None, &sets(&["model.arch=seaformer", "model.variant=small"])).unwrap();
    assert_eq!(small.seaformer_config(5).variant, advent_models::SeaFormerVariant::Small);
    // model.encoder: HRDA's alone; its "resnet" takes model.backbone, which others refuse.
    check_rejected(&["model.encoder=mit-b5"], "model.encoder");
    check_rejected(&["model.arch=baseg", "model.encoder=resnet"], "model.encoder");
    check_rejected(&["model.arch=hrda", "model.encoder=mit-b7"], "model.encoder");
    check_rejected(&["model.arch=hrda", "model.backbone=resnet34"], "model.backbone");
    check_rejected(&["model.arch=hrda", "lsm.policy=fi"], "lsm.policy");
    check_rejected(&["model.arch=hrda", "model.encoder=resnet", "lsm.policy=fi"], "lsm.policy");
    check_rejected(&["model.arch=hrda", "data.size=[32, 64]"], "data.size");
    let hrda = |s: &[&str]| Config::load(Some(Preset::Quick), None, &sets(s)).unwrap().hrda_config(5).encoder;
    assert_eq!(hrda(&["model.arch=hrda"]), advent_models::HrdaEncoder::MitB0);
    assert_eq!(hrda(&["model.arch=hrda", "model.encoder=mit-b5"]), advent_models::HrdaEncoder::MitB5);
    let resnet = ["model.arch=hrda", "model.encoder=resnet", "model.backbone=resnet34"];
    assert_eq!(hrda(&resnet), advent_models::HrdaEncoder::ResNet(advent_models::Backbone::ResNet34));
}

/// Every numeric key with values it must refuse, the key the error must name and a piece of
/// its message. `every_numeric_key_is_in_the_table` keeps it complete.
const BAD_VALUES: &[(&str, &str, &str)] = &[
    ("data.size=[0, 64]", "data.size", "out of range"),
    ("data.size=[8192, 64]", "data.size", "out of range"),
    ("data.size=[100, 256]", "data.size", "multiples of 32"),
    ("data.size=[64, 128, 3]", "data.size", "found 3 values"),
    ("data.size=[64]", "data.size", "found 1 values"),
    ("data.synth.sequences=2", "data.synth.sequences", "out of range"),
    ("data.synth.sequences=1000000", "data.synth.sequences", "out of range"),
    ("data.synth.frames=0", "data.synth.frames", "out of range"),
    ("data.synth.frames=3", "data.synth.frames", "window of 4"),
    ("data.synth.seed=-1", "data.synth.seed", "expected u64"),
    ("model.width=1e-6", "model.width", "out of range"),
    ("model.width=0", "model.width", "out of range"),
    ("model.width=-1.5", "model.width", "out of range"),
    ("model.width=nan", "model.width", "out of range"),
    ("model.width=100", "model.width", "out of range"),
    ("lsm.depth=0", "lsm.depth", "out of range"),
    ("lsm.depth=17", "lsm.depth", "out of range"),
    ("reg.layers=0", "reg.layers", "out of range"),
    ("reg.layers=1000000", "reg.layers", "out of range"),
    ("reg.tau=0", "reg.tau", "out of range"),
    ("reg.tau=inf", "reg.tau", "out of range"),
    ("reg.anchors_per_class=0", "reg.anchors_per_class", "out of range"),
    ("reg.anchors_per_class=1000000000", "reg.anchors_per_class", "out of range"),
    ("reg.alpha=-1", "reg.alpha", "out of range"),
    ("reg.gamma=-0.5", "reg.gamma", "out of range"),
    ("reg.eta=-0.1", "reg.eta", "out of range"),
    ("reg.eta=inf", "reg.eta", "out of range"),
    ("train.epochs=0", "train.epochs", "out of range"),
    ("train.epochs=10000000", "train.epochs", "out of range"),
    ("train.epochs=-3", "train.epochs", "expected u64"),
    ("train.batch_size=1", "train.batch_size", "out of range"),
    ("train.batch_size=100000", "train.batch_size", "out of range"),
    ("train.lr=0", "train.lr", "out of range"),
    ("train.lr=-1", "train.lr", "out of range"),
    ("train.lr=nan", "train.lr", "out of range"),
    ("train.weight_decay=-1", "train.weight_decay", "out of range"),
    ("train.seed=-1", "train.seed", "expected u64"),
    ("train.checkpoint_every=-1", "train.checkpoint_every", "expected u64"),
    ("eval.every=1.5", "eval.every", "expected u64"),
    ("eval.batch_size=0", "eval.batch_size", "out of range"),
    ("eval.batch_size=100000", "eval.batch_size", "out of range"),
];

#[test]
fn every_bad_value_is_refused_naming_its_key() {
    for (set, key, fragment) in BAD_VALUES {
        match Config::load(Some(Preset::Quick), None, &sets(&[set])) {
            Ok(_) => panic!("--set {set} was accepted"),
            Err(e) => {
                let e = e.to_string();
                assert!(e.contains(key) && e.contains(fragment), "--set {set}: `{e}` lacks `{key}` or `{fragment}`");
            }
        }
    }
    let cfg = Preset::Smoke.config();
    let e = advent_train::bench::bench(&cfg, 0, advent_train::bench::BenchLabels::World).unwrap_err().to_string();
    assert!(e.contains("--iterations") && e.contains("out of range"), "{e}");
}

#[test]
fn every_numeric_key_is_in_the_table() {
    for (key, value) in Preset::Quick.config().flatten() {
        let numeric = matches!(value, toml::Value::Integer(_) | toml::Value::Float(_) | toml::Value::Array(_));
        if numeric {
            assert!(BAD_VALUES.iter().any(|(_, k, _)| *k == key), "numeric key `{key}` has no bad value in the table");
        }
    }
}

#[test]
fn errors_point_at_the_users_file_line_or_set_argument() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("exp.toml");
    // An unknown key on line 2 of a two-line file is reported at line 2 of that file.
    std::fs::write(&p, "[train]\nepohcs = 3\n").unwrap();
    let e = Config::load(None, Some(&p), &[]).unwrap_err().to_string();
    assert!(e.contains("exp.toml") && e.contains("line 2") && e.contains("epohcs"), "{e}");
    // A value out of range is reported where it was given.
    std::fs::write(&p, "# mine\n\n[lsm]\ndepth = 0\n").unwrap();
    let e = Config::load(None, Some(&p), &[]).unwrap_err().to_string();
    assert!(e.contains("lsm.depth") && e.contains("exp.toml, line 4"), "{e}");
    let e = Config::load(None, Some(&p), &sets(&["lsm.depth=99"])).unwrap_err().to_string();
    assert!(e.contains("--set lsm.depth=99") && !e.contains("exp.toml"), "the later layer gave it: {e}");
    // A wrong type in --set quotes the argument, not the merged document.
    let e = Config::load(None, None, &sets(&["train.epochs=abc"])).unwrap_err().to_string();
    assert!(e.starts_with("--set train.epochs=abc:") && e.contains("expected u64"), "{e}");
    assert!(!e.contains("line") && !e.contains("[train]"), "an internal line is quoted: {e}");
}

#[test]
fn unknown_keys_and_wrong_types_name_the_key() {
    check_rejected(&["lsm.dept=3"], "lsm.dept");
    check_rejected(&["nosuch.key=1"], "nosuch");
    check_rejected(&["lsm=3"], "lsm");
    check_rejected(&["lsm.depth.x=3"], "lsm.depth");
    check_rejected(&["=3"], "empty key");
    check_rejected(&["lsm.depth=three"], "depth");
    check_rejected(&["lsm.policy=xy"], "policy");
    check_rejected(&["reg.kind=\"sometimes\""], "kind");
    check_rejected(&["no equals sign"], "key=value");
}

#[test]
fn a_file_with_an_unknown_key_names_the_key_and_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("exp.toml");
    std::fs::write(&p, "[lsm]\ndepth = 2\n\n[train]\nepohcs = 3\n").unwrap();
    let e = Config::load(None, Some(&p), &[]).unwrap_err().to_string();
    assert!(e.contains("exp.toml") && e.contains("epohcs"), "{e}");
    std::fs::write(&p, "[lsm]\ndepth = \"two\"\n").unwrap();
    let e = Config::load(None, Some(&p), &[]).unwrap_err().to_string();
    assert!(e.contains("exp.toml") && e.contains("depth"), "{e}");
}

#[test]
fn layers_apply_in_order_preset_file_set() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("exp.toml");
    std::fs::write(&p, "[lsm]\ndepth = 2\npolicy = \"fi\"\n\n[train]\nepochs = 7\n").unwrap();
    let c = Config::load(Some(Preset::Smoke), Some(&p), &sets(&["train.epochs=9", "data.size=[32, 64]"])).unwrap();
    assert_eq!(c.lsm.depth, 2);
    assert_eq!(c.lsm.policy, advent_lsm::Policy::Fi);
    assert_eq!(c.train.epochs, 9, "--set wins over the file");
    assert_eq!(c.data.size, [32, 64]);
    assert_eq!(c.model.width, Preset::Smoke.config().model.width, "the preset shows through");
    // Bare strings and quoted strings both work.
    let c = Config::load(None, None, &sets(&["reg.kind=vrs", "lsm.derivative=\"backward-difference\""])).unwrap();
    assert_eq!(c.reg.kind, RegKind::Vrs);
    assert_eq!(c.lsm.derivative, advent_lsm::Derivative::BackwardDifference);
}

#[test]
fn every_preset_validates_and_round_trips_through_toml() {
    for p in Preset::ALL {
        let c = p.config();
        c.validate().unwrap_or_else(|e| panic!("preset {}: {e}", p.name()));
        let back: Config = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(back, c, "preset {}", p.name());
        assert_eq!(p.name().parse::<Preset>().unwrap(), p);
    }
    assert!(matches!("huge".parse::<Preset>(), Err(TrainError::Config { .. })));
    // The paper's optimiser (SPEC §4).
    let paper = Preset::Paper.config();
    assert_eq!((paper.train.batch_size, paper.train.lr, paper.train.weight_decay), (8, 3e-4, 1e-4));
    assert_eq!((paper.model.width, paper.reg.kind, paper.reg.layers), (1.0, RegKind::Urs, 5));
}

#[test]
fn resume_compares_only_keys_that_change_the_computation() {
    let base = Preset::Smoke.config();
    let mut other = base.clone();
    other.train.checkpoint_every = 999;
    other.eval.every = 3;
    assert_eq!(other.computation_diff(&base), None);
    other.train.epochs += 5;
    assert_eq!(other.computation_diff(&base), None, "more epochs at a constant rate continue the run");
    other.train.schedule = advent_train::config::ScheduleKind::Poly;
    assert_eq!(other.computation_diff(&base).map(|d| d.0).as_deref(), Some("train.epochs"));
    let mut other = base.clone();
    other.lsm.depth = 1;
    let (key, requested, saved) = other.computation_diff(&base).unwrap();
    assert_eq!((key.as_str(), requested.as_str(), saved.as_str()), ("lsm.depth", "1", "3"));
}

#[test]
fn the_example_config_names_every_key_and_is_the_quick_preset() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/example.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let parsed: Config = toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(parsed, Preset::Quick.config(), "configs/example.toml is not the quick preset any more");
    // Every key of the config appears in the file (no undocumented key).
    fn keys(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
        for (k, v) in t {
            let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
            match v {
                toml::Value::Table(sub) => keys(&key, sub, out),
                _ => out.push(key),
            }
        }
    }
    let (mut want, mut got) = (Vec::new(), Vec::new());
    keys("", &toml::Table::try_from(Config::default()).unwrap(), &mut want);
    keys("", &toml::from_str(&text).unwrap(), &mut got);
    want.sort();
    got.sort();
    assert_eq!(got, want);
}

#[test]
fn the_sections_defaults_are_the_libraries_defaults() {
    // Written once, in the library crates: a section that drifted from them fails here.
    let c = Config::default();
    assert_eq!(c.lsm_config(), Some(advent_lsm::LsmConfig::default()));
    assert_eq!(c.lsm_depth(), advent_lsm::LsmConfig::default().depth);
    assert_eq!(c.unfold_config(), advent_unfold::UnfoldConfig::default());
    assert_eq!(c.vrs_config(), advent_unfold::VrsConfig::default());
    assert_eq!(c.synth_config(), advent_data::synth::SynthConfig::default());
    let mut off = c.clone();
    off.lsm.enabled = false;
    assert_eq!((off.lsm_config(), off.lsm_depth()), (None, 0), "LSM off: depth 0 everywhere");
}

#[test]
fn keyword_enums_round_trip_and_name_the_choices() {
    use advent_train::bench::BenchLabels;
    use advent_train::EvalLabels;
    for &v in EvalLabels::ALL {
        assert_eq!(v.as_str().parse::<EvalLabels>(), Ok(v));
        // The serde name is the same word.
        assert_eq!(serde_json::to_string(&v).unwrap(), format!("\"{}\"", v.as_str()));
    }
    for &v in BenchLabels::ALL {
        assert_eq!(v.as_str().parse::<BenchLabels>(), Ok(v));
        assert_eq!(serde_json::to_string(&v).unwrap(), format!("\"{}\"", v.as_str()));
    }
    assert_eq!("truth".parse::<EvalLabels>(), Err("`truth` is not one of `label-free`, `oracle`".to_string()));
    assert_eq!("none".parse::<BenchLabels>(), Err("`none` is not one of `world`, `random`".to_string()));
}
