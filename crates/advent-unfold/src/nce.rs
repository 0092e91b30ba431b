//! The InfoNCE attention of the unfolding (SPEC §3.2) on the CPU, with its own backward:
//! for the anchor embeddings `e` (N, C) of a layer, `Σ_k w^B_ak e_k − Σ_u w^A_au e_u` per
//! anchor (τ times `h_a`), keys not detached, where `w^B` is the softmax of `e_a·e_k/τ` over
//! the other anchors of the image and `w^A` over the other anchors of its class.
//!
//! Per image the similarities `S = E Eᵀ/τ` and the products with `E` run through candle's
//! matmul (gemm); the masked softmaxes are one host pass over `S` (rows in parallel), which
//! writes `w^B` as an (n, n) matrix and `w^A` as one small block per class (anchors are
//! grouped by class, so `U_a` is a contiguous block), where the composition of candle ops
//! makes a dozen passes over (n, n) matrices and their gradients. Anchors without a loss
//! (empty `U_a` or `V_a`) get zero rows: their output is multiplied by 0 downstream anyway.
//!
//! Backward, with `Ȳ` the upstream gradient, `M = Ȳ Eᵀ`, `ρ^X_a = Σ_k w^X_ak M_ak`,
//! `S̄_ak = w^B_ak (M_ak − ρ^B_a) − w^A_ak (M_ak − ρ^A_a)`:
//! `Ē = (w^B − w^A)ᵀ Ȳ + (S̄ + S̄ᵀ) E / τ` (keys directly, then through the similarities of
//! both the anchor and the key). Used only for CPU tensors in f32 or f64.

use std::sync::{Arc, Mutex};

use candle_core::{bail, CpuStorage, CustomOp1, DType, Layout, Result, Shape, Storage, StorageRef, Tensor, WithDType};
use rayon::prelude::*;

use crate::fused::Real;

/// The host data of a contiguous CPU tensor, held under its storage's read lock.
struct Host<'a> {
    guard: StorageRef<'a>,
    lo: usize,
    hi: usize,
}

impl<'a> Host<'a> {
    fn new(t: &'a Tensor) -> Result<Self> {
        let (guard, l) = t.storage_and_layout();
        let Some((lo, hi)) = l.contiguous_offsets() else { bail!("InfoNCE kernel: tensor is not contiguous") };
        Ok(Self { guard, lo, hi })
    }

    fn slice<T: WithDType>(&self) -> Result<&[T]> {
        match &*self.guard {
            Storage::Cpu(cpu) => Ok(&cpu.as_slice::<T>()?[self.lo..self.hi]),
            _ => bail!("InfoNCE kernel: needs a CPU tensor"),
        }
    }
}

/// One image's anchors: global rows `start..start + n`, class groups `(first, len)` local to
/// the image, and which anchors have a loss.
#[derive(Debug, Clone)]
pub(crate) struct ImageRuns {
    pub start: usize,
    pub n: usize,
    pub groups: Vec<(usize, usize)>,
    pub valid: Vec<bool>,
}

impl ImageRuns {
    /// The group index of every local anchor.
    fn group_of(&self) -> Vec<usize> {
        let mut out = vec![0; self.n];
        for (gi, &(g0, len)) in self.groups.iter().enumerate() {
            out[g0..g0 + len].fill(gi);
        }
        out
    }

    /// Offsets of the groups' `len²` blocks in one concatenated vector, and its length.
    fn block_offsets(&self) -> (Vec<usize>, usize) {
        let mut off = Vec::with_capacity(self.groups.len());
        let mut total = 0;
        for &(_, len) in &self.groups {
            off.push(total);
            total += len * len;
        }
        (off, total)
    }
}

/// The maximum of `v` (−∞ when empty), with eight running maxima so that it vectorises.
fn max8<T: Real>(v: &[T]) -> T {
    let mut acc = [T::NEG_INFINITY; 8];
    let mut chunks = v.chunks_exact(8);
    for ch in &mut chunks {
        for (a, &x) in acc.iter_mut().zip(ch) {
            *a = if x > *a { x } else { *a };
        }
    }
    acc.iter().chain(chunks.remainder()).fold(T::NEG_INFINITY, |m, &x| if x > m { x } else { m })
}

/// The softmax of `row` over `lo..hi` without `skip`, written to `out[0..hi − lo]` (0 at
/// `skip`); log-sum-exp with the max subtracted.
fn softmax_skip<T: Real>(row: &[T], lo: usize, hi: usize, skip: usize, out: &mut [T]) {
    let part = &row[lo..hi];
    let me = skip - lo;
    let m = max8(&part[..me]);
    let m2 = max8(&part[me + 1..]);
    let m = if m2 > m { m2 } else { m };
    for (o, &v) in out.iter_mut().zip(part) {
        *o = (v - m).exp_();
    }
    out[me] = T::zero();
    // Eight running sums, so that the reduction vectorises.
    let mut acc = [T::zero(); 8];
    let mut chunks = out.chunks_exact(8);
    for ch in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(ch) {
            *a += v;
        }
    }
    let z = acc.iter().chain(chunks.remainder()).fold(T::zero(), |z, &v| z + v);
    let iz = T::one() / z;
    for o in out.iter_mut() {
        *o *= iz;
    }
}

/// What the forward leaves for the backward, per image: `w^B` (n, n) and the `w^A` blocks
/// (concatenated, 1-D), both in the embeddings' dtype.
struct Saved {
    runs: ImageRuns,
    wb: Tensor,
    wa: Tensor,
}

/// The forward of one image: `(Y, saved)` with `Y = (w^B − w^A) E` (n, C).
fn forward_image<T: Real>(e: &Tensor, runs: &ImageRuns, tau: f64) -> Result<(Tensor, Saved)> {
    let (n, dev) = (runs.n, e.device());
    let ei = e.narrow(0, runs.start, n)?; // (n, C)
    let c = ei.dim(1)?;
    let s = (&ei / tau)?.matmul(&ei.t()?)?; // (n, n)
    let (off, total) = runs.block_offsets();
    let (s_h, e_h) = (Host::new(&s)?, Host::new(&ei)?);
    let (s, ev) = (s_h.slice::<T>()?, e_h.slice::<T>()?);
    let mut wb = vec![T::zero(); n * n];
    wb.par_chunks_mut(n.max(1)).enumerate().for_each(|(a, out)| {
        if runs.valid[a] {
            softmax_skip(&s[a * n..(a + 1) * n], 0, n, a, out);
        }
    });
    // One (len, len) block of w^A and its rows of Σ_u w^A_au e_u per group.
    let blocks: Vec<(Vec<T>, Vec<T>)> = runs
        .groups
        .par_iter()
        .map(|&(g0, len)| {
            let mut w = vec![T::zero(); len * len];
            let mut y = vec![T::zero(); len * c];
            for i in 0..len {
                let a = g0 + i;
                if !runs.valid[a] {
                    continue;
                }
                let wrow = &mut w[i * len..(i + 1) * len];
                softmax_skip(&s[a * n..(a + 1) * n], g0, g0 + len, a, wrow);
                let yrow = &mut y[i * c..(i + 1) * c];
                for (j, &wv) in wrow.iter().enumerate() {
                    for (yv, &ekv) in yrow.iter_mut().zip(&ev[(g0 + j) * c..(g0 + j + 1) * c]) {
                        *yv += wv * ekv;
                    }
                }
            }
            (w, y)
        })
        .collect();
    let mut wa = vec![T::zero(); total];
    let mut ya = vec![T::zero(); n * c];
    for ((&(g0, len), &o), (w, y)) in runs.groups.iter().zip(&off).zip(blocks) {
        wa[o..o + len * len].copy_from_slice(&w);
        ya[g0 * c..(g0 + len) * c].copy_from_slice(&y);
    }
    drop((s_h, e_h));
    let wb = Tensor::from_vec(wb, (n, n), dev)?;
    let y = (wb.matmul(&ei)? - Tensor::from_vec(ya, (n, c), dev)?)?;
    Ok((y, Saved { runs: runs.clone(), wb, wa: Tensor::from_vec(wa, total, dev)? }))
}

/// The backward of one image: `Ē` (n, C) for the upstream gradient `ȳ` (n, C).
fn backward_image<T: Real>(e: &Tensor, ybar: &Tensor, sv: &Saved, tau: f64) -> Result<Tensor> {
    let runs = &sv.runs;
    let (n, dev) = (runs.n, e.device());
    let ei = e.narrow(0, runs.start, n)?.contiguous()?; // (n, C)
    let c = ei.dim(1)?;
    let ybar = ybar.contiguous()?;
    let group_of = runs.group_of();
    let (off, _) = runs.block_offsets();
    let m = ybar.matmul(&ei.t()?)?; // M_ak = ȳ_a · e_k, (n, n)
    let mut sbar = vec![T::zero(); n * n];
    let (m_h, wb_h, wa_h, yb_h) = (Host::new(&m)?, Host::new(&sv.wb)?, Host::new(&sv.wa)?, Host::new(&ybar)?);
    let (m, wb, wa, yb) = (m_h.slice::<T>()?, wb_h.slice::<T>()?, wa_h.slice::<T>()?, yb_h.slice::<T>()?);
    sbar.par_chunks_mut(n.max(1)).enumerate().for_each(|(a, out)| {
        if !runs.valid[a] {
            return;
        }
        let (mr, wr) = (&m[a * n..(a + 1) * n], &wb[a * n..(a + 1) * n]);
        let rho_b = mr.iter().zip(wr).fold(T::zero(), |acc, (&m, &w)| acc + m * w);
        for ((o, &m), &w) in out.iter_mut().zip(mr).zip(wr) {
            *o = w * (m - rho_b);
        }
        let gi = group_of[a];
        let (g0, len) = runs.groups[gi];
        let i = a - g0;
        let war = &wa[off[gi] + i * len..off[gi] + (i + 1) * len];
        let mg = &mr[g0..g0 + len];
        let rho_a = mg.iter().zip(war).fold(T::zero(), |acc, (&m, &w)| acc + m * w);
        for ((o, &m), &w) in out[g0..g0 + len].iter_mut().zip(mg).zip(war) {
            *o -= w * (m - rho_a);
        }
    });
    // The w^A part of the key gradient, Σ_a w^A_ak ȳ_a, per group.
    let blocks: Vec<Vec<T>> = runs
        .groups
        .par_iter()
        .zip(&off)
        .map(|(&(g0, len), &o)| {
            let mut k = vec![T::zero(); len * c];
            for i in 0..len {
                let yrow = &yb[(g0 + i) * c..(g0 + i + 1) * c];
                for j in 0..len {
                    let w = wa[o + i * len + j];
                    for (kv, &yv) in k[j * c..(j + 1) * c].iter_mut().zip(yrow) {
                        *kv += w * yv;
                    }
                }
            }
            k
        })
        .collect();
    let mut ka = vec![T::zero(); n * c];
    for (&(g0, len), k) in runs.groups.iter().zip(blocks) {
        ka[g0 * c..(g0 + len) * c].copy_from_slice(&k);
    }
    drop((m_h, wb_h, wa_h, yb_h));
    let sbar = Tensor::from_vec(sbar, (n, n), dev)?;
    let keys = (sv.wb.t()?.matmul(&ybar)? - Tensor::from_vec(ka, (n, c), dev)?)?;
    let sims = ((sbar.matmul(&ei)? + sbar.t()?.matmul(&ei)?)? / tau)?;
    keys + sims
}

/// Hands the precomputed forward result to the graph of `e`, with the backward above.
struct NceAttach {
    out: Mutex<Option<Tensor>>,
    saved: Arc<Vec<Saved>>,
    tau: f64,
}

fn take_out<T: WithDType>(y: &Tensor) -> Result<(CpuStorage, Shape)> {
    Ok((T::to_cpu_storage_owned(y.flatten_all()?.to_vec1::<T>()?), y.shape().clone()))
}

impl CustomOp1 for NceAttach {
    fn name(&self) -> &'static str {
        "advent-info-nce-attend"
    }

    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        let y = self.out.lock().map_err(|_| candle_core::Error::Msg("InfoNCE attend: poisoned lock".into()))?.take();
        let Some(y) = y else { bail!("InfoNCE attend: the forward result was already taken") };
        match y.dtype() {
            DType::F32 => take_out::<f32>(&y),
            DType::F64 => take_out::<f64>(&y),
            d => bail!("InfoNCE attend CPU kernel: unsupported dtype {d:?}"),
        }
    }

    fn bwd(&self, e: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let e = e.detach().contiguous()?;
        let (n_all, c) = e.dims2()?;
        let mut parts = Vec::with_capacity(self.saved.len() + 1);
        let mut next = 0;
        for sv in self.saved.iter() {
            if sv.runs.start > next {
                parts.push(Tensor::zeros((sv.runs.start - next, c), e.dtype(), e.device())?);
            }
            let ybar = grad.narrow(0, sv.runs.start, sv.runs.n)?;
            parts.push(match e.dtype() {
                DType::F32 => backward_image::<f32>(&e, &ybar, sv, self.tau)?,
                DType::F64 => backward_image::<f64>(&e, &ybar, sv, self.tau)?,
                d => bail!("InfoNCE attend backward: unsupported dtype {d:?}"),
            });
            next = sv.runs.start + sv.runs.n;
        }
        if next < n_all {
            parts.push(Tensor::zeros((n_all - next, c), e.dtype(), e.device())?);
        }
        Ok(Some(Tensor::cat(&parts, 0)?))
    }
}

/// `Σ_k w^B_ak e_k − Σ_u w^A_au e_u` for every anchor of `e` (N, C), a CPU tensor in f32 or
/// f64, images and class groups given by `images` (covering the rows of `e` in order);
/// rows of anchors without a loss are 0. Differentiable with respect to `e` (keys included).
pub(crate) fn attend_diff(e: &Tensor, images: &[ImageRuns], tau: f64) -> Result<Tensor> {
    let (n_all, c) = e.dims2()?;
    let ed = e.detach().contiguous()?;
    let mut parts = Vec::with_capacity(images.len() + 1);
    let mut saved = Vec::with_capacity(images.len());
    let mut next = 0;
    for runs in images.iter().filter(|r| r.n > 0) {
        if runs.start > next {
            parts.push(Tensor::zeros((runs.start - next, c), e.dtype(), e.device())?);
        }
        let (y, sv) = match e.dtype() {
            DType::F32 => forward_image::<f32>(&ed, runs, tau)?,
            DType::F64 => forward_image::<f64>(&ed, runs, tau)?,
            d => bail!("InfoNCE attend: unsupported dtype {d:?}"),
        };
        parts.push(y);
        saved.push(sv);
        next = runs.start + runs.n;
    }
    if next < n_all {
        parts.push(Tensor::zeros((n_all - next, c), e.dtype(), e.device())?);
    }
    let y = Tensor::cat(&parts, 0)?;
    e.apply_op1(NceAttach { out: Mutex::new(Some(y)), saved: Arc::new(saved), tau })
}

#[cfg(test)]
mod tests {
    use super::{attend_diff, ImageRuns};
    use advent_testkit::{assert_close, check_grad, rand_tensor, to_vec};
    use candle_core::{DType, Device, Result, Tensor, Var};

    /// Two images: 7 anchors in groups (3, 1, 3) (the single one has no loss), then 5 of one
    /// class (no loss: empty V); then 6 in groups (2, 4).
    fn runs() -> Vec<ImageRuns> {
        let img = |start: usize, groups: &[(usize, usize)], one_class: bool| {
            let n: usize = groups.iter().map(|g| g.1).sum();
            let valid = groups.iter().flat_map(|&(_, len)| std::iter::repeat_n(len > 1 && !one_class, len)).collect();
            ImageRuns { start, n, groups: groups.to_vec(), valid }
        };
        vec![img(0, &[(0, 3), (3, 1), (4, 3)], false), img(7, &[(0, 5)], true), img(12, &[(0, 2), (2, 4)], false)]
    }

    /// Embeddings: rows of a softmax of random logits, (18, 4).
    fn embeddings(seed: u64) -> Result<Tensor> {
        let x = (rand_tensor(&[18, 4], seed, &Device::Cpu)? * 2.0)?;
        let e = x.exp()?;
        e.broadcast_div(&e.sum_keepdim(1)?)
    }

    /// A plain host loop over the definition with raw `exp`.
    fn reference(e: &[f64], c: usize, runs: &[ImageRuns], tau: f64) -> Vec<f64> {
        let mut out = vec![0.0; e.len()];
        let dot = |a: usize, k: usize| (0..c).map(|j| e[a * c + j] * e[k * c + j]).sum::<f64>() / tau;
        for r in runs {
            for &(g0, len) in &r.groups {
                for i in 0..len {
                    let a = r.start + g0 + i;
                    if !r.valid[g0 + i] {
                        continue;
                    }
                    let keys_b: Vec<usize> = (r.start..r.start + r.n).filter(|&k| k != a).collect();
                    let keys_a: Vec<usize> = (r.start + g0..r.start + g0 + len).filter(|&k| k != a).collect();
                    for (keys, sign) in [(keys_b, 1.0), (keys_a, -1.0)] {
                        let w: Vec<f64> = keys.iter().map(|&k| dot(a, k).exp()).collect();
                        let z: f64 = w.iter().sum();
                        for (&k, wk) in keys.iter().zip(&w) {
                            for j in 0..c {
                                out[a * c + j] += sign * wk / z * e[k * c + j];
                            }
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn forward_matches_reference() -> Result<()> {
        let e = embeddings(1)?;
        let got = to_vec(&attend_diff(&e, &runs(), 0.1)?)?;
        assert_close(&got, &reference(&to_vec(&e)?, 4, &runs(), 0.1), 1e-12, "attend_diff f64");
        let got = to_vec(&attend_diff(&e.to_dtype(DType::F32)?, &runs(), 0.1)?)?;
        assert_close(&got, &reference(&to_vec(&e)?, 4, &runs(), 0.1), 1e-5, "attend_diff f32");
        Ok(())
    }

    #[test]
    fn backward_finite_differences() -> Result<()> {
        for (seed, tau) in [(2, 0.1), (3, 0.5)] {
            check_grad(|e| attend_diff(e, &runs(), tau), &embeddings(seed)?, 1e-6)?;
        }
        Ok(())
    }

    /// A second backward through the same graph gives the same gradient (nothing consumed).
    #[test]
    fn backward_twice() -> Result<()> {
        let e = Var::from_tensor(&embeddings(4)?)?;
        let r = rand_tensor(&[18, 4], 5, &Device::Cpu)?;
        let loss = (attend_diff(e.as_tensor(), &runs(), 0.1)? * &r)?.sum_all()?;
        let g1 = to_vec(loss.backward()?.get(e.as_tensor()).expect("gradient"))?;
        let g2 = to_vec(loss.backward()?.get(e.as_tensor()).expect("gradient"))?;
        assert_eq!(g1, g2);
        Ok(())
    }
}
