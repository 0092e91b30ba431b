//! The SIMD toolbox of the CPU kernels: [`Real`], the float types (f32, f64) with the
//! vector routines each kernel calls (`exp`, reductions, the attention's product) and the
//! f32 reductions written with pulp's SIMD types. The f32 `exp` without a libm call
//! ([`exp_f32`]) and the run-time dispatch ([`vectorized`], which honours a level forced by
//! `advent_simd::pool`) are the `advent-simd` crate's, shared with advent-nn's kernels. It knows nothing of the
//! kernels above it; only the product of [`super::mm`] sits below it.
//!
//! The rules every kernel of [`crate::cpu`] follows. Every per-tile (or per-block) loop runs
//! under pulp's run-time dispatch ([`vectorized`]), so that it is compiled for AVX-512 or
//! AVX2 where the machine has them. The elementwise loops vectorise as plain Rust; the
//! reductions (sums over a tile's pixels against a 0/1 float mask) are written with pulp's
//! SIMD types ([`Real::vdot`]), because LLVM left the plain versions scalar (an in-order
//! float sum; a select on `bool`s or on a float compare became a branch per element: measured
//! in `perf annotate`). The kernels use plain `for` loops: a closure handed to an iterator
//! adapter (`.map(..).collect()`) is compiled as a function of its own, without the vector
//! extension (measured: SSE2 code in the middle of the AVX-512 kernel). No loop updates a
//! slice's element under a condition: LLVM makes `if v > m { m = v }` an AVX2 masked store,
//! which AMD cores run slowly, so running maxima use [`Real::max_`]. f64, which only the
//! tests use, keeps plain loops.

use candle_core::WithDType;
use pulp::Simd;

pub(crate) use advent_simd::{exp_f32, exp_f32_in_range, vectorized};

use super::mm::{lin_comb_f32, lin_comb_plain, Strided};

/// The float element types of the kernels.
pub(crate) trait Real: WithDType {
    const NEG_INFINITY: Self;
    /// `exp`: [`exp_f32`] in f32, to be called from a [`vectorized`] kernel only.
    /// (Arguments up to 88: the softmaxes' `x − max`.)
    fn exp_(self) -> Self;
    /// `exp` of an argument known to lie in [−87.33, 88] (not NaN): [`exp_f32_in_range`] in f32,
    /// under the same rule.
    fn exp_in_range(self) -> Self;
    /// The larger of two, the other where one is NaN (`f32::max`). In the kernels' running
    /// maxima this compiles to a vector max, where `if v > m { m = v }` became AVX2 masked
    /// stores, which AMD cores run slowly.
    fn max_(self, other: Self) -> Self;
    /// Of two slices, the one in this type (for data the kernels keep in both, as the mask).
    fn pick<'a>(f32s: &'a [f32], f64s: &'a [f64]) -> &'a [Self];
    /// `Σ a_i b_i`, `Σ a_i` and `max a_i` (−∞ when empty) with the vector registers of `simd`.
    fn vdot<S: pulp::Simd>(simd: S, a: &[Self], b: &[Self]) -> Self;
    fn vsum<S: pulp::Simd>(simd: S, a: &[Self]) -> Self;
    fn vmax<S: pulp::Simd>(simd: S, a: &[Self]) -> Self;
    /// The product `out = lhs · rhs` of [`super::mm`] with the vector registers of `simd`.
    fn lin_comb<S: pulp::Simd>(
        simd: S,
        shape: (usize, usize, usize),
        lhs: Strided<'_, Self>,
        rhs: &[Self],
        out: &mut [Self],
        scale: Self,
        accumulate: bool,
    );
}

impl Real for f32 {
    const NEG_INFINITY: Self = f32::NEG_INFINITY;
    #[inline(always)]
    fn max_(self, other: Self) -> Self {
        f32::max(self, other)
    }
    #[inline(always)]
    fn exp_(self) -> Self {
        exp_f32(self)
    }
    #[inline(always)]
    fn exp_in_range(self) -> Self {
        exp_f32_in_range(self)
    }
    fn pick<'a>(f32s: &'a [f32], _: &'a [f64]) -> &'a [Self] {
        f32s
    }
    #[inline(always)]
    fn vdot<S: pulp::Simd>(simd: S, a: &[Self], b: &[Self]) -> Self {
        dot_f32(simd, a, b)
    }
    #[inline(always)]
    fn vsum<S: pulp::Simd>(simd: S, a: &[Self]) -> Self {
        sum_f32(simd, a)
    }
    #[inline(always)]
    fn vmax<S: pulp::Simd>(simd: S, a: &[Self]) -> Self {
        max_f32(simd, a)
    }
    #[inline(always)]
    fn lin_comb<S: pulp::Simd>(
        simd: S,
        shape: (usize, usize, usize),
        lhs: Strided<'_, Self>,
        rhs: &[Self],
        out: &mut [Self],
        scale: Self,
        accumulate: bool,
    ) {
        lin_comb_f32(simd, shape, lhs, rhs, out, scale, accumulate);
    }
}

impl Real for f64 {
    const NEG_INFINITY: Self = f64::NEG_INFINITY;
    #[inline(always)]
    fn max_(self, other: Self) -> Self {
        f64::max(self, other)
    }
    #[inline(always)]
    fn exp_(self) -> Self {
        self.exp()
    }
    #[inline(always)]
    fn exp_in_range(self) -> Self {
        self.exp()
    }
    fn pick<'a>(_: &'a [f32], f64s: &'a [f64]) -> &'a [Self] {
        f64s
    }
    fn vdot<S: pulp::Simd>(_: S, a: &[Self], b: &[Self]) -> Self {
        a.iter().zip(b).fold(0.0, |s, (x, y)| s + x * y)
    }
    fn vsum<S: pulp::Simd>(_: S, a: &[Self]) -> Self {
        a.iter().sum()
    }
    fn vmax<S: pulp::Simd>(_: S, a: &[Self]) -> Self {
        a.iter().fold(f64::NEG_INFINITY, |m, &x| if x > m { x } else { m })
    }
    #[inline(always)]
    fn lin_comb<S: pulp::Simd>(
        _: S,
        shape: (usize, usize, usize),
        lhs: Strided<'_, Self>,
        rhs: &[Self],
        out: &mut [Self],
        scale: Self,
        accumulate: bool,
    ) {
        lin_comb_plain(shape, lhs, rhs, out, scale, accumulate);
    }
}

/// `Σ_i a_i b_i` over the common length, in f32 with the vector registers of `simd` (two
/// accumulators). The same reduction written with running-sum arrays was left scalar by
/// LLVM, with a compare and a branch per element when it selected.
#[inline(always)]
pub(crate) fn dot_f32<S: Simd>(simd: S, a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let ((ah, at), (bh, bt)) = (S::as_simd_f32s(&a[..n]), S::as_simd_f32s(&b[..n]));
    let (mut s0, mut s1) = (simd.splat_f32s(0.0), simd.splat_f32s(0.0));
    for (x, y) in ah.chunks_exact(2).zip(bh.chunks_exact(2)) {
        s0 = simd.mul_add_f32s(x[0], y[0], s0);
        s1 = simd.mul_add_f32s(x[1], y[1], s1);
    }
    if ah.len() % 2 == 1 {
        s0 = simd.mul_add_f32s(ah[ah.len() - 1], bh[bh.len() - 1], s0);
    }
    let mut s = simd.reduce_sum_f32s(simd.add_f32s(s0, s1));
    for (&x, &y) in at.iter().zip(bt) {
        s += x * y;
    }
    s
}

/// `Σ_i a_i`, in f32 with the vector registers of `simd`.
#[inline(always)]
pub(crate) fn sum_f32<S: Simd>(simd: S, a: &[f32]) -> f32 {
    let (ah, at) = S::as_simd_f32s(a);
    let (mut s0, mut s1) = (simd.splat_f32s(0.0), simd.splat_f32s(0.0));
    for x in ah.chunks_exact(2) {
        s0 = simd.add_f32s(x[0], s0);
        s1 = simd.add_f32s(x[1], s1);
    }
    if ah.len() % 2 == 1 {
        s0 = simd.add_f32s(ah[ah.len() - 1], s0);
    }
    let mut s = simd.reduce_sum_f32s(simd.add_f32s(s0, s1));
    for &x in at {
        s += x;
    }
    s
}

/// `max_i a_i` (−∞ for an empty slice), in f32 with the vector registers of `simd`.
#[inline(always)]
pub(crate) fn max_f32<S: Simd>(simd: S, a: &[f32]) -> f32 {
    let (ah, at) = S::as_simd_f32s(a);
    let mut m = simd.splat_f32s(f32::NEG_INFINITY);
    for &x in ah {
        m = simd.max_f32s(m, x);
    }
    let mut out = simd.reduce_max_f32s(m);
    for &x in at {
        if x > out {
            out = x;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    /// The f32 reductions against f64 loops, at every level of `advent_simd::levels_to_test`,
    /// for lengths with and without a partial vector, with an odd and an even number of whole
    /// vectors (the dot product and the sum keep two accumulators), and on empty input.
    #[test]
    fn reductions() {
        struct Run<'a>(&'a [f32], &'a [f32]);
        impl pulp::WithSimd for Run<'_> {
            type Output = (f32, f32, f32);
            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, simd: S) -> (f32, f32, f32) {
                (super::dot_f32(simd, self.0, self.1), super::sum_f32(simd, self.0), super::max_f32(simd, self.0))
            }
        }
        for level in advent_simd::levels_to_test() {
            let pool = advent_simd::pool(level, 1).expect("a pool");
            for n in [0, 1, 7, 15, 16, 17, 31, 32, 33, 48, 50, 129] {
                let a: Vec<f32> = (0..n).map(|i| ((i * 37 % 101) as f32 - 50.0) / 17.0).collect();
                let b: Vec<f32> = (0..n).map(|i| ((i * 53 % 97) as f32 - 48.0) / 13.0).collect();
                let (dot, sum, max) = pool.install(|| super::vectorized(Run(&a, &b)));
                let want_dot: f64 = a.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
                let want_sum: f64 = a.iter().map(|&x| x as f64).sum();
                let want_max = a.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
                let at = format!("{level:?}, n = {n}");
                assert!((dot as f64 - want_dot).abs() <= 1e-4 * (1.0 + want_dot.abs()), "dot, {at}");
                assert!((sum as f64 - want_sum).abs() <= 1e-4 * (1.0 + want_sum.abs()), "sum, {at}");
                assert_eq!(max, want_max, "max, {at}");
            }
        }
    }
}
