//! The gemm crate's throughput on the products of DeepLabv3+ ResNet-18's convs (batch 8,
//! 3×128×256), for each of the eight row/column-major layouts of `a`, `b` and the result
//! `d` in `d = a · b`: what `conv`'s kernels choose their operand layouts and thread split
//! from. Prints GFLOP/s, medians of 7 after a warm-up.
//!
//! ```text
//! cargo run --release -p advent-nn --example bench_gemm          # products on all threads
//! cargo run --release -p advent-nn --example bench_gemm -- image # one image's, one thread
//! ```
//! A layout code such as `RCR` says `a` row-major, `b` column-major, `d` row-major.
#![allow(unsafe_code)]

use std::time::Instant;

use gemm::{gemm, Parallelism};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// One product shape (m × k) · (k × n) in all eight layouts, on `threads` threads.
fn run(label: &str, (m, n, k): (usize, usize, usize), threads: usize) {
    let (a, b) = (vec![0.1f32; m * k], vec![0.2f32; k * n]);
    let mut d = vec![0f32; m * n];
    let flop = 2.0 * (m * n * k) as f64;
    let mut line = format!("{label:12} {m:5}×{n:5}×{k:5}");
    for code in 0..8 {
        let (ra, rb, rd) = (code & 4 != 0, code & 2 != 0, code & 1 != 0);
        // (row stride, column stride) of each matrix.
        let (ars, acs) = if ra { (k, 1) } else { (1, m) };
        let (brs, bcs) = if rb { (n, 1) } else { (1, k) };
        let (drs, dcs) = if rd { (n, 1) } else { (1, m) };
        let par = if threads > 1 { Parallelism::Rayon(threads) } else { Parallelism::None };
        let s = |x: usize| x as isize;
        let mut go = || {
            // SAFETY: every stride pair above addresses exactly the m·k, k·n and m·n cells
            // of the three vectors.
            unsafe {
                gemm(
                    m,
                    n,
                    k,
                    d.as_mut_ptr(),
                    s(dcs),
                    s(drs),
                    false,
                    a.as_ptr(),
                    s(acs),
                    s(ars),
                    b.as_ptr(),
                    s(bcs),
                    s(brs),
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    par,
                )
            }
        };
        go();
        let times: Vec<f64> = (0..7)
            .map(|_| {
                let t = Instant::now();
                go();
                t.elapsed().as_secs_f64()
            })
            .collect();
        let code = |r: bool| if r { 'R' } else { 'C' };
        line += &format!("  {}{}{} {:4.0}", code(ra), code(rb), code(rd), flop / median(times) / 1e9);
    }
    println!("{line}");
}

fn main() {
    // One image's products, as each thread runs them, or the batch's on all threads (m × n × k).
    let image: &[(&str, (usize, usize, usize))] = &[
        ("l1 fwd", (64, 2048, 576)),
        ("l4 fwd", (512, 128, 4608)),
        ("l1 dW", (64, 576, 2048)),
        ("l1 dWᵀ", (576, 64, 2048)),
        ("stem dW", (64, 147, 8192)),
        ("stem dWᵀ", (147, 64, 8192)),
        ("l4 dW", (512, 4608, 128)),
        ("l1 dX", (576, 2048, 64)),
        ("l4 dX", (4608, 128, 512)),
        ("l4 dW ×4", (512, 4608, 512)),
        ("dec 1×1 dX", (304, 2048, 256)),
        ("dec 1×1 dW", (256, 304, 2048)),
    ];
    let batch: &[(&str, (usize, usize, usize))] = &[
        ("square", (1024, 1024, 1024)),
        ("l1 fwd", (64, 16384, 576)),
        ("l4 fwd", (512, 1024, 4608)),
        ("l1 dW", (64, 576, 16384)),
        ("l4 dW", (512, 4608, 1024)),
        ("l1 dX", (576, 16384, 64)),
        ("l4 dX", (4608, 1024, 512)),
        ("dec 1×1 dW", (256, 304, 16384)),
    ];
    let (shapes, threads) = if std::env::args().nth(1).as_deref() == Some("image") {
        (image, 1)
    } else {
        (batch, rayon::current_num_threads())
    };
    for &(label, shape) in shapes {
        run(label, shape, threads);
    }
}
