//! Adam and AdamW with PyTorch's update rules, parameter groups, and a state (moments and step
//! counts per named variable) that saves to and loads from safetensors so that a resumed run
//! continues bit for bit; plus learning-rate schedules as pure functions of the step. It does
//! not do AMSGrad, maximisation or gradient clipping.
//!
//! Why not candle's: `candle_nn::optim::AdamW` (candle-nn 0.11.1, `src/optim.rs`,
//! `AdamW::step`) multiplies every variable by `1 − lr·λ` (BatchNorm weights and biases too),
//! has no parameter groups and no L2 (Adam) mode, and keeps its moments in private fields, so
//! they cannot be checkpointed.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backend::BackendStorage;
use candle_core::backprop::GradStore;
use candle_core::{bail, CpuStorage, DType, Device, InplaceOp3, Layout, Result, Tensor, Var};
use candle_nn::VarMap;
use rayon::prelude::*;

use crate::cpu::{slice, slice_mut, Real};
use crate::simd::{vectorized, Simd, WithSimd};

/// Variables that share a weight decay and a learning-rate multiplier.
#[derive(Clone, Debug)]
pub struct ParamGroup {
    /// The variables with their names (the names key the saved state; unique across groups).
    pub vars: Vec<(String, Var)>,
    /// Weight decay λ of this group (0 for none).
    pub weight_decay: f64,
    /// This group's learning rate is `lr · lr_scale`.
    pub lr_scale: f64,
}

impl ParamGroup {
    /// A group with `lr_scale` 1.
    pub fn new(vars: Vec<(String, Var)>, weight_decay: f64) -> Self {
        Self { vars, weight_decay, lr_scale: 1.0 }
    }
}

/// How weight decay enters the update.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DecayMode {
    /// `torch.optim.Adam`: `λ·θ` is added to the gradient before the moments (L2).
    L2,
    /// `torch.optim.AdamW`: `θ ← θ·(1 − lr·λ)` before the Adam step, apart from the moments.
    Decoupled,
}

/// Hyper-parameters shared by all groups.
#[derive(Clone, Debug, PartialEq)]
pub struct AdamConfig {
    /// Base learning rate (a schedule may change it between steps with [`Adam::set_lr`]).
    pub lr: f64,
    /// Decay rate of the first moment.
    pub beta1: f64,
    /// Decay rate of the second moment.
    pub beta2: f64,
    /// Added to `sqrt(v̂)` in the denominator.
    pub eps: f64,
    /// Adam (L2) or AdamW (decoupled).
    pub decay: DecayMode,
}

impl AdamConfig {
    /// `torch.optim.Adam` defaults: betas (0.9, 0.999), eps 1e-8, L2 decay.
    pub fn adam(lr: f64) -> Self {
        Self { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, decay: DecayMode::L2 }
    }

    /// `torch.optim.AdamW` defaults: betas (0.9, 0.999), eps 1e-8, decoupled decay.
    pub fn adamw(lr: f64) -> Self {
        Self { decay: DecayMode::Decoupled, ..Self::adam(lr) }
    }
}

struct Slot {
    name: String,
    var: Var,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    /// Steps this variable took (it skips a step where it has no gradient, as in PyTorch).
    step: u64,
}

struct Group {
    slots: Vec<Slot>,
    weight_decay: f64,
    lr_scale: f64,
}

/// Adam / AdamW over parameter groups, with PyTorch's bias-corrected update:
/// `m ← β1·m + (1−β1)·g`, `v ← β2·v + (1−β2)·g²`,
/// `θ ← θ − (lr/(1−β1ᵗ)) · m / (sqrt(v)/sqrt(1−β2ᵗ) + eps)`.
pub struct Adam {
    config: AdamConfig,
    groups: Vec<Group>,
    steps: u64,
}

const STEPS_KEY: &str = "steps";

fn key(kind: &str, name: &str) -> String {
    format!("{kind}/{name}")
}

impl Adam {
    /// An optimiser over `groups` with zero moments. Non-float variables are left out; a name
    /// used twice is an error.
    pub fn new(groups: Vec<ParamGroup>, config: AdamConfig) -> Result<Self> {
        let mut seen = std::collections::HashSet::new();
        let mut out = Vec::with_capacity(groups.len());
        for g in groups {
            let mut slots = Vec::with_capacity(g.vars.len());
            for (name, var) in g.vars {
                if !var.dtype().is_float() {
                    continue;
                }
                if !seen.insert(name.clone()) {
                    bail!("Adam: variable name {name:?} appears twice in the parameter groups")
                }
                let exp_avg = var.zeros_like()?;
                let exp_avg_sq = var.zeros_like()?;
                slots.push(Slot { name, var, exp_avg, exp_avg_sq, step: 0 });
            }
            out.push(Group { slots, weight_decay: g.weight_decay, lr_scale: g.lr_scale });
        }
        Ok(Self { config, groups: out, steps: 0 })
    }

    /// The hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// The current base learning rate.
    pub fn lr(&self) -> f64 {
        self.config.lr
    }

    /// Sets the base learning rate for the next steps (see [`LrSchedule`]).
    pub fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr
    }

    /// How many times [`Adam::step`] ran (restored by [`Adam::load`]).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Computes the gradients of `loss` and takes a step.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<()> {
        let grads = loss.backward()?;
        self.step(&grads)
    }

    /// One update of every variable that has a gradient in `grads`; the others (and their
    /// moments and step counts) stay as they are, as in PyTorch.
    ///
    /// For CPU variables in f32 or f64 the update is three in-place passes (the two moments,
    /// then the variable) in the variable's dtype; elsewhere it is
    /// [`Adam::step_portable`]'s candle ops. The two agree to rounding.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step_with(grads, false)
    }

    /// [`Adam::step`] as a composition of candle ops on every device (what non-CPU devices
    /// run): a dozen passes and temporaries per variable. For tests and comparisons.
    pub fn step_portable(&mut self, grads: &GradStore) -> Result<()> {
        self.step_with(grads, true)
    }

    fn step_with(&mut self, grads: &GradStore, portable: bool) -> Result<()> {
        let AdamConfig { lr, beta1, beta2, eps, decay } = self.config;
        for group in &mut self.groups {
            let lr = lr * group.lr_scale;
            let wd = group.weight_decay;
            for slot in &mut group.slots {
                let Some(grad) = grads.get(slot.var.as_tensor()) else { continue };
                slot.step += 1;
                let t = slot.step as f64;
                let c = Coef {
                    beta1,
                    beta2,
                    eps,
                    l2: if decay == DecayMode::L2 { wd } else { 0.0 },
                    shrink: if decay == DecayMode::Decoupled { 1.0 - lr * wd } else { 1.0 },
                    step_size: lr / (1.0 - beta1.powf(t)),
                    sqrt_bias2: (1.0 - beta2.powf(t)).sqrt(),
                };
                if !portable && fused_ok(slot, grad) {
                    let grad = grad.contiguous()?;
                    let theta = slot.var.as_detached_tensor();
                    let first = InPlace { kernel: Moment { c, second: false }, name: "advent-adam-moment" };
                    let second = InPlace { kernel: Moment { c, second: true }, name: "advent-adam-moment-sq" };
                    slot.exp_avg.inplace_op3(&grad, &theta, &first)?;
                    slot.exp_avg_sq.inplace_op3(&grad, &theta, &second)?;
                    theta.inplace_op3(
                        &slot.exp_avg,
                        &slot.exp_avg_sq,
                        &InPlace { kernel: Update { c }, name: "advent-adam-update" },
                    )?;
                } else {
                    portable_update(slot, grad, &c)?;
                }
            }
        }
        self.steps += 1;
        Ok(())
    }

    /// The state as named tensors: `exp_avg/NAME`, `exp_avg_sq/NAME` (the variable's shape and
    /// dtype), `step/NAME` and `steps` (i64 scalars).
    pub fn state(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        let i64_scalar = |v: u64| Tensor::new(&[v as i64], &Device::Cpu);
        out.insert(STEPS_KEY.to_string(), i64_scalar(self.steps)?);
        for slot in self.groups.iter().flat_map(|g| &g.slots) {
            // Copies: the moments are updated in place by later steps.
            out.insert(key("exp_avg", &slot.name), slot.exp_avg.copy()?);
            out.insert(key("exp_avg_sq", &slot.name), slot.exp_avg_sq.copy()?);
            out.insert(key("step", &slot.name), i64_scalar(slot.step)?);
        }
        Ok(out)
    }

    /// Restores a state made by [`Adam::state`]: every variable of this optimiser must be in it
    /// with the same shape, and it must hold nothing else (a renamed or missing variable is an
    /// error naming it, not a silent restart of its moments).
    pub fn load_state(&mut self, state: &HashMap<String, Tensor>) -> Result<()> {
        let read_u64 = |k: &str| -> Result<u64> {
            let t = state.get(k).ok_or_else(|| candle_core::Error::Msg(format!("optimiser state lacks {k:?}")))?;
            let v = t.to_dtype(DType::I64)?.flatten_all()?.to_vec1::<i64>()?;
            match v.as_slice() {
                [v] if *v >= 0 => Ok(*v as u64),
                _ => bail!("optimiser state: {k:?} is not a non-negative scalar"),
            }
        };
        let mut used = 1;
        let steps = read_u64(STEPS_KEY)?;
        let mut restored = Vec::new();
        for slot in self.groups.iter().flat_map(|g| &g.slots) {
            let moment = |kind: &str| -> Result<Tensor> {
                let k = key(kind, &slot.name);
                let t = state.get(&k).ok_or_else(|| candle_core::Error::Msg(format!("optimiser state lacks {k:?}")))?;
                if t.dims() != slot.var.dims() {
                    bail!("optimiser state: {k:?} has shape {:?}, the variable {:?}", t.dims(), slot.var.dims())
                }
                t.to_dtype(slot.var.dtype())?.to_device(slot.var.device())?.copy()
            };
            restored.push((moment("exp_avg")?, moment("exp_avg_sq")?, read_u64(&key("step", &slot.name))?));
            used += 3;
        }
        if used != state.len() {
            let known: std::collections::HashSet<String> = self
                .groups
                .iter()
                .flat_map(|g| &g.slots)
                .flat_map(|s| ["exp_avg", "exp_avg_sq", "step"].map(|k| key(k, &s.name)))
                .chain([STEPS_KEY.to_string()])
                .collect();
            let mut extra: Vec<&String> = state.keys().filter(|k| !known.contains(*k)).collect();
            extra.sort();
            bail!("optimiser state holds entries for no variable of this optimiser: {extra:?}")
        }
        for (slot, (m, v, step)) in self.groups.iter_mut().flat_map(|g| &mut g.slots).zip(restored) {
            slot.exp_avg = m;
            slot.exp_avg_sq = v;
            slot.step = step;
        }
        self.steps = steps;
        Ok(())
    }

    /// Writes [`Adam::state`] to a safetensors file: to a temporary sibling first, synced,
    /// then renamed over `path`, so that a kill mid-write leaves the old file intact.
    pub fn save(&self, path: &Path) -> Result<()> {
        let state = self.state()?;
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".tmp");
        let tmp = std::path::PathBuf::from(tmp);
        candle_core::safetensors::save(&state, &tmp)?;
        std::fs::File::open(&tmp)?.sync_all()?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }

    /// Reads a file written by [`Adam::save`] into this optimiser (see [`Adam::load_state`]).
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let state = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| candle_core::Error::Msg(format!("reading optimiser state {}: {e}", path.display())))?;
        self.load_state(&state)
    }
}

/// Whether a VarMap entry is a BatchNorm buffer (running statistics), not a parameter.
pub fn is_buffer(name: &str) -> bool {
    ["running_mean", "running_var", "num_batches_tracked"].iter().any(|s| name.ends_with(s))
}

/// Whether a parameter gets weight decay: not biases, not BatchNorm weights and biases, not
/// 1-element scalars, which (in a conv net) is everything of rank ≤ 1 or named `*bias`.
pub fn wants_decay(name: &str, dims: &[usize]) -> bool {
    let elems: usize = dims.iter().product();
    !(dims.len() <= 1 || elems == 1 || name.ends_with("bias"))
}

/// Splits a VarMap's float parameters into `[decay, no_decay]` groups, sorted by name: the
/// first with `weight_decay`, the second with 0 (see [`wants_decay`]); BatchNorm running
/// statistics ([`is_buffer`]) are left out.
pub fn split_decay(varmap: &VarMap, weight_decay: f64) -> Result<[ParamGroup; 2]> {
    let data = varmap.data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
    let mut named: Vec<(String, Var)> = data
        .iter()
        .filter(|(n, v)| !is_buffer(n) && v.dtype().is_float())
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let (decay, no_decay): (Vec<_>, Vec<_>) = named.into_iter().partition(|(n, v)| wants_decay(n, v.dims()));
    Ok([ParamGroup::new(decay, weight_decay), ParamGroup::new(no_decay, 0.0)])
}

/// A learning-rate schedule: the rate as a pure function of the step (0-based, the number of
/// steps already taken).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LrSchedule {
    /// `lr` at every step.
    Constant,
    /// `lr · (1 − step/total_steps)^power`, 0 from `total_steps` on (mmsegmentation's and
    /// DeepLab's "poly"; power 0.9 is the usual choice, [`LrSchedule::poly`]).
    Poly {
        /// Steps of the whole run.
        total_steps: u64,
        /// Exponent.
        power: f64,
    },
}

impl LrSchedule {
    /// Poly with power 0.9.
    pub fn poly(total_steps: u64) -> Self {
        Self::Poly { total_steps, power: 0.9 }
    }

    /// The learning rate at `step` for a base rate `lr`.
    pub fn lr_at(&self, lr: f64, step: u64) -> f64 {
        match *self {
            Self::Constant => lr,
            Self::Poly { total_steps, power } => {
                if step >= total_steps {
                    0.0
                } else {
                    lr * (1.0 - step as f64 / total_steps as f64).powf(power)
                }
            }
        }
    }
}

/// The per-step constants of one variable's update.
#[derive(Clone, Copy, Debug)]
struct Coef {
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// The L2 weight decay added to the gradient (Adam); 0 for AdamW.
    l2: f64,
    /// The decoupled decay factor `1 − lr·λ` applied to the variable (AdamW); 1 for Adam.
    shrink: f64,
    /// `lr / (1 − β1ᵗ)`.
    step_size: f64,
    /// `sqrt(1 − β2ᵗ)`.
    sqrt_bias2: f64,
}

/// Whether the in-place CPU kernels can update `slot` with `grad`: CPU tensors of one float
/// dtype, all contiguous (the moments always are; a variable could be a view).
fn fused_ok(slot: &Slot, grad: &Tensor) -> bool {
    let dt = slot.var.dtype();
    slot.var.device().is_cpu()
        && grad.device().is_cpu()
        && matches!(dt, DType::F32 | DType::F64)
        && grad.dtype() == dt
        && slot.exp_avg.dtype() == dt
        && slot.exp_avg_sq.dtype() == dt
        && slot.var.is_contiguous()
        && slot.exp_avg.is_contiguous()
        && slot.exp_avg_sq.is_contiguous()
}

/// The update as candle ops (PyTorch's `torch.optim.Adam(W)` formulas).
fn portable_update(slot: &mut Slot, grad: &Tensor, c: &Coef) -> Result<()> {
    let mut theta = slot.var.as_detached_tensor();
    let grad = if c.l2 != 0.0 { (grad + theta.affine(c.l2, 0.0)?)? } else { grad.clone() };
    if c.shrink != 1.0 {
        theta = theta.affine(c.shrink, 0.0)?;
    }
    slot.exp_avg = (slot.exp_avg.affine(c.beta1, 0.0)? + grad.affine(1.0 - c.beta1, 0.0)?)?;
    slot.exp_avg_sq = (slot.exp_avg_sq.affine(c.beta2, 0.0)? + grad.sqr()?.affine(1.0 - c.beta2, 0.0)?)?;
    let denom = slot.exp_avg_sq.sqrt()?.affine(1.0 / c.sqrt_bias2, c.eps)?;
    let theta = (theta - (&slot.exp_avg / denom)?.affine(c.step_size, 0.0)?)?;
    slot.var.set(&theta)
}

/// Elements per rayon task of the in-place kernels.
const CHUNK: usize = 1 << 15;

/// An elementwise update `d ← f(d, a, b)` of a chunk, with its constants in `T`.
trait Elementwise3: Sync {
    fn apply<T: Real>(&self, d: &mut [T], a: &[T], b: &[T]);
}

/// `m ← β1·m + (1−β1)·g'` (or, `second`, `v ← β2·v + (1−β2)·g'²`) in place, with
/// `g' = g + l2·θ`; the operands are `[g, θ]`. Arithmetic in the variable's dtype, the
/// constants rounded to it first, as PyTorch does (so f32 overflows where PyTorch's does).
struct Moment {
    c: Coef,
    second: bool,
}

impl Elementwise3 for Moment {
    #[inline(always)]
    fn apply<T: Real>(&self, d: &mut [T], grad: &[T], theta: &[T]) {
        let beta = T::from_f64(if self.second { self.c.beta2 } else { self.c.beta1 });
        let (keep, l2) = (T::one() - beta, T::from_f64(self.c.l2));
        for ((m, &g), &th) in d.iter_mut().zip(grad).zip(theta) {
            let g = g + l2 * th;
            *m = beta * *m + keep * if self.second { g * g } else { g };
        }
    }
}

/// `θ ← shrink·θ − step_size · m / (sqrt(v)/sqrt(1−β2ᵗ) + eps)` in place; the operands are
/// `[m, v]`. Arithmetic in the variable's dtype, as [`Moment`].
struct Update {
    c: Coef,
}

impl Elementwise3 for Update {
    #[inline(always)]
    fn apply<T: Real>(&self, d: &mut [T], m: &[T], v: &[T]) {
        let c = &self.c;
        let (shrink, step) = (T::from_f64(c.shrink), T::from_f64(c.step_size));
        let (sb2, eps) = (T::from_f64(c.sqrt_bias2), T::from_f64(c.eps));
        for ((th, &m), &v) in d.iter_mut().zip(m).zip(v) {
            *th = shrink * *th - step * (m / (v.sqrt_() / sb2 + eps));
        }
    }
}

/// One of the two kernels as candle's in-place op (`name` for its errors).
struct InPlace<K> {
    kernel: K,
    name: &'static str,
}

impl<K: Elementwise3> InPlace<K> {
    /// Runs the kernel over matching chunks of the updated storage and the two read-only
    /// ones (the same dtype and length), in parallel.
    fn run<T: Real>(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        (s2, l2): (&CpuStorage, &Layout),
        (s3, l3): (&CpuStorage, &Layout),
    ) -> Result<()> {
        let (d, a, b) = (slice_mut::<T>(s1, l1)?, slice::<T>(s2, l2)?, slice::<T>(s3, l3)?);
        if a.len() != d.len() || b.len() != d.len() {
            bail!("Adam {}: operands of {}, {} and {} elements", self.name, d.len(), a.len(), b.len())
        }
        d.par_chunks_mut(CHUNK).zip(a.par_chunks(CHUNK).zip(b.par_chunks(CHUNK))).for_each(|(d, (a, b))| {
            vectorized(Chunk { kernel: &self.kernel, d, a, b });
        });
        Ok(())
    }
}

/// One chunk of an [`Elementwise3`] kernel, vectorised.
struct Chunk<'a, K, T> {
    kernel: &'a K,
    d: &'a mut [T],
    a: &'a [T],
    b: &'a [T],
}

impl<K: Elementwise3, T: Real> WithSimd for Chunk<'_, K, T> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) {
        self.kernel.apply(self.d, self.a, self.b);
    }
}

impl<K: Elementwise3> InplaceOp3 for InPlace<K> {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        float_dispatch!(s1.dtype(), self.name, |T| self.run::<T>(s1, l1, (s2, l2), (s3, l3)))
    }
}
