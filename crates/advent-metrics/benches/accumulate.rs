//! Times [`ConfusionMatrix::accumulate`] on one 512×1024 frame with 23 classes (the CARLA
//! tag set): the median over many repetitions, per label layout, beside a calibration (one
//! plain read of the two maps) that shows how loaded the machine was. It must not assert
//! anything about speed (a timing is not a test); it prints one line per case.
//!
//! Run: `cargo bench -p advent-metrics --bench accumulate`.

use std::hint::black_box;
use std::time::{Duration, Instant};

use advent_metrics::ConfusionMatrix;

const W: usize = 1024;
const H: usize = 512;
const C: u64 = 23;
const REPS: usize = 300;

/// A small LCG for the synthetic label maps.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self, n: u64) -> u64 {
        self.0 = self.0.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 33) % n
    }
}

/// Ground truth of 32×32 blocks of one class each (long runs of the same class, the case
/// where a single tally would stall on its own stores), 2 % ignored; the prediction agrees
/// on 90 % of pixels.
fn blocky(rng: &mut Lcg) -> (Vec<u8>, Vec<u8>) {
    let blocks: Vec<u8> = (0..(H / 32) * (W / 32)).map(|_| rng.next(C) as u8).collect();
    let mut gt = Vec::with_capacity(W * H);
    let mut pred = Vec::with_capacity(W * H);
    for y in 0..H {
        for x in 0..W {
            let g = if rng.next(100) < 2 { 255 } else { blocks[(y / 32) * (W / 32) + x / 32] };
            gt.push(g);
            pred.push(if g != 255 && rng.next(10) != 0 { g } else { rng.next(C) as u8 });
        }
    }
    (pred, gt)
}

/// Independent uniform labels everywhere (no runs).
fn noise(rng: &mut Lcg) -> (Vec<u8>, Vec<u8>) {
    let gt = (0..W * H).map(|_| rng.next(C) as u8).collect();
    let pred = (0..W * H).map(|_| rng.next(C) as u8).collect();
    (pred, gt)
}

fn median_time<P: advent_metrics::Label, G: advent_metrics::Label>(pred: &[P], gt: &[G]) -> (Duration, Duration) {
    let mut times = Vec::with_capacity(REPS);
    for _ in 0..REPS + 10 {
        let mut m = ConfusionMatrix::new(C as usize).unwrap();
        let t = Instant::now();
        m.accumulate(black_box(pred), black_box(gt), 255).unwrap();
        times.push(t.elapsed());
        black_box(&m);
    }
    let mut times = times.split_off(10); // the first ten warm caches up
    times.sort();
    (times[times.len() / 2], times[0])
}

fn report(label: &str, (median, min): (Duration, Duration)) {
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    let mpx = (W * H) as f64 / median.as_secs_f64() / 1e6;
    println!(
        "{label:<44} median {:>7.1} µs/frame  (min {:>7.1} µs, {mpx:>6.0} Mpx/s, {REPS} reps)",
        us(median),
        us(min)
    );
}

/// A calibration for a shared machine: one read of both maps (a byte XOR-sum), which any
/// accumulation must at least do.
fn read_once(pred: &[u8], gt: &[u8]) -> (Duration, Duration) {
    let mut times: Vec<Duration> = (0..REPS)
        .map(|_| {
            let t = Instant::now();
            black_box(black_box(pred).iter().zip(black_box(gt)).map(|(&a, &b)| u64::from(a ^ b)).sum::<u64>());
            t.elapsed()
        })
        .collect();
    times.sort();
    (times[times.len() / 2], times[0])
}

fn main() {
    let mut rng = Lcg(2026);
    let (pred, gt) = blocky(&mut rng);
    report("calibration: read both u8 maps once", read_once(&pred, &gt));
    report("512x1024, 23 classes, u8, blocky", median_time(&pred, &gt));
    let p32: Vec<u32> = pred.iter().map(|&v| v as u32).collect();
    let g32: Vec<u32> = gt.iter().map(|&v| v as u32).collect();
    report("512x1024, 23 classes, u32, blocky", median_time(&p32, &g32));
    let (pred, gt) = noise(&mut rng);
    report("512x1024, 23 classes, u8, uniform noise", median_time(&pred, &gt));
}
