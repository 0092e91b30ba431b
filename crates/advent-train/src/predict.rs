//! Prediction over a sequence folder with a trained run: frames in name order go through
//! the streaming LSM (a ring buffer, the first frame padding the window, SPEC §1), the model
//! and, for URs, the label-free unfolding; each prediction is written as a colour PNG in the
//! data set's palette at the frame's own size, optionally beside the frame.
//!
//! Where the sequence has ground truth (the CARLA layout's `semantic/` beside `rgb/`, or a
//! folder given by name), each prediction is scored against it as `eval` scores, at the
//! model's input size, and the side-by-side image shows frame | ground truth | prediction.
//! Colour outputs come with `legend.png`: the classes present in the predictions or the
//! ground truth, in the palette.

use std::path::{Path, PathBuf};

use advent_data::batch::{normalise, resize_bilinear, resize_nearest};
use advent_data::{ClassSet, LabelFormat, LabelMap};
use advent_lsm::Stream;
use advent_metrics::ConfusionMatrix;
use advent_models::Mode;
use advent_nn::argmax::argmax_channels;
use candle_core::{Device, Tensor};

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

/// Where `predict` finds the ground truth of a sequence.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Truth {
    /// The CARLA layout's `semantic/` beside the `rgb/` frames, when there is one.
    Auto,
    /// This folder: for the frame `NAME.png` (or `.jpg`), the label `NAME.png`, `NAME_bin.png`
    /// (ApolloScape), or for `CITY_SEQ_FRAME_leftImg8bit`, `CITY_SEQ_FRAME_gtFine_labelIds.png`
    /// (Cityscapes).
    Dir(PathBuf),
}

/// What `predict` did.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// Frames predicted (one PNG each).
    pub frames: usize,
    /// The ground-truth folder used, if any.
    pub truth: Option<PathBuf>,
    /// Frames scored against a label (the others have none in the folder).
    pub scored: usize,
    /// The confusion matrix over the scored frames (`None` without ground truth).
    pub confusion: Option<ConfusionMatrix>,
    /// The legend written beside colour outputs.
    pub legend: Option<PathBuf>,
}

/// The file name of the class legend `predict` writes beside colour predictions.
pub const LEGEND: &str = "legend.png";

/// Predicts every frame of `input` with the run at `run` into `out` (created), one PNG per
/// frame under the frame's file name, at the frame's size, scoring each against its label
/// when `truth` finds one. `out` is checked first by [`prepare_output`]: nothing is
/// overwritten that is not an earlier prediction of the same run, unless `overwrite`.
pub fn predict(
    run: &Path,
    input: &Path,
    out: &Path,
    output: Output,
    overwrite: bool,
    truth: &Truth,
    observer: &mut dyn Observer,
) -> Result<Prediction> {
    let (cfg, net, device) = load_run(run)?;
    let classes = class_set(&cfg);
    let frames = sequence_frames(input)?;
    let truth_dir = match truth {
        Truth::Dir(d) if !d.is_dir() => {
            return Err(TrainError::io(d, std::io::Error::new(std::io::ErrorKind::NotFound, "no such folder")))
        }
        Truth::Dir(d) => Some(d.clone()),
        Truth::Auto => Some(input.join(advent_data::carla::SEMANTIC_DIR)).filter(|d| d.is_dir()),
    };
    let format = truth_dir.as_ref().map(|_| truth_format(&cfg, input)).transpose()?;
    let stems: Vec<String> = frames
        .iter()
        .enumerate()
        .map(|(i, p)| p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| format!("{i:06}")))
        .collect();
    let legend = (output != Output::Ids).then(|| out.join(LEGEND));
    if legend.is_some() && stems.iter().any(|s| format!("{s}.png") == LEGEND) {
        return Err(TrainError::Output {
            path: out.join(LEGEND),
            message: "a frame of the sequence has this name, so the class legend cannot be written beside it"
                .to_string(),
        });
    }
    prepare_output(run, input, &frames, out, overwrite)?;
    let [h, w] = cfg.data.size;
    let bc = cfg.batch_config();
    let mut stream = cfg.lsm_config().map(|l| Stream::new(l.depth, l.derivative));
    let mut confusion = match &truth_dir {
        Some(_) => Some(ConfusionMatrix::new(classes.len())?),
        None => None,
    };
    let (mut scored, mut present) = (0, vec![false; classes.len()]);
    // The weights are fixed for the whole sequence, so the convs keep what they derive from them.
    advent_nn::conv::with_frozen_weights(|| -> Result<()> {
        for (i, (path, name)) in frames.iter().zip(&stems).enumerate() {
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
            let ids: Vec<u32> = argmax_channels(&logits)?.flatten_all()?.to_device(&Device::Cpu)?.to_vec1()?;
            let small = LabelMap { width: w as u32, height: h as u32, data: ids.iter().map(|&v| v as u8).collect() };
            let label = resize_nearest(&small, rgb.height as usize, rgb.width as usize);
            let gt = match (&truth_dir, &format) {
                (Some(dir), Some(format)) => read_truth(dir, name, format, &rgb)?,
                _ => None,
            };
            if let (Some(gt), Some(m)) = (&gt, confusion.as_mut()) {
                // Scored as `eval` scores: at the model's input size.
                m.accumulate(&small.data, &resize_nearest(gt, h, w).data, u32::from(advent_data::IGNORE))?;
                scored += 1;
            }
            for &id in label.data.iter().chain(gt.iter().flat_map(|g| &g.data)) {
                if let Some(p) = present.get_mut(id as usize) {
                    *p = true;
                }
            }
            let target = out.join(format!("{name}.png"));
            let saved = match output {
                Output::Ids => image::GrayImage::from_raw(label.width, label.height, label.data)
                    .expect("a label map holds width × height ids")
                    .save(&target),
                Output::Colour => render(&[Panel::Labels(&label)], &rgb, &classes).save(&target),
                Output::SideBySide => {
                    let mut panels = vec![Panel::Frame];
                    if truth_dir.is_some() {
                        panels.push(gt.as_ref().map_or(Panel::Missing, Panel::Labels));
                    }
                    panels.push(Panel::Labels(&label));
                    render(&panels, &rgb, &classes).save(&target)
                }
            };
            saved.map_err(|e| TrainError::io(&target, std::io::Error::other(e)))?;
            observer.eval_progress(advent_data::Split::Test, i + 1, frames.len());
        }
        Ok(())
    })?;
    if let Some(path) = &legend {
        let entries: Vec<(String, [u8; 3])> = classes
            .classes
            .iter()
            .zip(&present)
            .filter(|(_, &p)| p)
            .map(|(c, _)| (c.name.to_string(), c.color))
            .collect();
        let img = advent_plot::legend(&entries, 680)
            .map_err(|e| TrainError::Output { path: path.clone(), message: e.to_string() })?;
        let png = advent_plot::encode_png(&img, &format!("classes present in the predictions of {}", input.display()))
            .map_err(|e| TrainError::Output { path: path.clone(), message: e.to_string() })?;
        checkpoint::atomic_write(path, &png)?;
    }
    Ok(Prediction { frames: frames.len(), truth: truth_dir, scored, confusion, legend })
}

/// How the labels of a sequence of `cfg`'s kind of data are read.
fn truth_format(cfg: &Config, input: &Path) -> Result<LabelFormat> {
    Ok(match cfg.data.kind {
        DataKind::WeatherWorld | DataKind::Carla => advent_data::carla::label_format_near(input)?,
        DataKind::Apollo => advent_data::apollo::label_format(),
        DataKind::Cityscapes => advent_data::cityscapes::label_format(),
    })
}

/// The label of the frame `stem` in `dir` (see [`Truth::Dir`] for the names tried), `None`
/// when there is none; one of another size than the frame is an error naming it.
fn read_truth(dir: &Path, stem: &str, format: &LabelFormat, rgb: &advent_data::RgbFrame) -> Result<Option<LabelMap>> {
    let mut names = vec![format!("{stem}.png"), format!("{stem}_bin.png")];
    if let Some(base) = stem.strip_suffix("_leftImg8bit") {
        names.push(format!("{base}_gtFine_labelIds.png"));
    }
    let Some(path) = names.into_iter().map(|n| dir.join(n)).find(|p| p.is_file()) else { return Ok(None) };
    let label = advent_data::dataset::read_label(&path, format)?;
    if (label.width, label.height) != (rgb.width, rgb.height) {
        let message = format!(
            "is {}×{}, its frame {}×{}: a label must have its frame's size",
            label.width, label.height, rgb.width, rgb.height
        );
        return Err(TrainError::Output { path, message });
    }
    Ok(Some(label))
}

/// One panel of a written image.
enum Panel<'a> {
    /// The frame itself.
    Frame,
    /// A label map in the palette.
    Labels(&'a LabelMap),
    /// No ground truth for this frame: mid grey.
    Missing,
}

/// `panels` side by side, each at the frame's size.
fn render(panels: &[Panel], rgb: &advent_data::RgbFrame, classes: &ClassSet) -> image::RgbImage {
    let (w, h) = (rgb.width, rgb.height);
    let mut img = image::RgbImage::new(w * panels.len() as u32, h);
    for (k, panel) in panels.iter().enumerate() {
        let offset = k as u32 * w;
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                let px = match panel {
                    Panel::Frame => [rgb.data[3 * i], rgb.data[3 * i + 1], rgb.data[3 * i + 2]],
                    Panel::Labels(l) => classes.color(l.data[i]),
                    Panel::Missing => [128, 128, 128],
                };
                img.put_pixel(x + offset, y, image::Rgb(px));
            }
        }
    }
    img
}
