//! `advent-cli data synth` and `data check` run as a user would: the binary on a temporary
//! folder, its output read back.

use std::process::{Command, Output};

fn cli(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_advent-cli")).args(args).output().expect("advent-cli runs")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn synth_then_check_reports_every_split_and_weather() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ww");
    let out_s = out.to_str().unwrap();
    let o =
        cli(&["data", "synth", "--out", out_s, "--sequences", "3", "--frames", "2", "--size", "32x64", "--seed", "4"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("wrote 3 sequences x 2 frames (32x64)"), "{}", text(&o));
    // Again with the same arguments: nothing to do (the files would be byte-identical).
    let o =
        cli(&["data", "synth", "--out", out_s, "--sequences", "3", "--frames", "2", "--size", "32x64", "--seed", "4"]);
    assert!(o.status.success() && text(&o).contains("nothing to do"), "{}", text(&o));
    // With other arguments into the same folder: refused, by name.
    let o =
        cli(&["data", "synth", "--out", out_s, "--sequences", "3", "--frames", "2", "--size", "32x64", "--seed", "5"]);
    assert!(!o.status.success() && text(&o).contains("not empty"), "{}", text(&o));
    let o = cli(&["data", "check", out_s]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    for want in ["train", "val", "test", "Carla", "labelled px", "Sky"] {
        assert!(t.contains(want), "`{want}` missing from:\n{t}");
    }
    let m = advent_data::manifest::Manifest::read(&out.join("manifest.toml")).unwrap();
    for s in &m.sequences {
        assert!(t.contains(s.weather.as_deref().unwrap()), "weather {:?} missing", s.weather);
    }
}

#[test]
fn bad_arguments_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x");
    let out_s = out.to_str().unwrap();
    for (args, want) in [
        (vec!["data", "synth", "--out", out_s, "--size", "128by256"], "HxW"),
        (vec!["data", "synth", "--out", out_s, "--weathers", "ClearNoon,Sandstorm"], "Sandstorm"),
        (vec!["data", "synth", "--out", out_s, "--frames", "0"], "frames"),
        (vec!["data", "check", dir.path().join("missing").to_str().unwrap()], "no such folder"),
    ] {
        let o = cli(&args);
        assert!(!o.status.success(), "{args:?} should fail");
        assert!(text(&o).contains(want), "{args:?}: `{want}` not in {}", text(&o));
    }
}
