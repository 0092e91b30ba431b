//! The fuzz targets, one per parser of outside input, each with a seed corpus of real files
//! made by the project's writers (the weather-world generator, the data-set fixtures, the
//! checkpoint writer, the example config) and, where a parse succeeds, an invariant that
//! must hold (a decoded image has its pixels; a config that loads validates and survives
//! a round trip through TOML).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use advent_data::dataset::{decode_label, decode_rgb, LabelFormat};
use advent_data::manifest::Manifest;
use advent_data::weather::parse_weather_file;
use advent_train::checkpoint::{self, Geometry, LoopState};
use advent_train::config::{Config, Preset};
use candle_core::{DType, Device};

use crate::mutate::fix_png_crcs;
use crate::Target;

/// Every target.
pub const ALL: &[Target] = &[
    Target {
        name: "rgb",
        about: "advent_data::dataset::decode_rgb: PNG and JPEG frames",
        corpus: rgb_corpus,
        run: run_rgb,
        dictionary: &[],
        repair: Some(fix_png_crcs),
    },
    Target {
        name: "label",
        about: "advent_data::dataset::decode_label: label PNGs through CARLA's, Cityscapes' and ApolloScape's class maps",
        corpus: label_corpus,
        run: run_label,
        dictionary: &[],
        repair: Some(fix_png_crcs),
    },
    Target {
        name: "manifest",
        about: "advent_data::manifest::Manifest::parse: a CARLA-layout manifest.toml",
        corpus: manifest_corpus,
        run: run_manifest,
        dictionary: TOML_TOKENS,
        repair: None,
    },
    Target {
        name: "weather",
        about: "advent_data::weather::parse_weather_file: a sequence's weather.toml",
        corpus: weather_corpus,
        run: run_weather,
        dictionary: TOML_TOKENS,
        repair: None,
    },
    Target {
        name: "config",
        about: "advent_train::Config::load_text: a config file over the smoke preset, and --set arguments (lines `@set K=V`)",
        corpus: config_corpus,
        run: run_config,
        dictionary: CONFIG_TOKENS,
        repair: None,
    },
    Target {
        name: "checkpoint",
        about: "advent_train::checkpoint::load_bytes: the safetensors header, metadata and checksum, then the config and geometry checks",
        corpus: checkpoint_corpus,
        run: run_checkpoint,
        dictionary: &["{", "}", "\"", ":", ",", "F32", "I64", "shape", "data_offsets", "__metadata__", "format", "loop", "geometry", "checksum", "crc32:", "advent-checkpoint/1", "advent-checkpoint/2", "18446744073709551615", "-1", "1e309"],
        repair: None,
    },
    Target {
        name: "pth",
        about: "advent_models::pretrained::read and apply: a torch.save state_dict (zip, pickle, tensor storages) as model.init reads it",
        corpus: pth_corpus,
        run: run_pth,
        dictionary: &["PK", "data.pkl", "archive/", "collections\nOrderedDict", "torch._utils\n_rebuild_tensor_v2", "FloatStorage", "LongStorage", "HalfStorage", "conv1.weight", "\u{80}\u{2}"],
        repair: None,
    },
];

/// The target named `name`.
pub fn by_name(name: &str) -> Option<&'static Target> {
    ALL.iter().find(|t| t.name == name)
}

const TOML_TOKENS: &[&str] = &[
    "[",
    "]",
    "[[",
    "]]",
    "=",
    "\"",
    "'",
    "\"\"\"",
    ".",
    ",",
    "\n",
    "#",
    "{",
    "}",
    "inf",
    "-inf",
    "nan",
    "-1",
    "0",
    "1e308",
    "9223372036854775807",
    "18446744073709551616",
    "true",
    "1979-05-27T07:32:00Z",
    "\\u0000",
    "\\",
    "split",
    "train",
    "val",
    "test",
    "weather",
    "sequence",
    "generator",
    "carla_version",
    "condition",
    "parameters",
    "frame",
    "drift",
    "preset",
    "fog_density",
    "sun_altitude_angle",
    "index",
];

const CONFIG_TOKENS: &[&str] = &[
    "[",
    "]",
    "=",
    "\"",
    ".",
    ",",
    "\n",
    "inf",
    "nan",
    "-1",
    "0",
    "1e308",
    "1e-300",
    "18446744073709551615",
    "true",
    "@set ",
    "[data]",
    "[model]",
    "[lsm]",
    "[gsm]",
    "[reg]",
    "[train]",
    "[eval]",
    "[data.synth]",
    "size",
    "[64, 128]",
    "depth",
    "layers",
    "anchors_per_class",
    "width",
    "epochs",
    "batch_size",
    "lr",
    "kind",
    "urs",
    "vrs",
    "policy",
    "fi",
    "root",
    "skip_bad",
    "train.epochs=",
    "lsm.depth=",
    "data.size=",
    "reg.layers=",
];

/// The files of a tiny weather world (8 sequences × 2 frames of 32×64, drifting ones
/// included): frames, labels, the manifest and the weather files.
struct World {
    rgb: Vec<Vec<u8>>,
    labels: Vec<Vec<u8>>,
    manifest: Vec<u8>,
    weather: Vec<Vec<u8>>,
}

fn world() -> &'static World {
    static WORLD: OnceLock<World> = OnceLock::new();
    WORLD.get_or_init(|| {
        let dir = tempfile::tempdir().expect("a temporary folder");
        let cfg =
            advent_data::synth::SynthConfig { sequences: 8, frames: 2, height: 32, width: 64, ..Default::default() };
        advent_data::synth::synthesize(dir.path(), &cfg, &|_, _| {}).expect("the weather world renders");
        let read = |p: PathBuf| std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        let seqs = ["seq0000", "seq0003", "seq0006", "seq0007"];
        World {
            rgb: seqs.iter().take(2).map(|s| read(dir.path().join(s).join("rgb/000000.png"))).collect(),
            labels: seqs.iter().take(2).map(|s| read(dir.path().join(s).join("semantic/000001.png"))).collect(),
            manifest: read(dir.path().join("manifest.toml")),
            weather: seqs.iter().map(|s| read(dir.path().join(s).join("weather.toml"))).collect(),
        }
    })
}

/// Up to `n` files under `root` whose names end in `suffix`, in name order.
fn files_in(root: &Path, suffix: &str, n: usize) -> Vec<Vec<u8>> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let mut entries: Vec<_> = std::fs::read_dir(dir).into_iter().flatten().flatten().map(|e| e.path()).collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(p);
            }
        }
    }
    let mut all = Vec::new();
    walk(root, &mut all);
    all.into_iter()
        .filter(|p| p.to_string_lossy().ends_with(suffix))
        .take(n)
        .map(|p| std::fs::read(p).expect("a fixture file"))
        .collect()
}

/// The data-set fixtures (CARLA 0.9.13 and 0.9.14, ApolloScape, Cityscapes) in one folder.
fn fixtures() -> &'static tempfile::TempDir {
    static FIXTURES: OnceLock<tempfile::TempDir> = OnceLock::new();
    FIXTURES.get_or_init(|| {
        let dir = tempfile::tempdir().expect("a temporary folder");
        advent_fixtures::carla_0913(&dir.path().join("carla")).expect("fixture");
        advent_fixtures::carla_0914(&dir.path().join("carla14")).expect("fixture");
        advent_fixtures::apollo(&dir.path().join("apollo")).expect("fixture");
        advent_fixtures::cityscapes(&dir.path().join("cityscapes")).expect("fixture");
        dir
    })
}

fn encode(img: image::DynamicImage, format: image::ImageFormat) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), format).expect("the image encodes");
    out
}

fn rgb_corpus() -> Vec<Vec<u8>> {
    let w = world();
    let frame = image::load_from_memory(&w.rgb[0]).expect("a world frame decodes");
    let mut out = w.rgb.clone();
    out.push(encode(image::DynamicImage::ImageLuma8(frame.to_luma8()), image::ImageFormat::Png));
    out.push(encode(image::DynamicImage::ImageRgba8(frame.to_rgba8()), image::ImageFormat::Png));
    out.push(encode(image::DynamicImage::ImageRgb16(frame.to_rgb16()), image::ImageFormat::Png));
    out.push(encode(image::DynamicImage::ImageRgb8(frame.to_rgb8()), image::ImageFormat::Jpeg));
    out.push(encode(image::DynamicImage::ImageRgb8(image::RgbImage::new(1, 1)), image::ImageFormat::Png));
    out.extend(files_in(&fixtures().path().join("apollo"), ".jpg", 1));
    out
}

fn label_corpus() -> Vec<Vec<u8>> {
    let mut out = world().labels.clone();
    out.extend(files_in(&fixtures().path().join("cityscapes"), "_labelIds.png", 1));
    out.extend(files_in(&fixtures().path().join("apollo"), "_bin.png", 1));
    out
}

fn manifest_corpus() -> Vec<Vec<u8>> {
    let mut out = vec![world().manifest.clone()];
    out.extend(files_in(&fixtures().path().join("carla"), "manifest.toml", 1));
    out.extend(files_in(&fixtures().path().join("carla14"), "manifest.toml", 1));
    out
}

fn weather_corpus() -> Vec<Vec<u8>> {
    let mut out = world().weather.clone();
    out.extend(files_in(&fixtures().path().join("carla"), "weather.toml", 1));
    out
}

fn config_corpus() -> Vec<Vec<u8>> {
    vec![
        include_bytes!("../../../configs/example.toml").to_vec(),
        b"[lsm]\ndepth = 2\npolicy = \"fi\"\n\n[train]\nepochs = 3\n".to_vec(),
        b"[data]\nsize = [64, 128]\n@set reg.kind=urs\n@set reg.layers=2\n".to_vec(),
        b"@set data.size=[32, 64]\n@set lsm.enabled=false\n".to_vec(),
    ]
}

/// A real checkpoint, written by [`checkpoint::save`]: two variables, Adam's state, a loop
/// position, the smoke preset's config.
fn checkpoint_corpus() -> Vec<Vec<u8>> {
    let dir = tempfile::tempdir().expect("a temporary folder");
    let varmap = small_varmap();
    let groups = advent_nn::optim::split_decay(&varmap, 1e-4).expect("groups");
    let adam = advent_nn::optim::Adam::new(groups.to_vec(), advent_nn::optim::AdamConfig::adam(1e-3)).expect("adam");
    let state = LoopState { epoch: 1, batch: 2, step: 7, loss_sum: 1.5, seconds: 0.25 };
    let geometry = Geometry { epochs: 2, batches_per_epoch: 5 };
    let path = dir.path().join("checkpoint.safetensors");
    let cfg = Preset::Smoke.config().to_toml();
    checkpoint::save(&path, &varmap, &adam, &state, &geometry, &cfg).expect("the checkpoint writes");
    vec![std::fs::read(&path).expect("the checkpoint reads")]
}

/// The seed: a three-entry state_dict written by `torch.save`
/// (data-fixtures/make_init_fixture.py; the project has no `.pth` writer of its own).
fn pth_corpus() -> Vec<Vec<u8>> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data-fixtures/init/tiny_state_dict.pth");
    vec![std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))]
}

fn run_pth(input: &[u8]) -> Result<(), String> {
    // candle's reader takes a path: one file a thread, in a folder made once.
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    let dir = DIR.get_or_init(|| tempfile::tempdir().expect("a temporary folder"));
    let path = dir.path().join(format!("{:?}.pth", std::thread::current().id()).replace(['(', ')'], ""));
    std::fs::write(&path, input).map_err(|e| e.to_string())?;
    let tensors = advent_models::pretrained::read(&path).map_err(|e| e.to_string())?;
    let varmap = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    vb.get_with_hints((2, 3, 1, 1), "encoder.conv1.weight", candle_nn::Init::Const(0.0)).expect("a variable");
    vb.get_with_hints(2, "encoder.bn1.running_mean", candle_nn::Init::Const(0.0)).expect("a variable");
    advent_models::pretrained::apply(&varmap, tensors, &path).map(|_| ()).map_err(|e| e.to_string())
}

fn small_varmap() -> candle_nn::VarMap {
    let varmap = candle_nn::VarMap::new();
    let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    vb.get_with_hints((2, 3), "conv.weight", candle_nn::Init::Const(0.5)).expect("a variable");
    vb.get_with_hints(3, "bn.running_mean", candle_nn::Init::Const(0.0)).expect("a variable");
    varmap
}

fn text(input: &[u8]) -> Result<&str, String> {
    std::str::from_utf8(input).map_err(|e| format!("not UTF-8: {e}"))
}

fn run_rgb(input: &[u8]) -> Result<(), String> {
    let f = decode_rgb(input, Path::new("fuzz.png")).map_err(|e| e.to_string())?;
    assert_eq!(f.data.len(), f.width as usize * f.height as usize * 3, "RGB bytes of a {}x{} frame", f.width, f.height);
    Ok(())
}

fn run_label(input: &[u8]) -> Result<(), String> {
    static FORMATS: OnceLock<[LabelFormat; 3]> = OnceLock::new();
    let formats = FORMATS.get_or_init(|| {
        [
            LabelFormat::Direct { classes: advent_data::CARLA.len() },
            advent_data::cityscapes::label_format(),
            advent_data::apollo::label_format(),
        ]
    });
    // Accepted when one class map takes it; refused with the last message otherwise.
    let mut last = Err(String::new());
    for format in formats {
        match decode_label(input, format, Path::new("fuzz.png")) {
            Ok(l) => {
                assert_eq!(l.data.len(), l.width as usize * l.height as usize, "one id a pixel");
                let n = format.num_classes();
                assert!(
                    l.data.iter().all(|&id| (id as usize) < n || id == advent_data::IGNORE),
                    "ids in the class map"
                );
                last = Ok(());
            }
            Err(e) if last.is_err() => last = Err(e.to_string()),
            Err(_) => {}
        }
    }
    last
}

fn run_manifest(input: &[u8]) -> Result<(), String> {
    let m = Manifest::parse(text(input)?, Path::new("manifest.toml")).map_err(|e| e.to_string())?;
    let again = Manifest::parse(&m.to_toml(), Path::new("manifest.toml")).expect("a written manifest parses");
    assert_eq!(again.to_toml(), m.to_toml(), "a manifest survives a round trip");
    advent_data::carla::label_format(&m.carla_version).map_err(|e| e.to_string())?;
    Ok(())
}

fn run_weather(input: &[u8]) -> Result<(), String> {
    parse_weather_file(text(input)?, Path::new("weather.toml")).map(|_| ()).map_err(|e| e.to_string())
}

fn run_config(input: &[u8]) -> Result<(), String> {
    let input = text(input)?;
    let (mut file, mut sets) = (String::new(), Vec::new());
    for line in input.lines() {
        match line.strip_prefix("@set ") {
            Some(set) => sets.push(set.to_string()),
            None => {
                file.push_str(line);
                file.push('\n');
            }
        }
    }
    let cfg = Config::load_text(Some(Preset::Smoke), Some((Path::new("fuzz.toml"), &file)), &sets)
        .map_err(|e| e.to_string())?;
    cfg.validate().expect("a loaded config validates");
    let back: Config = toml::from_str(&cfg.to_toml()).expect("a written config parses");
    assert_eq!(back, cfg, "a config survives a round trip through TOML");
    Ok(())
}

fn run_checkpoint(input: &[u8]) -> Result<(), String> {
    let path = Path::new("checkpoint.safetensors");
    let loaded = checkpoint::load_bytes(input, path, &Device::Cpu).map_err(|e| e.to_string())?;
    checkpoint::check_config(path, &loaded, &Preset::Smoke.config()).map_err(|e| e.to_string())?;
    if let Some(g) = loaded.geometry {
        g.check(&Geometry { epochs: 2, batches_per_epoch: 5 }, &loaded.state, path).map_err(|e| e.to_string())?;
    }
    checkpoint::restore_vars(path, &small_varmap(), &loaded.model).map_err(|e| e.to_string())
}
