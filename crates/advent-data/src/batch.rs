//! From segments to candle tensors: decode the frames of a batch of LSM windows in parallel,
//! fit them to the training size (bilinear resize or crop), flip, normalise, and stack them
//! into one `(B, 3, H, W)` tensor per window position plus a `(B, H, W)` label tensor.
//!
//! The image operations are plain functions on [`RgbFrame`], [`LabelMap`] and [`Planes`]
//! so that prediction code can reuse them; tensors are built once per window position with
//! `Tensor::from_vec`, never pixel by pixel. This module does not choose which segments go
//! into a batch (that is the sampler's job) and knows nothing of LSM fusion: it hands out
//! the raw window, oldest frame first.
//!
//! Random choices (flip, crop offset) are a pure function of `(seed, segment)` through
//! SplitMix64 (see [`splitmix64`]), so a training run is reproducible and can resume at
//! any step without replaying a generator.

use candle_core::{Device, Tensor};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, LabelMap, RgbFrame};
use crate::error::{DataError, Result};
use crate::window::{window, Segment};

/// ImageNet channel means on the [0, 1] scale (R, G, B).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations on the [0, 1] scale (R, G, B).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// How a frame is brought to the training size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fit {
    /// Bilinear resize of images (PyTorch `F.interpolate(mode="bilinear",
    /// align_corners=False)`, no antialias), nearest resize of labels (PyTorch `"nearest"`).
    #[default]
    Resize,
    /// A crop of the training size: at a uniformly random offset in training, centred in
    /// evaluation (top `⌊(frame height − height) / 2⌋`, left likewise). A frame smaller than
    /// the crop is an error naming the file.
    Crop,
}

/// How segments become tensors. Embedded in the trainer's config, so unknown keys are
/// errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchConfig {
    /// Output height in pixels; a positive multiple of 32.
    pub height: usize,
    /// Output width in pixels; a positive multiple of 32.
    pub width: usize,
    /// Resize or crop to `height × width` (default: resize).
    #[serde(default)]
    pub fit: Fit,
    /// Per-channel mean (R, G, B) on the [0, 1] scale, subtracted after dividing by 255
    /// (default: ImageNet's).
    #[serde(default = "imagenet_mean")]
    pub mean: [f32; 3],
    /// Per-channel standard deviation (R, G, B) on the [0, 1] scale (default: ImageNet's).
    #[serde(default = "imagenet_std")]
    pub std: [f32; 3],
    /// Horizontal flip with probability 0.5 in training (never in evaluation; default off).
    #[serde(default)]
    pub hflip: bool,
}

fn imagenet_mean() -> [f32; 3] {
    IMAGENET_MEAN
}

fn imagenet_std() -> [f32; 3] {
    IMAGENET_STD
}

impl Default for BatchConfig {
    /// 128×256 (the size of the built-in weather world), resize, ImageNet statistics, no flip.
    fn default() -> Self {
        BatchConfig { height: 128, width: 256, fit: Fit::Resize, mean: IMAGENET_MEAN, std: IMAGENET_STD, hflip: false }
    }
}

impl BatchConfig {
    /// Checks the values serde cannot: the size (key `data.size`), `data.mean`, `data.std`.
    pub fn validate(&self) -> Result<()> {
        for (name, v) in [("height", self.height), ("width", self.width)] {
            if v == 0 || v % 32 != 0 {
                return Err(DataError::invalid(
                    "data.size",
                    format!("{name} {v} must be a positive multiple of 32 (the backbone's output stride)"),
                ));
            }
        }
        if let Some(m) = self.mean.iter().find(|m| !m.is_finite()) {
            return Err(DataError::invalid("data.mean", format!("{m} is not a finite number")));
        }
        if let Some(s) = self.std.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
            return Err(DataError::invalid("data.std", format!("{s} must be a finite number above 0")));
        }
        Ok(())
    }
}

/// A batch of segments as tensors, on the device it was asked for.
#[derive(Debug, Clone)]
pub struct Batch {
    /// One `(B, 3, H, W)` f32 tensor per window position: `frames[0]` is `I_{t-D}`,
    /// `frames[D]` the current frame `I_t`. Normalised with the config's mean and std.
    pub frames: Vec<Tensor>,
    /// `(B, H, W)` u32 training ids of the current frames; the ignore index stays 255.
    pub labels: Tensor,
    /// The segments, in batch order.
    pub segments: Vec<Segment>,
}

/// Turns slices of segments into [`Batch`]es for one config and LSM depth.
#[derive(Debug, Clone)]
pub struct Batcher {
    cfg: BatchConfig,
    depth: usize,
    padded: bool,
}

/// An f32 image in planar layout `(3, height, width)`, channels R, G, B. Values are on the
/// 0..=255 scale until [`normalise`] maps them.
#[derive(Debug, Clone, PartialEq)]
pub struct Planes {
    /// Height in pixels.
    pub height: usize,
    /// Width in pixels.
    pub width: usize,
    /// `3 * height * width` values, channel-major: `data[(c * height + y) * width + x]`.
    pub data: Vec<f32>,
}

/// What one sample of a batch does with its frames.
#[derive(Debug, Clone, Copy)]
struct Plan {
    flip: bool,
    top: usize,
    left: usize,
}

/// Batching hashes with SplitMix64 ([`advent_rng`]): a sample's key is
/// `splitmix64(splitmix64(splitmix64(seed) ^ seq) ^ t)`, and its k-th random draw is the
/// k-th output of a SplitMix64 generator started at that key,
/// `splitmix64(key + k · GOLDEN)`. Draw 0 decides the flip (its top bit), draws 1 and 2 the
/// crop's top and left offsets (`⌊draw · n / 2^64⌋` for `n` choices).
pub use crate::rng::splitmix64;
use crate::rng::GOLDEN;

fn sample_key(seed: u64, seg: Segment) -> u64 {
    splitmix64(splitmix64(splitmix64(seed) ^ seg.seq as u64) ^ seg.t as u64)
}

fn draw(key: u64, k: u64) -> u64 {
    splitmix64(key.wrapping_add(k.wrapping_mul(GOLDEN)))
}

/// A value in `0..n` from a 64-bit draw (`n ≥ 1`), by the multiply-high method.
fn below(x: u64, n: usize) -> usize {
    ((x as u128 * n as u128) >> 64) as usize
}

impl Batcher {
    /// A batcher for windows of `depth + 1` frames; checks the config.
    pub fn new(cfg: BatchConfig, depth: usize) -> Result<Self> {
        cfg.validate()?;
        Ok(Batcher { cfg, depth, padded: false })
    }

    /// The same batcher, but accepting segments with `t < depth`: their windows are padded
    /// at the start by repeating frame 0 of the sequence (window position `j` holds frame
    /// `max(t − depth + j, 0)`), exactly as a stream pads its first frames (SPEC §1). This is
    /// how evaluation scores every labelled frame whatever the LSM depth, so that models of
    /// different depths are scored on the same frames.
    pub fn padded(mut self) -> Self {
        self.padded = true;
        self
    }

    /// The config.
    pub fn config(&self) -> &BatchConfig {
        &self.cfg
    }

    /// The LSM depth `D`; a batch has `D + 1` frame tensors.
    pub fn depth(&self) -> usize {
        self.depth
    }

    /// Decodes and stacks `segs` into a [`Batch`] on `device`.
    ///
    /// `augment = None` is evaluation: no flip, centre crop. `Some(seed)` is training: each
    /// sample's flip and crop offset follow from `(seed, segment)` alone (see
    /// [`splitmix64`]), and the same flip and crop apply to every frame of its window and
    /// to its label. Every distinct file of the batch is decoded once, in parallel.
    ///
    /// Errors: an empty `segs`, a segment outside the data set or with `t < depth` (unless [`Batcher::padded`])
    /// ([`DataError::Invalid`], key `segment`); any decoding error of
    /// [`Dataset::read_rgb`] / [`Dataset::read_label`]; a label whose size differs from its
    /// frame ([`DataError::SizeMismatch`]); a window frame whose size differs from the
    /// current frame, or a frame smaller than the crop ([`DataError::Layout`], naming the
    /// file).
    pub fn batch(&self, ds: &Dataset, segs: &[Segment], augment: Option<u64>, device: &Device) -> Result<Batch> {
        let (h, w, depth) = (self.cfg.height, self.cfg.width, self.depth);
        if segs.is_empty() {
            return Err(DataError::invalid("segment", "a batch needs at least one segment"));
        }
        for seg in segs {
            self.check_segment(ds, *seg)?;
        }

        // Every distinct file once: images of all windows, labels of all current frames.
        let mut images: Vec<(usize, usize)> =
            segs.iter().flat_map(|s| window(*s, depth).map(move |t| (s.seq, t))).collect();
        images.sort_unstable();
        images.dedup();
        let mut labels: Vec<(usize, usize)> = segs.iter().map(|s| (s.seq, s.t)).collect();
        labels.sort_unstable();
        labels.dedup();
        let n_img = images.len();
        let decoded: Vec<Result<Decoded>> = (0..n_img + labels.len())
            .into_par_iter()
            .map(|i| match i.checked_sub(n_img) {
                None => ds.read_rgb(images[i].0, images[i].1).map(Decoded::Rgb),
                Some(l) => ds.read_label(labels[l].0, labels[l].1).map(Decoded::Label),
            })
            .collect();
        // The first error in job order, so that the message does not depend on scheduling.
        let mut rgbs = Vec::with_capacity(n_img);
        let mut maps = Vec::with_capacity(labels.len());
        for d in decoded {
            match d? {
                Decoded::Rgb(r) => rgbs.push(r),
                Decoded::Label(l) => maps.push(l),
            }
        }
        // Every key looked up below is in its list by construction.
        let rgb_of = |seq: usize, t: usize| &rgbs[images.binary_search(&(seq, t)).unwrap_or(0)];
        let label_of = |seq: usize, t: usize| &maps[labels.binary_search(&(seq, t)).unwrap_or(0)];

        // Check sizes and fix each sample's random choices, sample by sample.
        let mut plans = Vec::with_capacity(segs.len());
        for seg in segs {
            let current = rgb_of(seg.seq, seg.t);
            if current.width == 0 || current.height == 0 {
                return Err(DataError::layout(&ds.sequences[seg.seq].frames[seg.t].image, "image has no pixels"));
            }
            ds.check_sizes(seg.seq, seg.t, current, label_of(seg.seq, seg.t))?;
            for t in window(*seg, depth) {
                let f = rgb_of(seg.seq, t);
                if (f.width, f.height) != (current.width, current.height) {
                    let sq = &ds.sequences[seg.seq];
                    return Err(DataError::layout(
                        &sq.frames[t].image,
                        format!(
                            "frame is {}x{} but the current frame {} of its LSM window is {}x{}",
                            f.width,
                            f.height,
                            sq.frames[seg.t].image.display(),
                            current.width,
                            current.height
                        ),
                    ));
                }
            }
            plans.push(self.plan(ds, *seg, current, augment)?);
        }

        // (B, 3, H, W) per window position, filled in parallel over (position, sample).
        let n = 3 * h * w;
        let mut bufs: Vec<Vec<f32>> = (0..=depth).map(|_| vec![0f32; segs.len() * n]).collect();
        let jobs: Vec<(usize, usize, &mut [f32])> = bufs
            .iter_mut()
            .enumerate()
            .flat_map(|(j, buf)| buf.chunks_mut(n).enumerate().map(move |(b, out)| (j, b, out)))
            .collect();
        jobs.into_par_iter().for_each(|(j, b, out)| {
            let seg = segs[b];
            let rgb = rgb_of(seg.seq, (seg.t + j).saturating_sub(depth));
            self.render_frame(rgb, plans[b], out);
        });
        // (B, H, W)
        let mut label_buf = vec![0u32; segs.len() * h * w];
        label_buf.par_chunks_mut(h * w).enumerate().for_each(|(b, out)| {
            let seg = segs[b];
            self.render_label(label_of(seg.seq, seg.t), plans[b], out);
        });

        let b = segs.len();
        let frames =
            bufs.into_iter().map(|buf| Tensor::from_vec(buf, (b, 3, h, w), device)).collect::<Result<_, _>>()?;
        let labels = Tensor::from_vec(label_buf, (b, h, w), device)?;
        Ok(Batch { frames, labels, segments: segs.to_vec() })
    }

    fn check_segment(&self, ds: &Dataset, seg: Segment) -> Result<()> {
        let Some(sq) = ds.sequences.get(seg.seq) else {
            return Err(DataError::invalid(
                "segment",
                format!("sequence {} does not exist ({} sequences)", seg.seq, ds.sequences.len()),
            ));
        };
        if seg.t >= sq.frames.len() {
            return Err(DataError::invalid(
                "segment",
                format!("frame {} of sequence `{}` does not exist ({} frames)", seg.t, sq.name, sq.frames.len()),
            ));
        }
        if seg.t < self.depth && !self.padded {
            return Err(DataError::invalid(
                "segment",
                format!("frame {} of sequence `{}` has fewer than {} frames before it", seg.t, sq.name, self.depth),
            ));
        }
        Ok(())
    }

    /// The flip and crop offset of one sample, checking that the frame holds the crop.
    fn plan(&self, ds: &Dataset, seg: Segment, current: &RgbFrame, augment: Option<u64>) -> Result<Plan> {
        let (h, w) = (self.cfg.height, self.cfg.width);
        let key = augment.map(|seed| sample_key(seed, seg));
        let flip = self.cfg.hflip && key.is_some_and(|k| draw(k, 0) >> 63 == 1);
        let (mut top, mut left) = (0, 0);
        if self.cfg.fit == Fit::Crop {
            let (fh, fw) = (current.height as usize, current.width as usize);
            if fh < h || fw < w {
                return Err(DataError::layout(
                    &ds.sequences[seg.seq].frames[seg.t].image,
                    format!("frame is {fw}x{fh}, smaller than the {w}x{h} crop (data.size)"),
                ));
            }
            (top, left) = match key {
                Some(k) => (below(draw(k, 1), fh - h + 1), below(draw(k, 2), fw - w + 1)),
                None => ((fh - h) / 2, (fw - w) / 2),
            };
        }
        Ok(Plan { flip, top, left })
    }

    /// Fits, flips and normalises one frame into `out`, `(3, H, W)`.
    fn render_frame(&self, rgb: &RgbFrame, plan: Plan, out: &mut [f32]) {
        let (h, w) = (self.cfg.height, self.cfg.width);
        match self.cfg.fit {
            Fit::Resize => resize_bilinear_into(rgb, h, w, out),
            Fit::Crop => crop_into(rgb, plan.top, plan.left, h, w, out),
        }
        if plan.flip {
            out.chunks_mut(w).for_each(<[f32]>::reverse);
        }
        normalise_slice(out, h * w, self.cfg.mean, self.cfg.std);
    }

    /// Fits and flips one label into `out`, `(H, W)`.
    fn render_label(&self, label: &LabelMap, plan: Plan, out: &mut [u32]) {
        let (h, w) = (self.cfg.height, self.cfg.width);
        match self.cfg.fit {
            Fit::Resize => {
                let ys = nearest_indices(label.height as usize, h);
                let xs = nearest_indices(label.width as usize, w);
                for (row, &sy) in out.chunks_mut(w).zip(&ys) {
                    let src = &label.data[sy * label.width as usize..];
                    for (o, &sx) in row.iter_mut().zip(&xs) {
                        *o = src[sx] as u32;
                    }
                }
            }
            Fit::Crop => {
                for (y, row) in out.chunks_mut(w).enumerate() {
                    let start = (plan.top + y) * label.width as usize + plan.left;
                    for (o, &v) in row.iter_mut().zip(&label.data[start..start + w]) {
                        *o = v as u32;
                    }
                }
            }
        }
        if plan.flip {
            out.chunks_mut(w).for_each(<[u32]>::reverse);
        }
    }
}

enum Decoded {
    Rgb(RgbFrame),
    Label(LabelMap),
}

/// Source taps of a linear resize along one axis, PyTorch's `align_corners=False` rule in
/// f32: source coordinate `max((dst + 0.5) · in/out − 0.5, 0)`, taps `⌊src⌋` and the next
/// pixel (the same one at the border), weights `1 − λ` and `λ = src − ⌊src⌋`.
fn linear_taps(in_size: usize, out_size: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = in_size as f32 / out_size as f32;
    (0..out_size)
        .map(|d| {
            let src = (scale * (d as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(in_size - 1);
            let i1 = if i0 + 1 < in_size { i0 + 1 } else { i0 };
            let l1 = (src - i0 as f32).clamp(0.0, 1.0);
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

/// Source indices of a nearest resize along one axis, as PyTorch's `"nearest"` mode
/// computes them: the index itself when sizes agree, `dst / 2` for an exact doubling, else
/// `min(⌊dst · (in/out)⌋, in − 1)` with the scale and the product in f32.
fn nearest_indices(in_size: usize, out_size: usize) -> Vec<usize> {
    if in_size == out_size {
        return (0..out_size).collect();
    }
    if out_size == 2 * in_size {
        return (0..out_size).map(|d| d >> 1).collect();
    }
    let scale = in_size as f32 / out_size as f32;
    (0..out_size).map(|d| ((d as f32 * scale).floor() as usize).min(in_size - 1)).collect()
}

fn resize_bilinear_into(img: &RgbFrame, height: usize, width: usize, out: &mut [f32]) {
    let (ih, iw) = (img.height as usize, img.width as usize);
    if ih == 0 || iw == 0 {
        out.fill(0.0);
        return;
    }
    let px = |y: usize, x: usize, c: usize| img.data[(y * iw + x) * 3 + c] as f32;
    if (ih, iw) == (height, width) {
        for c in 0..3 {
            for (i, o) in out[c * height * width..(c + 1) * height * width].iter_mut().enumerate() {
                *o = px(i / width, i % width, c);
            }
        }
        return;
    }
    let ys = linear_taps(ih, height);
    let xs = linear_taps(iw, width);
    for c in 0..3 {
        let plane = &mut out[c * height * width..(c + 1) * height * width];
        for (row, &(y0, y1, wy0, wy1)) in plane.chunks_mut(width).zip(&ys) {
            for (o, &(x0, x1, wx0, wx1)) in row.iter_mut().zip(&xs) {
                // Height outermost, as PyTorch's CPU kernel sums.
                *o = wy0 * (wx0 * px(y0, x0, c) + wx1 * px(y0, x1, c))
                    + wy1 * (wx0 * px(y1, x0, c) + wx1 * px(y1, x1, c));
            }
        }
    }
}

/// Copies the `height × width` window at (`top`, `left`) of `img` into planes; the window
/// must lie inside the image.
fn crop_into(img: &RgbFrame, top: usize, left: usize, height: usize, width: usize, out: &mut [f32]) {
    let iw = img.width as usize;
    for c in 0..3 {
        let plane = &mut out[c * height * width..(c + 1) * height * width];
        for (y, row) in plane.chunks_mut(width).enumerate() {
            let start = ((top + y) * iw + left) * 3 + c;
            for (o, v) in row.iter_mut().zip(img.data[start..].iter().step_by(3)) {
                *o = *v as f32;
            }
        }
    }
}

fn normalise_slice(data: &mut [f32], plane: usize, mean: [f32; 3], std: [f32; 3]) {
    for (c, p) in data.chunks_mut(plane).enumerate().take(3) {
        let (m, s) = (mean[c], std[c]);
        for v in p {
            *v = (*v / 255.0 - m) / s;
        }
    }
}

/// Resizes an RGB frame to `height × width` planes on the 0..=255 scale, exactly as
/// PyTorch's `F.interpolate(x, size=(height, width), mode="bilinear",
/// align_corners=False)` (no antialias) does on a float tensor: see [`Planes`]. The same
/// size is a plain conversion. An empty frame gives zeros.
pub fn resize_bilinear(img: &RgbFrame, height: usize, width: usize) -> Planes {
    let mut data = vec![0f32; 3 * height * width];
    resize_bilinear_into(img, height, width, &mut data);
    Planes { height, width, data }
}

/// Resizes a label map to `height × width` by PyTorch's `"nearest"` rule (source index
/// `⌊dst · in/out⌋`), so training ids and the ignore index are kept as they are. An empty
/// map gives an empty map.
pub fn resize_nearest(label: &LabelMap, height: usize, width: usize) -> LabelMap {
    let (lh, lw) = (label.height as usize, label.width as usize);
    if lh == 0 || lw == 0 {
        return LabelMap { width: 0, height: 0, data: Vec::new() };
    }
    let ys = nearest_indices(lh, height);
    let xs = nearest_indices(lw, width);
    let data = ys.iter().flat_map(|&sy| xs.iter().map(move |&sx| label.data[sy * lw + sx])).collect();
    LabelMap { width: width as u32, height: height as u32, data }
}

/// The `height × width` window of `img` whose top-left pixel is (`top`, `left`), as planes
/// on the 0..=255 scale; `None` where the window does not lie inside the frame.
pub fn crop_planes(img: &RgbFrame, top: usize, left: usize, height: usize, width: usize) -> Option<Planes> {
    if top + height > img.height as usize || left + width > img.width as usize {
        return None;
    }
    let mut data = vec![0f32; 3 * height * width];
    crop_into(img, top, left, height, width, &mut data);
    Some(Planes { height, width, data })
}

/// The `height × width` window of `label` whose top-left pixel is (`top`, `left`); `None`
/// where the window does not lie inside the map.
pub fn crop_label(label: &LabelMap, top: usize, left: usize, height: usize, width: usize) -> Option<LabelMap> {
    let lw = label.width as usize;
    if top + height > label.height as usize || left + width > lw {
        return None;
    }
    let data =
        (top..top + height).flat_map(|y| label.data[y * lw + left..y * lw + left + width].iter().copied()).collect();
    Some(LabelMap { width: width as u32, height: height as u32, data })
}

/// Mirrors planes left to right.
pub fn hflip_planes(p: &mut Planes) {
    if p.width > 0 {
        p.data.chunks_mut(p.width).for_each(<[f32]>::reverse);
    }
}

/// Mirrors a label map left to right.
pub fn hflip_label(l: &mut LabelMap) {
    if l.width > 0 {
        l.data.chunks_mut(l.width as usize).for_each(<[u8]>::reverse);
    }
}

/// Maps planes on the 0..=255 scale to `(v / 255 − mean[c]) / std[c]` per channel, the
/// torchvision `ToTensor` + `Normalize` convention.
pub fn normalise(p: &mut Planes, mean: [f32; 3], std: [f32; 3]) {
    let plane = p.height * p.width;
    if plane > 0 {
        normalise_slice(&mut p.data, plane, mean, std);
    }
}
