//! Shared test helpers of advent-models: tiny model configurations and its deterministic
//! f32 inputs (the VarMap's names, shapes and counts and the per-device test macro are
//! advent-testkit's).
#![allow(dead_code)]

use advent_models::{Backbone, DeepLabV3PlusConfig};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarMap;

/// A DeepLabv3+ configuration.
pub fn deeplab(backbone: Backbone, in_channels: usize, num_classes: usize, width: f64) -> DeepLabV3PlusConfig {
    DeepLabV3PlusConfig { backbone, in_channels, num_classes, width }
}

/// A deterministic pseudo-random f32 tensor with values in [-1, 1) (a 64-bit LCG).
pub fn rand_tensor(shape: &[usize], seed: u64, dev: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let data: Vec<f32> = (0..n)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0) as f32
        })
        .collect();
    Tensor::from_vec(data, shape, dev)
}

/// Replaces every randomly initialised variable by seeded values, because candle's CPU
/// generator cannot be seeded: the start of training is then the same on every run. The scale
/// is fixed by the shape alone (a sample's standard deviation would differ from run to run):
/// uniform with the standard deviation `sqrt(2 / fan_in)` (He's), `fan_in` the product of the
/// dimensions after the first (the length for a vector). Constant tensors (BatchNorm weights
/// and biases, running statistics, zero biases) are left as they are; a tensor of one value is
/// constant when that value is 0 or 1.
pub fn reseed(vm: &VarMap, dev: &Device) -> Result<()> {
    let data = vm.data().lock().expect("VarMap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for (k, name) in names.into_iter().enumerate() {
        let var = &data[name];
        let t = var.as_tensor().flatten_all()?.to_dtype(DType::F64)?;
        let (lo, hi) = (t.min(0)?.to_scalar::<f64>()?, t.max(0)?.to_scalar::<f64>()?);
        // All values equal is a constant initialisation, except one random value (BASeg's
        // 1×1 convs of one channel), which no constant initialiser sets to anything but 0 or 1.
        if lo == hi && (t.elem_count() > 1 || lo == 0.0 || lo == 1.0) {
            continue;
        }
        let dims = var.dims();
        let fan_in: usize = if dims.len() > 1 { dims[1..].iter().product() } else { dims[0] };
        let std = (2.0 / fan_in as f64).sqrt();
        let fresh = (rand_tensor(dims, 1000 + k as u64, dev)? * (std * 3f64.sqrt()))?;
        var.set(&fresh.to_dtype(var.dtype())?)?;
    }
    Ok(())
}

fn fnv1a64(name: &str) -> u64 {
    name.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3))
}

/// u_i in [-1, 1) for the tensor `name`, i in 0..n (the formula of
/// data-fixtures/make_deeplab_parity.py).
pub fn uniform(name: &str, n: usize) -> Vec<f64> {
    let seed = fnv1a64(name);
    (1..=n as u64)
        .map(|i| {
            let mut z = seed.wrapping_add(i.wrapping_mul(0x9E37_79B9_7F4A_7C15));
            z ^= z >> 30;
            z = z.wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z ^= z >> 27;
            z = z.wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 * 2f64.powi(-53) * 2.0 - 1.0
        })
        .collect()
}

/// The script's value for every element of `name`, rounded to f32.
pub fn value(name: &str, shape: &[usize]) -> Vec<f32> {
    let u = uniform(name, shape.iter().product());
    let f: Box<dyn Fn(f64) -> f64> = if name.ends_with("running_var") {
        Box::new(|u| 1.0 + u / 4.0)
    } else if name.ends_with("running_mean") {
        Box::new(|u| u / 10.0)
    } else if shape.len() == 1 && name.ends_with("weight") {
        Box::new(|u| 1.0 + u / 4.0)
    } else if shape.len() == 1 && name.ends_with("bias") {
        Box::new(|u| u / 10.0)
    } else if shape.len() == 4 {
        let fan_in = (shape[1] * shape[2] * shape[3]) as f64;
        Box::new(move |u| u * (4.5 / fan_in).sqrt())
    } else if shape.len() == 3 {
        // Positional embeddings (1, C, L).
        Box::new(|u| u)
    } else if shape.len() == 2 {
        // Linear weights (out, in).
        let fan_in = shape[1] as f64;
        Box::new(move |u| u * (3.0 / fan_in).sqrt())
    } else {
        panic!("no formula for {name} {shape:?}")
    };
    u.into_iter().map(|u| f(u) as f32).collect()
}

/// Sets every variable of `vm` to the formula's value of its name (in `dtype`).
pub fn fill_by_formula(vm: &VarMap, dtype: DType, dev: &Device) -> Result<()> {
    for (name, var) in vm.data().lock().expect("VarMap lock").iter() {
        let t = Tensor::from_vec(value(name, var.dims()), var.dims(), dev)?.to_dtype(dtype)?;
        var.set(&t)?;
    }
    Ok(())
}

/// An input image batch: u_i of `name`, as f32.
pub fn formula_input(name: &str, shape: (usize, usize, usize, usize), dev: &Device) -> Result<Tensor> {
    let u: Vec<f32> = uniform(name, shape.0 * shape.1 * shape.2 * shape.3).into_iter().map(|u| u as f32).collect();
    Tensor::from_vec(u, shape, dev)
}

/// max |t|, as f64.
pub fn max_abs(t: &Tensor) -> Result<f64> {
    t.abs()?.flatten_all()?.max(0)?.to_dtype(DType::F64)?.to_scalar::<f64>()
}

/// A fixture file of `data-fixtures/parity`.
pub fn parity_fixture(file: &str) -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../data-fixtures/parity").join(file)
}

/// The `state_dict` names and shapes a fixture's metadata records.
pub fn fixture_names(path: &std::path::Path) -> std::collections::BTreeMap<String, Vec<usize>> {
    fixture_names_at(path, "state_dict")
}

/// The names and shapes a fixture's metadata records under `key` (a list like `state_dict`).
pub fn fixture_names_at(path: &std::path::Path, key: &str) -> std::collections::BTreeMap<String, Vec<usize>> {
    let meta = advent_testkit::safetensors_metadata(path);
    let names: Vec<(String, Vec<usize>)> = serde_json::from_str(&meta[key]).expect("a list of names and shapes");
    names.into_iter().collect()
}

/// One row of a fixture's `counts` metadata: the reference's own counts of a configuration.
#[derive(serde::Deserialize)]
pub struct CountRow {
    /// Classes.
    pub classes: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Parameters of the inference network.
    pub params: u64,
    /// Parameters of the auxiliary heads (0 for a model without them).
    #[serde(default)]
    pub aux_params: u64,
    /// Channels of the head, for a model whose fixture varies them (TopFormer's).
    #[serde(default)]
    pub head: Option<usize>,
    /// The variant, for a model whose fixture has several (SeaFormer's "base", "small").
    #[serde(default)]
    pub variant: Option<String>,
    /// FLOPs of the inference network on one image.
    pub flops: u64,
}

/// The `counts` rows of a fixture's metadata.
pub fn fixture_counts(path: &std::path::Path) -> Vec<CountRow> {
    serde_json::from_str(&advent_testkit::safetensors_metadata(path)["counts"]).expect("counts table")
}

/// `got` against `want` to `tol` (max abs), `want` at least `min_scale` somewhere so the test
/// can fail.
pub fn check_close(what: &str, got: &Tensor, want: &Tensor, tol: f64, min_scale: f64) -> Result<()> {
    assert_eq!(got.dims(), want.dims(), "{what}");
    let scale = max_abs(want)?;
    assert!(scale > min_scale, "{what}: values too small to test anything: {scale}");
    let err = advent_testkit::max_abs_diff(got, want)?;
    eprintln!("parity {what}: max abs error {err:e} (max |value| {scale:.3})");
    assert!(err < tol, "{what}: max abs error {err:e} ≥ {tol:e}");
    Ok(())
}

/// The fixed batch of the loss-falls tests: images (2, 3, 32, 64) and labels (2, 32, 64)
/// of four vertical bands, every 97th pixel ignored.
pub fn fixed_batch(dev: &Device) -> Result<(Tensor, Tensor)> {
    let x = rand_tensor(&[2, 3, 32, 64], 3, dev)?;
    let labels: Vec<u32> = (0..2 * 32 * 64)
        .map(|i| if i % 97 == 0 { advent_nn::loss::IGNORE_INDEX } else { ((i % 64) / 16) as u32 })
        .collect();
    Ok((x, Tensor::from_vec(labels, (2, 32, 64), dev)?))
}

/// `steps` Adam steps (lr 3e-3, no decay) on the variables of `vm`, `step(i)` giving the loss to
/// record and the loss to minimise of step i; the recorded losses.
pub fn adam_losses(vm: &VarMap, steps: u64, mut step: impl FnMut(u64) -> Result<(Tensor, Tensor)>) -> Result<Vec<f32>> {
    use advent_nn::optim::{split_decay, Adam, AdamConfig};
    let [decay, no_decay] = split_decay(vm, 0.0)?;
    let mut opt = Adam::new(vec![decay, no_decay], AdamConfig::adam(3e-3))?;
    let mut losses = Vec::new();
    for i in 0..steps {
        let (shown, total) = step(i)?;
        losses.push(shown.to_scalar::<f32>()?);
        opt.step(&total.backward()?)?;
    }
    Ok(losses)
}

/// Forty Adam steps of cross-entropy on the [`fixed_batch`] through `forward` (training mode,
/// the step as the dropout seed), after [`reseed`]ing `vm`, take the loss below 30 % of its
/// start.
pub fn cross_entropy_falls(
    vm: &VarMap,
    forward: impl Fn(&Tensor, advent_models::Mode) -> Result<Tensor>,
) -> Result<()> {
    use advent_nn::loss::{cross_entropy2d, IGNORE_INDEX};
    let dev = Device::Cpu;
    reseed(vm, &dev)?;
    let (x, y) = fixed_batch(&dev)?;
    let losses = adam_losses(vm, 40, |step| {
        let logits = forward(&x, advent_models::Mode::Train { dropout_seed: step })?;
        let loss = cross_entropy2d(&logits, &y, IGNORE_INDEX, None)?;
        Ok((loss.clone(), loss))
    })?;
    assert!(losses[39] < 0.3 * losses[0], "loss {} → {}", losses[0], losses[39]);
    Ok(())
}

/// A training forward of 8 images (B, `in_channels`, 64, 64) through `forward` is the same
/// for the same seed and differs for another (drop path needs a batch whose samples can be
/// dropped).
pub fn training_is_seeded(
    in_channels: usize,
    forward: impl Fn(&Tensor, advent_models::Mode) -> Result<Tensor>,
) -> Result<()> {
    let x = rand_tensor(&[8, in_channels, 64, 64], 2, &Device::Cpu)?;
    let run = |seed| forward(&x, advent_models::Mode::Train { dropout_seed: seed });
    assert_eq!(advent_testkit::max_abs_diff(&run(3)?, &run(3)?)?, 0.0, "the same seed, the same step");
    assert!(advent_testkit::max_abs_diff(&run(3)?, &run(4)?)? > 0.0, "another seed, other masks");
    Ok(())
}
