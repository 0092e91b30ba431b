//! Loading benchmark: how fast segments become tensors (PNG decoding, fitting, stacking)
//! for batch 8 at LSM depth 0 and 3, on a synthetic CARLA-layout set of 128x256 noisy
//! PNGs written to a temporary folder. Plain `std::time`, no harness:
//! `cargo bench -p advent-data --bench loading`.
//!
//! It measures two segment orders: shuffled (GSM on, the training default; windows of one
//! batch rarely share frames) and sequential (GSM off; neighbouring windows share D of
//! their D + 1 frames, which per-batch decoding dedupes). It never touches the renderer or
//! the loaders, so it measures batching alone.

use std::path::Path;
use std::time::{Duration, Instant};

use advent_data::batch::{splitmix64, BatchConfig, Batcher};
use advent_data::window::{segments, Segment};
use advent_data::{Dataset, Frame, LabelFormat, Layout, OnBadInput, Sequence, Split, CARLA};
use candle_core::Device;
use image::{Rgb, RgbImage};

const W: u32 = 256;
const H: u32 = 128;
const SEQUENCES: usize = 10;
const FRAMES: usize = 20;
const BATCH: usize = 8;
const REPS: usize = 7;

/// Smooth bands plus per-pixel noise, so that PNG compression is neither trivial nor
/// pathological (about what a rendered frame compresses to).
fn write_frame(dir: &Path, seq: usize, t: usize) -> Frame {
    let image = dir.join("rgb").join(format!("{t:06}.png"));
    let label = dir.join("semantic").join(format!("{t:06}.png"));
    let mut state = splitmix64((seq * 1000 + t) as u64);
    let rgb = RgbImage::from_fn(W, H, |x, y| {
        state = splitmix64(state);
        let n = (state & 0x1f) as u8;
        let band = ((x + 2 * t as u32) / 16 + y / 16) as u8;
        Rgb([band.wrapping_mul(23).wrapping_add(n), (y as u8).wrapping_add(n), (x as u8) / 2 + n])
    });
    rgb.save(&image).expect("write rgb");
    let sem = RgbImage::from_fn(W, H, |x, y| Rgb([(((x + t as u32) / 32 + y / 32) % 23) as u8, 0, 0]));
    sem.save(&label).expect("write label");
    Frame { index: t as u64, image, label: Some(label) }
}

fn dataset(root: &Path) -> Dataset {
    let sequences = (0..SEQUENCES)
        .map(|s| {
            let dir = root.join(format!("seq{s:03}"));
            std::fs::create_dir_all(dir.join("rgb")).expect("mkdir");
            std::fs::create_dir_all(dir.join("semantic")).expect("mkdir");
            let frames = (0..FRAMES).map(|t| write_frame(&dir, s, t)).collect();
            Sequence { name: format!("seq{s:03}"), dir, split: Split::Train, weather: None, frames }
        })
        .collect();
    Dataset {
        layout: Layout::Carla,
        root: root.to_path_buf(),
        classes: CARLA,
        label_format: LabelFormat::Direct { classes: 23 },
        sequences,
        warnings: Vec::new(),
    }
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn run(ds: &Dataset, depth: usize, order: &str) {
    let (mut segs, _) = segments(ds, Split::Train, depth, OnBadInput::Error).expect("segments");
    if order == "shuffled" {
        segs.sort_by_key(|s: &Segment| splitmix64(((s.seq as u64) << 32) ^ s.t as u64));
    }
    let batches: Vec<&[Segment]> = segs.chunks(BATCH).filter(|c| c.len() == BATCH).collect();
    let batcher = Batcher::new(BatchConfig { hflip: true, ..BatchConfig::default() }, depth).expect("batcher");
    let dev = Device::Cpu;
    // One warm-up pass, then REPS timed passes over all batches.
    let mut passes = Vec::with_capacity(REPS);
    for rep in 0..=REPS {
        let start = Instant::now();
        for (i, b) in batches.iter().enumerate() {
            let batch = batcher.batch(ds, b, Some(rep as u64 * 1000 + i as u64), &dev).expect("batch");
            std::hint::black_box(batch);
        }
        if rep > 0 {
            passes.push(start.elapsed());
        }
    }
    let pass = median(passes).as_secs_f64();
    let n = batches.len() as f64;
    let frames = n * (BATCH * (depth + 1)) as f64;
    println!(
        "depth {depth} {order:>10}: {:>3} batches of {BATCH} x {} frames: {:>7.1} ms/batch  {:>6.2} batches/s  {:>7.1} frames/s  (median of {REPS} passes)",
        batches.len(),
        depth + 1,
        1e3 * pass / n,
        n / pass,
        frames / pass,
    );
}

fn main() {
    let dir = tempfile::tempdir().expect("tempdir");
    let start = Instant::now();
    let ds = dataset(dir.path());
    println!(
        "wrote {SEQUENCES} sequences x {FRAMES} frames of {W}x{H} in {:.1} s; {} rayon threads",
        start.elapsed().as_secs_f64(),
        rayon::current_num_threads()
    );
    for depth in [0, 3] {
        for order in ["shuffled", "sequential"] {
            run(&ds, depth, order);
        }
    }
}
