//! Checkpoints (SPEC §7): one safetensors file holding the weights and BatchNorm statistics
//! (`model/NAME`, the regularizer scalars among them), the optimiser's moments and step
//! counts (`optim/KEY`), and, in the safetensors metadata, where the loop stands
//! ([`LoopState`]). Every random generator the loop uses is counter-based (augmentation,
//! dropout and anchor seeds are pure functions of the seed, the epoch and the step; the GSM
//! order of the seed and the epoch), so the loop position *is* the generator state.
//!
//! Writes are atomic: a temporary file in the same folder, fsync, rename over the target,
//! fsync the folder. The previous checkpoint stays in place until the new one has replaced
//! it, so a kill at any moment leaves one complete checkpoint.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use advent_nn::optim::Adam;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// The format tag in every checkpoint's metadata.
pub const FORMAT: &str = "advent-checkpoint/1";

/// Where the training loop stands.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LoopState {
    /// Epochs completed.
    pub epoch: u64,
    /// Batches completed in the current (incomplete) epoch.
    pub batch: u64,
    /// Optimiser steps taken in the whole run.
    pub step: u64,
    /// Sum of the training losses of the current epoch's completed batches.
    pub loss_sum: f64,
    /// Seconds spent in the current epoch so far (wall clock, for the log).
    pub seconds: f64,
}

/// Writes `bytes` to `path` atomically (see the module docs).
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let write = || -> std::io::Result<()> {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)?;
        // The rename is durable once the folder's entry is.
        std::fs::File::open(dir)?.sync_all()
    };
    write().map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        TrainError::io(path, e)
    })
}

/// Saves the model variables, the optimiser state and the loop position to `path`.
pub fn save(path: &Path, varmap: &VarMap, optim: &Adam, state: &LoopState, config_toml: &str) -> Result<()> {
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    {
        let data = varmap.data().lock().map_err(|_| TrainError::checkpoint(path, "variable map lock poisoned"))?;
        for (name, var) in data.iter() {
            tensors.push((format!("model/{name}"), var.as_tensor().to_device(&Device::Cpu)?));
        }
    }
    for (key, t) in optim.state()? {
        tensors.push((format!("optim/{key}"), t.to_device(&Device::Cpu)?));
    }
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), FORMAT.to_string());
    meta.insert("loop".to_string(), serde_json::to_string(state).expect("LoopState serialises"));
    meta.insert("config".to_string(), config_toml.to_string());
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(meta))
        .map_err(|e| TrainError::checkpoint(path, format!("cannot serialise: {e}")))?;
    atomic_write(path, &bytes)
}

/// A checkpoint read back.
#[derive(Debug)]
pub struct Loaded {
    /// `model/NAME` tensors, by NAME.
    pub model: HashMap<String, Tensor>,
    /// `optim/KEY` tensors, by KEY.
    pub optim: HashMap<String, Tensor>,
    /// The loop position.
    pub state: LoopState,
    /// The config it was written under (TOML).
    pub config: String,
}

/// Reads a checkpoint onto `device`. Errors name the file: missing, not safetensors, not
/// ours, or lacking its metadata.
pub fn load(path: &Path, device: &Device) -> Result<Loaded> {
    let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
    let bad = |m: String| TrainError::checkpoint(path, m);
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| bad(format!("not a safetensors file ({e}); is it truncated?")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    match meta.get("format") {
        Some(f) if f == FORMAT => {}
        Some(f) => return Err(bad(format!("format `{f}`, expected `{FORMAT}`"))),
        None => return Err(bad("no `format` metadata: not an advent checkpoint".to_string())),
    }
    let state: LoopState = meta
        .get("loop")
        .ok_or_else(|| bad("no `loop` metadata".to_string()))
        .and_then(|s| serde_json::from_str(s).map_err(|e| bad(format!("bad `loop` metadata: {e}"))))?;
    let config = meta.get("config").cloned().unwrap_or_default();
    let all = candle_core::safetensors::load_buffer(&bytes, device)
        .map_err(|e| bad(format!("cannot read its tensors: {e}")))?;
    let (mut model, mut optim) = (HashMap::new(), HashMap::new());
    for (k, t) in all {
        if let Some(n) = k.strip_prefix("model/") {
            model.insert(n.to_string(), t);
        } else if let Some(n) = k.strip_prefix("optim/") {
            optim.insert(n.to_string(), t);
        } else {
            return Err(bad(format!("unexpected tensor `{k}`")));
        }
    }
    Ok(Loaded { model, optim, state, config })
}

/// Copies `tensors` into the variables of `varmap`: every variable must be there with its
/// shape and dtype, and nothing else may be (a renamed layer is an error naming it).
pub fn restore_vars(path: &Path, varmap: &VarMap, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let data = varmap.data().lock().map_err(|_| TrainError::checkpoint(path, "variable map lock poisoned"))?;
    for (name, var) in data.iter() {
        let t = tensors
            .get(name)
            .ok_or_else(|| TrainError::checkpoint(path, format!("has no variable `{name}` (a different model?)")))?;
        if t.dims() != var.dims() || t.dtype() != var.dtype() {
            return Err(TrainError::checkpoint(
                path,
                format!(
                    "variable `{name}` is {:?} {:?}, the model wants {:?} {:?}",
                    t.dims(),
                    t.dtype(),
                    var.dims(),
                    var.dtype()
                ),
            ));
        }
        var.set(t)?;
    }
    if let Some(extra) = tensors.keys().find(|k| !data.contains_key(*k)) {
        return Err(TrainError::checkpoint(path, format!("holds `{extra}`, which the model does not have")));
    }
    Ok(())
}

/// Loads only the weights of a checkpoint into `varmap` (evaluation, prediction).
pub fn load_weights(path: &Path, varmap: &VarMap, device: &Device) -> Result<LoopState> {
    let loaded = load(path, device)?;
    restore_vars(path, varmap, &loaded.model)?;
    Ok(loaded.state)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temporary() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| TrainError::io("tempdir", e))?;
        let p = dir.path().join("x.bin");
        atomic_write(&p, b"one")?;
        atomic_write(&p, b"two")?;
        assert_eq!(std::fs::read(&p).map_err(|e| TrainError::io(&p, e))?, b"two");
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
        Ok(())
    }

    #[test]
    fn corrupt_and_foreign_files_are_named_errors() -> Result<()> {
        let dir = tempfile::tempdir().map_err(|e| TrainError::io("tempdir", e))?;
        let p = dir.path().join("checkpoint.safetensors");
        std::fs::write(&p, b"garbage").unwrap();
        let e = load(&p, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("checkpoint.safetensors") && e.contains("not a safetensors"), "{e}");
        let t = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu)?;
        candle_core::safetensors::save(&HashMap::from([("w".to_string(), t)]), &p)?;
        let e = load(&p, &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("not an advent checkpoint"), "{e}");
        let e = load(&dir.path().join("missing.safetensors"), &Device::Cpu).unwrap_err().to_string();
        assert!(e.contains("missing.safetensors"), "{e}");
        Ok(())
    }
}
