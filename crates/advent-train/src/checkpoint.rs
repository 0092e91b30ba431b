//! Checkpoints (SPEC §7): one safetensors file holding the weights and BatchNorm statistics
//! (`model/NAME`, the regularizer scalars among them), the optimiser's moments and step
//! counts (`optim/KEY`), and, in the safetensors metadata, where the loop stands
//! ([`LoopState`]). Every random generator the loop uses is counter-based (augmentation,
//! dropout and anchor seeds are pure functions of the seed, the epoch and the step; the GSM
//! order of the seed and the epoch), so the loop position *is* the generator state.
//!
//! A checkpoint knows what it belongs to: its metadata also holds the config it was written
//! under, the loop's geometry ([`Geometry`]: epochs, batches an epoch) and a CRC-32 of its
//! tensors. [`load`] verifies the checksum, so flipped bytes are an error naming the file;
//! [`check_config`] and [`Geometry::check`] refuse a checkpoint of another config or of
//! another data set, naming the key.
//!
//! Writes are atomic: a temporary file in the same folder, fsync, rename over the target,
//! fsync the folder. The previous checkpoint stays in place until the new one has replaced
//! it, so a kill at any moment leaves one complete checkpoint. The temporary files of
//! writers that were killed are removed by [`remove_stale_temporaries`].

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use advent_nn::optim::Adam;
use candle_core::safetensors::Load;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use safetensors::tensor::View;
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::{Result, TrainError};

/// The format tag written into every checkpoint's metadata.
pub const FORMAT: &str = "advent-checkpoint/2";

/// The first format (no checksum, no geometry), still read.
pub const FORMAT_V1: &str = "advent-checkpoint/1";

/// The shape of the training loop a checkpoint's [`LoopState`] counts in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Geometry {
    /// Epochs of the run (`train.epochs`).
    pub epochs: u64,
    /// Optimiser steps an epoch (batches of the training split).
    pub batches_per_epoch: u64,
}

impl Geometry {
    /// Checks that `state`, saved under geometry `self`, can continue in a loop of geometry
    /// `now`: the same batches an epoch (the training split and the batch size are the same)
    /// and a position inside it whose step count agrees.
    pub fn check(&self, now: &Geometry, state: &LoopState, path: &Path) -> Result<()> {
        if self.batches_per_epoch != now.batches_per_epoch {
            return Err(TrainError::checkpoint(
                path,
                format!(
                    "its epochs had {} batches, this config and data set give {}: the training split or \
                     train.batch_size changed since it was written",
                    self.batches_per_epoch, now.batches_per_epoch
                ),
            ));
        }
        let b = now.batches_per_epoch;
        let expected = state.epoch.checked_mul(b).and_then(|s| s.checked_add(state.batch));
        if (b > 0 && state.batch >= b) || expected != Some(state.step) {
            return Err(TrainError::checkpoint(
                path,
                format!(
                    "its loop position (epoch {}, batch {}, step {}) does not fit epochs of {b} batches",
                    state.epoch, state.batch, state.step
                ),
            ));
        }
        Ok(())
    }
}

/// The CRC-32 of `tensors` in name order: each name, dtype, shape and data bytes, as the
/// safetensors file stores them.
fn checksum<'a, V: View>(tensors: impl IntoIterator<Item = (&'a str, V)>) -> String {
    let mut sorted: Vec<_> = tensors.into_iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    let mut h = crc32fast::Hasher::new();
    for (name, view) in sorted {
        h.update(name.as_bytes());
        h.update(format!("{:?}{:?}", view.dtype(), view.shape()).as_bytes());
        h.update(&view.data());
    }
    format!("crc32:{:08x}", h.finalize())
}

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

/// Saves the model variables, the optimiser state, the loop position and geometry, and the
/// config to `path`.
pub fn save(
    path: &Path,
    varmap: &VarMap,
    optim: &Adam,
    state: &LoopState,
    geometry: &Geometry,
    config_toml: &str,
) -> Result<()> {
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
    meta.insert("geometry".to_string(), serde_json::to_string(geometry).expect("Geometry serialises"));
    meta.insert("config".to_string(), config_toml.to_string());
    meta.insert("checksum".to_string(), checksum(tensors.iter().map(|(k, t)| (k.as_str(), t))));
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
    /// The loop's geometry (`None` in a first-format checkpoint).
    pub geometry: Option<Geometry>,
}

/// Reads a checkpoint onto `device`, verifying its checksum. Errors name the file: missing,
/// not safetensors, not ours, lacking its metadata, or with tensor bytes that do not match
/// the checksum written with them.
pub fn load(path: &Path, device: &Device) -> Result<Loaded> {
    let bytes = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
    load_bytes(&bytes, path, device)
}

/// [`load`] of a checkpoint file's bytes; errors name `path`.
pub fn load_bytes(bytes: &[u8], path: &Path, device: &Device) -> Result<Loaded> {
    let bad = |m: String| TrainError::checkpoint(path, m);
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("not a safetensors file ({e}); is it truncated?")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let v1 = match meta.get("format") {
        Some(f) if f == FORMAT => false,
        Some(f) if f == FORMAT_V1 => true,
        Some(f) => return Err(bad(format!("format `{f}`, expected `{FORMAT}`"))),
        None => return Err(bad("no `format` metadata: not an advent checkpoint".to_string())),
    };
    let json = |key: &str| -> Result<Option<&String>> {
        match meta.get(key) {
            None if v1 && key != "loop" => Ok(None),
            None => Err(bad(format!("no `{key}` metadata"))),
            Some(s) => Ok(Some(s)),
        }
    };
    let state: LoopState =
        serde_json::from_str(json("loop")?.expect("required")).map_err(|e| bad(format!("bad `loop` metadata: {e}")))?;
    let geometry: Option<Geometry> = json("geometry")?
        .map(|g| serde_json::from_str(g).map_err(|e| bad(format!("bad `geometry` metadata: {e}"))))
        .transpose()?;
    let config = json("config")?.cloned().unwrap_or_default();
    // The tensors are parsed once: checksummed, then loaded onto the device.
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(format!("cannot read its tensors: {e}")))?;
    let views = st.tensors();
    if let Some(expected) = json("checksum")? {
        let actual = checksum(views.iter().map(|(k, v)| (k.as_str(), v)));
        if &actual != expected {
            return Err(bad(format!(
                "its tensor data does not match its checksum ({actual}, written {expected}): the file is corrupt; \
                 resume from a copy or retrain"
            )));
        }
    }
    let all = views
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.load(device)?)))
        .collect::<candle_core::Result<Vec<(String, Tensor)>>>()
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
    Ok(Loaded { model, optim, state, config, geometry })
}

/// Refuses a checkpoint written under a config whose computation differs from `cfg` (see
/// [`Config::computation_diff`]), naming the first differing key: a checkpoint of another
/// run, or a run whose `config.toml` was edited by hand.
pub fn check_config(path: &Path, loaded: &Loaded, cfg: &Config) -> Result<()> {
    if loaded.config.is_empty() {
        return Ok(());
    }
    let saved: Config = toml::from_str(&loaded.config)
        .map_err(|e| TrainError::checkpoint(path, format!("its `config` metadata does not parse: {e}")))?;
    if let Some((key, config, checkpoint)) = cfg.computation_diff(&saved) {
        return Err(TrainError::CheckpointMismatch { path: path.to_path_buf(), key, config, checkpoint });
    }
    Ok(())
}

/// Removes the temporary files that killed writers left in the run folder `dir`
/// (`.NAME.tmp-PID` of [`atomic_write`], from another PID than this process's), returning
/// each with its size. Only for the holder of the folder's lock, which no other live
/// writer can have.
pub fn remove_stale_temporaries(dir: &Path) -> Result<Vec<(PathBuf, u64)>> {
    let own = format!(".tmp-{}", std::process::id());
    let mut removed = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(d) => d,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(removed),
        Err(e) => return Err(TrainError::io(dir, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| TrainError::io(dir, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some((_, pid)) = name.rsplit_once(".tmp-") else { continue };
        let ours = name.ends_with(&own);
        if !name.starts_with('.') || ours || pid.is_empty() || !pid.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        let path = entry.path();
        let meta = std::fs::symlink_metadata(&path).map_err(|e| TrainError::io(&path, e))?;
        if meta.is_file() {
            std::fs::remove_file(&path).map_err(|e| TrainError::io(&path, e))?;
            removed.push((path, meta.len()));
        }
    }
    removed.sort();
    Ok(removed)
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

/// Loads only the weights of a checkpoint into `varmap` (evaluation, prediction), after
/// checking that it was written under `cfg`'s computation.
pub fn load_weights(path: &Path, varmap: &VarMap, cfg: &Config, device: &Device) -> Result<LoopState> {
    let loaded = load(path, device)?;
    check_config(path, &loaded, cfg)?;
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

    #[test]
    fn geometry_refuses_another_epoch_length_and_an_impossible_position() {
        let p = Path::new("run/checkpoint.safetensors");
        let g = Geometry { epochs: 2, batches_per_epoch: 48 };
        let at = |epoch, batch, step| LoopState { epoch, batch, step, ..LoopState::default() };
        g.check(&g, &at(1, 3, 51), p).expect("48 + 3 steps is epoch 1, batch 3");
        g.check(&Geometry { epochs: 5, ..g }, &at(2, 0, 96), p).expect("more epochs continue the same loop");
        let e = g.check(&Geometry { batches_per_epoch: 47, ..g }, &at(1, 3, 51), p).unwrap_err().to_string();
        assert!(e.contains("48 batches") && e.contains("give 47"), "{e}");
        // The "step 97 of 96" of a checkpoint whose position does not add up.
        let e = g.check(&g, &at(2, 0, 97), p).unwrap_err().to_string();
        assert!(e.contains("step 97") && e.contains("48 batches"), "{e}");
        assert!(g.check(&g, &at(0, 48, 48), p).is_err(), "batch 48 of 48 is the next epoch's batch 0");
    }
}
