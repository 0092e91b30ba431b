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

use candle_core::backprop::GradStore;
use candle_core::{bail, DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;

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
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        let AdamConfig { lr, beta1, beta2, eps, decay } = self.config;
        for group in &mut self.groups {
            let lr = lr * group.lr_scale;
            let wd = group.weight_decay;
            for slot in &mut group.slots {
                let Some(grad) = grads.get(slot.var.as_tensor()) else { continue };
                slot.step += 1;
                let t = slot.step as f64;
                let mut theta = slot.var.as_detached_tensor();
                let grad = match decay {
                    DecayMode::L2 if wd != 0.0 => (grad + theta.affine(wd, 0.0)?)?,
                    _ => grad.clone(),
                };
                if decay == DecayMode::Decoupled && wd != 0.0 {
                    theta = theta.affine(1.0 - lr * wd, 0.0)?;
                }
                slot.exp_avg = (slot.exp_avg.affine(beta1, 0.0)? + grad.affine(1.0 - beta1, 0.0)?)?;
                slot.exp_avg_sq = (slot.exp_avg_sq.affine(beta2, 0.0)? + grad.sqr()?.affine(1.0 - beta2, 0.0)?)?;
                let bias1 = 1.0 - beta1.powf(t);
                let bias2 = 1.0 - beta2.powf(t);
                let denom = slot.exp_avg_sq.sqrt()?.affine(1.0 / bias2.sqrt(), eps)?;
                let theta = (theta - (&slot.exp_avg / denom)?.affine(lr / bias1, 0.0)?)?;
                slot.var.set(&theta)?;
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
            out.insert(key("exp_avg", &slot.name), slot.exp_avg.clone());
            out.insert(key("exp_avg_sq", &slot.name), slot.exp_avg_sq.clone());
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
