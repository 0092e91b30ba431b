//! Prediction over a sequence folder with a trained run: frames in name order go through
//! the streaming LSM (a ring buffer, the first frame padding the window, SPEC §1), the model
//! and, for URs, the label-free unfolding; each prediction is written as a colour PNG in the
//! data set's palette at the frame's own size, optionally beside the frame.

use std::path::{Path, PathBuf};

use advent_data::batch::{normalise, resize_bilinear, resize_nearest};
use advent_data::{ClassSet, LabelMap};
use advent_lsm::Stream;
use advent_models::Mode;
use candle_core::{DType, Device, Tensor};

use crate::checkpoint;
use crate::config::{Config, DataKind, EvalLabels};
use crate::error::{Result, TrainError};
use crate::network::Network;
use crate::observer::Observer;
use crate::train::{device, RunDir};

/// The class set (names and palette) of a config's data.
pub fn class_set(cfg: &Config) -> ClassSet {
    match cfg.data.kind {
        DataKind::WeatherWorld | DataKind::Carla => advent_data::CARLA,
        DataKind::Apollo => advent_data::classes::APOLLO,
        DataKind::Cityscapes => advent_data::classes::CITYSCAPES,
    }
}

/// A run's network with its trained weights, and its config.
pub fn load_run(run: &Path) -> Result<(Config, Network, Device)> {
    let dir = RunDir::new(run);
    let cfg = dir.load_config()?;
    let device = device(cfg.train.device)?;
    let ckpt = dir.checkpoint();
    if !ckpt.is_file() {
        return Err(TrainError::checkpoint(&ckpt, "missing: the run has not written a checkpoint yet"));
    }
    let net = Network::new(&cfg, class_set(&cfg).len(), &device)?;
    checkpoint::load_weights(&ckpt, net.vars.varmap(), &cfg, &device)?;
    Ok((cfg, net, device))
}

/// The frames of a sequence folder: its images (PNG or JPEG) in name order, or those of its
/// `rgb/` subfolder when it has one (the CARLA layout).
pub fn sequence_frames(input: &Path) -> Result<Vec<PathBuf>> {
    let dir = if input.join("rgb").is_dir() { input.join("rgb") } else { input.to_path_buf() };
    let entries = std::fs::read_dir(&dir).map_err(|e| TrainError::io(&dir, e))?;
    let mut frames = Vec::new();
    for e in entries {
        let p = e.map_err(|e| TrainError::io(&dir, e))?.path();
        let ext = p.extension().and_then(|x| x.to_str()).map(|x| x.to_ascii_lowercase());
        if matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) && p.is_file() {
            frames.push(p);
        }
    }
    frames.sort();
    if frames.is_empty() {
        return Err(TrainError::io(&dir, std::io::Error::new(std::io::ErrorKind::NotFound, "no PNG or JPEG frames")));
    }
    Ok(frames)
}

/// What `predict` writes for each frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    /// The prediction in the data set's palette.
    Colour,
    /// The prediction in the palette, to the right of the frame.
    SideBySide,
    /// 8-bit grey PNGs of the class ids (what `advent-cli metrics` reads).
    Ids,
}

/// The file that marks a folder as `predict`'s output, naming the run that wrote it.
pub const MARKER: &str = ".advent-predict";

/// Makes `out` ready for the predictions of `run` over `frames` (of the input folder
/// `input`) without losing anything: never the input folder or the frames' folder (not even
/// with `overwrite`); an existing non-empty folder only when it holds nothing but an
/// earlier prediction of the same run (its [`MARKER`] and PNGs), or with `overwrite`.
/// Writes the marker.
pub fn prepare_output(run: &Path, input: &Path, frames: &[PathBuf], out: &Path, overwrite: bool) -> Result<()> {
    let canon = |p: &Path| std::fs::canonicalize(p).map_err(|e| TrainError::io(p, e));
    let marker = format!("run = {:?}\n", canon(run)?.display().to_string());
    if out.exists() {
        let here = canon(out)?;
        let frames_dir = frames.first().and_then(|f| f.parent()).unwrap_or(input);
        if here == canon(input)? || here == canon(frames_dir)? {
            return Err(TrainError::Output {
                path: out.to_path_buf(),
                message: "is the input sequence's folder: predictions are never written among the frames; choose another --out"
                    .to_string(),
            });
        }
        let entries: Vec<PathBuf> = std::fs::read_dir(out)
            .map_err(|e| TrainError::io(out, e))?
            .map(|e| e.map(|e| e.path()).map_err(|e| TrainError::io(out, e)))
            .collect::<Result<_>>()?;
        let ours = std::fs::read_to_string(out.join(MARKER)).is_ok_and(|t| t == marker);
        let only_pngs = entries.iter().all(|p| {
            p.file_name().is_some_and(|n| n == MARKER)
                || (p.is_file() && p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")))
        });
        if !(entries.is_empty() || overwrite || ours && only_pngs) {
            let first = entries.iter().find(|p| p.file_name().is_none_or(|n| n != MARKER)).unwrap_or(&entries[0]);
            let why =
                if ours { "holds files that are not predictions" } else { "is not an earlier prediction of this run" };
            return Err(TrainError::Output {
                path: out.to_path_buf(),
                message: format!(
                    "is not empty ({} entries, among them {}) and {why}; choose an empty or new folder, or pass --overwrite",
                    entries.len(),
                    first.display()
                ),
            });
        }
    }
    std::fs::create_dir_all(out).map_err(|e| TrainError::io(out, e))?;
    checkpoint::atomic_write(&out.join(MARKER), marker.as_bytes())
}

/// Predicts every frame of `input` with the run at `run` into `out` (created), one PNG per
/// frame under the frame's file name, at the frame's size. Returns the number of frames
/// written. `out` is checked first by [`prepare_output`]: nothing is overwritten that is not
/// an earlier prediction of the same run, unless `overwrite`.
pub fn predict(
    run: &Path,
    input: &Path,
    out: &Path,
    output: Output,
    overwrite: bool,
    observer: &mut dyn Observer,
) -> Result<usize> {
    let (cfg, net, device) = load_run(run)?;
    let classes = class_set(&cfg);
    let frames = sequence_frames(input)?;
    prepare_output(run, input, &frames, out, overwrite)?;
    let [h, w] = cfg.data.size;
    let bc = cfg.batch_config();
    let mut stream = cfg.lsm_config().map(|l| Stream::new(l.depth, l.derivative));
    for (i, path) in frames.iter().enumerate() {
        let rgb = advent_data::dataset::read_rgb(path)?;
        let mut planes = resize_bilinear(&rgb, h, w);
        normalise(&mut planes, bc.mean, bc.std);
        // (1, 3, H, W)
        let x = Tensor::from_vec(planes.data, (1, 3, h, w), &device)?;
        let x0 = match &mut stream {
            Some(s) => net.model.forward_units(&s.push(&x)?, Mode::Eval)?,
            None => net.model.forward_frame(&x, Mode::Eval)?,
        };
        let logits = net.finish(&x0, EvalLabels::LabelFree, None, &[Network::frame_key(0, i)])?;
        let ids: Vec<u32> =
            logits.argmax(1)?.to_dtype(DType::U32)?.flatten_all()?.to_device(&Device::Cpu)?.to_vec1()?;
        let small = LabelMap { width: w as u32, height: h as u32, data: ids.iter().map(|&v| v as u8).collect() };
        let label = resize_nearest(&small, rgb.height as usize, rgb.width as usize);
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| format!("{i:06}"));
        let target = out.join(format!("{name}.png"));
        let saved = match output {
            Output::Ids => image::GrayImage::from_raw(label.width, label.height, label.data)
                .expect("a label map holds width × height ids")
                .save(&target),
            Output::Colour | Output::SideBySide => {
                render(&rgb, &label, &classes, output == Output::SideBySide).save(&target)
            }
        };
        saved.map_err(|e| TrainError::io(&target, std::io::Error::other(e)))?;
        observer.eval_progress(advent_data::Split::Test, i + 1, frames.len());
    }
    Ok(frames.len())
}

/// The colour image of `label` (and `rgb` to its left when `side_by_side`).
fn render(rgb: &advent_data::RgbFrame, label: &LabelMap, classes: &ClassSet, side_by_side: bool) -> image::RgbImage {
    let (w, h) = (label.width, label.height);
    let offset = if side_by_side { w } else { 0 };
    let mut img = image::RgbImage::new(w + offset, h);
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            img.put_pixel(x + offset, y, image::Rgb(classes.color(label.data[i])));
            if side_by_side {
                let p = &rgb.data[3 * i..3 * i + 3];
                img.put_pixel(x, y, image::Rgb([p[0], p[1], p[2]]));
            }
        }
    }
    img
}
