//! Run-time dispatch of the workspace's CPU kernels (advent-nn's and advent-unfold's) to the
//! machine's widest vector extension, and the two kernels they share: the f32 `exp` and the
//! argmax over the channels of logits ([`argmax_channels`]). The crates compile for
//! baseline x86-64 (SSE2), so that one binary runs everywhere; a kernel written as a [`pulp::WithSimd`] struct whose `with_simd` is
//! `#[inline(always)]` and run through [`vectorized`] is compiled again for AVX2+FMA
//! (pulp's x86-v3) and AVX-512 (x86-v4), and the best one the machine has is picked at run
//! time. Plain Rust loops inside vectorise for that extension; closures handed to iterator
//! adapters may stay calls into baseline code, so kernels use `for` loops.
//!
//! [`pool`] builds a rayon pool whose threads run every kernel at one [`Level`]: the tests
//! compare the AVX2 and AVX-512 paths with the portable one through it. With the `emulate`
//! feature, which advent-unfold's tests turn on (so a workspace test run has it), there is
//! one more level for them, [`Level::Emulated512`] in [`levels_to_test`]:
//! AVX-512's 16 lanes in portable code, so that the lane-width logic of kernels written with
//! pulp's vector types (advent-unfold's products and reductions) runs at that width on
//! machines without AVX-512. The environment
//! variable `ADVENT_SIMD` (`portable`, `avx2` or `avx512`) holds the whole process to one
//! level, for benchmarks (`docs/BENCHMARKS.md`); a level the machine lacks is refused with
//! a message on first use and the best one is used. It steers our kernels only: gemm's
//! products pick their kernels themselves. advent-nn's kernels keep
//! the order of every float operation the same at every level (no reassociation; `mul_add`
//! is fused at every level, in hardware or by libm), so their results agree bit for bit;
//! advent-unfold's reductions over pulp's vectors sum lane by lane, so theirs agree to rounding.

use std::cell::Cell;

pub use pulp::{Simd, WithSimd};

/// The vector extensions a kernel can run with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Level {
    /// Baseline code, no extension (what any x86-64 or other machine runs).
    Portable,
    /// AVX2 and FMA (pulp's x86-v3).
    Avx2,
    /// AVX-512 F/BW/CD/DQ/VL (pulp's x86-v4).
    Avx512,
    /// AVX-512's vector width on any machine: baseline code with pulp's emulated 512-bit
    /// vectors (`pulp::Scalar512b`, 16 f32 lanes held as arrays), slow. For tests only, and
    /// only with this crate's `emulate` feature: it runs the kernels' lane-width logic (register
    /// blocks, partial vectors, reductions over pulp's vector types) at AVX-512's 16 lanes on a
    /// machine without AVX-512. Never picked by the dispatch nor listed by [`available`];
    /// [`levels_to_test`] lists it.
    Emulated512,
}

impl Level {
    /// Its name, as `ADVENT_SIMD` spells it: `portable`, `avx2`, `avx512` (and `emulated512`,
    /// which `ADVENT_SIMD` does not take).
    pub fn name(self) -> &'static str {
        match self {
            Level::Portable => "portable",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
            Level::Emulated512 => "emulated512",
        }
    }
}

/// The levels of real vector extensions, narrowest first: what a machine may run and
/// `ADVENT_SIMD` may name ([`Level::Emulated512`] is neither).
const MACHINE_LEVELS: [Level; 3] = [Level::Portable, Level::Avx2, Level::Avx512];

thread_local! {
    /// The level this thread's kernels are held to ([`pool`]); none: the best there is.
    static FORCED: Cell<Option<Level>> = const { Cell::new(None) };
}

/// The level `ADVENT_SIMD` asks for, read once; `None` when unset (or unusable, said once).
fn from_env() -> Option<Level> {
    static LEVEL: std::sync::OnceLock<Option<Level>> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        let v = std::env::var("ADVENT_SIMD").ok()?;
        let asked = v.to_ascii_lowercase();
        let named = MACHINE_LEVELS.into_iter().find(|l| l.name() == asked);
        let Some(level) = named else {
            eprintln!("ADVENT_SIMD={v}: not one of portable, avx2, avx512; using the best level");
            return None;
        };
        if arch(level).is_none() {
            eprintln!("ADVENT_SIMD={v}: this machine has no {level:?}; using the best level");
            return None;
        }
        Some(level)
    })
}

/// The level forced on this thread ([`pool`]), else by `ADVENT_SIMD`.
fn forced() -> Option<Level> {
    FORCED.with(Cell::get).or_else(from_env)
}

/// pulp's dispatch for a level, or `None` where the machine lacks it (and for the emulated
/// level, which is no `pulp::Arch`).
fn arch(level: Level) -> Option<pulp::Arch> {
    match level {
        Level::Portable => Some(pulp::Arch::Scalar),
        Level::Emulated512 => None,
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        Level::Avx2 => pulp::x86::V3::try_new().map(pulp::Arch::V3),
        #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
        Level::Avx512 => pulp::x86::V4::try_new().map(pulp::Arch::V4),
        #[cfg(not(any(target_arch = "x86", target_arch = "x86_64")))]
        _ => None,
    }
}

/// The levels this machine can run, portable first.
pub fn available() -> Vec<Level> {
    MACHINE_LEVELS.into_iter().filter(|&l| arch(l).is_some()).collect()
}

/// The levels a test should run its kernels at: [`available`], then [`Level::Emulated512`]
/// where the `emulate` feature is on.
pub fn levels_to_test() -> Vec<Level> {
    let mut levels = available();
    if cfg!(feature = "emulate") {
        levels.push(Level::Emulated512);
    }
    levels
}

/// Whether [`pool`] can hold threads to `level` here.
fn runs_here(level: Level) -> bool {
    arch(level).is_some() || (cfg!(feature = "emulate") && level == Level::Emulated512)
}

/// The level kernels run at on this thread: the forced one, else the best available. Off
/// x86 the unforced dispatch is pulp's own pick for the machine (NEON on aarch64), which has
/// no [`Level`]: this says `Portable` there, [`current_name`] says `native`.
pub fn current() -> Level {
    forced().unwrap_or_else(|| *available().last().unwrap_or(&Level::Portable))
}

/// What kernels run at on this thread, for reports: [`Level::name`] of [`current`], except
/// `native` for pulp's own pick off x86 when nothing is forced.
pub fn current_name() -> &'static str {
    match forced() {
        None if !cfg!(any(target_arch = "x86", target_arch = "x86_64")) => "native",
        _ => current().name(),
    }
}

/// Why [`pool`] failed.
#[derive(Debug, thiserror::Error)]
pub enum PoolError {
    /// The machine lacks the level asked for.
    #[error("this machine has no {0:?}")]
    Unavailable(Level),
    /// rayon could not build the pool.
    #[error("a rayon pool at {0:?}: {1}")]
    Build(Level, rayon::ThreadPoolBuildError),
}

/// A rayon pool of `threads` threads on which every kernel runs at `level` (its worker
/// threads hold it; run work there with `ThreadPool::install`). An error if the machine
/// lacks the level (or, for [`Level::Emulated512`], if the `emulate` feature is off).
pub fn pool(level: Level, threads: usize) -> Result<rayon::ThreadPool, PoolError> {
    if !runs_here(level) {
        return Err(PoolError::Unavailable(level));
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .start_handler(move |_| FORCED.with(|f| f.set(Some(level))))
        .build()
        .map_err(|e| PoolError::Build(level, e))
}

/// Runs a kernel compiled for the current [`Level`] of this thread.
#[inline(always)]
pub fn vectorized<K: WithSimd>(kernel: K) -> K::Output {
    match forced() {
        #[cfg(feature = "emulate")]
        Some(Level::Emulated512) => kernel.with_simd(pulp::Scalar512b),
        level => match level.and_then(arch) {
            Some(arch) => arch.dispatch(kernel),
            None => pulp::Arch::new().dispatch(kernel),
        },
    }
}

/// `exp` in f32 without a libm call, so that loops over it vectorise: `2^n · p(r)` with
/// `n = round(x · log2 e)`, `r = x − n ln 2` in two parts (Cody–Waite) and a degree-7
/// polynomial `p` (the Cephes `expf` coefficients, the last rounded to f32's 0.5; within
/// about 1 ulp of `f32::exp` over the normal range). For the softmaxes' `x − max`: arguments
/// up to 88 (above that the result is meaningless: no caller passes a positive one);
/// arguments below −87.33 give about 1.2e-38 instead of a subnormal or 0 (the softmax terms
/// it feeds are then negligible against the max term, which is 1); NaN stays NaN. The
/// steps are fused multiply-adds (`mul_add`): one instruction each inside the kernels, which
/// are compiled with FMA, but a libm call each where the caller is not (baseline x86-64), so
/// call it from a [`vectorized`] kernel only. (Rust does not fuse separate multiplies and
/// adds; what fusing them gained is in docs/BENCHMARKS.md.)
///
/// The clamp is written `if x < −87.33 { −87.33 } else { x }`, which x86 computes as one
/// `max` that returns `x` when it is NaN; the NaN then passes through every step to the
/// polynomial's value, and NaN times whatever scale its bits give is NaN, so no separate
/// check is needed.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    exp_f32_in_range(if x < -87.33 { -87.33 } else { x })
}

/// [`exp_f32`] for arguments known to lie in [−87.33, 88] (not NaN): no clamp. Outside that
/// range the result is meaningless. The same vectorisation rule applies.
#[inline(always)]
pub fn exp_f32_in_range(x: f32) -> f32 {
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // `t = x log2 e + 1.5 · 2^23 + 127` rounds to an integer: `t − SHIFT` is `n`, and the
    // low mantissa bits of `t` hold `n + 127`, 2^n's exponent bits (no float-to-int
    // conversion, which would not vectorise).
    let t = x.mul_add(std::f32::consts::LOG2_E, EXP_SHIFT);
    let n = t - EXP_SHIFT;
    let r = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, x));
    let p = 1.987_569_1e-4_f32;
    let p = p.mul_add(r, 1.398_199_9e-3);
    let p = p.mul_add(r, 8.333_452e-3);
    let p = p.mul_add(r, 4.166_579_6e-2);
    let p = p.mul_add(r, 1.666_666_5e-1);
    let p = p.mul_add(r, 5e-1);
    let y = p.mul_add(r * r, r) + 1.0;
    // Shifting `n + 127` into the exponent field drops the bits above it (those of
    // 1.5 · 2^23), leaving exactly 2^n for n ∈ [−126, 127].
    y * f32::from_bits(t.to_bits() << 23)
}

/// 1.5 · 2^23 + 127: adding it rounds to an integer held, plus 127, in the low mantissa bits.
const EXP_SHIFT: f32 = 12_583_039.0;

/// Positions per task of [`argmax_channels`]: its running maxima and indices, two buffers of
/// each (16 kB in f32), stay in L1 while the channels stream past.
const ARGMAX_BLOCK: usize = 1024;

/// The channel of the largest value at every position of `b` images of `c` channels,
/// channel-major: image `i`'s channel `ch` is `x[(i·c + ch)·p ..][..p]` with `p = out.len() / b`,
/// and `out[i·p + q]` gets the first channel with the largest value at position `q`. Ties go
/// to the lower channel and a NaN never replaces the running maximum (so a NaN in channel 0
/// keeps index 0): candle's `argmax` semantics, in one pass over the logits where candle's
/// strided reduction over the channel dimension makes a gather per value. Blocks of
/// [`ARGMAX_BLOCK`] positions run in parallel on rayon's pool, each a [`vectorized`] kernel.
///
/// # Panics
/// If `b` or `c` is 0, `out.len()` is not a multiple of `b`, or `x.len() != c · out.len()`.
pub fn argmax_channels<T: Copy + PartialOrd + Send + Sync>(x: &[T], b: usize, c: usize, out: &mut [u32]) {
    use rayon::prelude::*;
    assert!(
        b > 0 && c > 0 && out.len().is_multiple_of(b),
        "argmax_channels: {b} images of {c} channels, {} outputs",
        out.len()
    );
    assert_eq!(
        x.len(),
        c * out.len(),
        "argmax_channels: {} values for {} positions of {c} channels",
        x.len(),
        out.len()
    );
    let p = out.len() / b;
    if p == 0 {
        return;
    }
    out.par_chunks_mut(p).enumerate().for_each(|(img, o)| {
        let image = &x[img * c * p..(img + 1) * c * p];
        o.par_chunks_mut(ARGMAX_BLOCK).enumerate().for_each(|(k, out)| {
            vectorized(ArgmaxBlock { x: image, c, p, start: k * ARGMAX_BLOCK, out });
        });
    });
}

/// One block of [`argmax_channels`]: positions `start..start + out.len()` of one image.
struct ArgmaxBlock<'a, T> {
    x: &'a [T],
    c: usize,
    p: usize,
    start: usize,
    out: &'a mut [u32],
}

impl<T: Copy + PartialOrd> WithSimd for ArgmaxBlock<'_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        let Self { x, c, p, start, out } = self;
        let n = out.len();
        // The running maxima and their indices in two buffers each, read from one and
        // written to the other: a select of a buffer into itself became an AVX2 masked
        // store, which AMD cores run slowly.
        let (mut best, mut best_next) = (x[start..start + n].to_vec(), x[start..start + n].to_vec());
        let (mut idx, mut next) = (vec![0u32; n], vec![0u32; n]);
        for ch in 1..c {
            let row = &x[ch * p + start..ch * p + start + n];
            let ch = ch as u32;
            // Selects, not branches, so that the loop vectorises.
            let outs = best_next.iter_mut().zip(next.iter_mut());
            for (((bo, o), &b), (&i, &v)) in outs.zip(&best).zip(idx.iter().zip(row)) {
                let gt = b < v;
                *o = if gt { ch } else { i };
                *bo = if gt { v } else { b };
            }
            std::mem::swap(&mut best, &mut best_next);
            std::mem::swap(&mut idx, &mut next);
        }
        out.copy_from_slice(&idx);
    }
}

#[cfg(test)]
mod tests {
    use super::{
        argmax_channels, current, current_name, exp_f32, exp_f32_in_range, levels_to_test, pool, Level, PoolError,
    };

    /// The first index of the largest value per position, by a plain loop over the positions.
    fn by_hand(x: &[f32], b: usize, c: usize, p: usize) -> Vec<u32> {
        let mut out = Vec::with_capacity(b * p);
        for img in 0..b {
            for q in 0..p {
                let (mut best, mut at) = (x[img * c * p + q], 0);
                for ch in 1..c {
                    let v = x[(img * c + ch) * p + q];
                    if best < v {
                        (best, at) = (v, ch as u32);
                    }
                }
                out.push(at);
            }
        }
        out
    }

    /// Against the plain loop, at every level, on sizes around a block (so that the last block
    /// is partial), with ties, a NaN in channel 0 and one later, and one channel; and in f64.
    #[test]
    fn argmax_channels_matches_a_plain_loop() {
        for (b, c, p) in [(1, 1, 5), (2, 23, 2048 + 37), (3, 4, 1), (1, 5, 4096)] {
            let mut x: Vec<f32> = (0..b * c * p).map(|i| ((i * 7919 % 1013) as f32 / 97.0).floor()).collect();
            if p > 10 {
                x[3] = f32::NAN;
                x[p + 5] = f32::NAN;
            }
            let want = by_hand(&x, b, c, p);
            for &level in &levels_to_test() {
                let mut got = vec![u32::MAX; b * p];
                pool(level, 2).expect("a pool").install(|| argmax_channels(&x, b, c, &mut got));
                assert_eq!(got, want, "{level:?}: {b} × {c} × {p}");
            }
            let x64: Vec<f64> = x.iter().map(|&v| v as f64).collect();
            let mut got = vec![u32::MAX; b * p];
            argmax_channels(&x64, b, c, &mut got);
            assert_eq!(got, want, "f64: {b} × {c} × {p}");
        }
    }

    /// A pool's threads run at its level; the portable path is always there; a level the
    /// machine lacks is refused, and the emulated one without the `emulate` feature.
    #[test]
    fn a_pool_runs_at_its_level() {
        let levels = levels_to_test();
        assert_eq!(levels[0], Level::Portable);
        assert_eq!(levels.contains(&Level::Emulated512), cfg!(feature = "emulate"));
        for &level in &levels {
            let pool = pool(level, 1).expect("a pool");
            assert_eq!(pool.install(current), level);
            assert_eq!(pool.install(current_name), level.name());
        }
        for level in [Level::Avx2, Level::Avx512, Level::Emulated512] {
            if !levels.contains(&level) {
                assert!(matches!(pool(level, 1), Err(PoolError::Unavailable(l)) if l == level));
            }
        }
    }

    /// The f32 lanes of the vectors a kernel gets.
    struct Lanes;

    impl super::WithSimd for Lanes {
        type Output = usize;
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) -> usize {
            S::F32_LANES
        }
    }

    /// Each level's kernels get vectors of its width: 1 lane portable, 8 with AVX2, 16 with
    /// AVX-512 and emulated.
    #[test]
    fn a_kernel_gets_its_levels_lanes() {
        for &level in &levels_to_test() {
            let want = match level {
                Level::Portable => 1,
                Level::Avx2 => 8,
                Level::Avx512 | Level::Emulated512 => 16,
            };
            assert_eq!(pool(level, 1).expect("a pool").install(|| super::vectorized(Lanes)), want, "{level:?}");
        }
    }

    /// [`exp_f32`] and [`exp_f32_in_range`] over a slice, as the kernels call them: inside a
    /// [`super::vectorized`] kernel, so compiled for the level it runs at.
    struct ExpMap<'a> {
        x: &'a [f32],
        out: [&'a mut [f32]; 2],
    }

    impl super::WithSimd for ExpMap<'_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) {
            let [a, b] = self.out;
            for ((a, b), &x) in a.iter_mut().zip(b.iter_mut()).zip(self.x) {
                (*a, *b) = (exp_f32(x), exp_f32_in_range(x));
            }
        }
    }

    /// The f32 `exp` against `f64::exp` over the softmax range and beyond, called plainly and
    /// from a vectorised kernel at every level of [`levels_to_test`]: within 3e-7 relative, 1 at 0,
    /// NaN (of either sign) stays NaN, and −∞ and −1000 give the clamp's value.
    #[test]
    fn exp_f32_accuracy() {
        let mut x: Vec<f32> = (0..=200_000).map(|i| (-87.0 + 175.0 * i as f64 / 200_000.0) as f32).collect();
        let special = [0.0, -0.0, -1000.0, f32::NEG_INFINITY, f32::NAN, -f32::NAN, -87.33];
        x.extend(special);
        let plain: Vec<[f32; 2]> = x.iter().map(|&v| [exp_f32(v), exp_f32_in_range(v)]).collect();
        let mut runs = vec![("plain".to_string(), plain)];
        for &level in &levels_to_test() {
            let (mut a, mut b) = (vec![0f32; x.len()], vec![0f32; x.len()]);
            pool(level, 1).expect("a pool").install(|| super::vectorized(ExpMap { x: &x, out: [&mut a, &mut b] }));
            runs.push((format!("{level:?}"), a.into_iter().zip(b).map(|(a, b)| [a, b]).collect()));
        }
        let grid = x.len() - special.len();
        for (how, got) in &runs {
            let mut worst = [0f64; 2];
            for (&v, g) in x[..grid].iter().zip(got) {
                let want = (v as f64).exp();
                for (w, &g) in worst.iter_mut().zip(g) {
                    *w = w.max((g as f64 - want).abs() / want);
                }
            }
            assert!(worst[0] < 3e-7 && worst[1] < 3e-7, "{how}: relative errors {worst:?}");
            let e = |v: f32| got[grid + special.iter().position(|s| s.to_bits() == v.to_bits()).expect("special")][0];
            assert_eq!(e(0.0), 1.0, "{how}");
            assert_eq!(e(-0.0), 1.0, "{how}");
            assert!(e(f32::NAN).is_nan() && e(-f32::NAN).is_nan(), "{how}: NaN");
            assert!(e(-1000.0) < 2e-38 && e(-1000.0) > 0.0, "{how}: {}", e(-1000.0));
            assert_eq!(e(f32::NEG_INFINITY), e(-87.33), "{how}");
            assert_eq!(e(-1000.0), e(-87.33), "{how}");
        }
    }
}
