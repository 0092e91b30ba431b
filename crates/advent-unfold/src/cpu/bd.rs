//! The fused CPU kernel of the Bhattacharyya gradient `G_BD` (SPEC §3.1) and its analytic
//! vector-Jacobian product, as candle custom ops: [`bd_grad_fused`] computes `G_BD` in two
//! passes over each image (the class sums `P_X` of the softmax, `class_sums`, then the
//! per-pixel update, `bd_forward`), where the composition of candle ops of
//! [`crate::bd::bd_grad_portable`] makes a dozen full-size passes, and its backward
//! (`bd_backward`) is two more, in place on the upstream gradient. The unfolding's one op
//! ([`super::op`]) calls the same kernels for the step `x − σ G_BD(x)` of each layer and its
//! vector-Jacobian product; the forward kernel also adds the anchors' InfoNCE step at a few
//! pixels (`PixelAdds`) and sums the softmax of its own output for the next layer, so a
//! layer is one pass over the logits; in the backward, a layer's second pass and the first
//! pass of the layer before it run on each tile together (`BdBackward::finish`), so the
//! upstream gradient is read once a layer. The softmax is never stored: each pass recomputes
//! it for its tile, which costs less than writing 24 MB and reading it back.
//!
//! Every per-tile loop is a [`vectorized`] kernel, under the rules of [`super::simd`].
//!
//! The kernels run only for CPU tensors in f32 or f64; [`crate::bd_grad`] sends every other
//! device to the portable composition (the "portability rule"), and the tests check both
//! against each other, against finite differences and against candle's autograd, on images
//! of one tile and of several.
//!
//! Layout: every image is split into tiles of `TILE` consecutive pixels, each holding its
//! slice of all C channel rows; rayon runs over the tiles of all images at once, each worker
//! with its own scratch. Class sums are reduced per tile (in the logits' dtype) and then
//! over the tiles of an image in f64 in a fixed order, so results do not
//! depend on the thread count. The per-image scalars (`P_X`, `BC`, `g`, and in the backward
//! `h` and `k`) are computed in f64, the per-pixel work in the logits' dtype.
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
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::simd::{vectorized, Real};
use super::{fast, same_dtype, slice};
use crate::{check_inputs, BC_FLOOR, PX_FLOOR};

/// Pixels per tile: 23 channel rows of 1024 f32 are 94 KiB, which stay in L2 between the
/// passes over a tile.
const TILE: usize = 1024;

/// The labels the Bhattacharyya gradient sees, held on the host, with what the kernels
/// derive from them once: the valid mask, `N_b` and `sqrt(P_Y^b(c))`. A label that is not
/// ignored but ≥ C counts in `N_b` and in no class, as in §3.1.
#[derive(Debug)]
pub(crate) struct BdLabels {
    b: usize,
    c: usize,
    p: usize,
    /// `m_p` per pixel as 1 or 0, in f32 and in f64 for the kernels of each dtype, (B·P).
    mask32: Vec<f32>,
    mask64: Vec<f64>,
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
        // Per image in parallel: its valid pixels' count N and `√(k_c / N)` per class.
        let per_image: Vec<(usize, Vec<f64>)> = (0..b)
            .into_par_iter()
            .map(|i| {
                let img = &labels[i * p..(i + 1) * p];
                let mut counts = vec![0usize; c];
                let mut n = 0;
                for &y in img.iter().filter(|&&y| Some(y) != ignore) {
                    n += 1;
                    if (y as usize) < c {
                        counts[y as usize] += 1;
                    }
                }
                let nn = n.max(1) as f64;
                (n, counts.into_iter().map(|k| (k as f64 / nn).sqrt()).collect())
            })
            .collect();
        let (n, sqrt_q): (Vec<usize>, Vec<Vec<f64>>) = per_image.into_iter().unzip();
        let sqrt_q = sqrt_q.concat();
        let mask32 = labels.par_iter().map(|&y| if Some(y) != ignore { 1.0 } else { 0.0 }).collect();
        let mask64 = labels.par_iter().map(|&y| if Some(y) != ignore { 1.0 } else { 0.0 }).collect();
        Ok(Self { b, c, p, mask32, mask64, n, sqrt_q })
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

    /// The number of pixels P of an image.
    pub(crate) fn p(&self) -> usize {
        self.p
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

/// The valid-pixel mask of a tile as 1 or 0 in the data's dtype.
fn mask_of<T: Real>(lab: &BdLabels, (img, start, len): Pos) -> &[T] {
    &T::pick(&lab.mask32, &lab.mask64)[img * lab.p + start..img * lab.p + start + len]
}

/// `Σ_i m_i a_i` for the 0/1 mask `m`, in the data's dtype with the vector registers of
/// `simd`, returned in f64. No closures or iterator adapters in the kernels' loops: those are
/// compiled as functions of their own, outside the vectorised kernel (measured: SSE2 code).
#[inline(always)]
fn masked_sum<T: Real, S: pulp::Simd>(simd: S, a: &[T], m: &[T]) -> f64 {
    T::vdot(simd, a, m).to_f64()
}

/// [`masked_sum`] of every channel row of a tile's softmax `s` (C·len, channel-major).
#[inline(always)]
fn masked_row_sums<T: Real, S: pulp::Simd>(simd: S, s: &[T], m: &[T]) -> Vec<f64> {
    let mut out = Vec::with_capacity(s.len() / m.len().max(1));
    for row in s.chunks_exact(m.len()) {
        out.push(masked_sum(simd, row, m));
    }
    out
}

/// Per-tile scratch: the tile's softmax (C·[`TILE`], channel-major) and four per-pixel rows.
struct Scratch<T> {
    s: Vec<T>,
    px: [Vec<T>; 4],
}

impl<T: Real> Scratch<T> {
    fn new(c: usize) -> Self {
        Self { s: vec![T::zero(); c * TILE], px: std::array::from_fn(|_| vec![T::zero(); TILE]) }
    }
}

/// The softmax over channels of a tile's rows `x` (C rows of `len` pixels) into `s` (C·len,
/// channel-major), max subtracted; `mx` and `z` (≥ len) are scratch.
#[inline(always)]
fn softmax_tile<T: Real>(x: &[&[T]], s: &mut [T], mx: &mut [T], z: &mut [T]) {
    let len = exp_tile(x, s, mx, z);
    let z = &mut z[..len];
    for z in z.iter_mut() {
        *z = T::one() / *z;
    }
    for srow in s.chunks_exact_mut(len).take(x.len()) {
        for (o, &iz) in srow.iter_mut().zip(z.iter()) {
            *o *= iz;
        }
    }
}

/// The unnormalised softmax of a tile's rows: `exp(x − max)` into `s` (C·len) and the
/// per-pixel sums `Σ_c` into `z[..len]`; `mx` is scratch. Returns `len`.
#[inline(always)]
fn exp_tile<T: Real>(x: &[&[T]], s: &mut [T], mx: &mut [T], z: &mut [T]) -> usize {
    let len = x.first().map_or(0, |r| r.len());
    let (mx, z) = (&mut mx[..len], &mut z[..len]);
    mx.fill(T::NEG_INFINITY);
    for row in x {
        for (m, &v) in mx.iter_mut().zip(row.iter()) {
            *m = m.max_(v);
        }
    }
    z.fill(T::zero());
    for (srow, xr) in s.chunks_exact_mut(len).zip(x) {
        for (((o, &v), &m), z) in srow.iter_mut().zip(xr.iter()).zip(mx.iter()).zip(z.iter_mut()) {
            *o = (v - m).exp_();
            *z += *o;
        }
    }
    len
}

/// The masked class sums `Σ_p m_p s_pc` of the softmax of a tile's rows `x`, without
/// normalising the softmax itself: `Σ_p (m_p / z_p) exp(x_pc − max_p)`. `s`, `mx`, `z` are
/// scratch.
#[inline(always)]
fn softmax_sums<T: Real, S: pulp::Simd>(
    simd: S,
    x: &[&[T]],
    mask: &[T],
    s: &mut [T],
    mx: &mut [T],
    z: &mut [T],
) -> Vec<f64> {
    let len = exp_tile(x, s, mx, z);
    let wt = &mut mx[..len];
    for ((w, &z), &m) in wt.iter_mut().zip(z.iter()).zip(mask) {
        *w = m / z;
    }
    masked_row_sums(simd, &s[..x.len() * len], wt)
}

/// `out_p = Σ_c s_pc v_c` over a tile's softmax `s` (C·len, channel-major), `v` per channel.
#[inline(always)]
fn weighted_channels<T: Real>(s: &[T], v: &[T], out: &mut [T]) {
    out.fill(T::zero());
    for (srow, &vc) in s.chunks_exact(out.len()).zip(v) {
        for (o, &sv) in out.iter_mut().zip(srow) {
            *o += sv * vc;
        }
    }
}

/// Sparse additions at pixels, grouped by tile of [`positions`]: `by_tile[t]` lists
/// `(pixel within tile t, row j)`, and row j of `values` (C values, row-major) is added at
/// that pixel's C channels. The unfolding adds `−η γ G_con` at the anchors this way in the
/// forward, and the anchors' part of the gradient in the backward.
#[derive(Clone, Copy)]
pub(crate) struct PixelAdds<'a, T> {
    pub by_tile: &'a [Vec<(u32, u32)>],
    pub values: &'a [T],
}

/// The lists of [`PixelAdds::by_tile`] for pixels `(image, pixel)`, row j the j-th pixel.
pub(crate) fn tile_lists(lab: &BdLabels, pixels: impl Iterator<Item = (usize, usize)>) -> Vec<Vec<(u32, u32)>> {
    let per_image = lab.p.div_ceil(TILE);
    let mut out = vec![Vec::new(); lab.b * per_image];
    for (j, (img, px)) in pixels.enumerate() {
        out[img * per_image + px / TILE].push(((px % TILE) as u32, j as u32));
    }
    out
}

/// Adds tile `t`'s part of `adds` into its rows.
#[inline(always)]
fn add_at<T: Real>(rows: &mut [&mut [T]], adds: Option<PixelAdds<'_, T>>, t: usize) {
    let Some(adds) = adds else { return };
    let c = rows.len();
    for &(px, j) in &adds.by_tile[t] {
        for (row, &v) in rows.iter_mut().zip(&adds.values[j as usize * c..(j as usize + 1) * c]) {
            row[px as usize] += v;
        }
    }
}

/// Adds the tile `pos` of `plus` (B, C, P) into its rows.
#[inline(always)]
fn add_rows<T: Real>(rows: &mut [&mut [T]], plus: Option<&[T]>, pos: Pos, lab: &BdLabels) {
    let Some(plus) = plus else { return };
    for (o, pr) in rows.iter_mut().zip(rows_of(plus, pos, lab.c, lab.p)) {
        for (o, &v) in o.iter_mut().zip(pr) {
            *o += v;
        }
    }
}

/// The per-image class sums `Σ_p m_p s_pc` (B·C) of the softmax of contiguous logits `x`
/// (B, C, P), tiles added in pixel order.
pub(crate) fn class_sums<T: Real>(x: &[T], lab: &BdLabels) -> Vec<f64> {
    let pos = positions(lab);
    let partial: Vec<Vec<f64>> =
        pos.par_iter().map_init(|| Scratch::new(lab.c), |sc, &pos| vectorized(SumsTile { x, pos, lab, sc })).collect();
    per_image(&pos, &partial, lab.b, lab.c)
}

/// One tile of [`class_sums`].
struct SumsTile<'a, T> {
    x: &'a [T],
    pos: Pos,
    lab: &'a BdLabels,
    sc: &'a mut Scratch<T>,
}

impl<T: Real> pulp::WithSimd for SumsTile<'_, T> {
    type Output = Vec<f64>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) -> Vec<f64> {
        let Self { x, pos, lab, sc } = self;
        let (c, len) = (lab.c, pos.2);
        let [mx, z, ..] = &mut sc.px;
        let s = &mut sc.s[..c * len];
        softmax_sums(simd, &rows_of(x, pos, c, lab.p), mask_of(lab, pos), s, mx, z)
    }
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

/// What [`bd_forward`] does besides `G_BD`.
#[derive(Clone, Copy)]
pub(crate) struct ForwardOpts<'a, T> {
    /// `Some(σ)`: the output is the step `x − σ G_BD` instead of `G_BD`.
    pub step: Option<T>,
    /// Added into the output at a few pixels after the step (the anchors' `−η γ G_con`).
    pub adds: Option<PixelAdds<'a, T>>,
    /// Added into the output last, everywhere (the unfolding's `x⁽⁰⁾ +`).
    pub plus: Option<&'a [T]>,
    /// Whether to return the class sums of the output's softmax (the next layer's).
    pub next_sums: bool,
}

impl<T> Default for ForwardOpts<'_, T> {
    fn default() -> Self {
        Self { step: None, adds: None, plus: None, next_sums: false }
    }
}

/// The forward kernel on contiguous logits `x` (B, C, P) with their class sums `sums` (from
/// [`class_sums`], or the previous layer's `next_sums`): `G_BD`, or what `opts` asks for, in
/// one pass over each tile; returns it with the class sums of its softmax when
/// `opts.next_sums` (else empty).
pub(crate) fn bd_forward<T: Real>(
    x: &[T],
    lab: &BdLabels,
    sums: &[f64],
    opts: ForwardOpts<'_, T>,
) -> (Vec<T>, Vec<f64>) {
    let mut out = vec![T::zero(); x.len()];
    let next = bd_forward_into(x, lab, sums, opts, &mut out);
    (out, next)
}

/// [`bd_forward`] into `out` (B, C, P), every value of which it overwrites; returns the next
/// class sums (empty unless `opts.next_sums`).
pub(crate) fn bd_forward_into<T: Real>(
    x: &[T],
    lab: &BdLabels,
    sums: &[f64],
    opts: ForwardOpts<'_, T>,
    out: &mut [T],
) -> Vec<f64> {
    assert_eq!(out.len(), x.len(), "bd_forward: output of another size than the logits");
    let c = lab.c;
    let g: Vec<T> = ImageBd::all(sums, lab).into_iter().flat_map(|i| i.g).map(T::from_f64).collect();
    let pos = positions(lab);
    let partial: Vec<Vec<f64>> = tiles_mut(out, lab)
        .into_par_iter()
        .zip(pos.par_iter().enumerate())
        .map_init(
            || Scratch::new(c),
            |sc, (mut rows, (t, &pos))| {
                let g = &g[pos.0 * c..(pos.0 + 1) * c];
                vectorized(ForwardTile { x, g, rows: &mut rows, pos, t, lab, opts, sc })
            },
        )
        .collect();
    if opts.next_sums {
        per_image(&pos, &partial, lab.b, c)
    } else {
        Vec::new()
    }
}

/// One tile of [`bd_forward`].
struct ForwardTile<'a, 'b, T> {
    x: &'a [T],
    /// `g_c` of the tile's image.
    g: &'a [T],
    rows: &'a mut [&'b mut [T]],
    pos: Pos,
    /// The tile's index in [`positions`].
    t: usize,
    lab: &'a BdLabels,
    opts: ForwardOpts<'a, T>,
    sc: &'a mut Scratch<T>,
}

impl<T: Real> pulp::WithSimd for ForwardTile<'_, '_, T> {
    type Output = Vec<f64>;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) -> Vec<f64> {
        let Self { x, g, rows, pos, t, lab, opts, sc } = self;
        let (c, p, len) = (lab.c, lab.p, pos.2);
        let mask = mask_of::<T>(lab, pos);
        let xrows = rows_of(x, pos, c, p);
        let [mx, z, r, _] = &mut sc.px;
        let s = &mut sc.s[..c * len];
        softmax_tile(&xrows, s, mx, z);
        let r = &mut r[..len];
        weighted_channels(s, g, r);
        for (((o, srow), &gc), xr) in rows.iter_mut().zip(s.chunks_exact(len)).zip(g).zip(&xrows) {
            for ((((o, &s), &r), &m), &xv) in o.iter_mut().zip(srow).zip(r.iter()).zip(mask).zip(xr.iter()) {
                let gbd = if m != T::zero() { s * (gc - r) } else { T::zero() };
                *o = match opts.step {
                    Some(step) => xv - step * gbd,
                    None => gbd,
                };
            }
        }
        add_at(rows, opts.adds, t);
        let mut sums = Vec::new();
        if opts.next_sums {
            let orows: Vec<&[T]> = rows.iter().map(|r| &r[..]).collect();
            sums = softmax_sums(simd, &orows, mask, s, mx, z);
        }
        add_rows(rows, opts.plus, pos, lab);
        sums
    }
}

/// What [`bd_backward`] does besides the VJP of `G_BD`.
#[derive(Clone, Copy)]
pub(crate) struct BackwardOpts<'a, T> {
    /// `Some(σ)`: the gradient of the step `x − σ G_BD` instead of the VJP of `G_BD`.
    pub step: Option<T>,
    /// Added into the gradient at a few pixels (the anchors' part).
    pub adds: Option<PixelAdds<'a, T>>,
    /// Added into the gradient last, everywhere (the unfolding's `x⁽⁰⁾ +`).
    pub plus: Option<&'a [T]>,
}

impl<T> Default for BackwardOpts<'_, T> {
    fn default() -> Self {
        Self { step: None, adds: None, plus: None }
    }
}

/// The backward kernel at contiguous logits `x` (B, C, P) with their class sums `sums`: turns
/// the upstream gradient `d` (B, C, P) in place into the VJP of `G_BD`, or what `opts` asks
/// for (with `step = Some(σ)`, `d − σ · VJP`, the gradient of `x − σ · G_BD`; then `adds`,
/// then `plus`); returns `−Σ d · G_BD` (with the incoming `d`). Two passes over each tile,
/// the softmax recomputed in both ([`BdBackward::start`], then [`BdBackward::finish`]). See
/// the module documentation.
pub(crate) fn bd_backward<T: Real>(
    x: &[T],
    d: &mut [T],
    lab: &BdLabels,
    sums: &[f64],
    opts: BackwardOpts<'_, T>,
) -> f64 {
    let pending = BdBackward::start(x, d, lab, sums);
    let ug = pending.ug;
    pending.finish(d, opts, None);
    ug
}

/// A layer's backward between its two passes: what the first pass left for the second.
pub(crate) struct BdBackward<'a, T> {
    x: &'a [T],
    lab: &'a BdLabels,
    /// `g_c` and `k_c / N` per image and class (B·C).
    g: Vec<T>,
    kn: Vec<T>,
    /// `−Σ d · G_BD` with the layer's incoming `d`.
    pub ug: f64,
}

impl<'a, T: Real> BdBackward<'a, T> {
    /// The first pass over `d`, the gradient of the layer's output, at its input `x` with
    /// class sums `sums`.
    pub(crate) fn start(x: &'a [T], d: &[T], lab: &'a BdLabels, sums: &[f64]) -> Self {
        let c = lab.c;
        let pos = positions(lab);
        let imgs = ImageBd::all(sums, lab);
        let g = Self::g_of(&imgs);
        let pass1: Vec<(Vec<f64>, f64)> = pos
            .par_iter()
            .map_init(
                || Scratch::new(c),
                |sc, &pos| {
                    let g = &g[pos.0 * c..(pos.0 + 1) * c];
                    vectorized(Pass1Tile { x, u: Rows::Of(d), g, pos, lab, sc })
                },
            )
            .collect();
        Self::from_pass1(x, lab, &imgs, g, &pos, &pass1)
    }

    /// `g_c` of every image (B·C) in the data's dtype.
    fn g_of(imgs: &[ImageBd]) -> Vec<T> {
        imgs.iter().flat_map(|i| i.g.iter().map(|&v| T::from_f64(v))).collect()
    }

    /// The per-image `k / N` from the first pass's tiles: `h_c = Σ_p m_p s_pc (u_pc − w_p)`
    /// and `Σ u · G` per tile.
    fn from_pass1(
        x: &'a [T],
        lab: &'a BdLabels,
        imgs: &[ImageBd],
        g: Vec<T>,
        pos: &[Pos],
        pass1: &[(Vec<f64>, f64)],
    ) -> Self {
        let c = lab.c;
        let hs: Vec<Vec<f64>> = pass1.iter().map(|t| t.0.clone()).collect();
        let hs = per_image(pos, &hs, lab.b, c);
        let ug: f64 = pass1.iter().map(|t| t.1).sum();
        let kn: Vec<T> = imgs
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
        Self { x, lab, g, kn, ug: -ug }
    }

    /// The second pass: turns `d` in place into the gradient of the layer's input (as
    /// [`bd_backward`] describes). With `next = Some((x', sums'))`, the input and class sums
    /// of the layer before, also runs that layer's first pass on each tile just written (one
    /// pass over `d` instead of two) and returns its [`BdBackward`].
    pub(crate) fn finish<'b>(
        self,
        d: &mut [T],
        opts: BackwardOpts<'_, T>,
        next: Option<(&'b [T], &[f64])>,
    ) -> Option<BdBackward<'b, T>>
    where
        'a: 'b,
    {
        let (x, lab) = (self.x, self.lab);
        let c = lab.c;
        let pos = positions(lab);
        let next_imgs = next.map(|(_, sums)| ImageBd::all(sums, lab));
        let next_g = next_imgs.as_deref().map(Self::g_of);
        let pass1: Vec<Option<(Vec<f64>, f64)>> = tiles_mut(d, lab)
            .into_par_iter()
            .zip(pos.par_iter().enumerate())
            .map_init(
                || Scratch::new(c),
                |sc, (mut rows, (t, &pos))| {
                    let at = pos.0 * c..(pos.0 + 1) * c;
                    let (g, kn) = (&self.g[at.clone()], &self.kn[at.clone()]);
                    vectorized(Pass2Tile { x, g, kn, rows: &mut rows, pos, t, lab, opts, sc: &mut *sc });
                    let (xn, gn) = (next?.0, &next_g.as_ref()?[at]);
                    Some(vectorized(Pass1Tile { x: xn, u: Rows::Given(&rows), g: gn, pos, lab, sc }))
                },
            )
            .collect();
        let (xn, _) = next?;
        let pass1: Vec<(Vec<f64>, f64)> = pass1.into_iter().flatten().collect();
        Some(BdBackward::from_pass1(xn, lab, &next_imgs?, next_g?, &pos, &pass1))
    }
}

/// The upstream gradient of a first pass: a tile's rows of the whole `d`, or the rows
/// themselves.
#[derive(Clone, Copy)]
enum Rows<'a, 'b, T> {
    Of(&'a [T]),
    Given(&'a [&'b mut [T]]),
}

/// The first pass of [`bd_backward`] over a tile: its part of `h_c` and of `Σ u · G`.
struct Pass1Tile<'a, 'b, T> {
    x: &'a [T],
    u: Rows<'a, 'b, T>,
    /// `g_c` of the tile's image.
    g: &'a [T],
    pos: Pos,
    lab: &'a BdLabels,
    sc: &'a mut Scratch<T>,
}

impl<T: Real> pulp::WithSimd for Pass1Tile<'_, '_, T> {
    type Output = (Vec<f64>, f64);

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, simd: S) -> (Vec<f64>, f64) {
        let Self { x, u, g, pos, lab, sc } = self;
        let (c, p, len) = (lab.c, lab.p, pos.2);
        let mask = mask_of::<T>(lab, pos);
        let urows: Vec<&[T]> = match u {
            Rows::Of(u) => rows_of(u, pos, c, p),
            Rows::Given(rows) => rows.iter().map(|r| &r[..]).collect(),
        };
        let [mx, z, r, w] = &mut sc.px;
        let s = &mut sc.s[..c * len];
        softmax_tile(&rows_of(x, pos, c, p), s, mx, z);
        let (r, w, q) = (&mut r[..len], &mut w[..len], &mut mx[..len]);
        // r_p = Σ_c s_pc g_c, w_p = Σ_c s_pc u_pc and q_p = Σ_c s_pc u_pc g_c in one sweep.
        r.fill(T::zero());
        w.fill(T::zero());
        q.fill(T::zero());
        for ((srow, ur), &gc) in s.chunks_exact(len).zip(&urows).zip(g) {
            for ((((r, w), q), &s), &uu) in r.iter_mut().zip(w.iter_mut()).zip(q.iter_mut()).zip(srow).zip(ur.iter()) {
                let su = s * uu;
                *r += s * gc;
                *w += su;
                *q += su * gc;
            }
        }
        // h_c = Σ_p m_p s_pc (u_pc − w_p), the products into z first.
        let zt = &mut z[..len];
        let mut h = Vec::with_capacity(c);
        for (srow, ur) in s.chunks_exact(len).zip(&urows) {
            for (((o, &s), &uu), &w) in zt.iter_mut().zip(srow).zip(ur.iter()).zip(w.iter()) {
                *o = s * (uu - w);
            }
            h.push(masked_sum(simd, zt, mask));
        }
        // Σ_c u_pc G_pc = m_p (Σ_c u_pc s_pc g_c − r_p w_p).
        for (((o, &q), &r), &w) in zt.iter_mut().zip(q.iter()).zip(r.iter()).zip(w.iter()) {
            *o = q - r * w;
        }
        (h, masked_sum(simd, zt, mask))
    }
}

/// The second pass of [`bd_backward`] over a tile: the VJP (or `u − σ · VJP`) into its rows,
/// in place, then the tile's part of `adds`.
struct Pass2Tile<'a, 'b, T> {
    x: &'a [T],
    /// `g_c` and `k_c / N` of the tile's image.
    g: &'a [T],
    kn: &'a [T],
    rows: &'a mut [&'b mut [T]],
    pos: Pos,
    t: usize,
    lab: &'a BdLabels,
    opts: BackwardOpts<'a, T>,
    sc: &'a mut Scratch<T>,
}

impl<T: Real> pulp::WithSimd for Pass2Tile<'_, '_, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Self { x, g, kn, rows, pos, t, lab, opts, sc } = self;
        let (c, p, len) = (lab.c, lab.p, pos.2);
        let mask = mask_of::<T>(lab, pos);
        let [mx, z, r, w] = &mut sc.px;
        let s = &mut sc.s[..c * len];
        softmax_tile(&rows_of(x, pos, c, p), s, mx, z);
        let (r, w, sz) = (&mut r[..len], &mut w[..len], &mut mx[..len]);
        // r_p = Σ_c s_pc g_c and w_p = Σ_c s_pc u_pc in one sweep.
        r.fill(T::zero());
        w.fill(T::zero());
        for ((srow, ur), &gc) in s.chunks_exact(len).zip(rows.iter()).zip(g) {
            for (((r, w), &s), &uu) in r.iter_mut().zip(w.iter_mut()).zip(srow).zip(ur.iter()) {
                *r += s * gc;
                *w += s * uu;
            }
        }
        let zf = |uu: T, r: T, w: T, gc: T, kc: T| uu * (gc - r) - gc * w + kc;
        sz.fill(T::zero());
        for (((srow, ur), &gc), &kc) in s.chunks_exact(len).zip(rows.iter()).zip(g).zip(kn) {
            for ((((o, &s), &uu), &r), &w) in sz.iter_mut().zip(srow).zip(ur.iter()).zip(r.iter()).zip(w.iter()) {
                *o += s * zf(uu, r, w, gc, kc);
            }
        }
        for (((o, srow), &gc), &kc) in rows.iter_mut().zip(s.chunks_exact(len)).zip(g).zip(kn) {
            for (((((o, &s), &r), &w), &sz), &m) in
                o.iter_mut().zip(srow).zip(r.iter()).zip(w.iter()).zip(sz.iter()).zip(mask)
            {
                let uu = *o;
                let v = if m != T::zero() { s * (zf(uu, r, w, gc, kc) - sz) } else { T::zero() };
                *o = match opts.step {
                    Some(step) => uu - step * v,
                    None => v,
                };
            }
        }
        add_at(rows, opts.adds, t);
        add_rows(rows, opts.plus, pos, lab);
    }
}

/// The class sums left by a forward kernel, if they are still there.
fn take_sums(cache: &Mutex<Option<Vec<f64>>>) -> Option<Vec<f64>> {
    cache.lock().ok()?.take()
}

/// `G_BD` on logits (B, C, …) as a custom op with the labels on the host; backward through
/// [`BdVjp`].
pub(crate) struct BdGradOp {
    labels: Arc<BdLabels>,
    /// The class sums of the forward's softmax, for the backward.
    cache: Arc<Mutex<Option<Vec<f64>>>>,
}

impl BdGradOp {
    fn run<T: Real>(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        self.labels.check(l, "bd_grad_fused")?;
        let x = slice::<T>(s, l, "bd_grad_fused")?;
        let sums = class_sums(x, &self.labels);
        let (out, _) = bd_forward(x, &self.labels, &sums, ForwardOpts::default());
        if let Ok(mut c) = self.cache.lock() {
            *c = Some(sums);
        }
        Ok((T::to_cpu_storage_owned(out), l.shape().clone()))
    }
}

impl CustomOp1 for BdGradOp {
    fn name(&self) -> &'static str {
        "advent-bd-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        float_dispatch!(s.dtype(), "bd_grad_fused", |T| self.run::<T>(s, l))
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
    cache: Arc<Mutex<Option<Vec<f64>>>>,
}

impl BdVjp {
    fn run<T: Real>(&self, x: (&CpuStorage, &Layout), u: (&CpuStorage, &Layout)) -> Result<(CpuStorage, Shape)> {
        let what = "bd_grad_fused backward";
        self.labels.check(x.1, what)?;
        if x.1.dims() != u.1.dims() {
            bail!("{what}: gradient shape {:?} differs from the logits' {:?}", u.1.dims(), x.1.dims());
        }
        let (xs, us) = (slice::<T>(x.0, x.1, what)?, slice::<T>(u.0, u.1, what)?);
        let sums = take_sums(&self.cache).unwrap_or_else(|| class_sums(xs, &self.labels));
        let mut d = us.to_vec();
        bd_backward(xs, &mut d, &self.labels, &sums, BackwardOpts::default());
        Ok((T::to_cpu_storage_owned(d), x.1.shape().clone()))
    }
}

impl CustomOp2 for BdVjp {
    fn name(&self) -> &'static str {
        "advent-bd-grad-vjp"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        same_dtype(s1, s2, "bd_grad_fused backward")?;
        float_dispatch!(s1.dtype(), "bd_grad_fused backward", |T| self.run::<T>((s1, l1), (s2, l2)))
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
