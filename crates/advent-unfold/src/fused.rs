//! The fused CPU kernel of the Bhattacharyya gradient `G_BD` (SPEC §3.1) and its analytic
//! vector-Jacobian product, as candle custom ops: [`bd_grad_fused`] computes `G_BD` in two
//! passes over each image (softmax and the class sums `P_X`, then the per-pixel update),
//! where the composition of candle ops of [`crate::bd::bd_grad_portable`] makes a dozen
//! full-size passes, and its backward is one more kernel of three passes. The unfolding's
//! one op (`crate::whole`) calls the same kernels for the step `x − σ G_BD(x)` of each
//! layer and its vector-Jacobian product (`bd_forward`, `bd_backward`). Every per-tile loop
//! runs under pulp's run-time dispatch (`vectorized`), so that it is compiled for AVX-512
//! or AVX2 where the machine has them: `G_BD`'s forward and backward took 28% less CPU time
//! for it on this AVX-512 machine.
//!
//! The kernels run only for CPU tensors in f32 or f64; [`crate::bd_grad`] sends every other
//! device to the portable composition (the "portability rule"), and the tests check both
//! against each other, against finite differences and against candle's autograd.
//!
//! Layout: every image is split into tiles of [`TILE`] consecutive pixels, each holding its
//! slice of all C channel rows; rayon runs over the tiles of all images at once. Class sums
//! are reduced per tile in f64 and then over the tiles of an image in a fixed order, so
//! results do not depend on the thread count. The per-image scalars (`P_X`, `BC`, `g`, and
//! in the backward `h` and `k`) are computed in f64, the per-pixel work in the logits' dtype.
//!
//! The VJP (upstream gradient `u`, per image, `m_p` the valid mask, `N = Σ m_p`,
//! `r_p = Σ_c s_pc g_c`, `G_pc = m_p s_pc (g_c − r_p)`):
//! - `w_p = Σ_c u_pc s_pc`; through `s` with `g` held fixed, `v_pc = m_p (u_pc (g_c − r_p) − g_c w_p)`;
//! - through `g`: `h_c = ∂L/∂g_c = Σ_p m_p s_pc (u_pc − w_p)`;
//! - `g_c = −sqrt(Q_c) / (2 BC sqrt(P_c))` with `BC = Σ_d sqrt(P_d Q_d)`, so
//!   `∂g_c/∂P_d = −δ_cd g_c / (2 P_c) + g_c g_d` and `k_d = ∂L/∂P_d = −h_d g_d / (2 P_d) + g_d Σ_c h_c g_c`;
//!   a floored `P_d` (a constant) gives `k_d = 0`, a floored `BC` drops the second term, and
//!   a class with `Q_d = 0` has `g_d = 0`, hence `k_d = 0`;
//! - `z_pc = v_pc + m_p k_c / N` (`P_c = Σ_p m_p s_pc / N`), then the softmax VJP
//!   `∂L/∂x_pc = s_pc (z_pc − Σ_c' s_pc' z_pc')`.
//!
//! The backward kernel itself has no backward (no second derivatives through `G_BD`).

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType};
use rayon::prelude::*;

use crate::{check_inputs, BC_FLOOR, PX_FLOOR};

/// Pixels per tile: 23 channel rows of 1024 f32 are 94 KiB, which stay in L2 between the
/// passes over a tile.
const TILE: usize = 1024;

/// Whether `t` takes the fused CPU kernels (a CPU tensor in f32 or f64).
pub(crate) fn fast(t: &Tensor) -> bool {
    t.device().is_cpu() && matches!(t.dtype(), DType::F32 | DType::F64)
}

/// The float element types of the kernels.
pub(crate) trait Real: WithDType {
    const NEG_INFINITY: Self;
    fn exp_(self) -> Self;
}

impl Real for f32 {
    const NEG_INFINITY: Self = f32::NEG_INFINITY;
    #[inline(always)]
    fn exp_(self) -> Self {
        exp_f32(self)
    }
}

/// `exp` in f32 without a libm call, so that loops over it vectorise: `2^n · p(r)` with
/// `n = round(x · log2 e)`, `r = x − n ln 2` in two parts (Cody–Waite) and a degree-7
/// polynomial `p` (the Cephes `expf` coefficients, the last rounded to f32's 0.5; within
/// about 1 ulp of `f32::exp` over the normal range). Arguments below −87.33 give about
/// 1.2e-38 instead of a subnormal or 0 (the softmax terms it feeds are then negligible
/// against the max term, which is 1), arguments above 88.72 give `+∞`; NaN stays NaN.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 · 2^23: adding it rounds to an integer held in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    if x > 88.72 {
        return f32::INFINITY;
    }
    let xc = x.max(-87.33);
    // n ≤ 127 keeps 2^n finite; for x ∈ (88.37, 88.72] r then reaches ln 2 (still accurate).
    let n = ((xc * LOG2E + MAGIC) - MAGIC).min(127.0);
    let r = xc - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4_f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 5e-1;
    let y = p * r * r + r + 1.0;
    // 2^n as a float's exponent bits, n ∈ [−126, 127] after the clamps, read from the low
    // mantissa bits of n + MAGIC (no float-to-int conversion, which would not vectorise).
    let bits = (((n + MAGIC).to_bits() as i32) - 0x4B40_0000 + 127) << 23;
    let y = y * f32::from_bits(bits as u32);
    if x.is_nan() {
        x
    } else {
        y
    }
}

impl Real for f64 {
    const NEG_INFINITY: Self = f64::NEG_INFINITY;
    #[inline(always)]
    fn exp_(self) -> Self {
        self.exp()
    }
}

/// The labels the Bhattacharyya gradient sees, held on the host, with what the kernels
/// derive from them once: the valid mask, `N_b` and `sqrt(P_Y^b(c))`. A label that is not
/// ignored but ≥ C counts in `N_b` and in no class, as in §3.1.
#[derive(Debug)]
pub(crate) struct BdLabels {
    b: usize,
    c: usize,
    p: usize,
    /// `m_p` per pixel, (B·P).
    valid: Vec<bool>,
    /// `N_b`, (B).
    n: Vec<usize>,
    /// `sqrt(P_Y^b(c))`, (B·C).
    sqrt_q: Vec<f64>,
}

impl BdLabels {
    /// From `labels` (B·P, image-major), valid where they differ from `ignore` (all valid
    /// when `ignore` is `None`), for logits with `c` classes.
    pub(crate) fn new(labels: &[u32], ignore: Option<u32>, b: usize, c: usize, p: usize) -> Result<Self> {
        if labels.len() != b * p {
            bail!("bd_grad_fused: {} labels for {b} images of {p} pixels", labels.len());
        }
        let valid: Vec<bool> = labels.iter().map(|&y| Some(y) != ignore).collect();
        let mut n = vec![0usize; b];
        let mut sqrt_q = vec![0f64; b * c];
        for img in 0..b {
            let mut counts = vec![0usize; c];
            for (&y, &ok) in labels[img * p..(img + 1) * p].iter().zip(&valid[img * p..(img + 1) * p]) {
                if ok {
                    n[img] += 1;
                    if (y as usize) < c {
                        counts[y as usize] += 1;
                    }
                }
            }
            let nn = n[img].max(1) as f64;
            for (q, k) in sqrt_q[img * c..(img + 1) * c].iter_mut().zip(counts) {
                *q = (k as f64 / nn).sqrt();
            }
        }
        Ok(Self { b, c, p, valid, n, sqrt_q })
    }

    /// From a (B, H, W) u32 target tensor and the ignore index, for logits (B, C, H, W).
    pub(crate) fn from_target(logits: &Tensor, target: &Tensor, ignore_index: u32, what: &str) -> Result<Self> {
        let (b, c, h, w) = check_inputs(logits, target, what)?;
        let labels = target.flatten_all()?.to_vec1::<u32>()?;
        Self::new(&labels, Some(ignore_index), b, c, h * w)
    }

    /// The number of classes C.
    pub(crate) fn c(&self) -> usize {
        self.c
    }

    pub(crate) fn check(&self, l: &Layout, what: &str) -> Result<()> {
        let n = l.shape().elem_count();
        if n != self.b * self.c * self.p || l.dims().len() < 2 || l.dims()[0] != self.b || l.dims()[1] != self.c {
            bail!(
                "{what}: tensor {:?} does not match labels of {} images, {} classes, {} pixels",
                l.dims(),
                self.b,
                self.c,
                self.p
            );
        }
        Ok(())
    }
}

/// The contiguous data of a storage as a slice (the ops make their inputs contiguous first).
pub(crate) fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s.as_slice::<T>()?[a..b]),
        None => bail!("{what}: input is not contiguous"),
    }
}

/// A tile: `(image, first pixel, length)`.
type Pos = (usize, usize, usize);

/// The tiles of every image, image-major, in pixel order.
fn positions(lab: &BdLabels) -> Vec<Pos> {
    if lab.c == 0 {
        return Vec::new();
    }
    (0..lab.b)
        .flat_map(|img| (0..lab.p).step_by(TILE).map(move |start| (img, start, TILE.min(lab.p - start))))
        .collect()
}

/// Splits `out` (B, C, P) into the C mutable rows of every tile of [`positions`], same order.
fn tiles_mut<'a, T>(out: &'a mut [T], lab: &BdLabels) -> Vec<Vec<&'a mut [T]>> {
    let (c, p) = (lab.c, lab.p);
    let mut tiles = Vec::with_capacity(lab.b * p.div_ceil(TILE));
    if c == 0 || p == 0 {
        return tiles;
    }
    for image in out.chunks_mut(c * p) {
        let mut rows: Vec<_> = image.chunks_mut(p).map(|row| row.chunks_mut(TILE)).collect();
        for _ in (0..p).step_by(TILE) {
            tiles.push(rows.iter_mut().filter_map(|row| row.next()).collect());
        }
    }
    tiles
}

/// The rows of channel-major data `d` (B, C, P) for the tile `(image, first pixel, length)`:
/// C slices of `len` pixels.
fn rows_of<T>(d: &[T], (img, start, len): Pos, c: usize, p: usize) -> Vec<&[T]> {
    let base = img * c * p + start;
    (0..c).map(|ch| &d[base + ch * p..base + ch * p + len]).collect()
}

/// The valid-pixel flags of a tile.
fn valid_of(lab: &BdLabels, (img, start, len): Pos) -> &[bool] {
    &lab.valid[img * lab.p + start..img * lab.p + start + len]
}

/// Runs a tile's work, a [`pulp::WithSimd`], compiled for the best vector extension of the
/// machine (AVX-512 or AVX2 where there is one; this crate itself compiles for baseline
/// x86-64, SSE2). Every kernel below is a struct whose `with_simd` is `#[inline(always)]`, so
/// that its body, and everything it calls with `#[inline(always)]`, is compiled into pulp's
/// `#[target_feature]` functions. A closure is not inlined there (measured: it stayed a call
/// into SSE2 code), which is why the kernels are not closures.
#[inline(always)]
pub(crate) fn vectorized<K: pulp::WithSimd>(kernel: K) -> K::Output {
    pulp::Arch::new().dispatch(kernel)
}

/// Writes the softmax over channels of the tile's logits `x` into its rows `out`, and returns
/// `Σ_p m_p s_pc` over the tile per channel (f64).
struct SoftmaxTile<'a, 'b, T> {
    x: &'a [T],
    out: &'a mut [&'b mut [T]],
    pos: Pos,
    lab: &'a BdLabels,
}

impl<T: Real> pulp::WithSimd for SoftmaxTile<'_, '_, T> {
    type Output = Vec<f64>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) -> Vec<f64> {
        let Self { x, out, pos, lab } = self;
        softmax_tile(x, out, pos, lab)
    }
}

/// The body of [`SoftmaxTile`].
#[inline(always)]
fn softmax_tile<T: Real>(x: &[T], out: &mut [&mut [T]], pos: Pos, lab: &BdLabels) -> Vec<f64> {
    let (c, p, len) = (lab.c, lab.p, pos.2);
    let xrows = rows_of(x, pos, c, p);
    let mut mx = vec![T::NEG_INFINITY; len];
    for row in &xrows {
        for (m, &v) in mx.iter_mut().zip(row.iter()) {
            if v > *m {
                *m = v;
            }
        }
    }
    let mut z = vec![T::zero(); len];
    for (o, xr) in out.iter_mut().zip(&xrows) {
        for (((o, &v), &m), z) in o.iter_mut().zip(xr.iter()).zip(&mx).zip(z.iter_mut()) {
            *o = (v - m).exp_();
            *z += *o;
        }
    }
    for z in &mut z {
        *z = T::one() / *z;
    }
    let valid = valid_of(lab, pos);
    let mut sums = vec![0f64; c];
    for (o, sum) in out.iter_mut().zip(&mut sums) {
        let mut acc = 0f64;
        for ((o, &iz), &ok) in o.iter_mut().zip(&z).zip(valid) {
            *o *= iz;
            if ok {
                acc += o.to_f64();
            }
        }
        *sum = acc;
    }
    sums
}

/// The softmax `s` (B·C·P) of contiguous logits `x` and the per-image class sums
/// `Σ_p m_p s_pc` (B·C), tiles added in pixel order.
fn softmax_pass<T: Real>(x: &[T], lab: &BdLabels) -> (Vec<T>, Vec<f64>) {
    let (b, c, p) = (lab.b, lab.c, lab.p);
    let pos = positions(lab);
    let mut s = vec![T::zero(); b * c * p];
    let partial: Vec<Vec<f64>> = tiles_mut(&mut s, lab)
        .into_par_iter()
        .zip(pos.par_iter())
        .map(|(mut rows, &pos)| vectorized(SoftmaxTile { x, out: &mut rows, pos, lab }))
        .collect();
    (s, per_image(&pos, &partial, b, c))
}

/// The per-image sums of per-tile class vectors (B·C), tiles added in pixel order.
fn per_image(pos: &[Pos], partial: &[Vec<f64>], b: usize, c: usize) -> Vec<f64> {
    let mut out = vec![0f64; b * c];
    for (&(img, _, _), part) in pos.iter().zip(partial) {
        for (o, v) in out[img * c..(img + 1) * c].iter_mut().zip(part) {
            *o += v;
        }
    }
    out
}

/// The Bhattacharyya quantities of one image from its class sums `Σ_p m_p s_pc`.
struct ImageBd {
    /// `P_X(c)` before the floor.
    px: Vec<f64>,
    /// Whether `P_X(c)` was floored (then `sqrt(P_X)` is a constant).
    px_floored: Vec<bool>,
    /// Whether `BC` was floored (then it is a constant).
    bc_floored: bool,
    /// `g_c = −sqrt(Q_c) / (2 BC sqrt(P_c))` with the floors.
    g: Vec<f64>,
}

impl ImageBd {
    fn new(sums: &[f64], sqrt_q: &[f64], n: usize) -> Self {
        let nn = n.max(1) as f64;
        let px: Vec<f64> = sums.iter().map(|s| s / nn).collect();
        let px_floored: Vec<bool> = px.iter().map(|&v| v < PX_FLOOR).collect();
        let sqrt_px: Vec<f64> = px.iter().map(|&v| v.max(PX_FLOOR).sqrt()).collect();
        let bc: f64 = sqrt_px.iter().zip(sqrt_q).map(|(a, b)| a * b).sum();
        let bc_floored = bc < BC_FLOOR;
        let bc = bc.max(BC_FLOOR);
        let g = sqrt_q.iter().zip(&sqrt_px).map(|(q, sp)| -q / (2.0 * bc * sp)).collect();
        Self { px, px_floored, bc_floored, g }
    }

    /// Every image's quantities from the class sums (B·C).
    fn all(sums: &[f64], lab: &BdLabels) -> Vec<Self> {
        let c = lab.c;
        (0..lab.b).map(|i| Self::new(&sums[i * c..(i + 1) * c], &lab.sqrt_q[i * c..(i + 1) * c], lab.n[i])).collect()
    }
}

/// What the forward kernel leaves for the backward: the softmax (B·C·P, in the logits'
/// dtype) and the per-image class sums (B·C).
pub(crate) struct BdCache {
    s: CpuStorage,
    sums: Vec<f64>,
}

/// The forward kernel on contiguous logits `x` (B, C, P): `G_BD`, or `x − σ · G_BD` when
/// `step` is `Some(σ)`; with the softmax and the class sums for the backward.
pub(crate) fn bd_forward<T: Real>(x: &[T], lab: &BdLabels, step: Option<T>) -> (Vec<T>, BdCache) {
    let c = lab.c;
    let (s, sums) = softmax_pass(x, lab);
    let g: Vec<T> = ImageBd::all(&sums, lab).into_iter().flat_map(|i| i.g).map(T::from_f64).collect();
    let pos = positions(lab);
    let mut out = vec![T::zero(); x.len()];
    tiles_mut(&mut out, lab).into_par_iter().zip(pos.par_iter()).for_each(|(mut rows, &pos)| {
        vectorized(ForwardTile { x, s: &s, g: &g[pos.0 * c..(pos.0 + 1) * c], rows: &mut rows, pos, lab, step });
    });
    (out, BdCache { s: T::to_cpu_storage_owned(s), sums })
}

/// The second pass of [`bd_forward`] over a tile: `G_BD` (or `x − σ G_BD`) into its rows.
struct ForwardTile<'a, 'b, T> {
    x: &'a [T],
    s: &'a [T],
    /// `g_c` of the tile's image.
    g: &'a [T],
    rows: &'a mut [&'b mut [T]],
    pos: Pos,
    lab: &'a BdLabels,
    step: Option<T>,
}

impl<T: Real> pulp::WithSimd for ForwardTile<'_, '_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Self { x, s, g, rows, pos, lab, step } = self;
        let (c, p) = (lab.c, lab.p);
        let valid = valid_of(lab, pos);
        let srows = rows_of(s, pos, c, p);
        let mut r = vec![T::zero(); pos.2];
        for (sr, &gc) in srows.iter().zip(g) {
            for (r, &s) in r.iter_mut().zip(sr.iter()) {
                *r += s * gc;
            }
        }
        for ((o, sr), &gc) in rows.iter_mut().zip(&srows).zip(g) {
            for (((o, &s), &r), &ok) in o.iter_mut().zip(sr.iter()).zip(&r).zip(valid) {
                *o = if ok { s * (gc - r) } else { T::zero() };
            }
        }
        if let Some(step) = step {
            for (o, xr) in rows.iter_mut().zip(rows_of(x, pos, c, p)) {
                for (o, &xv) in o.iter_mut().zip(xr) {
                    *o = xv - step * *o;
                }
            }
        }
    }
}

/// What the first backward pass leaves per tile: `r_p`, `w_p`, the tile's part of `h_c`
/// and of `Σ u · G`.
type Pass1<T> = (Vec<T>, Vec<T>, Vec<f64>, f64);

/// The backward kernel at contiguous logits `x` (B, C, P) for the upstream gradient `u`
/// (B, C, P): the VJP of `G_BD` and `−Σ u · G_BD`; with `step = Some(σ)` the first is
/// `u − σ · VJP` (the gradient of `x − σ · G_BD`). See the module documentation.
pub(crate) fn bd_backward<T: Real>(
    x: &[T],
    u: &[T],
    lab: &BdLabels,
    step: Option<T>,
    cache: Option<&BdCache>,
) -> Result<(Vec<T>, f64)> {
    let c = lab.c;
    let recomputed;
    let (s, sums): (&[T], &[f64]) = match cache {
        Some(BdCache { s, sums }) => (s.as_slice::<T>()?, sums),
        None => {
            recomputed = softmax_pass(x, lab);
            (&recomputed.0, &recomputed.1)
        }
    };
    let imgs = ImageBd::all(sums, lab);
    let g: Vec<T> = imgs.iter().flat_map(|i| i.g.iter().map(|&v| T::from_f64(v))).collect();
    let pos = positions(lab);
    // Pass 1: r_p, w_p per pixel; per tile h_c = Σ_p m_p s_pc (u_pc − w_p) and Σ u · G.
    let pass1: Vec<Pass1<T>> = pos
        .par_iter()
        .map(|&pos| vectorized(Pass1Tile { s, u, g: &g[pos.0 * c..(pos.0 + 1) * c], pos, lab }))
        .collect();
    let hs: Vec<Vec<f64>> = pass1.iter().map(|t| t.2.clone()).collect();
    let hs = per_image(&pos, &hs, lab.b, c);
    let ug: f64 = pass1.iter().map(|t| t.3).sum();
    // k_d / N per image.
    let k_over_n: Vec<T> = imgs
        .iter()
        .enumerate()
        .flat_map(|(img, ib)| {
            let h = &hs[img * c..(img + 1) * c];
            let hg: f64 = if ib.bc_floored { 0.0 } else { h.iter().zip(&ib.g).map(|(h, g)| h * g).sum() };
            let nn = lab.n[img].max(1) as f64;
            (0..c)
                .map(|d| {
                    let k = if ib.px_floored[d] { 0.0 } else { -h[d] * ib.g[d] / (2.0 * ib.px[d]) + ib.g[d] * hg };
                    T::from_f64(k / nn)
                })
                .collect::<Vec<_>>()
        })
        .collect();
    // Pass 2: z_pc = m_p (u_pc (g_c − r_p) − g_c w_p + k_c / N), then the softmax VJP.
    let mut out = vec![T::zero(); x.len()];
    tiles_mut(&mut out, lab).into_par_iter().zip(pos.par_iter().zip(&pass1)).for_each(|(mut rows, (&pos, t))| {
        let (g, kn) = (&g[pos.0 * c..(pos.0 + 1) * c], &k_over_n[pos.0 * c..(pos.0 + 1) * c]);
        vectorized(Pass2Tile { s, u, g, kn, r: &t.0, w: &t.1, rows: &mut rows, pos, lab, step });
    });
    Ok((out, -ug))
}

/// The first pass of [`bd_backward`] over a tile: `r_p`, `w_p`, the tile's part of `h_c` and
/// of `Σ u · G`.
struct Pass1Tile<'a, T> {
    s: &'a [T],
    u: &'a [T],
    /// `g_c` of the tile's image.
    g: &'a [T],
    pos: Pos,
    lab: &'a BdLabels,
}

impl<T: Real> pulp::WithSimd for Pass1Tile<'_, T> {
    type Output = Pass1<T>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) -> Pass1<T> {
        let Self { s, u, g, pos, lab } = self;
        let (c, p) = (lab.c, lab.p);
        let valid = valid_of(lab, pos);
        let (srows, urows) = (rows_of(s, pos, c, p), rows_of(u, pos, c, p));
        let mut r = vec![T::zero(); pos.2];
        let mut w = vec![T::zero(); pos.2];
        let mut q = vec![T::zero(); pos.2];
        for ((sr, ur), &gc) in srows.iter().zip(&urows).zip(g) {
            for ((((r, w), q), &s), &uu) in
                r.iter_mut().zip(w.iter_mut()).zip(q.iter_mut()).zip(sr.iter()).zip(ur.iter())
            {
                *r += s * gc;
                *w += s * uu;
                *q += s * uu * gc;
            }
        }
        let mut h = vec![0f64; c];
        for ((sr, ur), h) in srows.iter().zip(&urows).zip(&mut h) {
            let mut acc = T::zero();
            for (((&s, &uu), &w), &ok) in sr.iter().zip(ur.iter()).zip(&w).zip(valid) {
                if ok {
                    acc += s * (uu - w);
                }
            }
            *h = acc.to_f64();
        }
        // Σ_c u_pc G_pc = m_p (Σ_c u_pc s_pc g_c − r_p w_p).
        let mut ug = T::zero();
        for (((&q, &r), &w), &ok) in q.iter().zip(&r).zip(&w).zip(valid) {
            if ok {
                ug += q - r * w;
            }
        }
        (r, w, h, ug.to_f64())
    }
}

/// The second pass of [`bd_backward`] over a tile: the VJP (or `u − σ · VJP`) into its rows.
struct Pass2Tile<'a, 'b, T> {
    s: &'a [T],
    u: &'a [T],
    /// `g_c` and `k_c / N` of the tile's image.
    g: &'a [T],
    kn: &'a [T],
    /// `r_p` and `w_p` of the tile from [`Pass1Tile`].
    r: &'a [T],
    w: &'a [T],
    rows: &'a mut [&'b mut [T]],
    pos: Pos,
    lab: &'a BdLabels,
    step: Option<T>,
}

impl<T: Real> pulp::WithSimd for Pass2Tile<'_, '_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Self { s, u, g, kn, r, w, rows, pos, lab, step } = self;
        let (c, p) = (lab.c, lab.p);
        let valid = valid_of(lab, pos);
        let (srows, urows) = (rows_of(s, pos, c, p), rows_of(u, pos, c, p));
        let z = |uu: T, r: T, w: T, gc: T, kc: T| uu * (gc - r) - gc * w + kc;
        let mut sz = vec![T::zero(); pos.2];
        for (((sr, ur), &gc), &kc) in srows.iter().zip(&urows).zip(g).zip(kn) {
            for (i, (&s, &uu)) in sr.iter().zip(ur.iter()).enumerate() {
                sz[i] += s * z(uu, r[i], w[i], gc, kc);
            }
        }
        for ((((o, sr), ur), &gc), &kc) in rows.iter_mut().zip(&srows).zip(&urows).zip(g).zip(kn) {
            for (i, ((o, &s), &uu)) in o.iter_mut().zip(sr.iter()).zip(ur.iter()).enumerate() {
                let v = if valid[i] { s * (z(uu, r[i], w[i], gc, kc) - sz[i]) } else { T::zero() };
                *o = match step {
                    Some(step) => uu - step * v,
                    None => v,
                };
            }
        }
    }
}

/// The cache left by a forward kernel, if it is still there and of this dtype.
fn take_cache(cache: &Mutex<Option<BdCache>>, dtype: DType) -> Option<BdCache> {
    let c = cache.lock().ok()?.take()?;
    (c.s.dtype() == dtype).then_some(c)
}

/// `G_BD` on logits (B, C, …) as a custom op with the labels on the host; backward through
/// [`BdVjp`].
pub(crate) struct BdGradOp {
    labels: Arc<BdLabels>,
    cache: Arc<Mutex<Option<BdCache>>>,
}

impl BdGradOp {
    fn run<T: Real>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        self.labels.check(l, "bd_grad_fused")?;
        let x = slice::<T>(s, l, "bd_grad_fused")?;
        let (out, cache) = bd_forward(x, &self.labels, None);
        if let Ok(mut c) = self.cache.lock() {
            *c = Some(cache);
        }
        Ok((T::to_cpu_storage_owned(out), l.shape().clone()))
    }
}

impl CustomOp1 for BdGradOp {
    fn name(&self) -> &'static str {
        "advent-bd-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        match s.dtype() {
            DType::F32 => self.run::<f32>(s, l),
            DType::F64 => self.run::<f64>(s, l),
            d => bail!("bd_grad_fused CPU kernel: unsupported dtype {d:?}"),
        }
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let vjp = BdVjp { labels: self.labels.clone(), cache: self.cache.clone() };
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(&grad.contiguous()?, &vjp)?))
    }
}

/// The backward kernel of [`BdGradOp`], forward only: as a `CustomOp2` on `(x, u)`,
/// `∂(Σ u · G_BD)/∂x`.
struct BdVjp {
    labels: Arc<BdLabels>,
    cache: Arc<Mutex<Option<BdCache>>>,
}

impl BdVjp {
    fn run<T: Real>(&self, x: (&CpuStorage, &Layout), u: (&CpuStorage, &Layout)) -> Result<Vec<T>> {
        let what = "bd_grad_fused backward";
        self.labels.check(x.1, what)?;
        if x.1.dims() != u.1.dims() {
            bail!("{what}: gradient shape {:?} differs from the logits' {:?}", u.1.dims(), x.1.dims());
        }
        let (xs, us) = (slice::<T>(x.0, x.1, what)?, slice::<T>(u.0, u.1, what)?);
        Ok(bd_backward(xs, us, &self.labels, None, take_cache(&self.cache, T::DTYPE).as_ref())?.0)
    }
}

pub(crate) fn same_dtype(a: &CpuStorage, b: &CpuStorage, what: &str) -> Result<()> {
    if a.dtype() != b.dtype() {
        bail!("{what}: dtype {:?} differs from the logits' {:?}", b.dtype(), a.dtype());
    }
    Ok(())
}

impl CustomOp2 for BdVjp {
    fn name(&self) -> &'static str {
        "advent-bd-grad-vjp"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        same_dtype(s1, s2, "bd_grad_fused backward")?;
        match s1.dtype() {
            DType::F32 => Ok((f32::to_cpu_storage_owned(self.run::<f32>((s1, l1), (s2, l2))?), l1.shape().clone())),
            DType::F64 => Ok((f64::to_cpu_storage_owned(self.run::<f64>((s1, l1), (s2, l2))?), l1.shape().clone())),
            d => bail!("bd_grad_fused backward CPU kernel: unsupported dtype {d:?}"),
        }
    }
}

/// `G_BD` of `logits` (B, C, …, contiguous or not) through the fused kernel, for labels
/// already on the host. The caller checks [`fast`].
pub(crate) fn bd_grad_with(logits: &Tensor, labels: &Arc<BdLabels>) -> Result<Tensor> {
    logits.contiguous()?.apply_op1(BdGradOp { labels: labels.clone(), cache: Arc::default() })
}

/// The per-pixel Bhattacharyya gradient `G_BD` of SPEC §3.1 through the fused CPU kernel:
/// the same values as [`crate::bd::bd_grad_portable`] (same floors: `P_X` at 1e-30 before
/// its square root, `BC` at 1e-12; 0 on ignored pixels and on images without a valid pixel)
/// in two passes per image, differentiable with respect to `logits` through an analytic
/// backward kernel. The target is read to the host and not differentiated.
///
/// `logits` (B, C, H, W) f32 or f64 **on the CPU**, `target` (B, H, W) u32. Fails on any
/// other device (use [`crate::bd_grad`], which picks the path).
pub fn bd_grad_fused(logits: &Tensor, target: &Tensor, ignore_index: u32) -> Result<Tensor> {
    let what = "bd_grad_fused";
    let labels = BdLabels::from_target(logits, target, ignore_index, what)?;
    if !fast(logits) {
        bail!("{what}: needs CPU logits in f32 or f64, got {:?} on {:?}", logits.dtype(), logits.device().location());
    }
    bd_grad_with(logits, &Arc::new(labels))
}

#[cfg(test)]
mod tests {
    use super::exp_f32;

    /// The f32 `exp` against `f64::exp` over the softmax range and beyond.
    #[test]
    fn exp_f32_accuracy() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 175.7 * i as f64 / 200_000.0;
            let got = exp_f32(x as f32) as f64;
            let want = (x as f32 as f64).exp();
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 3e-7, "relative error {worst:e}");
        assert_eq!(exp_f32(0.0), 1.0);
        assert_eq!(exp_f32(100.0), f32::INFINITY);
        assert!(exp_f32(-1000.0) < 2e-38 && exp_f32(-1000.0) >= 0.0);
        assert!(exp_f32(f32::NAN).is_nan());
        assert_eq!(exp_f32(f32::NEG_INFINITY), exp_f32(-87.33));
    }
}
