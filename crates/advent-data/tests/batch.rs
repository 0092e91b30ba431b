//! Tests of batching (`advent_data::batch`): the pure image functions against values worked
//! out on paper (PyTorch's bilinear `align_corners=False` and `nearest` rules, flips,
//! normalisation), the config's validation, SplitMix64 against its reference outputs, and
//! whole batches read from PNGs written here into a temporary CARLA-layout folder: window
//! order, labels, the same flip and crop for a window and its label, determinism, and bad
//! input that must name the file.

use std::path::{Path, PathBuf};

use advent_data::batch::{
    crop_label, crop_planes, hflip_label, hflip_planes, normalise, resize_bilinear, resize_nearest, splitmix64, Batch,
    BatchConfig, Batcher, Fit, Planes, IMAGENET_MEAN, IMAGENET_STD,
};
use advent_data::window::Segment;
use advent_data::{DataError, Dataset, Frame, LabelFormat, LabelMap, Layout, RgbFrame, Sequence, Split, CARLA};
use candle_core::{DType, Device};
use image::{Rgb, RgbImage};

const TOL: f32 = 1e-4;

fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= TOL, "{what}: element {i} is {g}, expected {w}\n got {got:?}\nwant {want:?}");
    }
}

// ---------------------------------------------------------------------------------------
// Pure functions.

/// A frame whose red channel is `red` (row-major), green `255 − red`, blue 7.
fn rgb(h: u32, w: u32, red: &[u8]) -> RgbFrame {
    assert_eq!(red.len(), (h * w) as usize);
    RgbFrame { width: w, height: h, data: red.iter().flat_map(|&r| [r, 255 - r, 7]).collect() }
}

/// Bilinear resize of `red` (`in_h × in_w`) to `out_h × out_w`; `want` is the red plane,
/// worked out by hand; green must be `255 − want` and blue 7 (the weights sum to 1).
fn check_bilinear(in_h: u32, in_w: u32, red: &[u8], out_h: usize, out_w: usize, want: &[f32]) {
    let what = format!("{in_h}x{in_w} -> {out_h}x{out_w}");
    let p = resize_bilinear(&rgb(in_h, in_w, red), out_h, out_w);
    assert_eq!((p.height, p.width, p.data.len()), (out_h, out_w, 3 * out_h * out_w), "{what}: shape");
    let n = out_h * out_w;
    assert_close(&p.data[..n], want, &format!("{what} red"));
    let green: Vec<f32> = want.iter().map(|v| 255.0 - v).collect();
    assert_close(&p.data[n..2 * n], &green, &format!("{what} green"));
    assert_close(&p.data[2 * n..], &vec![7.0; n], &format!("{what} blue"));
}

#[test]
fn bilinear_matches_pytorch_align_corners_false() {
    // Upsampling 2 -> 4: source coordinates max((d + 0.5) / 2 − 0.5, 0) = 0, 0.25, 0.75,
    // 1.25 (the last clamps to pixel 1), weights (1,0) (.75,.25) (.25,.75) (0,1).
    #[rustfmt::skip]
    check_bilinear(2, 2, &[0, 40, 80, 120], 4, 4, &[
         0.0, 10.0,  30.0,  40.0,
        20.0, 30.0,  50.0,  60.0,
        60.0, 70.0,  90.0, 100.0,
        80.0, 90.0, 110.0, 120.0,
    ]);
    // One hot pixel: the output is 160 · w_y · w_x.
    #[rustfmt::skip]
    check_bilinear(2, 2, &[0, 0, 0, 160], 4, 4, &[
        0.0,  0.0,   0.0,   0.0,
        0.0, 10.0,  30.0,  40.0,
        0.0, 30.0,  90.0, 120.0,
        0.0, 40.0, 120.0, 160.0,
    ]);
    // Downsampling 4 -> 2 without antialias: sources 0.5 and 2.5, so each output is the
    // mean of a 2x2 block.
    #[rustfmt::skip]
    check_bilinear(4, 4, &[
         0,  8, 16, 200,
         4, 12,  0, 100,
        50, 50, 30,  30,
        70, 90, 10,  10,
    ], 2, 2, &[6.0, 79.0, 65.0, 20.0]);
    // Non-square: rows 2 -> 4 (upsampling), columns 4 -> 2 (pair means).
    #[rustfmt::skip]
    check_bilinear(2, 4, &[0, 20, 40, 60, 100, 120, 140, 160], 4, 2, &[
         10.0,  50.0,
         35.0,  75.0,
         85.0, 125.0,
        110.0, 150.0,
    ]);
    // Rows 3 -> 2 (sources 0.25, 1.75), columns 2 -> 3 (sources 0, 0.5, 1.1667 -> pixel 1).
    check_bilinear(3, 2, &[0, 30, 60, 90, 120, 150], 2, 3, &[15.0, 30.0, 45.0, 105.0, 120.0, 135.0]);
    // 3 -> 2 on a bump: .75·0 + .25·90, .25·90 + .75·30.
    check_bilinear(1, 3, &[0, 90, 30], 1, 2, &[22.5, 45.0]);
    // 5 -> 3: sources 1/3, 2, 11/3: (2/3)·0 + (1/3)·90, 30, (1/3)·60 + (2/3)·150.
    check_bilinear(1, 5, &[0, 90, 30, 60, 150], 1, 3, &[30.0, 30.0, 120.0]);
    // Same size: a copy.
    check_bilinear(2, 3, &[1, 2, 3, 4, 5, 250], 2, 3, &[1.0, 2.0, 3.0, 4.0, 5.0, 250.0]);
}

fn label(h: u32, w: u32, data: &[u8]) -> LabelMap {
    assert_eq!(data.len(), (h * w) as usize);
    LabelMap { width: w, height: h, data: data.to_vec() }
}

/// Nearest resize; `want` by PyTorch's rule: source `⌊dst · in/out⌋`.
fn check_nearest(in_h: u32, in_w: u32, data: &[u8], out_h: usize, out_w: usize, want: &[u8]) {
    let got = resize_nearest(&label(in_h, in_w, data), out_h, out_w);
    assert_eq!(got, label(out_h as u32, out_w as u32, want), "{in_h}x{in_w} -> {out_h}x{out_w}");
}

#[test]
fn nearest_matches_pytorch() {
    #[rustfmt::skip]
    check_nearest(2, 2, &[1, 2, 3, 255], 4, 4, &[
        1, 1,   2,   2,
        1, 1,   2,   2,
        3, 3, 255, 255,
        3, 3, 255, 255,
    ]);
    #[rustfmt::skip]
    check_nearest(4, 4, &[
         0,  1,  2,  3,
         4,  5,  6,  7,
         8,  9, 10, 11,
        12, 13, 14, 15,
    ], 2, 2, &[0, 2, 8, 10]);
    check_nearest(1, 3, &[5, 6, 7], 1, 2, &[5, 6]); // 0, ⌊1.5⌋
    check_nearest(1, 2, &[5, 6], 1, 3, &[5, 5, 6]); // 0, ⌊0.67⌋, ⌊1.33⌋
    check_nearest(1, 5, &[10, 11, 12, 13, 14], 1, 3, &[10, 11, 13]); // 0, ⌊1.67⌋, ⌊3.33⌋
    check_nearest(2, 3, &[1, 2, 3, 4, 5, 255], 4, 2, &[1, 2, 1, 2, 4, 5, 4, 5]);
    check_nearest(2, 3, &[1, 2, 3, 4, 5, 255], 2, 3, &[1, 2, 3, 4, 5, 255]);
}

fn check_crop(top: usize, left: usize, h: usize, w: usize, want_red: Option<&[u8]>) {
    // 3x4 frame, red = 10·y + x; label = the same numbers.
    let red: Vec<u8> = (0..3u8).flat_map(|y| (0..4u8).map(move |x| 10 * y + x)).collect();
    let what = format!("crop {h}x{w} at ({top}, {left})");
    let planes = crop_planes(&rgb(3, 4, &red), top, left, h, w);
    let map = crop_label(&label(3, 4, &red), top, left, h, w);
    match want_red {
        None => assert!(planes.is_none() && map.is_none(), "{what}: expected None"),
        Some(want) => {
            let p = planes.unwrap_or_else(|| panic!("{what}: planes"));
            let n = h * w;
            let want_f: Vec<f32> = want.iter().map(|&v| v as f32).collect();
            assert_close(&p.data[..n], &want_f, &what);
            let green: Vec<f32> = want.iter().map(|&v| 255.0 - v as f32).collect();
            assert_close(&p.data[n..2 * n], &green, &what);
            assert_eq!(map, Some(label(h as u32, w as u32, want)), "{what}: label");
        }
    }
}

#[test]
fn crops() {
    check_crop(1, 2, 2, 2, Some(&[12, 13, 22, 23]));
    check_crop(0, 0, 1, 4, Some(&[0, 1, 2, 3]));
    check_crop(0, 1, 3, 1, Some(&[1, 11, 21]));
    check_crop(2, 0, 2, 1, None);
    check_crop(0, 3, 1, 2, None);
}

#[test]
fn flips() {
    // Planes 2x3: red rows [1 2 3] [4 5 6], green [7 8 9] [10 11 12], blue [13 .. 18].
    let mut p = Planes { height: 2, width: 3, data: (1..=18).map(|v| v as f32).collect() };
    hflip_planes(&mut p);
    #[rustfmt::skip]
    let want = [3.0, 2.0, 1.0, 6.0, 5.0, 4.0, 9.0, 8.0, 7.0, 12.0, 11.0, 10.0, 15.0, 14.0, 13.0, 18.0, 17.0, 16.0];
    assert_close(&p.data, &want, "hflip planes");
    let mut l = label(2, 3, &[0, 1, 2, 255, 4, 5]);
    hflip_label(&mut l);
    assert_eq!(l, label(2, 3, &[2, 1, 0, 5, 4, 255]));
}

/// One pixel `px` normalised with `mean`/`std` must give `want` (worked out by hand).
fn check_normalise(px: [u8; 3], mean: [f32; 3], std: [f32; 3], want: [f32; 3]) {
    let mut p = Planes { height: 1, width: 1, data: px.iter().map(|&v| v as f32).collect() };
    normalise(&mut p, mean, std);
    assert_close(&p.data, &want, &format!("normalise {px:?}"));
}

#[test]
fn normalisation() {
    check_normalise([255, 0, 51], [0.5; 3], [0.25, 0.5, 0.2], [2.0, -1.0, -1.5]);
    check_normalise([0, 0, 0], IMAGENET_MEAN, IMAGENET_STD, [-2.117_904, -2.035_714_3, -1.804_444_4]);
    check_normalise([255, 255, 255], IMAGENET_MEAN, IMAGENET_STD, [2.248_908_3, 2.428_571_4, 2.64]);
    check_normalise([128, 128, 128], IMAGENET_MEAN, IMAGENET_STD, [0.074_064_56, 0.205_182_07, 0.426_492_37]);
    check_normalise([51, 102, 204], [0.0; 3], [1.0; 3], [0.2, 0.4, 0.8]);
}

#[test]
fn splitmix64_reference_outputs() {
    // The first three outputs of the reference SplitMix64 seeded with 0 (its state advances
    // by 0x9E3779B97F4A7C15 a step).
    const G: u64 = 0x9E37_79B9_7F4A_7C15;
    assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
    assert_eq!(splitmix64(G), 0x6E78_9E6A_A1B9_65F4);
    assert_eq!(splitmix64(G.wrapping_mul(2)), 0x06C4_5D18_8009_454F);
}

// ---------------------------------------------------------------------------------------
// Configuration.

fn cfg(height: usize, width: usize) -> BatchConfig {
    BatchConfig { height, width, fit: Fit::Resize, mean: [0.0; 3], std: [1.0; 3], hflip: false }
}

/// `Batcher::new` with this config fails with `DataError::Invalid` on `key`, or succeeds.
fn check_config(c: BatchConfig, key: Option<&str>) {
    match (Batcher::new(c.clone(), 1), key) {
        (Ok(_), None) => {}
        (Err(DataError::Invalid { key: got, .. }), Some(want)) => assert_eq!(got, want, "{c:?}"),
        (other, want) => panic!("{c:?}: expected error on {want:?}, got {other:?}"),
    }
}

#[test]
fn config_validation() {
    check_config(cfg(32, 32), None);
    check_config(cfg(128, 256), None);
    check_config(cfg(0, 32), Some("data.size"));
    check_config(cfg(32, 0), Some("data.size"));
    check_config(cfg(31, 32), Some("data.size"));
    check_config(cfg(128, 250), Some("data.size"));
    check_config(cfg(48, 64), Some("data.size"));
    check_config(BatchConfig { std: [0.2, 0.0, 0.2], ..cfg(32, 32) }, Some("data.std"));
    check_config(BatchConfig { std: [0.2, -1.0, 0.2], ..cfg(32, 32) }, Some("data.std"));
    check_config(BatchConfig { mean: [f32::NAN, 0.0, 0.0], ..cfg(32, 32) }, Some("data.mean"));
    let e = Batcher::new(cfg(100, 32), 0).unwrap_err().to_string();
    assert!(e.contains("data.size") && e.contains("100"), "{e}");
}

/// TOML text parses to `want`, or fails with a message that contains `want_err`.
fn check_toml(text: &str, want: Result<BatchConfig, &str>) {
    let got = toml::from_str::<BatchConfig>(text);
    match (got, want) {
        (Ok(g), Ok(w)) => assert_eq!(g, w, "{text}"),
        (Err(e), Err(w)) => assert!(e.to_string().contains(w), "{text}: {e}"),
        (g, w) => panic!("{text}: got {g:?}, expected {w:?}"),
    }
}

#[test]
fn config_from_toml() {
    let imagenet = BatchConfig {
        height: 64,
        width: 128,
        fit: Fit::Resize,
        mean: [0.485, 0.456, 0.406],
        std: [0.229, 0.224, 0.225],
        hflip: false,
    };
    check_toml("height = 64\nwidth = 128", Ok(imagenet.clone()));
    check_toml(
        "height = 64\nwidth = 128\nfit = \"crop\"\nhflip = true\nmean = [0.5, 0.5, 0.5]\nstd = [0.25, 0.25, 0.25]",
        Ok(BatchConfig { fit: Fit::Crop, hflip: true, mean: [0.5; 3], std: [0.25; 3], ..imagenet.clone() }),
    );
    check_toml("height = 64\nwidth = 128\nfit = \"resize\"", Ok(imagenet.clone()));
    check_toml("height = 64\nwidth = 128\nflip = true", Err("unknown field `flip`"));
    check_toml("height = 64\nwidth = 128\nfit = \"stretch\"", Err("stretch"));
    check_toml("height = 64", Err("width"));
    let back = toml::to_string(&imagenet).unwrap();
    check_toml(&back, Ok(imagenet));
}

// ---------------------------------------------------------------------------------------
// Whole batches from PNG files.

/// A data set under construction in a temporary folder, CARLA layout.
struct Fixture {
    dir: tempfile::TempDir,
    ds: Dataset,
}

fn write_rgb(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    RgbImage::from_fn(w, h, |x, y| Rgb(f(x, y))).save(path).unwrap();
}

/// A CARLA label: the class id in the red channel (green and blue hold noise to ignore).
fn write_label(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> u8) {
    write_rgb(path, w, h, |x, y| [f(x, y), 77, (x * 7 + y) as u8]);
}

impl Fixture {
    fn new() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let ds = Dataset {
            layout: Layout::Carla,
            root: dir.path().to_path_buf(),
            classes: CARLA,
            label_format: LabelFormat::Direct { classes: 23 },
            sequences: Vec::new(),
            warnings: Vec::new(),
        };
        Fixture { dir, ds }
    }

    /// Adds a train sequence of `n` labelled frames of `w × h`; `rgb(t, x, y)` and
    /// `class(t, x, y)` give the pixels. Returns its index.
    fn seq(
        &mut self,
        n: usize,
        (w, h): (u32, u32),
        rgb: impl Fn(usize, u32, u32) -> [u8; 3],
        class: impl Fn(usize, u32, u32) -> u8,
    ) -> usize {
        let idx = self.ds.sequences.len();
        let name = format!("seq{idx:02}");
        let dir = self.dir.path().join(&name);
        let mut frames = Vec::new();
        for t in 0..n {
            let image = dir.join("rgb").join(format!("{t:06}.png"));
            let label = dir.join("semantic").join(format!("{t:06}.png"));
            write_rgb(&image, w, h, |x, y| rgb(t, x, y));
            write_label(&label, w, h, |x, y| class(t, x, y));
            frames.push(Frame { index: t as u64, image, label: Some(label) });
        }
        self.ds.sequences.push(Sequence { name, dir, split: Split::Train, weather: None, frames });
        idx
    }

    fn image(&self, seq: usize, t: usize) -> PathBuf {
        self.ds.sequences[seq].frames[t].image.clone()
    }

    fn label(&self, seq: usize, t: usize) -> PathBuf {
        self.ds.sequences[seq].frames[t].label.clone().unwrap()
    }
}

fn segs(seq: usize, ts: impl IntoIterator<Item = usize>) -> Vec<Segment> {
    ts.into_iter().map(|t| Segment { seq, t }).collect()
}

/// Frames and labels of a batch as plain vectors, with their shapes checked.
struct Host {
    frames: Vec<Vec<f32>>, // per position: (B, 3, H, W)
    labels: Vec<u32>,      // (B, H, W)
    h: usize,
    w: usize,
}

impl Host {
    fn new(b: &Batch, n: usize, depth: usize, h: usize, w: usize) -> Self {
        assert_eq!(b.frames.len(), depth + 1, "one tensor per window position");
        for f in &b.frames {
            assert_eq!(f.dims(), &[n, 3, h, w]);
            assert_eq!(f.dtype(), DType::F32);
            assert!(f.device().is_cpu());
        }
        assert_eq!(b.labels.dims(), &[n, h, w]);
        assert_eq!(b.labels.dtype(), DType::U32);
        let frames = b.frames.iter().map(|f| f.flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect();
        Host { frames, labels: b.labels.flatten_all().unwrap().to_vec1::<u32>().unwrap(), h, w }
    }

    /// A pixel of window position `j`, sample `b`, channel `c`, back on the 0..=255 scale
    /// (the batches here use mean 0, std 1).
    fn px(&self, j: usize, b: usize, c: usize, y: usize, x: usize) -> u32 {
        let v = self.frames[j][((b * 3 + c) * self.h + y) * self.w + x] * 255.0;
        assert!((v - v.round()).abs() < 1e-3, "pixel value {v} is not an integer");
        v.round() as u32
    }

    fn label(&self, b: usize, y: usize, x: usize) -> u32 {
        self.labels[(b * self.h + y) * self.w + x]
    }
}

fn batch(fx: &Fixture, c: BatchConfig, depth: usize, s: &[Segment], augment: Option<u64>) -> Batch {
    Batcher::new(c, depth).unwrap().batch(&fx.ds, s, augment, &Device::Cpu).unwrap()
}

/// Six uniform frames: red `10 + 40·t`, green `t`, blue `255 − t`; label `t + 1`, with the
/// ignore index at pixel (0, 0).
fn uniform_frames() -> Fixture {
    let mut fx = Fixture::new();
    fx.seq(
        6,
        (32, 32),
        |t, _, _| [10 + 40 * t as u8, t as u8, 255 - t as u8],
        |t, x, y| if (x, y) == (0, 0) { 255 } else { t as u8 + 1 },
    );
    fx
}

/// Window position `j` of a sample with current frame `t` must be frame `t − depth + j`.
fn check_window_order(depth: usize, ts: &[usize]) {
    let fx = uniform_frames();
    let s = segs(0, ts.iter().copied());
    let b = batch(&fx, cfg(32, 32), depth, &s, None);
    assert_eq!(b.segments, s);
    let host = Host::new(&b, ts.len(), depth, 32, 32);
    for (bi, &t) in ts.iter().enumerate() {
        for j in 0..=depth {
            let k = (t - depth + j) as u32;
            for (y, x) in [(0, 0), (5, 17), (31, 31)] {
                let got = [0, 1, 2].map(|c| host.px(j, bi, c, y, x));
                assert_eq!(got, [10 + 40 * k, k, 255 - k], "depth {depth}, t {t}, position {j}, pixel ({y}, {x})");
            }
        }
        assert_eq!(host.label(bi, 0, 0), 255, "ignore index kept");
        assert_eq!(host.label(bi, 3, 9), t as u32 + 1, "label of the current frame");
    }
}

#[test]
fn window_order_and_labels() {
    check_window_order(0, &[0, 5, 2]);
    check_window_order(1, &[1, 2]);
    check_window_order(3, &[3, 5, 4]);
    check_window_order(5, &[5]);
    check_window_order(2, &[4, 4]);
}

/// A padded batcher repeats frame 0 before the start: position `j` of current frame `t`
/// holds frame `max(t − depth + j, 0)`; an unpadded one refuses `t < depth`.
#[test]
fn padded_windows_repeat_the_first_frame() {
    let fx = uniform_frames();
    let s = segs(0, [0, 1, 4]);
    let b = Batcher::new(cfg(32, 32), 3).unwrap().padded().batch(&fx.ds, &s, None, &Device::Cpu).unwrap();
    let host = Host::new(&b, 3, 3, 32, 32);
    // (t, the frame each of the four positions must hold), counted by hand.
    for (bi, (t, want)) in [(0, [0, 0, 0, 0]), (1, [0, 0, 0, 1]), (4, [1, 2, 3, 4])].into_iter().enumerate() {
        for (j, k) in want.into_iter().enumerate() {
            assert_eq!(host.px(j, bi, 0, 7, 7), 10 + 40 * k, "t {t}, position {j}");
        }
        assert_eq!(host.label(bi, 3, 9), t + 1);
    }
    check_fails(&fx, cfg(32, 32), 3, &segs(0, [1]), invalid_segment);
}

#[test]
fn normalised_values_in_a_batch() {
    let fx = uniform_frames();
    let c = BatchConfig { mean: [0.5, 0.0, 1.0], std: [0.5, 2.0, 0.5], ..cfg(32, 32) };
    let b = batch(&fx, c, 0, &segs(0, [3]), None);
    // Frame 3: red 130, green 3, blue 252.
    let want = [(130.0 / 255.0 - 0.5) / 0.5, (3.0 / 255.0) / 2.0, (252.0 / 255.0 - 1.0) / 0.5];
    let v = b.frames[0].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let n = 32 * 32;
    for c in 0..3 {
        assert_close(&v[c * n..c * n + 1], &want[c..c + 1], &format!("channel {c}"));
    }
}

/// 24 frames 32x32: red `4·x + t`, green `y`; label `x % 23`.
fn gradient_frames() -> Fixture {
    let mut fx = Fixture::new();
    fx.seq(24, (32, 32), |t, x, y| [4 * x as u8 + t as u8, y as u8, 0], |_, x, _| (x % 23) as u8);
    fx
}

/// Whether each sample of a batch of [`gradient_frames`] is mirrored; checks that the
/// whole window and the label of every sample are mirrored alike.
fn flips_of(b: &Batch, depth: usize) -> Vec<bool> {
    let host = Host::new(b, b.segments.len(), depth, 32, 32);
    let mut out = Vec::new();
    for (bi, seg) in b.segments.iter().enumerate() {
        let flipped = match host.label(bi, 0, 0) {
            0 => false,
            8 => true, // 31 % 23
            other => panic!("label {other} at x = 0"),
        };
        for x in 0..32 {
            let src = if flipped { 31 - x } else { x };
            assert_eq!(host.label(bi, 7, x), (src % 23) as u32, "{seg:?}: label at x = {x}");
            for j in 0..=depth {
                let t = (seg.t - depth + j) as u32;
                assert_eq!(host.px(j, bi, 0, 7, x), 4 * src as u32 + t, "{seg:?} position {j}: red at x = {x}");
                assert_eq!(host.px(j, bi, 1, 7, x), 7, "{seg:?} position {j}: green at x = {x}");
            }
        }
        out.push(flipped);
    }
    out
}

#[test]
fn flip_applies_to_the_whole_window_and_its_label() {
    let fx = gradient_frames();
    let s = segs(0, 2..24);
    let c = BatchConfig { hflip: true, ..cfg(32, 32) };
    let flips = flips_of(&batch(&fx, c.clone(), 2, &s, Some(7)), 2);
    assert!(flips.iter().any(|&f| f) && flips.iter().any(|&f| !f), "seed 7: {flips:?}");
    // Evaluation never flips; nor does training with hflip off.
    assert!(flips_of(&batch(&fx, c, 2, &s, None), 2).iter().all(|&f| !f));
    assert!(flips_of(&batch(&fx, cfg(32, 32), 2, &s, Some(7)), 2).iter().all(|&f| !f));
}

#[test]
fn augmentation_is_a_function_of_seed_and_segment() {
    let fx = gradient_frames();
    let s = segs(0, 3..24);
    let c = BatchConfig { hflip: true, ..cfg(32, 32) };
    let a = batch(&fx, c.clone(), 3, &s, Some(11));
    let b = batch(&fx, c.clone(), 3, &s, Some(11));
    let host_a = Host::new(&a, s.len(), 3, 32, 32);
    let host_b = Host::new(&b, s.len(), 3, 32, 32);
    assert_eq!(host_a.frames, host_b.frames, "same seed, same frames");
    assert_eq!(host_a.labels, host_b.labels, "same seed, same labels");
    // Different seeds flip 21 segments differently (the chance of a tie is 2^-21).
    let flips: Vec<Vec<bool>> =
        [11, 12, 13].iter().map(|&seed| flips_of(&batch(&fx, c.clone(), 3, &s, Some(seed)), 3)).collect();
    assert_ne!(flips[0], flips[1]);
    assert_ne!(flips[0], flips[2]);
    assert_ne!(flips[1], flips[2]);
    // A sample does not depend on the rest of its batch: resuming mid-epoch is exact.
    let part = batch(&fx, c, 3, &s[5..9], Some(11));
    assert_eq!(flips_of(&part, 3), flips[0][5..9].to_vec());
}

/// 6 frames 51 wide, 41 high (odd margins, to pin the rounding of the centre): red `x`, green `y`, blue `10·t`; label `(x + 2y) % 23`.
fn crop_frames() -> Fixture {
    let mut fx = Fixture::new();
    fx.seq(6, (51, 41), |t, x, y| [x as u8, y as u8, 10 * t as u8], |_, x, y| ((x + 2 * y) % 23) as u8);
    fx
}

/// The (top, left, flipped) of every sample of a 32x32 crop batch of [`crop_frames`],
/// checking that every frame of the window and the label show the same window.
fn crops_of(b: &Batch, depth: usize) -> Vec<(usize, usize, bool)> {
    let host = Host::new(b, b.segments.len(), depth, 32, 32);
    let mut out = Vec::new();
    for (bi, seg) in b.segments.iter().enumerate() {
        let top = host.px(depth, bi, 1, 0, 0) as usize;
        let flipped = host.px(depth, bi, 0, 0, 1) < host.px(depth, bi, 0, 0, 0);
        let left = host.px(depth, bi, 0, 0, if flipped { 31 } else { 0 }) as usize;
        assert!(top <= 9 && left <= 19, "{seg:?}: crop at ({top}, {left}) leaves the frame");
        for y in 0..32 {
            for x in 0..32 {
                let (sy, sx) = (top + y, left + if flipped { 31 - x } else { x });
                for j in 0..=depth {
                    let t = (seg.t - depth + j) as u32;
                    let got = [0, 1, 2].map(|c| host.px(j, bi, c, y, x));
                    assert_eq!(got, [sx as u32, sy as u32, 10 * t], "{seg:?} position {j} at ({y}, {x})");
                }
                assert_eq!(host.label(bi, y, x), ((sx + 2 * sy) % 23) as u32, "{seg:?} label at ({y}, {x})");
            }
        }
        out.push((top, left, flipped));
    }
    out
}

#[test]
fn centre_crop_in_evaluation() {
    let fx = crop_frames();
    let c = BatchConfig { fit: Fit::Crop, hflip: true, ..cfg(32, 32) };
    // ⌊(41 − 32) / 2⌋ = 4, ⌊(51 − 32) / 2⌋ = 9.
    assert_eq!(crops_of(&batch(&fx, c, 1, &segs(0, [1, 5]), None), 1), [(4, 9, false), (4, 9, false)]);
}

#[test]
fn random_crop_in_training_is_shared_by_the_window() {
    let fx = crop_frames();
    let c = BatchConfig { fit: Fit::Crop, hflip: true, ..cfg(32, 32) };
    let s = segs(0, 2..6);
    let mut seen = Vec::new();
    for seed in 0..6 {
        seen.extend(crops_of(&batch(&fx, c.clone(), 2, &s, Some(seed)), 2));
    }
    let tops: std::collections::BTreeSet<usize> = seen.iter().map(|c| c.0).collect();
    let lefts: std::collections::BTreeSet<usize> = seen.iter().map(|c| c.1).collect();
    assert!(tops.len() > 3 && lefts.len() > 3, "crop offsets barely vary: {seen:?}");
    // Top and left are drawn independently: not all on one line through the origin.
    assert!(seen.iter().any(|c| c.1 / 2 != c.0), "top and left move together: {seen:?}");
    assert!(seen.iter().any(|c| c.2) && seen.iter().any(|c| !c.2), "flips: {seen:?}");
}

#[test]
fn resize_in_a_batch() {
    // 16x16 -> 32x32: red 16·x; label x. Bilinear sources max(x/2 − 0.25, 0), the last
    // clamped to pixel 15: red 0, then 8x − 4, then 240; labels by nearest doubling: x / 2.
    let mut fx = Fixture::new();
    fx.seq(2, (16, 16), |_, x, _| [16 * x as u8, 100, 0], |_, x, _| x as u8);
    let b = batch(&fx, cfg(32, 32), 1, &segs(0, [1]), None);
    let host = Host::new(&b, 1, 1, 32, 32);
    for x in 0..32 {
        let want = match x {
            0 => 0,
            31 => 240,
            _ => 8 * x as u32 - 4,
        };
        for j in 0..2 {
            assert_eq!(host.px(j, 0, 0, 20, x), want, "red at x = {x}");
            assert_eq!(host.px(j, 0, 1, 20, x), 100, "green at x = {x}");
        }
        assert_eq!(host.label(0, 20, x), x as u32 / 2, "label at x = {x}");
    }
}

// ---------------------------------------------------------------------------------------
// Bad input.

/// The batch must fail; `check` inspects the error.
fn check_fails(fx: &Fixture, c: BatchConfig, depth: usize, s: &[Segment], check: impl Fn(&DataError) -> bool) {
    match Batcher::new(c, depth).unwrap().batch(&fx.ds, s, Some(1), &Device::Cpu) {
        Err(e) => assert!(check(&e), "unexpected error: {e:?}"),
        Ok(_) => panic!("batch of {s:?} at depth {depth} should fail"),
    }
}

fn layout_at(path: PathBuf) -> impl Fn(&DataError) -> bool {
    move |e| matches!(e, DataError::Layout { path: p, .. } if *p == path)
}

fn invalid_segment(e: &DataError) -> bool {
    matches!(e, DataError::Invalid { key, .. } if key == "segment")
}

#[test]
fn crop_larger_than_the_frame_names_the_file() {
    let fx = uniform_frames(); // 32x32
    let c = BatchConfig { fit: Fit::Crop, ..cfg(64, 32) };
    check_fails(&fx, c.clone(), 1, &segs(0, [2]), layout_at(fx.image(0, 2)));
    let c = BatchConfig { fit: Fit::Crop, ..cfg(32, 64) };
    check_fails(&fx, c, 0, &segs(0, [4]), layout_at(fx.image(0, 4)));
}

#[test]
fn label_of_another_size_names_both_files() {
    let fx = uniform_frames();
    write_label(&fx.label(0, 3), 32, 16, |_, _| 1);
    let (image, label) = (fx.image(0, 3), fx.label(0, 3));
    check_fails(
        &fx,
        cfg(32, 32),
        0,
        &segs(0, [3]),
        |e| matches!(e, DataError::SizeMismatch { image: i, label: l, label_w: 32, label_h: 16, .. } if *i == image && *l == label),
    );
    // Frame 3 is only a past frame here: its label is not read.
    batch(&fx, cfg(32, 32), 1, &segs(0, [4]), None);
}

#[test]
fn window_frames_of_another_size_name_the_file() {
    let fx = uniform_frames();
    write_rgb(&fx.image(0, 2), 64, 32, |_, _| [0, 0, 0]);
    check_fails(&fx, cfg(32, 32), 2, &segs(0, [4]), layout_at(fx.image(0, 2)));
    check_fails(&fx, cfg(32, 32), 1, &segs(0, [3]), layout_at(fx.image(0, 2)));
    // Outside the window it does not matter.
    batch(&fx, cfg(32, 32), 1, &segs(0, [4, 5]), None);
}

#[test]
fn bad_segments_are_invalid() {
    let fx = uniform_frames();
    check_fails(&fx, cfg(32, 32), 0, &[], invalid_segment);
    check_fails(&fx, cfg(32, 32), 3, &segs(0, [2]), invalid_segment);
    check_fails(&fx, cfg(32, 32), 0, &segs(0, [6]), invalid_segment);
    check_fails(&fx, cfg(32, 32), 0, &segs(1, [0]), invalid_segment);
}

#[test]
fn missing_label_and_corrupt_image_name_the_file() {
    let mut fx = uniform_frames();
    fx.ds.sequences[0].frames[5].label = None;
    let image = fx.image(0, 5);
    check_fails(
        &fx,
        cfg(32, 32),
        1,
        &segs(0, [5]),
        |e| matches!(e, DataError::MissingLabel { image: i, .. } if *i == image),
    );
    std::fs::write(fx.image(0, 1), b"not a png").unwrap();
    let bad = fx.image(0, 1);
    check_fails(
        &fx,
        cfg(32, 32),
        2,
        &segs(0, [3]),
        |e| matches!(e, DataError::CorruptImage { path, .. } if *path == bad),
    );
    // Under a label-out-of-range value, the label file is named.
    write_label(&fx.label(0, 4), 32, 32, |_, _| 30);
    let label = fx.label(0, 4);
    check_fails(
        &fx,
        cfg(32, 32),
        0,
        &segs(0, [4]),
        |e| matches!(e, DataError::LabelOutOfRange { path, value: 30, .. } if *path == label),
    );
}
