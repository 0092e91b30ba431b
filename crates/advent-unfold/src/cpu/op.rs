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
//! Per layer k, forward: at the anchors of the layer's input, their logits `z` gathered, the
//! embeddings `e = softmax(z)`, the attention `y = Σ w^B e − Σ w^A e` of [`super::nce`],
//! `h = y / τ`, `g = e ⊙ (h − e·h)` (0 for anchors without a loss); then one pass of
//! [`super::bd`]'s forward kernel over the logits writes the step `x − η_k α_k G_BD`, adds
//! `−η_k γ_k g` at the anchors, and sums the softmax of the result for the next layer's `G_BD`
//! (the last layer adds `x⁽⁰⁾` instead). Backward with `d` the gradient of the layer's output:
//! at the anchors, with `q = Σ_c dg_c e_c`, `∂e = dg ⊙ (h − e·h) − q h`, `∂h = e ⊙ (dg − q)`,
//! the attention's own backward for `∂h / τ`, and the softmax's `e ⊙ (∂e − e·∂e)`; then
//! [`super::bd`]'s VJP turns `d` in place into the gradient of the layer's input and adds
//! the anchors' part (its second pass on each tile runs together with the next layer's
//! first). The scalars get `−Σ d ⊙ G_BD` and `−Σ d_anchors ⊙ g`.
//!
//! The op keeps what the backward needs until it is dropped, so the backward can run more than
//! once: every layer's input `x⁽ᵏ⁾` for k ≥ 1 (`x⁽⁰⁾` is the op's argument), its class sums and
//! its anchors' `e` and `h`. When it is dropped, the kept inputs go back to the module's
//! [`Buffers`] for the next op's layer outputs. The softmax is recomputed wherever it is
//! needed, which costs less than writing and reading it back. CPU tensors in f32 or f64 only;
//! [`crate::Unfolding::forward_portable`] is the same computation in candle ops, and the tests
//! hold the two together and both to finite differences.

use std::sync::{Arc, Mutex};

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Storage, Tensor, WithDType};

use rayon::prelude::*;

use super::bd::{bd_forward_into, class_sums, tile_lists, BackwardOpts, BdBackward, BdLabels, ForwardOpts, PixelAdds};
use super::nce::{backward_all, forward_all, ImageRuns};
use super::simd::{vectorized, Real};
use super::{same_dtype, slice};

/// One layer's anchors: flat indices into the logits, anchor-major (N·C), their images and
/// class groups, and which anchors have a loss.
#[derive(Debug, Clone)]
pub(crate) struct LayerAnchors {
    pub idx: Arc<Vec<u32>>,
    pub n: usize,
    pub runs: Vec<ImageRuns>,
    pub valid: Vec<bool>,
}

/// A layer's anchors with their pixels listed per tile of the kernels ([`PixelAdds`]).
struct Layer {
    a: LayerAnchors,
    tiles: Vec<Vec<(u32, u32)>>,
}

/// What the forward keeps of one layer.
struct Kept {
    /// The class sums of the softmax of the layer's input.
    sums: Vec<f64>,
    /// `e` and `h` at the anchors, (N·C) each, in the logits' dtype; empty without anchors.
    e: CpuStorage,
    h: CpuStorage,
}

/// What the forward keeps: each layer's [`Kept`] and the inputs of layers 1..K.
struct State {
    layers: Vec<Kept>,
    inputs: Vec<CpuStorage>,
}

/// Logits-sized buffers handed back by dropped ops for the next one's layer outputs, in f32
/// and f64; owned by the [`crate::Unfolding`] module, shared by its ops. Why: each
/// intermediate layer's output is a fresh 24 MB at training size, which the allocator either
/// zero-fills or maps as fresh pages that fault on first write (measured in the training
/// step: 5% of the op's time); the kept inputs of one step's op serve the next step's.
#[derive(Default)]
pub(crate) struct Buffers {
    f32: Mutex<Vec<Vec<f32>>>,
    f64: Mutex<Vec<Vec<f64>>>,
}

/// At most this many buffers are kept (a K-layer op returns K − 1).
const KEEP_BUFFERS: usize = 16;

impl std::fmt::Debug for Buffers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n32 = self.f32.lock().map(|v| v.len()).unwrap_or(0);
        let n64 = self.f64.lock().map(|v| v.len()).unwrap_or(0);
        write!(f, "Buffers {{ f32: {n32}, f64: {n64} }}")
    }
}

impl Buffers {
    fn of<T: Real>(&self) -> Option<&Mutex<Vec<Vec<T>>>> {
        let any: &dyn std::any::Any = match T::DTYPE {
            DType::F32 => &self.f32,
            DType::F64 => &self.f64,
            _ => return None,
        };
        any.downcast_ref()
    }

    /// A buffer of exactly `len` values (contents unspecified), or a new one from [`zeros`].
    fn take<T: Real>(&self, len: usize) -> Vec<T> {
        let found = self.of::<T>().and_then(|m| {
            let mut v = m.lock().ok()?;
            let i = v.iter().position(|b| b.len() == len)?;
            Some(v.swap_remove(i))
        });
        found.unwrap_or_else(|| zeros(len))
    }

    /// Keeps `buf` for a later [`Buffers::take`] (dropped when [`KEEP_BUFFERS`] are kept).
    fn give<T: Real>(&self, buf: Vec<T>) {
        if let Some(mut v) = self.of::<T>().and_then(|m| m.lock().ok()) {
            if v.len() < KEEP_BUFFERS {
                v.push(buf);
            }
        }
    }
}

/// The op: the labels' Bhattacharyya inputs, each layer's anchors (`None`: no anchor has a
/// loss) and τ; what the forward kept, and where its buffers go when it is dropped.
pub(crate) struct UnfoldOp {
    labels: Arc<BdLabels>,
    layers: Vec<Option<Layer>>,
    tau: f64,
    kept: Mutex<Option<State>>,
    buffers: Arc<Buffers>,
}

impl Drop for UnfoldOp {
    fn drop(&mut self) {
        let state = self.kept.get_mut().ok().and_then(|s| s.take());
        for input in state.into_iter().flat_map(|s| s.inputs) {
            match input {
                CpuStorage::F32(v) => self.buffers.give(v),
                CpuStorage::F64(v) => self.buffers.give(v),
                _ => {}
            }
        }
    }
}

impl UnfoldOp {
    pub(crate) fn new(
        labels: Arc<BdLabels>,
        layers: Vec<Option<LayerAnchors>>,
        tau: f64,
        buffers: Arc<Buffers>,
    ) -> Self {
        let (c, p) = (labels.c(), labels.p());
        let layers = layers
            .into_iter()
            .map(|a| {
                a.map(|a| {
                    // Anchor j's pixel from its channel-0 index b·C·P + p.
                    let pixels = a.idx.iter().step_by(c.max(1)).map(|&i| (i as usize / (c * p), i as usize % (c * p)));
                    Layer { tiles: tile_lists(&labels, pixels), a }
                })
            })
            .collect();
        Self { labels, layers, tau, kept: Mutex::new(None), buffers }
    }
}

/// Anchors per task of the per-anchor loops ([`softmax_rows`], the anchors' parts of the
/// forward and the backward), which run in parallel; their sums are added task by task in
/// order, so the results do not depend on the thread count.
const ANCHORS_PER_TASK: usize = 256;

/// `softmax` over each row of `z` (rows of `c`), max subtracted, in parallel; each task a
/// [`vectorized`] kernel, as [`Real::exp_`] must be.
fn softmax_rows<T: Real>(z: &[T], c: usize) -> Vec<T> {
    struct Rows<'a, T>(&'a [T], &'a mut [T], usize);
    impl<T: Real> pulp::WithSimd for Rows<'_, T> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) {
            let Self(z, out, c) = self;
            for (o, r) in out.chunks_mut(c).zip(z.chunks(c)) {
                let mut m = T::NEG_INFINITY;
                for &v in r {
                    m = m.max_(v);
                }
                let mut sum = T::zero();
                for (o, &v) in o.iter_mut().zip(r) {
                    *o = (v - m).exp_();
                    sum += *o;
                }
                let inv = T::one() / sum;
                for o in o.iter_mut() {
                    *o *= inv;
                }
            }
        }
    }
    let mut out = vec![T::zero(); z.len()];
    let task = ANCHORS_PER_TASK * c.max(1);
    out.par_chunks_mut(task).zip(z.par_chunks(task)).for_each(|(o, z)| vectorized(Rows(z, o, c)));
    out
}

/// `src` at the flat indices `idx`, in parallel: the anchors' values, C rows a pixel apart,
/// scattered reads over the logits.
fn gather<T: Real>(src: &[T], idx: &[u32]) -> Vec<T> {
    idx.par_iter().map(|&i| src[i as usize]).collect()
}

/// `len` zeros, written in parallel (and so are the fresh pages' first-touch faults).
fn zeros<T: Real>(len: usize) -> Vec<T> {
    (0..len).into_par_iter().map(|_| T::zero()).collect()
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

fn poisoned<E>(_: E) -> candle_core::Error {
    candle_core::Error::Msg("Unfolding op: poisoned lock".into())
}

impl UnfoldOp {
    fn forward<T: Real>(&self, x0: &[T], steps: &[T]) -> Result<Vec<T>> {
        let (lab, c) = (&*self.labels, self.labels.c());
        let mut state = State { layers: Vec::with_capacity(self.layers.len()), inputs: Vec::new() };
        if self.layers.is_empty() {
            *self.kept.lock().map_err(poisoned)? = Some(state);
            return Ok(x0.iter().map(|&v| v + v).collect());
        }
        let mut out = Vec::new();
        let mut sums = class_sums(x0, lab);
        let inv_tau = T::from_f64(1.0 / self.tau);
        for (k, layer) in self.layers.iter().enumerate() {
            let last = k + 1 == self.layers.len();
            let prev: &[T] = if k == 0 { x0 } else { state.inputs[k - 1].as_slice::<T>()? };
            // −η_k γ_k g at the anchors, from the layer's input.
            let (e, h, corr) = match layer {
                None => (Vec::new(), Vec::new(), Vec::new()),
                Some(Layer { a, .. }) => {
                    let z = gather(prev, &a.idx);
                    let e = softmax_rows(&z, c);
                    let mut h = forward_all(&e, c, &a.runs, self.tau);
                    h.par_iter_mut().for_each(|v| *v *= inv_tau);
                    let step = steps[2 * k + 1];
                    let mut corr = vec![T::zero(); a.n * c];
                    let task = ANCHORS_PER_TASK * c;
                    let parts = corr.par_chunks_mut(task).zip(e.par_chunks(task)).zip(h.par_chunks(task));
                    parts.zip(a.valid.par_chunks(ANCHORS_PER_TASK)).for_each(|(((corr, e), h), valid)| {
                        for (((cr, er), hr), _) in
                            corr.chunks_mut(c).zip(e.chunks(c)).zip(h.chunks(c)).zip(valid).filter(|(_, &v)| v)
                        {
                            let m = dot(er, hr);
                            for ((o, &ev), &hv) in cr.iter_mut().zip(er).zip(hr) {
                                *o = T::zero() - step * (ev * (hv - m));
                            }
                        }
                    });
                    (e, h, corr)
                }
            };
            let adds = layer.as_ref().map(|l| PixelAdds { by_tile: &l.tiles, values: &corr });
            let opts = ForwardOpts { step: Some(steps[2 * k]), adds, plus: last.then_some(x0), next_sums: !last };
            // Intermediate outputs in recycled buffers (every value is overwritten); the last
            // one becomes the op's output tensor.
            let mut o = if last { zeros(x0.len()) } else { self.buffers.take::<T>(x0.len()) };
            let next = bd_forward_into(prev, lab, &sums, opts, &mut o);
            let sums_k = std::mem::replace(&mut sums, next);
            state.layers.push(Kept { sums: sums_k, e: T::to_cpu_storage_owned(e), h: T::to_cpu_storage_owned(h) });
            if last {
                out = o;
            } else {
                state.inputs.push(T::to_cpu_storage_owned(o));
            }
        }
        *self.kept.lock().map_err(poisoned)? = Some(state);
        Ok(out)
    }

    /// The gradients for `x⁽⁰⁾` and the steps, from the upstream gradient `u`.
    fn backward<T: Real>(&self, x0: &[T], u: &[T], steps: &[T]) -> Result<(Vec<T>, Vec<T>)> {
        let (lab, c) = (&*self.labels, self.labels.c());
        let kept = self.kept.lock().map_err(poisoned)?;
        let Some(state) = kept.as_ref() else { bail!("Unfolding op: backward before forward") };
        // A parallel copy; rayon's collect writes into the new vector without zeroing it first.
        let mut d: Vec<T> = u.par_iter().copied().collect();
        let mut dsteps = vec![T::zero(); steps.len()];
        let inv_tau = T::from_f64(1.0 / self.tau);
        let input = |k: usize| -> Result<&[T]> {
            if k == 0 {
                Ok(x0)
            } else {
                state.inputs[k - 1].as_slice::<T>()
            }
        };
        // Layer k's first pass; its second pass runs together with layer k − 1's first.
        let mut pending = match self.layers.len() {
            0 => None,
            n => Some(BdBackward::start(input(n - 1)?, &d, lab, &state.layers[n - 1].sums)),
        };
        for (k, layer) in self.layers.iter().enumerate().rev() {
            let kp = &state.layers[k];
            // The anchors' part of the input's gradient, from d at the anchors.
            let mut vals = Vec::new();
            if let Some(Layer { a, .. }) = layer {
                let (e, h) = (kp.e.as_slice::<T>()?, kp.h.as_slice::<T>()?);
                let step = steps[2 * k + 1];
                let (mut de, mut dy) = (zeros(a.n * c), zeros(a.n * c));
                let mut d_at = gather(&d, &a.idx);
                // Per task of anchors: dg = −step · d at the anchors, ∂e's own part `de`, and
                // the attention's upstream gradient ∂h / τ; the step's gradient −Σ d ⊙ g in
                // parts, added in order.
                let task = ANCHORS_PER_TASK * c;
                let chunks = d_at.par_chunks_mut(task).zip(de.par_chunks_mut(task)).zip(dy.par_chunks_mut(task));
                let parts: Vec<T> = chunks
                    .enumerate()
                    .map(|(t, ((d_at, de), dy))| {
                        let j0 = t * ANCHORS_PER_TASK;
                        let mut dstep = T::zero();
                        for (i, ((dg, de), dy)) in
                            d_at.chunks_mut(c).zip(de.chunks_mut(c)).zip(dy.chunks_mut(c)).enumerate()
                        {
                            let j = j0 + i;
                            if !a.valid[j] {
                                continue;
                            }
                            let (er, hr) = (&e[j * c..(j + 1) * c], &h[j * c..(j + 1) * c]);
                            let m = dot(er, hr);
                            // With d the gradient at the anchor: the step's own gradient is
                            // −Σ d ⊙ g, and dg = −step · d.
                            dstep -= (0..c).fold(T::zero(), |s, ch| s + dg[ch] * er[ch] * (hr[ch] - m));
                            dg.iter_mut().for_each(|v| *v = T::zero() - step * *v);
                            let q = dot(dg, er);
                            for ch in 0..c {
                                de[ch] = dg[ch] * (hr[ch] - m) - q * hr[ch];
                                dy[ch] = er[ch] * (dg[ch] - q) * inv_tau;
                            }
                        }
                        dstep
                    })
                    .collect();
                dsteps[2 * k + 1] = parts.into_iter().fold(T::zero(), |s, v| s + v);
                let de_att = backward_all(e, &dy, c, &a.runs, self.tau);
                // Through the anchors' softmax, ∂e = de + the attention's part.
                vals = zeros(a.n * c);
                let chunks = vals.par_chunks_mut(task).zip(e.par_chunks(task));
                chunks.zip(de.par_chunks_mut(task).zip(de_att.par_chunks(task))).for_each(|((vals, e), (de, da))| {
                    for ((vr, er), (dej, daj)) in
                        vals.chunks_mut(c).zip(e.chunks(c)).zip(de.chunks_mut(c).zip(da.chunks(c)))
                    {
                        dej.iter_mut().zip(daj).for_each(|(v, &w)| *v += w);
                        let s = dot(er, dej);
                        for ((o, &ev), &dv) in vr.iter_mut().zip(er).zip(dej.iter()) {
                            *o = ev * (dv - s);
                        }
                    }
                });
            }
            let adds = layer.as_ref().map(|l| PixelAdds { by_tile: &l.tiles, values: &vals });
            // The last one (layer 0) also adds `u` itself, the gradient through `x⁽⁰⁾ +`.
            let opts = BackwardOpts { step: Some(steps[2 * k]), adds, plus: (k == 0).then_some(u) };
            let Some(this) = pending.take() else { bail!("Unfolding op: layer {k}'s backward has no first pass") };
            dsteps[2 * k] = T::from_f64(this.ug);
            let before = match k {
                0 => None,
                k => Some((input(k - 1)?, &state.layers[k - 1].sums[..])),
            };
            pending = this.finish(&mut d, opts, before);
        }
        if self.layers.is_empty() {
            d.par_iter_mut().zip(u).for_each(|(o, &v)| *o += v);
        }
        Ok((d, dsteps))
    }
}

/// The contiguous data of a CPU tensor.
fn cpu_slice<'a, T: WithDType>(storage: &'a Storage, l: &Layout) -> Result<&'a [T]> {
    match storage {
        Storage::Cpu(s) => slice::<T>(s, l, "Unfolding op backward"),
        _ => bail!("Unfolding op backward: needs a CPU tensor"),
    }
}

impl UnfoldOp {
    /// The forward on the logits `x` (B, C, P) and the steps `s` (K, 2), as storages.
    fn run<T: Real>(&self, x: (&CpuStorage, &Layout), s: (&CpuStorage, &Layout)) -> Result<(CpuStorage, Shape)> {
        self.labels.check(x.1, "Unfolding op")?;
        let steps = steps::<T>(s.0, s.1, self.layers.len())?;
        let out = self.forward::<T>(slice::<T>(x.0, x.1, "Unfolding op")?, &steps)?;
        Ok((T::to_cpu_storage_owned(out), x.1.shape().clone()))
    }

    /// The backward on the op's arguments and the upstream gradient, as tensors.
    fn run_backward<T: Real>(
        &self,
        x: &Tensor,
        steps: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let s = host::<T>(steps)?;
        let grad = grad.contiguous()?;
        let (storage, layout) = x.storage_and_layout();
        let (gstorage, glayout) = grad.storage_and_layout();
        let (dx, ds) =
            self.backward::<T>(cpu_slice::<T>(&storage, layout)?, cpu_slice::<T>(&gstorage, glayout)?, &s)?;
        drop((storage, gstorage));
        Ok((Some(Tensor::from_vec(dx, x.shape(), x.device())?), Some(Tensor::from_vec(ds, steps.shape(), x.device())?)))
    }
}

impl CustomOp2 for UnfoldOp {
    fn name(&self) -> &'static str {
        "advent-unfolding"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        same_dtype(s1, s2, "Unfolding op")?;
        float_dispatch!(s1.dtype(), "Unfolding op", |T| self.run::<T>((s1, l1), (s2, l2)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        steps: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        float_dispatch!(x.dtype(), "Unfolding op backward", |T| self.run_backward::<T>(x, steps, grad))
    }
}
