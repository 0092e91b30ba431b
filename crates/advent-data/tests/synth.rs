//! The weather world on disk: byte-identical output for the same arguments whatever the
//! thread count, the CARLA layout and manifest, labels that follow the geometry, weather
//! effects that show in the pixels, noise drawn anew every frame, temporal coherence.

use std::collections::BTreeMap;
use std::path::Path;

use advent_data::classes::carla as tag;
use advent_data::synth::{synthesize, SynthConfig};
use advent_data::weather::{preset, WeatherFile};
use advent_data::world::{RenderConfig, Scene};

fn small(seed: u64) -> SynthConfig {
    SynthConfig { sequences: 3, frames: 3, height: 32, width: 64, seed, ..SynthConfig::default() }
}

fn files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.strip_prefix(root).unwrap().display().to_string(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

fn run(cfg: &SynthConfig, threads: usize) -> (tempfile::TempDir, BTreeMap<String, Vec<u8>>) {
    let dir = tempfile::tempdir().unwrap();
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| synthesize(dir.path(), cfg, &|_, _| {})).unwrap();
    let f = files(dir.path());
    (dir, f)
}

#[test]
fn same_arguments_give_byte_identical_files_on_any_thread_count() {
    let (_a, one) = run(&small(5), 1);
    let (_b, two) = run(&small(5), 3);
    assert_eq!(one.keys().collect::<Vec<_>>(), two.keys().collect::<Vec<_>>());
    for (k, v) in &one {
        assert!(v == &two[k], "{k} differs between 1 and 3 threads");
    }
    let (_c, other) = run(&small(6), 2);
    assert!(one.iter().any(|(k, v)| other.get(k) != Some(v)), "another seed must change the output");
}

#[test]
fn output_follows_the_carla_layout_with_a_manifest() {
    let cfg = small(1);
    let (dir, all) = run(&cfg, 2);
    for seq in ["seq0000", "seq0001", "seq0002"] {
        for f in 0..3 {
            for sub in ["rgb", "semantic"] {
                assert!(all.contains_key(&format!("{seq}/{sub}/{f:06}.png")), "{seq}/{sub}/{f:06}.png");
            }
        }
        let w: WeatherFile =
            toml::from_str(std::str::from_utf8(&all[&format!("{seq}/weather.toml")]).unwrap()).unwrap();
        assert!(w.parameters.is_some() == w.frames.is_empty(), "constant or per-frame, not both");
    }
    let m = advent_data::manifest::Manifest::read(&dir.path().join("manifest.toml")).unwrap();
    let g = m.generator.unwrap();
    assert_eq!((g.seed, g.sequences, g.frames, g.height, g.width), (1, 3, 3, 32, 64));
    let splits: Vec<&str> = m.sequences.iter().map(|s| s.split.as_str()).collect();
    assert_eq!(splits, ["train", "val", "test"]);
    assert!(m.sequences.iter().all(|s| s.reason.is_some() && s.weather.is_some()));
    // Labels are RGB with the tag in the red channel, G = B = 0, every tag a CARLA 0.9.13 tag.
    let img = image::load_from_memory(&all["seq0000/semantic/000000.png"]).unwrap().to_rgb8();
    assert!(img.pixels().all(|p| p.0[0] < 23 && p.0[1] == 0 && p.0[2] == 0));
}

#[test]
fn a_non_empty_output_folder_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("keep.txt"), b"mine").unwrap();
    let err = synthesize(dir.path(), &small(0), &|_, _| {}).unwrap_err().to_string();
    assert!(err.contains(&dir.path().display().to_string()) && err.contains("not empty"), "{err}");
    assert_eq!(std::fs::read(dir.path().join("keep.txt")).unwrap(), b"mine");
}

const CFG: RenderConfig = RenderConfig { height: 64, width: 128, fov_deg: 90.0, fps: 10.0 };

fn luma(rgb: &[u8]) -> Vec<f64> {
    rgb.chunks(3).map(|p| 0.2126 * p[0] as f64 + 0.7152 * p[1] as f64 + 0.0722 * p[2] as f64).collect()
}
fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}
fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt()
}

#[test]
fn labels_follow_the_geometry() {
    // Whatever the drive, the camera sits in its lane 1.6 m up looking ahead: the pixels
    // just below the image centre are road (or a line, or a vehicle ahead), the top rows
    // are not ground, sky pixels have infinite depth and nothing else does.
    for index in 0..6 {
        let scene = Scene::generate(11, index, 10, 10.0);
        for f in [0, 9] {
            let fr = scene.render(f, &preset("ClearNoon").unwrap(), &CFG, 1);
            let w = CFG.width as usize;
            let below = fr.label[(CFG.height as usize - 2) * w + w / 2];
            assert!([tag::ROAD, tag::ROAD_LINE, tag::VEHICLES].contains(&below), "scene {index} frame {f}: {below}");
            for (k, (&l, &d)) in fr.label.iter().zip(&fr.depth).enumerate() {
                assert_eq!(l == tag::SKY, d.is_infinite(), "pixel {k}");
                assert!(l < 23);
            }
            for &l in &fr.label[..w] {
                assert!(![tag::ROAD, tag::ROAD_LINE, tag::SIDEWALK, tag::TERRAIN, tag::GROUND].contains(&l));
            }
        }
    }
}

#[test]
fn weather_shows_in_the_pixels_and_not_in_the_labels() {
    let scene = Scene::generate(2, 0, 5, 10.0);
    let render = |name: &str| scene.render(2, &preset(name).unwrap(), &CFG, 9);
    let (clear, fog, night, rain, snow) = (
        render("ClearNoon"),
        render("DenseFogNoon"),
        render("ClearNight"),
        render("HardRainNoon"),
        render("HardSnowNoon"),
    );
    for other in [&fog, &night, &rain, &snow] {
        assert_eq!(other.label, clear.label);
        assert_eq!(other.depth, clear.depth);
    }
    let (lc, lf, ln) = (luma(&clear.rgb), luma(&fog.rgb), luma(&night.rgb));
    assert!(std(&lf) < 0.6 * std(&lc), "fog lowers contrast: {} vs {}", std(&lf), std(&lc));
    assert!(mean(&ln) < 0.4 * mean(&lc), "night is dark: {} vs {}", mean(&ln), mean(&lc));
    // Fog hides the far more than the near: far pixels move towards the airlight.
    let far: Vec<usize> =
        (0..clear.depth.len()).filter(|&k| clear.depth[k] > 60.0 && clear.depth[k].is_finite()).collect();
    let near: Vec<usize> = (0..clear.depth.len()).filter(|&k| clear.depth[k] < 8.0).collect();
    assert!(!far.is_empty() && !near.is_empty());
    let spread = |l: &[f64], ks: &[usize]| std(&ks.iter().map(|&k| l[k]).collect::<Vec<_>>());
    assert!(spread(&lf, &far) < spread(&lf, &near) + 1e-9);
    // Rain and snow change the image beyond the clear one.
    assert!(rain.rgb != clear.rgb && snow.rgb != clear.rgb);
}

#[test]
fn noise_rain_and_snow_are_drawn_anew_every_frame() {
    let scene = Scene::generate(4, 1, 5, 10.0);
    for name in ["ClearNight", "HardRainNoon", "HardSnowNoon"] {
        let w = preset(name).unwrap();
        let (a, b) = (scene.render(3, &w, &CFG, 100), scene.render(3, &w, &CFG, 101));
        assert_eq!(a.label, b.label);
        let diff = a.rgb.iter().zip(&b.rgb).filter(|(x, y)| x != y).count();
        assert!(diff > a.rgb.len() / 10, "{name}: only {diff} bytes differ between two noise draws");
    }
}

#[test]
fn consecutive_frames_are_coherent() {
    // At 10 Hz neighbouring frames share most labels; frames 3 s apart share fewer.
    let scene = Scene::generate(8, 2, 40, 10.0);
    let w = preset("ClearNoon").unwrap();
    let labels: Vec<Vec<u8>> = [0, 1, 30].iter().map(|&f| scene.render(f, &w, &CFG, 0).label).collect();
    let agree = |a: &[u8], b: &[u8]| a.iter().zip(b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64;
    let (near, far) = (agree(&labels[0], &labels[1]), agree(&labels[0], &labels[2]));
    assert!(near > 0.8, "neighbours agree on {near}");
    assert!(far < near, "{far} vs {near}");
}
