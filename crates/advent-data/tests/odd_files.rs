//! Files a data set should not hold, and the weather files it should: a FIFO named like a
//! frame (opening one blocks until something writes to it) is reported and left out, never
//! waited on; every `weather.toml` is parsed by the verification pass (`data check`), and
//! garbage in one is an error naming the file, or under skip a warning.

use std::path::Path;
use std::sync::mpsc;
use std::time::Duration;

use advent_data::weather::{read_weather_file, SequenceWeather};
use advent_data::{DataError, Dataset, LoadOptions, OnBadInput};
use advent_fixtures as fx;

fn opts(on_bad_input: OnBadInput) -> LoadOptions {
    LoadOptions { on_bad_input, verify: true }
}

/// `Dataset::open` on another thread, failing the test instead of hanging it.
fn open_within(root: &Path, o: LoadOptions, secs: u64) -> advent_data::Result<Dataset> {
    let (tx, rx) = mpsc::channel();
    let root = root.to_path_buf();
    std::thread::spawn(move || {
        let _ = tx.send(Dataset::open(&root, &o));
    });
    rx.recv_timeout(Duration::from_secs(secs)).expect("Dataset::open hung on a non-regular file")
}

#[cfg(unix)]
#[test]
fn a_fifo_named_like_a_frame_is_reported_not_waited_on() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    fx::carla_0913(root).unwrap();
    for name in ["Town02/rgb/000003.png", "Town02/semantic/000003.png"] {
        let status = std::process::Command::new("mkfifo").arg(root.join(name)).status().expect("mkfifo runs");
        assert!(status.success());
    }
    let fifo = root.join("Town02/rgb/000003.png");
    match open_within(root, opts(OnBadInput::Error), 20) {
        Err(e @ DataError::Layout { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains(&fifo.display().to_string()) && msg.contains("not a regular file"), "{msg}");
        }
        other => panic!("expected an error naming the FIFO, got {other:?}"),
    }
    let ds = open_within(root, opts(OnBadInput::Skip), 20).unwrap();
    assert_eq!(ds.warnings.len(), 2, "{:?}", ds.warnings);
    assert!(ds.warnings.iter().any(|w| w.path == fifo));
    let town02 = ds.sequences.iter().find(|s| s.name == "Town02").unwrap();
    assert_eq!(town02.frames.len(), 3, "the FIFO is not a frame");
    // Read directly (a path from elsewhere), it is an error too, not a hang.
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(advent_data::dataset::read_rgb(&fifo).map(|_| ()));
    });
    let r = rx.recv_timeout(Duration::from_secs(20)).expect("read_rgb hung on a FIFO");
    assert!(r.unwrap_err().to_string().contains("not a regular file"));
}

/// Weather files that must be refused, each with a piece of the message.
const GARBAGE: &[(&str, &str)] = &[
    ("this is = = not toml", "TOML parse error"),
    ("preset = \"ClearNoon\"\nfog_density = 250.0\n", "fog_density"),
    ("preset = \"ClearNoon\"\ncloudines = 5.0\n", "unknown key `cloudines`"),
    ("preset = 3\n", "`preset` must be a string"),
    ("wetness = \"very\"\n", "`wetness` must be a number"),
    ("condition = \"ClearNoon\"\n[parameters]\ncloudiness = 5.0\n", "missing field"),
    ("condition = \"Fog\"\ndrift = \"fog-rolling-in\"\n", "neither `parameters` nor"),
    ("preset = \"WetNoon\"\n", "not the manifest's weather `ClearNoon`"),
];

#[test]
fn garbage_in_a_weather_file_is_named() {
    for (text, fragment) in GARBAGE {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        fx::carla_0913(root).unwrap();
        let file = root.join("Town 01 run/weather.toml");
        std::fs::write(&file, text).unwrap();
        match Dataset::open(root, &opts(OnBadInput::Error)) {
            Err(e) => {
                let msg = e.to_string();
                assert!(msg.contains(&file.display().to_string()) && msg.contains(fragment), "{text:?}: {msg}");
            }
            Ok(_) => panic!("{text:?} was accepted"),
        }
        let ds = Dataset::open(root, &opts(OnBadInput::Skip)).unwrap();
        assert_eq!(ds.warnings.len(), 1, "{text:?}: {:?}", ds.warnings);
        assert_eq!(ds.warnings[0].path, file);
        assert_eq!(ds.sequences.len(), 4, "the sequence itself still loads");
        // Without verification nothing reads it.
        Dataset::open(root, &LoadOptions { on_bad_input: OnBadInput::Error, verify: false }).unwrap();
    }
}

#[test]
fn good_weather_files_parse_both_forms() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    fx::carla_0913(root).unwrap();
    match read_weather_file(&root.join("Town 01 run/weather.toml")).unwrap() {
        SequenceWeather::Recording { name, fields } => {
            assert_eq!(name.as_deref(), Some("ClearNoon"));
            assert_eq!(fields["sun_altitude_angle"], 75.0);
            assert_eq!(fields.len(), 8);
        }
        other => panic!("a recording's flat table, got {other:?}"),
    }
    // The weather world's own files, drifting ones included, pass the verification pass.
    let cfg = advent_data::synth::SynthConfig { sequences: 12, frames: 3, height: 32, width: 64, ..Default::default() };
    let world = root.join("ww");
    advent_data::synth::synthesize(&world, &cfg, &|_, _| {}).unwrap();
    let ds = Dataset::open(&world, &opts(OnBadInput::Error)).unwrap();
    assert!(ds.warnings.is_empty());
    assert!(ds.sequences.iter().any(|s| s.weather.as_deref().is_some_and(|w| w.contains('~'))), "a drifting one");
    for s in &ds.sequences {
        let w = read_weather_file(&s.dir.join("weather.toml")).unwrap();
        assert!(matches!(w, SequenceWeather::World(_)));
        assert_eq!(w.condition(), s.weather.as_deref(), "{}", s.name);
    }
}
