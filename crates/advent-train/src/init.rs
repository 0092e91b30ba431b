//! Seeded initial weights. candle's CPU generator cannot be seeded (`Device::set_seed` is
//! refused on CPU), so a `VarBuilder` over a plain `VarMap` gives different initial weights
//! on every run, and "same seed, same run" would be false. [`SeededVarMap`] is a
//! `SimpleBackend` that keeps candle's init *hints* (each layer still says "Kaiming uniform,
//! fan-in, ReLU" or "constant 1") but draws the values on the host from a SplitMix64 stream
//! keyed by `(seed, variable name)`: the same seed gives the same weights whatever the order
//! in which layers are built, on any device.

use advent_rng::{splitmix64, GOLDEN};
use candle_core::{DType, Device, Result, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};

/// A [`VarMap`] whose new variables are drawn from a seeded generator.
#[derive(Clone)]
pub struct SeededVarMap {
    varmap: VarMap,
    seed: u64,
}

impl SeededVarMap {
    /// An empty map drawing with `seed`.
    pub fn new(seed: u64) -> Self {
        SeededVarMap { varmap: VarMap::new(), seed }
    }

    /// The variables made so far.
    pub fn varmap(&self) -> &VarMap {
        &self.varmap
    }

    /// A `VarBuilder` (f32, on `device`) that creates its variables here.
    pub fn builder(&self, device: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), DType::F32, device.clone())
    }
}

/// FNV-1a of a variable name.
fn name_hash(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// `n` uniform draws in [0, 1) from the stream `key` (53-bit mantissas).
fn uniforms(key: u64, n: usize) -> impl Iterator<Item = f64> {
    (0..n as u64)
        .map(move |i| (splitmix64(key.wrapping_add(i.wrapping_mul(GOLDEN))) >> 11) as f64 / (1u64 << 53) as f64)
}

/// `n` standard normal draws (Box–Muller on pairs of uniforms).
fn normals(key: u64, n: usize) -> Vec<f64> {
    let u: Vec<f64> = uniforms(key, n + n % 2).collect();
    let mut out = Vec::with_capacity(n + 1);
    for p in u.chunks(2) {
        let r = (-2.0 * (1.0 - p[0]).ln()).sqrt();
        let th = 2.0 * std::f64::consts::PI * p[1];
        out.push(r * th.cos());
        out.push(r * th.sin());
    }
    out.truncate(n);
    out
}

/// The values `init` asks for, drawn from the stream `key`.
pub fn draw(init: Init, shape: &Shape, key: u64) -> Vec<f64> {
    let n = shape.elem_count();
    let uniform = |lo: f64, up: f64| uniforms(key, n).map(|u| lo + (up - lo) * u).collect::<Vec<_>>();
    match init {
        Init::Const(c) => vec![c; n],
        Init::Uniform { lo, up } => uniform(lo, up),
        Init::Randn { mean, stdev } => normals(key, n).into_iter().map(|z| mean + stdev * z).collect(),
        Init::Kaiming { dist, fan, non_linearity } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => uniform(-(3f64.sqrt()) * std, 3f64.sqrt() * std),
                candle_nn::init::NormalOrUniform::Normal => normals(key, n).into_iter().map(|z| std * z).collect(),
            }
        }
    }
}

impl SimpleBackend for SeededVarMap {
    fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        let mut data = self.varmap.data().lock().map_err(|_| candle_core::Error::Msg("VarMap lock poisoned".into()))?;
        if let Some(v) = data.get(name) {
            if v.shape() != &s {
                candle_core::bail!("shape mismatch on {name}: {s:?} <> {:?}", v.shape())
            }
            return Ok(v.as_tensor().clone());
        }
        let key = splitmix64(name_hash(name) ^ splitmix64(self.seed));
        let values = draw(h, &s, key);
        let t = Tensor::from_vec(values, s, &Device::Cpu)?.to_dtype(dtype)?.to_device(dev)?;
        let var = Var::from_tensor(&t)?;
        let out = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(out)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle_core::bail!("variable `{name}` has no shape hint: SeededVarMap creates variables only through `get`")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.data().lock().map(|d| d.contains_key(name)).unwrap_or(false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_weights_in_any_build_order() -> Result<()> {
        let dev = Device::Cpu;
        let hint = candle_nn::init::DEFAULT_KAIMING_UNIFORM;
        let (a, b) = (SeededVarMap::new(7), SeededVarMap::new(7));
        let (va, vb) = (a.builder(&dev), b.builder(&dev));
        let a1 = va.get_with_hints((16, 8, 3, 3), "x.weight", hint)?;
        let _ = va.get_with_hints(4, "y.bias", Init::Const(0.0))?;
        let _ = vb.get_with_hints(4, "y.bias", Init::Const(0.0))?;
        let b1 = vb.get_with_hints((16, 8, 3, 3), "x.weight", hint)?;
        assert_eq!(a1.flatten_all()?.to_vec1::<f32>()?, b1.flatten_all()?.to_vec1::<f32>()?);
        let c = SeededVarMap::new(8);
        let c1 = c.builder(&dev).get_with_hints((16, 8, 3, 3), "x.weight", hint)?;
        assert_ne!(a1.flatten_all()?.to_vec1::<f32>()?, c1.flatten_all()?.to_vec1::<f32>()?);
        Ok(())
    }

    #[test]
    fn draws_follow_the_hinted_distribution() {
        // Kaiming uniform, fan-in 8·3·3 = 72, ReLU gain √2: bound √3·√2/√72 = 0.2887.
        let shape = Shape::from((64, 8, 3, 3));
        let v = draw(candle_nn::init::DEFAULT_KAIMING_UNIFORM, &shape, 1);
        let bound = 3f64.sqrt() * 2f64.sqrt() / 72f64.sqrt();
        assert!(v.iter().all(|x| x.abs() <= bound));
        let var = v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64;
        assert!((var - bound * bound / 3.0).abs() < 0.05 * bound * bound / 3.0, "variance {var}");
        let z = draw(Init::Randn { mean: 2.0, stdev: 0.5 }, &Shape::from(20000), 3);
        let mean = z.iter().sum::<f64>() / z.len() as f64;
        let sd = (z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (z.len() - 1) as f64).sqrt();
        assert!((mean - 2.0).abs() < 0.02 && (sd - 0.5).abs() < 0.02, "mean {mean} sd {sd}");
        assert_eq!(draw(Init::Const(0.25), &Shape::from(3), 9), vec![0.25; 3]);
    }
}
