//! The one small matrix product of the InfoNCE attention blocks ([`super::nce`]): `out = L·R`
//! for a left operand read through strides (so that a transposed operand needs no copy of
//! its own) and a row-major right operand, single-threaded (the blocks themselves run in
//! parallel).
//!
//! The shapes are those of the attention: similarities `(128, n) = (128, C)·(C, n)` with
//! `C ≈ 23` and `n` the image's anchors (several hundred), products `(128, C) = (128, n)·(n, C)`
//! and key gradients `(C, n) = (C, 128)·(128, n)`. A general gemm spends much of such calls
//! on set-up (candle's matmul also zero-fills its output and dispatches per call); this
//! kernel packs the right operand into panels of two vectors of columns (three on AVX2 for
//! the products with C columns), zero-padded, and computes a few rows of a panel at a time
//! in registers with fused multiply-adds,
//! written with pulp's SIMD types: the same loops in plain Rust were unrolled by LLVM into
//! scalar code with the accumulators on the stack (measured: four times slower than candle's
//! matmul). It is `#[inline(always)]` so that it is compiled into the caller's
//! [`pulp::WithSimd`] kernel (AVX-512 or AVX2 where there is one); nothing in its loops is a
//! closure (`array::from_fn`'s was called out of line, measured).

use candle_core::WithDType;
use pulp::Simd;

/// Rows of a register block with AVX-512 (32 vector registers: 16 accumulators, two panel
/// vectors and a broadcast), and with narrower vectors (AVX2 has 16 registers: 12
/// accumulators, two panel vectors and a broadcast; 6 rows measured 4–12% faster than 4 on
/// the attention's shapes). The tests size their shapes by the largest.
const NR_WIDE: usize = 8;
const NR_NARROW: usize = 6;
/// Rows of a narrow block three vectors wide (12 accumulators), for a right operand of 17 to
/// 24 columns (the C ≈ 23 classes of the products with `E`), which two-vector panels pad to 32.
const NR_NARROW_3: usize = 4;

/// A matrix read in place: element `(i, k)` at `data[i·row + k·col]`, so that a transposed
/// operand is the same data with the strides swapped.
#[derive(Clone, Copy)]
pub(crate) struct Strided<'a, T> {
    pub data: &'a [T],
    pub row: usize,
    pub col: usize,
}

impl<'a, T> Strided<'a, T> {
    /// A row-major (·, `width`) matrix.
    pub(crate) fn rows(data: &'a [T], width: usize) -> Self {
        Self { data, row: width, col: 1 }
    }

    /// The transpose of a row-major (·, `width`) matrix.
    pub(crate) fn cols(data: &'a [T], width: usize) -> Self {
        Self { data, row: 1, col: width }
    }

    /// Whether every element `(i, k)`, `i < rows`, `k < inner`, lies in `data`.
    fn covers(&self, rows: usize, inner: usize) -> bool {
        rows == 0 || inner == 0 || (rows - 1) * self.row + (inner - 1) * self.col < self.data.len()
    }
}

/// `out[i·n + j] (+)= scale · Σ_k lhs(i, k) · rhs[k·n + j]` for `i < rows`, `j < n`,
/// `k < inner`: `rhs` is (inner, n) row-major, `out` (rows, n) row-major, overwritten, or
/// added to when `accumulate`. In f32 with the vector registers of `simd`: blocks of
/// [`NR_WIDE`] rows by two vectors of columns with 16-lane vectors; with narrower ones,
/// [`NR_NARROW`] rows by two vectors, or [`NR_NARROW_3`] by three where `n` fits three
/// vectors but not two; in registers, fused multiply-adds, the left operand's elements
/// broadcast from where they are. Whole blocks of a row-major or transposed left operand
/// run without bounds checks in the inner loop, which bounds checks made issue-bound
/// (docs/BENCHMARKS.md).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(crate) fn lin_comb_f32<S: Simd>(
    simd: S,
    shape: (usize, usize, usize),
    lhs: Strided<'_, f32>,
    rhs: &[f32],
    out: &mut [f32],
    scale: f32,
    accumulate: bool,
) {
    let n = shape.2;
    if S::F32_LANES >= 16 {
        lin_comb_nr::<S, NR_WIDE, 2>(simd, shape, lhs, rhs, out, scale, accumulate);
    } else if n > 2 * S::F32_LANES && n <= 3 * S::F32_LANES {
        lin_comb_nr::<S, NR_NARROW_3, 3>(simd, shape, lhs, rhs, out, scale, accumulate);
    } else {
        lin_comb_nr::<S, NR_NARROW, 2>(simd, shape, lhs, rhs, out, scale, accumulate);
    }
}

/// The first vector of `s` (zeros past its end when it is shorter). A full vector is a
/// plain load; pulp's partial load is an indirect call on AVX2 (it showed up at 3–4% of the
/// unfolding's samples), so it is kept for the last, short one.
#[inline(always)]
fn load<S: Simd>(simd: S, s: &[f32]) -> S::f32s {
    if s.len() >= S::F32_LANES {
        S::as_simd_f32s(s).0[0]
    } else {
        simd.partial_load_f32s(s)
    }
}

/// `v` into the first `min(len, lanes)` cells of `d`, as [`load`].
#[inline(always)]
fn store<S: Simd>(simd: S, d: &mut [f32], v: S::f32s) {
    if d.len() >= S::F32_LANES {
        S::as_mut_simd_f32s(d).0[0] = v;
    } else {
        simd.partial_store_f32s(d, v);
    }
}

/// [`lin_comb_f32`] with register blocks of `NR` rows by `PV` vectors of columns.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lin_comb_nr<S: Simd, const NR: usize, const PV: usize>(
    simd: S,
    (rows, inner, n): (usize, usize, usize),
    lhs: Strided<'_, f32>,
    rhs: &[f32],
    out: &mut [f32],
    scale: f32,
    accumulate: bool,
) {
    assert!(lhs.covers(rows, inner) && rhs.len() >= inner * n && out.len() >= rows * n, "lin_comb: operands too short");
    if rows == 0 || n == 0 {
        return;
    }
    let lanes = S::F32_LANES;
    let zero = simd.splat_f32s(0.0);
    let vscale = simd.splat_f32s(scale);
    let Strided { data: l, row: lr, col: lc } = lhs;
    // The right operand's panel of `PV` vectors of columns, zero past the last column.
    let mut panel = vec![[zero; PV]; inner];
    for j0 in (0..n).step_by(PV * lanes) {
        let w = (PV * lanes).min(n - j0);
        for (k, p) in panel.iter_mut().enumerate() {
            let src = &rhs[k * n + j0..k * n + j0 + w];
            for (v, pv) in p.iter_mut().enumerate() {
                *pv = if v * lanes < w { load(simd, &src[v * lanes..w.min((v + 1) * lanes)]) } else { zero };
            }
        }
        for i0 in (0..rows).step_by(NR) {
            let nr = NR.min(rows - i0);
            let acc = if nr == NR && lc == 1 {
                // A loop, not `array::from_fn`: its closure was called out of line.
                let mut rows_of: [&[f32]; NR] = [&[]; NR];
                for (ii, r) in rows_of.iter_mut().enumerate() {
                    *r = &l[(i0 + ii) * lr..(i0 + ii) * lr + inner];
                }
                block_rows(simd, &panel, rows_of)
            } else if nr == NR && lr == 1 && inner > 0 {
                block_cols::<S, NR, PV>(simd, &panel, &l[i0..], lc)
            } else {
                block_any::<S, NR, PV>(simd, &panel, lhs, i0, nr)
            };
            store_block(simd, acc, nr, out, i0, Out { n, j0, w, scale: vscale, accumulate });
        }
    }
}

/// Where a register block goes: columns `j0..j0 + w` of the (·, `n`) output, scaled, and
/// added to what is there when `accumulate`.
#[derive(Clone, Copy)]
struct Out<V> {
    n: usize,
    j0: usize,
    w: usize,
    scale: V,
    accumulate: bool,
}

/// The first `nr` rows of a register block into rows `i0..` of `out`. The loops run to the
/// constants `NR` and `PV` and test the row and the column inside, so that LLVM unrolls them
/// and stores the accumulators straight from their registers (a loop to `nr` made it spill
/// them all to the stack first).
#[inline(always)]
fn store_block<S: Simd, const NR: usize, const PV: usize>(
    simd: S,
    acc: [[S::f32s; PV]; NR],
    nr: usize,
    out: &mut [f32],
    i0: usize,
    Out { n, j0, w, scale, accumulate }: Out<S::f32s>,
) {
    let lanes = S::F32_LANES;
    for (ii, a) in acc.iter().enumerate() {
        if ii >= nr {
            break;
        }
        let at = (i0 + ii) * n + j0;
        for (v, &x) in a.iter().enumerate() {
            let lo = v * lanes;
            if lo < w {
                let d = &mut out[at + lo..at + w.min(lo + lanes)];
                let y = if accumulate { simd.mul_add_f32s(x, scale, load(simd, d)) } else { simd.mul_f32s(x, scale) };
                store(simd, d, y);
            }
        }
    }
}

/// A register block of `NR` rows of a row-major left operand, `rows[ii]` the `inner`
/// elements of row `ii`, against the packed panel.
#[inline(always)]
fn block_rows<S: Simd, const NR: usize, const PV: usize>(
    simd: S,
    panel: &[[S::f32s; PV]],
    rows: [&[f32]; NR],
) -> [[S::f32s; PV]; NR] {
    let zero = simd.splat_f32s(0.0);
    let mut acc = [[zero; PV]; NR];
    let inner = panel.len();
    // Equal lengths, so that the indexing below needs no checks.
    let mut rows = rows;
    for r in rows.iter_mut() {
        *r = &r[..inner];
    }
    for (k, p) in panel.iter().enumerate() {
        for (a, r) in acc.iter_mut().zip(&rows) {
            let lv = simd.splat_f32s(r[k]);
            for (a, &p) in a.iter_mut().zip(p) {
                *a = simd.mul_add_f32s(lv, p, *a);
            }
        }
    }
    acc
}

/// A register block of `NR` rows of a transposed left operand: element `(ii, k)` at
/// `l[ii + k·lc]`, the block's `NR` elements of each `k` contiguous.
#[inline(always)]
fn block_cols<S: Simd, const NR: usize, const PV: usize>(
    simd: S,
    panel: &[[S::f32s; PV]],
    l: &[f32],
    lc: usize,
) -> [[S::f32s; PV]; NR] {
    let zero = simd.splat_f32s(0.0);
    let mut acc = [[zero; PV]; NR];
    for (k, p) in panel.iter().enumerate() {
        let col: &[f32; NR] = l[k * lc..k * lc + NR].try_into().expect("NR elements");
        for (a, &v) in acc.iter_mut().zip(col) {
            let lv = simd.splat_f32s(v);
            for (a, &p) in a.iter_mut().zip(p) {
                *a = simd.mul_add_f32s(lv, p, *a);
            }
        }
    }
    acc
}

/// A register block of the first `nr ≤ NR` rows from row `i0` of any left operand (partial
/// blocks and other strides), element by element.
#[inline(always)]
fn block_any<S: Simd, const NR: usize, const PV: usize>(
    simd: S,
    panel: &[[S::f32s; PV]],
    lhs: Strided<'_, f32>,
    i0: usize,
    nr: usize,
) -> [[S::f32s; PV]; NR] {
    let zero = simd.splat_f32s(0.0);
    let mut acc = [[zero; PV]; NR];
    for (k, p) in panel.iter().enumerate() {
        for (ii, a) in acc.iter_mut().enumerate().take(nr) {
            let lv = simd.splat_f32s(lhs.data[(i0 + ii) * lhs.row + k * lhs.col]);
            for (a, &p) in a.iter_mut().zip(p) {
                *a = simd.mul_add_f32s(lv, p, *a);
            }
        }
    }
    acc
}

/// [`lin_comb_f32`] for any float type, in plain loops (f64 is used by the tests only).
pub(crate) fn lin_comb_plain<T: WithDType>(
    (rows, inner, n): (usize, usize, usize),
    lhs: Strided<'_, T>,
    rhs: &[T],
    out: &mut [T],
    scale: T,
    accumulate: bool,
) {
    assert!(lhs.covers(rows, inner) && rhs.len() >= inner * n && out.len() >= rows * n, "lin_comb: operands too short");
    let mut acc = vec![T::zero(); n];
    for (i, o) in out.chunks_exact_mut(n.max(1)).take(rows).enumerate() {
        acc.fill(T::zero());
        for (k, r) in rhs.chunks_exact(n.max(1)).take(inner).enumerate() {
            let lv = lhs.data[i * lhs.row + k * lhs.col];
            for (a, &rv) in acc.iter_mut().zip(r) {
                *a += lv * rv;
            }
        }
        for (o, &a) in o.iter_mut().zip(&acc) {
            *o = if accumulate { *o + scale * a } else { scale * a };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{lin_comb_f32, lin_comb_nr, lin_comb_plain, Strided, NR_NARROW, NR_NARROW_3, NR_WIDE as NR};

    const NC: usize = 32;

    /// Which register blocks a [`Run`] uses: [`lin_comb_f32`]'s own choice for the level, or
    /// one configuration forced, so that every configuration (the AVX-512 one, 8 rows by two
    /// vectors, included) is checked at whatever level the machine runs.
    #[derive(Clone, Copy, Debug)]
    enum Blocks {
        Auto,
        Wide,
        Narrow,
        Narrow3,
    }

    struct Run<'a> {
        blocks: Blocks,
        shape: (usize, usize, usize),
        lhs: Strided<'a, f32>,
        rhs: &'a [f32],
        out: &'a mut [f32],
        scale: f32,
        acc: bool,
    }

    impl pulp::WithSimd for Run<'_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, simd: S) {
            let Self { blocks, shape, lhs, rhs, out, scale, acc } = self;
            match blocks {
                Blocks::Auto => lin_comb_f32(simd, shape, lhs, rhs, out, scale, acc),
                Blocks::Wide => lin_comb_nr::<S, NR, 2>(simd, shape, lhs, rhs, out, scale, acc),
                Blocks::Narrow => lin_comb_nr::<S, NR_NARROW, 2>(simd, shape, lhs, rhs, out, scale, acc),
                Blocks::Narrow3 => lin_comb_nr::<S, NR_NARROW_3, 3>(simd, shape, lhs, rhs, out, scale, acc),
            }
        }
    }

    /// Against a plain triple loop in f64, on shapes with and without partial blocks, with an
    /// operand read transposed, a scale, and accumulation into the output; f32 (the SIMD
    /// kernel, at every level of `advent_simd::levels_to_test`, AVX-512's 16 lanes emulated
    /// among them, and with every block configuration) and f64 (the plain loops).
    #[test]
    fn matches_the_definition() {
        let pools: Vec<_> =
            advent_simd::levels_to_test().into_iter().map(|l| (l, advent_simd::pool(l, 1).expect("a pool"))).collect();
        for (rows, inner, n) in [
            (1, 1, 1),
            (NR, 3, NC),
            (NR + 1, 23, NC + 7),
            (9, 40, 3),
            (130, 23, 70),
            (3, 0, 5),
            (23, 17, 16),
            (2 * NR, 5, 3),
            // 17 to 24 columns: the narrow kernel's three-vector panels.
            (130, 50, 23),
            (7, 9, 17),
            (5, 3, 24),
            (3, 1000, 23),
        ] {
            let lhs: Vec<f64> = (0..rows * inner).map(|i| ((i * 37 % 101) as f64 - 50.0) / 17.0).collect();
            let rhs: Vec<f64> = (0..inner * n).map(|i| ((i * 53 % 97) as f64 - 48.0) / 13.0).collect();
            let prior: Vec<f64> = (0..rows * n).map(|i| ((i * 29 % 89) as f64 - 44.0) / 11.0).collect();
            // lhs stored transposed, (inner, rows).
            let lt: Vec<f64> = (0..inner * rows).map(|t| lhs[(t % rows) * inner + t / rows]).collect();
            let want = |i: usize, j: usize, acc: bool| {
                let v: f64 = (0..inner).map(|k| lhs[i * inner + k] * rhs[k * n + j]).sum();
                2.0 * v + if acc { prior[i * n + j] } else { 0.0 }
            };
            for acc in [false, true] {
                let mut got = prior.clone();
                lin_comb_plain((rows, inner, n), Strided::cols(&lt, rows), &rhs, &mut got, 2.0, acc);
                // f32, the left operand read row-major and transposed.
                let to32 = |v: &[f64]| -> Vec<f32> { v.iter().map(|&x| x as f32).collect() };
                let (l32, lt32, r32) = (to32(&lhs), to32(&lt), to32(&rhs));
                let mut runs = Vec::new();
                for (level, pool) in &pools {
                    for blocks in [Blocks::Auto, Blocks::Wide, Blocks::Narrow, Blocks::Narrow3] {
                        for (how, l) in [("rows", Strided::rows(&l32, inner)), ("cols", Strided::cols(&lt32, rows))] {
                            let mut got = to32(&prior);
                            let run = Run {
                                blocks,
                                shape: (rows, inner, n),
                                lhs: l,
                                rhs: &r32,
                                out: &mut got,
                                scale: 2.0,
                                acc,
                            };
                            pool.install(|| advent_simd::vectorized(run));
                            runs.push((format!("{level:?} {blocks:?} {how}"), got));
                        }
                    }
                }
                for i in 0..rows {
                    for j in 0..n {
                        let w = want(i, j, acc);
                        let g = got[i * n + j];
                        assert!(
                            (g - w).abs() <= 1e-12 * (1.0 + w.abs()),
                            "f64 ({rows},{inner},{n}) {acc} at ({i},{j})"
                        );
                        for (how, got32) in &runs {
                            let g32 = got32[i * n + j];
                            assert!(
                                (g32 as f64 - w).abs() <= 1e-4 * (1.0 + w.abs()),
                                "f32 {how} ({rows},{inner},{n}) {acc} at ({i},{j}): {g32} against {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
