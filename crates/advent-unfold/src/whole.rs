//! The whole K-layer unfolding of SPEC §3.3 on the CPU as one custom op, with a hand-written
//! backward: `x⁽⁰⁾ + x⁽ᴷ⁾` from the logits `x⁽⁰⁾` (B, C, P) and the layers' steps `(η_k α_k,
//! η_k γ_k)` as a (K, 2) tensor, both differentiable.
//!
//! Why one op: candle's backward makes a zeroed tensor and an addition for every gradient
//! it accumulates, so each full-size node of a layer (its output, the anchors' gather, the
//! scatter of `G_con`) cost two more passes over the logits and two fresh 24 MB buffers a
//! layer at training size. Here the upstream gradient runs back through the K layers in one
//! buffer.
//!
//! Per layer k, forward: `G_BD` and the step through the kernels of [`crate::fused`] (which
//! keep the softmax for the backward), then at the anchors: their logits `z` gathered, the
//! embeddings `e = softmax(z)`, the attention `y = Σ w^B e − Σ w^A e` of [`crate::nce`],
//! `h = y / τ`, `g = e ⊙ (h − e·h)` (0 for anchors without a loss), and `−η_k γ_k g` added
//! at the anchors. Backward with `d` the gradient of the layer's output: through the step
//! ([`crate::fused`]'s VJP), and at the anchors, with `q = Σ_c dg_c e_c`,
//! `∂e = dg ⊙ (h − e·h) − q h`, `∂h = e ⊙ (dg − q)`, the attention's own backward for
//! `∂h / τ`, and the softmax's `e ⊙ (∂e − e·∂e)` added into the logits' gradient. The
//! scalars get `−Σ d ⊙ G_BD` and `−Σ d_anchors ⊙ g`.
//!
//! The op keeps what the backward needs (each layer's softmax and its anchors' `e` and `h`)
//! until it is dropped, so the backward can run more than once. CPU tensors in f32 or f64
//! only; [`crate::Unfolding::forward_portable`] is the same computation in candle ops, and
//! the tests hold the two together and both to finite differences.

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType};

use crate::fused::{bd_backward, bd_forward, same_dtype, slice, BdCache, BdLabels, Real};
use crate::nce::{backward_all, forward_all, ImageRuns};

/// One layer's anchors: flat indices into the logits, anchor-major (N·C), their images and
/// class groups, and which anchors have a loss.
#[derive(Debug, Clone)]
pub(crate) struct LayerAnchors {
    pub idx: Arc<Vec<u32>>,
    pub n: usize,
    pub runs: Vec<ImageRuns>,
    pub valid: Vec<bool>,
}

/// What the forward keeps of one layer.
struct Kept {
    bd: BdCache,
    /// `e` and `h` at the anchors, (N·C) each, in the logits' dtype; empty without anchors.
    e: CpuStorage,
    h: CpuStorage,
}

/// The op: the labels' Bhattacharyya inputs, each layer's anchors (`None`: no anchor has a
/// loss) and τ; what the forward kept.
pub(crate) struct UnfoldOp {
    pub labels: Arc<BdLabels>,
    pub layers: Vec<Option<LayerAnchors>>,
    pub tau: f64,
    kept: Mutex<Vec<Kept>>,
}

impl UnfoldOp {
    pub(crate) fn new(labels: Arc<BdLabels>, layers: Vec<Option<LayerAnchors>>, tau: f64) -> Self {
        Self { labels, layers, tau, kept: Mutex::new(Vec::new()) }
    }
}

/// `softmax` over each row of `z` (rows of `c`), max subtracted.
fn softmax_rows<T: Real>(z: &[T], c: usize) -> Vec<T> {
    let mut out = vec![T::zero(); z.len()];
    for (o, r) in out.chunks_mut(c).zip(z.chunks(c)) {
        let m = r.iter().fold(T::NEG_INFINITY, |m, &v| if v > m { v } else { m });
        let mut sum = T::zero();
        for (o, &v) in o.iter_mut().zip(r) {
            *o = (v - m).exp_();
            sum += *o;
        }
        let inv = T::one() / sum;
        o.iter_mut().for_each(|o| *o *= inv);
    }
    out
}

fn dot<T: Real>(a: &[T], b: &[T]) -> T {
    a.iter().zip(b).fold(T::zero(), |s, (&x, &y)| s + x * y)
}

fn host<T: WithDType>(t: &Tensor) -> Result<Vec<T>> {
    t.flatten_all()?.to_vec1::<T>()
}

/// The steps `(η_k α_k, η_k γ_k)` of every layer from the (K, 2) storage.
fn steps<T: Real>(s: &CpuStorage, l: &Layout, k: usize) -> Result<Vec<T>> {
    if l.dims() != [k, 2] {
        bail!("Unfolding op: steps of shape {:?}, want [{k}, 2]", l.dims());
    }
    Ok(slice::<T>(s, l, "Unfolding op")?.to_vec())
}

impl UnfoldOp {
    fn forward<T: Real>(&self, x0: &[T], steps: &[T], dev: &candle_core::Device) -> Result<Vec<T>> {
        let c = self.labels.c();
        let mut x = x0.to_vec();
        let mut kept = Vec::with_capacity(self.layers.len());
        for (k, layer) in self.layers.iter().enumerate() {
            let (mut out, bd) = bd_forward(&x, &self.labels, Some(steps[2 * k]));
            let (e, h) = match layer {
                None => (Vec::new(), Vec::new()),
                Some(a) => {
                    let z: Vec<T> = a.idx.iter().map(|&i| x[i as usize]).collect();
                    let e = softmax_rows(&z, c);
                    let y = host::<T>(&forward_all::<T>(&Tensor::from_slice(&e, (a.n, c), dev)?, &a.runs, self.tau)?)?;
                    let inv_tau = T::from_f64(1.0 / self.tau);
                    let h: Vec<T> = y.iter().map(|&v| v * inv_tau).collect();
                    let step = steps[2 * k + 1];
                    for (j, (er, hr)) in e.chunks(c).zip(h.chunks(c)).enumerate() {
                        if !a.valid[j] {
                            continue;
                        }
                        let m = dot(er, hr);
                        for (ch, (&ev, &hv)) in er.iter().zip(hr).enumerate() {
                            out[a.idx[j * c + ch] as usize] -= step * (ev * (hv - m));
                        }
                    }
                    (e, h)
                }
            };
            kept.push(Kept { bd, e: T::to_cpu_storage_owned(e), h: T::to_cpu_storage_owned(h) });
            x = out;
        }
        for (o, &v) in x.iter_mut().zip(x0) {
            *o += v;
        }
        *self.kept.lock().map_err(|_| candle_core::Error::Msg("Unfolding op: poisoned lock".into()))? = kept;
        Ok(x)
    }

    /// The gradients for `x⁽⁰⁾` and the steps, from the upstream gradient `u`.
    fn backward<T: Real>(&self, u: &[T], steps: &[T], dev: &candle_core::Device) -> Result<(Vec<T>, Vec<T>)> {
        let c = self.labels.c();
        let kept = self.kept.lock().map_err(|_| candle_core::Error::Msg("Unfolding op: poisoned lock".into()))?;
        if kept.len() != self.layers.len() {
            bail!("Unfolding op: backward before forward");
        }
        let mut d = u.to_vec();
        let mut dsteps = vec![T::zero(); steps.len()];
        for (k, layer) in self.layers.iter().enumerate().rev() {
            let kp = &kept[k];
            // `bd_backward` reads its first argument only to recompute a missing softmax; the
            // kept one is always there, so the layer's input is not needed (nor kept).
            let (mut dx, dbd) = bd_backward(&d, &d, &self.labels, Some(steps[2 * k]), Some(&kp.bd))?;
            dsteps[2 * k] = T::from_f64(dbd);
            if let Some(a) = layer {
                let (e, h) = (kp.e.as_slice::<T>()?, kp.h.as_slice::<T>()?);
                let step = steps[2 * k + 1];
                let mut dstep = T::zero();
                let mut de = vec![T::zero(); a.n * c];
                let mut dh = vec![T::zero(); a.n * c];
                let mut dg = vec![T::zero(); c];
                for j in 0..a.n {
                    if !a.valid[j] {
                        continue;
                    }
                    let (er, hr) = (&e[j * c..(j + 1) * c], &h[j * c..(j + 1) * c]);
                    let m = dot(er, hr);
                    // With d the gradient at the anchor: the step's own gradient is −Σ d ⊙ g,
                    // and dg = −step · d.
                    for (ch, v) in dg.iter_mut().enumerate() {
                        *v = d[a.idx[j * c + ch] as usize];
                    }
                    dstep -= (0..c).fold(T::zero(), |s, ch| s + dg[ch] * er[ch] * (hr[ch] - m));
                    dg.iter_mut().for_each(|v| *v = T::zero() - step * *v);
                    let q = dot(&dg, er);
                    for ch in 0..c {
                        de[j * c + ch] = dg[ch] * (hr[ch] - m) - q * hr[ch];
                        dh[j * c + ch] = er[ch] * (dg[ch] - q);
                    }
                }
                dsteps[2 * k + 1] = dstep;
                let inv_tau = T::from_f64(1.0 / self.tau);
                let dy: Vec<T> = dh.iter().map(|&v| v * inv_tau).collect();
                let et = Tensor::from_slice(e, (a.n, c), dev)?;
                let de_att =
                    host::<T>(&backward_all::<T>(&et, &Tensor::from_slice(&dy, (a.n, c), dev)?, &a.runs, self.tau)?)?;
                // Through the anchors' softmax, ∂e = de + the attention's part, into the logits.
                for (j, (er, (dej, daj))) in e.chunks(c).zip(de.chunks_mut(c).zip(de_att.chunks(c))).enumerate() {
                    dej.iter_mut().zip(daj).for_each(|(v, &w)| *v += w);
                    let s = dot(er, dej);
                    for (ch, (&ev, &dv)) in er.iter().zip(dej.iter()).enumerate() {
                        dx[a.idx[j * c + ch] as usize] += ev * (dv - s);
                    }
                }
            }
            d = dx;
        }
        for (o, &v) in d.iter_mut().zip(u) {
            *o += v;
        }
        Ok((d, dsteps))
    }
}

impl CustomOp2 for UnfoldOp {
    fn name(&self) -> &'static str {
        "advent-unfolding"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        fn go<T: Real>(
            op: &UnfoldOp,
            x: (&CpuStorage, &Layout),
            s: (&CpuStorage, &Layout),
        ) -> Result<(CpuStorage, Shape)> {
            op.labels.check(x.1, "Unfolding op")?;
            let steps = steps::<T>(s.0, s.1, op.layers.len())?;
            let out = op.forward::<T>(slice::<T>(x.0, x.1, "Unfolding op")?, &steps, &candle_core::Device::Cpu)?;
            Ok((T::to_cpu_storage_owned(out), x.1.shape().clone()))
        }
        same_dtype(s1, s2, "Unfolding op")?;
        match s1.dtype() {
            DType::F32 => go::<f32>(self, (s1, l1), (s2, l2)),
            DType::F64 => go::<f64>(self, (s1, l1), (s2, l2)),
            d => bail!("Unfolding op CPU kernel: unsupported dtype {d:?}"),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        steps: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        fn go<T: Real>(
            op: &UnfoldOp,
            x: &Tensor,
            steps: &Tensor,
            grad: &Tensor,
        ) -> Result<(Option<Tensor>, Option<Tensor>)> {
            let (u, s) = (host::<T>(grad)?, host::<T>(steps)?);
            let (dx, ds) = op.backward::<T>(&u, &s, x.device())?;
            Ok((
                Some(Tensor::from_vec(dx, x.shape(), x.device())?),
                Some(Tensor::from_vec(ds, steps.shape(), x.device())?),
            ))
        }
        match x.dtype() {
            DType::F32 => go::<f32>(self, x, steps, grad),
            DType::F64 => go::<f64>(self, x, steps, grad),
            d => bail!("Unfolding op backward: unsupported dtype {d:?}"),
        }
    }
}
