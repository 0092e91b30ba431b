//! Severity sweeps: only the RGB changes with the level, and level 0 is the world's own
//! clear-weather render (checked against `synthesize` of a ClearNoon-only world, the other
//! writer of the same frames).

use std::path::Path;

use advent_data::sweep::{self, Axis};
use advent_data::synth::{synthesize, SynthConfig};
use advent_data::{Dataset, LoadOptions, Split};

fn tiny() -> SynthConfig {
    SynthConfig {
        sequences: 3,
        frames: 3,
        height: 32,
        width: 64,
        seed: 5,
        weathers: vec!["ClearNoon".into()],
        fps: 10.0,
    }
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .map(|p| (p.file_name().unwrap().to_string_lossy().into_owned(), std::fs::read(&p).unwrap()))
        .collect();
    out.sort();
    out
}

#[test]
fn level_zero_is_the_clear_render_and_labels_never_change() {
    let cfg = tiny();
    let tmp = tempfile::tempdir().unwrap();
    let world = tmp.path().join("world");
    synthesize(&world, &cfg, &|_, _| {}).unwrap();
    let drives = sweep::test_drives(&cfg, 2).unwrap();
    let plan = cfg.plan().unwrap();
    let cache = tmp.path().join("cache");
    let clear = sweep::level_dir(&cache, &cfg, Axis::Fog, 0.0);
    assert_eq!(sweep::render(&cfg, Axis::Fog, 0.0, &drives, &clear, &|_, _| {}).unwrap(), drives.len());
    for &i in &drives {
        let name = &plan[i].name;
        for sub in ["rgb", "semantic"] {
            assert_eq!(files(&clear.join(name).join(sub)), files(&world.join(name).join(sub)), "{name}/{sub}");
        }
    }
    // Level 0 is one folder for every axis.
    assert_eq!(sweep::level_dir(&cache, &cfg, Axis::Night, 0.0), clear);
    for axis in Axis::ALL {
        let dir = sweep::level_dir(&cache, &cfg, axis, 1.0);
        sweep::render(&cfg, axis, 1.0, &drives, &dir, &|_, _| {}).unwrap();
        for &i in &drives {
            let name = &plan[i].name;
            assert_eq!(files(&dir.join(name).join("semantic")), files(&clear.join(name).join("semantic")), "{axis:?}");
            assert_ne!(
                files(&dir.join(name).join("rgb")),
                files(&clear.join(name).join("rgb")),
                "{axis:?} changes nothing"
            );
        }
        // A data set of its own: the drives, in the test split, named by the level.
        let ds = Dataset::open(&dir, &LoadOptions { verify: true, ..Default::default() }).unwrap();
        let test: Vec<_> = ds.split(Split::Test).map(|(_, s)| s.weather.clone().unwrap()).collect();
        assert_eq!(test, vec![sweep::level_name(axis, 1.0); drives.len()]);
    }
    // Cached: nothing to render a second time; one more drive renders one.
    let fog = sweep::level_dir(&cache, &cfg, Axis::Fog, 1.0);
    assert_eq!(sweep::render(&cfg, Axis::Fog, 1.0, &drives, &fog, &|_, _| {}).unwrap(), 0);
}

/// The night axis's end renders as ClearNight (−90°): below −8° the world's day is over.
#[test]
fn night_level_one_is_clear_night() {
    let cfg = SynthConfig { weathers: vec!["ClearNight".into()], ..tiny() };
    let tmp = tempfile::tempdir().unwrap();
    let world = tmp.path().join("world");
    synthesize(&world, &cfg, &|_, _| {}).unwrap();
    let drives = sweep::test_drives(&cfg, 1).unwrap();
    let dir = sweep::level_dir(&tmp.path().join("cache"), &cfg, Axis::Night, 1.0);
    sweep::render(&cfg, Axis::Night, 1.0, &drives, &dir, &|_, _| {}).unwrap();
    let name = &cfg.plan().unwrap()[drives[0]].name;
    assert_eq!(files(&dir.join(name).join("rgb")), files(&world.join(name).join("rgb")));
}

/// A drive rendered under another weather (a mapping changed since) is rendered again.
#[test]
fn a_drive_of_another_weather_is_rendered_again() {
    let cfg = tiny();
    let tmp = tempfile::tempdir().unwrap();
    let drives = sweep::test_drives(&cfg, 1).unwrap();
    let dir = sweep::level_dir(&tmp.path().join("cache"), &cfg, Axis::Fog, 0.5);
    sweep::render(&cfg, Axis::Fog, 0.5, &drives, &dir, &|_, _| {}).unwrap();
    let weather = dir.join(&cfg.plan().unwrap()[drives[0]].name).join("weather.toml");
    let edited = std::fs::read_to_string(&weather).unwrap().replace("fog_density = 51.0", "fog_density = 50.0");
    std::fs::write(&weather, edited).unwrap();
    assert_eq!(sweep::render(&cfg, Axis::Fog, 0.5, &drives, &dir, &|_, _| {}).unwrap(), 1);
    assert_eq!(sweep::render(&cfg, Axis::Fog, 0.5, &drives, &dir, &|_, _| {}).unwrap(), 0);
}

#[test]
fn the_levels_follow_the_table() {
    let fog = sweep::weather(Axis::Fog, 0.5).unwrap();
    // ClearNoon's fog density 2 and distance 60 halfway to 100 and 0.
    assert_eq!((fog.fog_density, fog.fog_distance), (51.0, 30.0));
    let night = sweep::weather(Axis::Night, 1.0).unwrap();
    assert_eq!(night.sun_altitude_angle, -10.0);
    assert_eq!(sweep::weather(Axis::Rain, 0.0).unwrap(), advent_data::weather::preset("ClearNoon").unwrap());
    assert!(sweep::weather(Axis::Snow, 1.5).is_err());
    assert!("hail".parse::<Axis>().unwrap_err().to_string().contains("fog, rain, snow, night, noise"));
    assert_eq!(sweep::level_name(Axis::Rain, 0.4), "rain-0.40");
}
