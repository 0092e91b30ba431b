//! The Locally Sequential Mechanism (`shared/design/SPEC.md` §1): the three inputs of a
//! segment `I_{t-D} .. I_t` (InsU `I_t`, IntU `Ī_t`, DU `Δ_t`) in batch form for training
//! ([`units`]) and in streaming form for prediction ([`Stream`], O(1) per frame), and the
//! segmentation model with the LSM off, with channel enhancement (CE: one 9-channel backbone)
//! or with feature interaction (FI: three backbones fused at layer1 and layer4), all sharing
//! smp's DeepLabv3+ head and its variable names ([`LsmModel`]).
//!
//! Architecture invariant: builds on `advent-models` and `advent-nn` only; it knows nothing of
//! data files, samplers or the training loop. Frames are `(B, 3, H, W)` tensors, windows are
//! oldest first, and every forward takes an [`advent_models::Mode`] so that training's dropout
//! is seeded.
//!
//! ```
//! use advent_lsm::{Derivative, LsmConfig, LsmModel, Policy, Stream};
//! use advent_models::{Backbone, DeepLabV3PlusConfig, Mode};
//! use candle_core::{DType, Device, Tensor};
//! use candle_nn::{VarBuilder, VarMap};
//!
//! # fn main() -> candle_core::Result<()> {
//! let dev = Device::Cpu;
//! let varmap = VarMap::new();
//! let head = DeepLabV3PlusConfig { backbone: Backbone::ResNet18, in_channels: 3, num_classes: 4, width: 0.125 };
//! let lsm = LsmConfig { depth: 2, policy: Policy::Fi, derivative: Derivative::VsIntegral };
//! let model = LsmModel::new(&head, Some(lsm), VarBuilder::from_varmap(&varmap, DType::F32, &dev))?;
//! // A window of D + 1 = 3 frames, oldest first, each (B, 3, H, W).
//! let window: Vec<Tensor> = (0..3).map(|_| Tensor::zeros((1, 3, 32, 64), DType::F32, &dev)).collect::<Result<_, _>>()?;
//! let logits = model.forward(&window, Mode::Eval)?;
//! assert_eq!(logits.dims(), &[1, 4, 32, 64]);
//!
//! // Prediction on a stream: one frame at a time, the first frame padding the window.
//! let mut stream = Stream::new(model.depth(), lsm.derivative);
//! for frame in &window {
//!     let y = model.forward_units(&stream.push(frame)?, Mode::Eval)?;
//!     assert_eq!(y.dims(), &[1, 4, 32, 64]);
//! }
//! # Ok(())
//! # }
//! ```

mod model;
mod stream;
mod units;

pub use model::{LsmConfig, LsmModel, Outputs, Policy};
pub use stream::Stream;
pub use units::{units, Derivative, Units};

/// A model, window or stream the LSM cannot work with. Tensor functions return it wrapped in
/// a `candle_core::Error`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LsmError {
    /// An LSM of depth 0.
    #[error("LSM depth must be at least 1, is 0 (use no LSM for a single-frame model)")]
    Depth,
    /// A window too short for the units.
    #[error("an LSM window needs at least 2 frames (D ≥ 1 past frames and the current one), got {0}")]
    ShortWindow(usize),
    /// A window whose length is not the model's depth + 1.
    #[error("window of {got} frames, the model wants depth + 1 = {want}")]
    WindowLength {
        /// depth + 1.
        want: usize,
        /// The window's length.
        got: usize,
    },
    /// A window whose frames differ in shape.
    #[error("frame {index} of the window has shape {got:?}, frame 0 has {want:?}")]
    FrameShape {
        /// The frame's index in the window.
        index: usize,
        /// The first frame's shape.
        want: Vec<usize>,
        /// This frame's shape.
        got: Vec<usize>,
    },
    /// A stream frame unlike the stream's first.
    #[error("stream frame is {got}, the stream started with {want} (reset the stream between sequences)")]
    StreamFrame {
        /// The first frame's shape and dtype.
        want: String,
        /// This frame's.
        got: String,
    },
    /// A frame that is not (B, 3, H, W) with H and W multiples of the model's stride.
    #[error("a frame must be (B, 3, H, W) with H and W multiples of {stride}, is {shape:?}")]
    Frame {
        /// The frame's shape.
        shape: Vec<usize>,
        /// The model's output stride (16 for DeepLabv3+, 32 for SegNet and BiSeNetV2).
        stride: usize,
    },
    /// FI asked of a model without a ResNet encoder and decoder split.
    #[error("lsm.policy = \"fi\" fuses three ResNet encoders at the maps the decoder reads, and {0} has no such encoder: use \"ce\" (or model.arch = \"deeplabv3plus\" or \"attanet\")")]
    FiUnsupported(&'static str),
    /// FI asked of a model with an encoder that FI's fusion is not built for.
    #[error("lsm.policy = \"fi\" is not built for {0}, whose heads read every stage of an encoder with its own stem: use \"ce\" (or model.arch = \"deeplabv3plus\" or \"attanet\" for FI)")]
    FiNotBuilt(&'static str),
    /// Units of different shapes.
    #[error("units differ in shape: instant {instant:?}, integral {integral:?}, derivative {derivative:?}")]
    UnitShapes {
        /// InsU's shape.
        instant: Vec<usize>,
        /// IntU's shape.
        integral: Vec<usize>,
        /// DU's shape.
        derivative: Vec<usize>,
    },
    /// A head configuration without 3 input channels.
    #[error("the LSM model's head configuration must have in_channels 3 (CE makes it 9 itself), has {0}")]
    InChannels(usize),
    /// `forward_units` on a model without LSM.
    #[error("the model has no LSM: call forward_frame (or forward with one frame)")]
    Off,
    /// `forward_frame` on a model with LSM.
    #[error("the model has an LSM of depth {0}: call forward with a window or forward_units")]
    On(usize),
}
