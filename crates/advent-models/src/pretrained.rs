//! Starting from trained weights: read a weight file (PyTorch's `torch.save` format through
//! candle's pickle reader, or safetensors), map its names onto a model's variables, set
//! them, and say what happened to every variable and every tensor of the file.
//!
//! The names this crate's models use are those of segmentation_models.pytorch (`encoder.*`
//! is torchvision's ResNet under smp's prefix, then `decoder.*` and `segmentation_head.*`),
//! so three kinds of file load by name:
//! - **torchvision ResNet** (`resnet18-f37072fd.pth`: `conv1.weight`,
//!   `layer1.0.bn1.running_mean`, ...): every name gets the prefix of the model's ResNet
//!   (one of [`ENCODER_ROOTS`]: smp's `encoder.`, as smp's `ResNetEncoder` loads it, or
//!   AttaNet's `head.resnet.`, as its reference loads ImageNet weights); `fc.*` is ignored.
//! - **SegFormer MiT** (`mit_b0.pth`: `patch_embed1.proj.weight`, `block1.0.attn.q.weight`,
//!   ...): every name gets HRDA's encoder root `backbone.`, as HRDA loads ImageNet weights;
//!   the classification `head.*` is ignored.
//! - **smp model** (`DeepLabV3Plus(...).state_dict()`): names as they are.
//! - **a model of this project** (a checkpoint's weights, handed over by advent-train).
//!
//! A model variable is *in scope* when its group is one the file has: its encoder root if it
//! lies under one, else its first name component (`encoder`, `decoder`, `head`, ...): every variable in scope must be in the file, with its shape, or the
//! load fails naming it; variables out of scope keep their initial value and are listed.
//! Two adaptations are made, each listed in the [`Report`]:
//! - **a first conv of other input channels** (LSM-CE's 9-channel stem): a file's 3-channel
//!   `*.conv1.weight` of shape (O, 3, k, k) becomes (O, C, k, k) as smp's `patch_first_conv`
//!   makes it for pretrained weights: for C = 1 the sum over the three channels, otherwise
//!   channel i is the file's channel i mod 3, all scaled by 3/C.
//! - **extra encoders** (LSM-FI's `encoder_integral.*` and `encoder_derivative.*`): when the
//!   file has no tensor under such a prefix but has the model's main encoder (`encoder.*` or
//!   `head.resnet.*`), each gets a copy of the file's encoder.
//!
//! BatchNorm's `num_batches_tracked` counters (which no forward reads) are ignored. Tensors
//! are converted to the variable's dtype and device.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;

/// What went wrong reading or applying a weight file; each names the file, and the tensor
/// where one is at fault.
#[derive(Debug, thiserror::Error)]
pub enum PretrainedError {
    /// The file could not be read as a `.pth` or `.safetensors` file.
    #[error("{}: cannot read weights: {message}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What the reader said.
        message: String,
    },
    /// The file holds no tensor.
    #[error("{}: holds no tensors (for a checkpoint saved as a dict, the state_dict must be under `state_dict` or `model`)", path.display())]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// No tensor of the file names a variable of the model.
    #[error("{}: none of its {count} tensors names a variable of the model (its names start like `{example}`; expected torchvision ResNet names such as `conv1.weight`, SegFormer MiT names such as `patch_embed1.proj.weight`, or the model's own such as `encoder.conv1.weight`)", path.display())]
    NothingMatches {
        /// The file.
        path: PathBuf,
        /// Its number of tensors.
        count: usize,
        /// One of its names.
        example: String,
    },
    /// A variable in the file's scope that the file lacks.
    #[error("{}: has no tensor `{name}` (the file has `{prefix}.*` tensors, so every `{prefix}.*` variable of the model must be in it; another backbone?)", path.display())]
    Missing {
        /// The file.
        path: PathBuf,
        /// The model's variable name.
        name: String,
        /// Its first name component.
        prefix: String,
    },
    /// A tensor whose shape is not the variable's.
    #[error("{}: tensor `{file_name}` has shape {file_shape:?}, the model's `{name}` has {model_shape:?} (another backbone, model.width or number of classes?)", path.display())]
    Shape {
        /// The file.
        path: PathBuf,
        /// The name in the file.
        file_name: String,
        /// The model's variable name.
        name: String,
        /// The file's shape.
        file_shape: Vec<usize>,
        /// The variable's shape.
        model_shape: Vec<usize>,
    },
    /// candle failed converting or setting a tensor.
    #[error("{}: setting `{name}`: {source}", path.display())]
    Set {
        /// The file.
        path: PathBuf,
        /// The model's variable name.
        name: String,
        /// candle's error.
        source: Box<candle_core::Error>,
    },
}

/// A result with a [`PretrainedError`].
pub type Result<T> = std::result::Result<T, PretrainedError>;

/// How a file's names were read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Naming {
    /// torchvision's ResNet names, put under the model's encoder root (`encoder.`,
    /// `head.resnet.` or `backbone.`).
    Torchvision,
    /// SegFormer's MiT names, put under the model's encoder root (HRDA's `backbone.`).
    SegFormer,
    /// The model's own names (an smp state_dict or a checkpoint of this project).
    Model,
}

/// What [`apply`] did, every list sorted by the model's variable names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Report {
    /// How the file's names were read.
    pub naming: Naming,
    /// The model's main encoder, one of [`ENCODER_ROOTS`] (where an encoder's own names go).
    pub root: &'static str,
    /// Variables set from the tensor of the same name (after the prefix of `naming`).
    pub loaded: Vec<String>,
    /// First convs widened from the file's 3 input channels: (variable, its input channels).
    pub expanded: Vec<(String, usize)>,
    /// Variables of an extra encoder set from the file's main-encoder tensor: (variable, source).
    pub copied: Vec<(String, String)>,
    /// Variables left at their initial value (out of the file's scope).
    pub untouched: Vec<String>,
    /// The file's tensors no variable took (`fc.*`, counters, ...), by their names in the file.
    pub ignored: Vec<String>,
}

impl Report {
    /// A few lines for a person: counts, and the untouched and ignored names grouped by
    /// their first two components.
    pub fn summary(&self) -> String {
        let names = match self.naming {
            Naming::Torchvision => format!("torchvision ResNet names, put under `{}.`", self.root),
            Naming::SegFormer => format!("SegFormer MiT names, put under `{}.`", self.root),
            Naming::Model => "the model's own names".to_string(),
        };
        let mut out = format!("loaded {} tensors ({names})", self.loaded.len() + self.expanded.len());
        if !self.copied.is_empty() {
            out.push_str(&format!(", copied {} into the extra encoders", self.copied.len()));
        }
        for (i, c) in &self.expanded {
            out.push_str(&format!("\n  widened {i} from 3 to {c} input channels (smp's patch_first_conv)"));
        }
        if !self.untouched.is_empty() {
            out.push_str(&format!("\n  left at their initial value: {}", groups(&self.untouched)));
        }
        if !self.ignored.is_empty() {
            out.push_str(&format!("\n  ignored from the file: {}", groups(&self.ignored)));
        }
        out
    }
}

/// `names` grouped by their first two dotted components, with counts: `decoder.aspp (20), ...`.
fn groups(names: &[String]) -> String {
    let mut by: BTreeMap<String, usize> = BTreeMap::new();
    for n in names {
        let key: Vec<&str> = n.split('.').take(2).collect();
        let key = if n.ends_with("num_batches_tracked") { "*.num_batches_tracked".to_string() } else { key.join(".") };
        *by.entry(key).or_default() += 1;
    }
    by.into_iter().map(|(k, n)| format!("{k} ({n})")).collect::<Vec<_>>().join(", ")
}

/// The tensors of a `.safetensors` file, or of a `torch.save` file (`.pth`, `.pt`, `.bin`:
/// any other name) whose object is a state_dict, or a dict holding one under `state_dict` or
/// `model`. Names are the file's; tensors are on the CPU in the file's dtype.
pub fn read(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let err = |e: candle_core::Error| PretrainedError::Read { path: path.to_path_buf(), message: e.to_string() };
    let is_safetensors = path.extension().is_some_and(|e| e == "safetensors");
    let tensors: Vec<(String, Tensor)> = if is_safetensors {
        candle_core::safetensors::load(path, &Device::Cpu).map_err(err)?.into_iter().collect()
    } else {
        if !path.is_file() {
            return Err(PretrainedError::Read { path: path.to_path_buf(), message: "no such file".into() });
        }
        let mut found = pickle(path, None)?.map_err(err)?;
        for key in ["state_dict", "model"] {
            if found.is_empty() {
                found = pickle(path, Some(key))?.unwrap_or_default();
            }
        }
        found
    };
    if tensors.is_empty() {
        return Err(PretrainedError::Empty { path: path.to_path_buf() });
    }
    Ok(tensors)
}

/// candle's pickle reader on `path` (under `key`), its panics made an error: on some
/// malformed archives it indexes past its stack (found by advent-fuzz's `pth` target).
fn pickle(path: &Path, key: Option<&str>) -> Result<candle_core::Result<Vec<(String, Tensor)>>> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| candle_core::pickle::read_all_with_key(path, key)))
        .map_err(|p| {
            let why = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()));
            PretrainedError::Read {
                path: path.to_path_buf(),
                message: format!(
                    "not a valid torch.save archive (the pickle reader failed: {})",
                    why.unwrap_or_default()
                ),
            }
        })
}

/// The group of a dotted name: the encoder root it lies under, else its first component.
fn prefix(name: &str) -> &str {
    ENCODER_ROOTS
        .into_iter()
        .find(|r| name.strip_prefix(r).is_some_and(|rest| rest.starts_with('.')))
        .unwrap_or_else(|| name.split('.').next().unwrap_or(name))
}

/// Where a model keeps its main encoder: smp's `encoder` (DeepLabv3+), AttaNet's
/// `head.resnet`, HRDA's `backbone` (a MiT or a ResNet).
pub const ENCODER_ROOTS: [&str; 3] = ["encoder", "head.resnet", "backbone"];

/// The first conv of an encoder in its own names: torchvision's ResNet, SegFormer's MiT.
pub const ENCODER_STEMS: [&str; 2] = ["conv1.weight", "patch_embed1.proj.weight"];

/// Encoders that get a copy of the file's main encoder when the file has none of their own.
pub const EXTRA_ENCODERS: [&str; 2] = ["encoder_integral", "encoder_derivative"];

/// Sets the variables of `varmap` from `tensors` (read from `path`, named in the error
/// messages), by name, as the module header describes.
pub fn apply(varmap: &VarMap, tensors: Vec<(String, Tensor)>, path: &Path) -> Result<Report> {
    let vars = varmap.data().lock().expect("the var map's lock is not poisoned");
    let count = tensors.len();
    let example = tensors.first().map(|t| t.0.clone()).unwrap_or_default();
    let has = |stem: &str| tensors.iter().any(|(n, _)| n == stem);
    let naming = if tensors.iter().any(|(n, _)| vars.contains_key(n)) {
        Naming::Model
    } else if has(ENCODER_STEMS[0]) {
        Naming::Torchvision
    } else if has(ENCODER_STEMS[1]) {
        Naming::SegFormer
    } else {
        Naming::Model
    };
    // The model's main encoder (smp's `encoder` unless only another root is there).
    let root = ENCODER_ROOTS
        .into_iter()
        .find(|r| ENCODER_STEMS.iter().any(|stem| vars.contains_key(&format!("{r}.{stem}"))))
        .unwrap_or("encoder");
    // Model name → (file name, tensor).
    let mut file: BTreeMap<String, (String, Tensor)> = BTreeMap::new();
    let mut ignored = Vec::new();
    for (name, t) in tensors {
        let model_name = match naming {
            Naming::Torchvision | Naming::SegFormer => format!("{root}.{name}"),
            Naming::Model => name.clone(),
        };
        if name.ends_with("num_batches_tracked") || !vars.contains_key(&model_name) {
            ignored.push(name);
        } else {
            file.insert(model_name, (name, t));
        }
    }
    ignored.sort();
    if file.is_empty() {
        return Err(PretrainedError::NothingMatches { path: path.to_path_buf(), count, example });
    }
    let scope: BTreeSet<&str> = file.keys().map(|n| prefix(n)).collect();
    let copies: Vec<&str> = EXTRA_ENCODERS
        .into_iter()
        .filter(|e| !scope.contains(e) && scope.contains(root) && vars.keys().any(|n| prefix(n) == *e))
        .collect();

    let names: BTreeSet<&String> = vars.keys().collect();
    let mut report = Report {
        naming,
        root,
        loaded: Vec::new(),
        expanded: Vec::new(),
        copied: Vec::new(),
        untouched: Vec::new(),
        ignored,
    };
    for name in names {
        let var = &vars[name];
        let p = prefix(name);
        let source = if scope.contains(p) {
            name.clone()
        } else if copies.contains(&p) {
            format!("{root}{}", &name[p.len()..])
        } else {
            report.untouched.push(name.clone());
            continue;
        };
        let Some((file_name, t)) = file.get(&source) else {
            let prefix = prefix(&source).to_string();
            return Err(PretrainedError::Missing { path: path.to_path_buf(), name: source, prefix });
        };
        let want = var.dims().to_vec();
        let set = |t: &Tensor| -> Result<()> { set_var(var, t, name, path) };
        if t.dims() == want.as_slice() {
            set(t)?;
            if source == *name {
                report.loaded.push(name.clone());
            } else {
                report.copied.push((name.clone(), source.clone()));
            }
        } else if let Some(wide) = widen_first_conv(name, t, &want) {
            set(&wide.map_err(|e| PretrainedError::Set {
                path: path.to_path_buf(),
                name: name.clone(),
                source: Box::new(e),
            })?)?;
            report.expanded.push((name.clone(), want[1]));
        } else {
            return Err(PretrainedError::Shape {
                path: path.to_path_buf(),
                file_name: file_name.clone(),
                name: name.clone(),
                file_shape: t.dims().to_vec(),
                model_shape: want,
            });
        }
    }
    Ok(report)
}

fn set_var(var: &Var, t: &Tensor, name: &str, path: &Path) -> Result<()> {
    let err = |e| PretrainedError::Set { path: path.to_path_buf(), name: name.to_string(), source: Box::new(e) };
    let t = t.to_dtype(var.dtype()).and_then(|t| t.to_device(var.device())).map_err(err)?;
    var.set(&t).map_err(err)
}

/// For a first conv (an [`ENCODER_STEMS`] name directly under an encoder root:
/// `encoder.conv1.weight`, `head.resnet.conv1.weight`, `backbone.patch_embed1.proj.weight`; not
/// a block's) of shape (O, C, k, k) and a file tensor
/// (O, 3, k, k), the widened weight of smp's `patch_first_conv`; `None` for any other pair
/// of shapes.
fn widen_first_conv(name: &str, t: &Tensor, want: &[usize]) -> Option<candle_core::Result<Tensor>> {
    let rest = name.strip_prefix(prefix(name)).and_then(|r| r.strip_prefix('.'));
    let first_conv = rest.is_some_and(|r| ENCODER_STEMS.contains(&r));
    let have = t.dims();
    let widenable = first_conv && have.len() == 4 && want.len() == 4 && have[1] == 3 && want[1] != 3;
    if !(widenable && have[0] == want[0] && have[2..] == want[2..]) {
        return None;
    }
    Some(widen(t, want[1]))
}

/// smp's `patch_first_conv` for pretrained weights: (O, 3, k, k) → (O, c, k, k); c = 1 sums
/// the three channels, any other c takes channel i mod 3 and scales by 3/c.
/// The product is taken in the weight's dtype, as PyTorch does, so that an f32 weight
/// widens to the same bits.
pub fn widen(weight: &Tensor, c: usize) -> candle_core::Result<Tensor> {
    if c == 1 {
        return weight.sum_keepdim(1);
    }
    let parts: Vec<Tensor> = (0..c).map(|i| weight.narrow(1, i % 3, 1)).collect::<candle_core::Result<_>>()?;
    Tensor::cat(&parts, 1)? * (3.0 / c as f64)
}
