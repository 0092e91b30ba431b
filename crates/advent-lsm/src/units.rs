//! The three LSM inputs of one segment (`shared/design/SPEC.md` §1) computed from a whole
//! window `I_{t-D} .. I_t` (oldest first): InsU `I_t`, IntU `Ī_t` (the mean of the D past
//! frames) and DU `Δ_t` (`I_t − Ī_t`, or `I_t − I_{t-1}`). Training uses this batch form; the
//! streaming form for prediction is `crate::stream`. Invariant: a pure function of the window,
//! differentiable, on the frames' device and dtype; it knows nothing of models.

use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

use crate::LsmError;

/// How the derivative unit DU is taken.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Derivative {
    /// `Δ_t = I_t − Ī_t`, the change against the stable background (`"vs-integral"`).
    #[default]
    VsIntegral,
    /// `Δ_t = I_t − I_{t-1}`, the change since the previous frame (`"backward-difference"`).
    BackwardDifference,
}

/// InsU, IntU and DU of one window (or one batch of windows), each (B, C, H, W) like a frame.
#[derive(Clone, Debug)]
pub struct Units {
    /// InsU: the current frame `I_t`.
    pub instant: Tensor,
    /// IntU: `Ī_t = (1/D) Σ_{j=1..D} I_{t-j}`.
    pub integral: Tensor,
    /// DU: `Δ_t` as the [`Derivative`] says.
    pub derivative: Tensor,
}

impl Units {
    /// CE's input: `concat(I_t, Ī_t, Δ_t)` along the channels, (B, 3·C, H, W) (9 channels
    /// for RGB frames).
    pub fn concat(&self) -> Result<Tensor> {
        Tensor::cat(&[&self.instant, &self.integral, &self.derivative], 1)
    }
}

/// The units of the window `I_{t-D} .. I_t`, oldest first, `D + 1 ≥ 2` frames of one shape
/// (B, C, H, W): `Ī_t` is the sum of the D past frames times `1/D`.
pub fn units(window: &[Tensor], derivative: Derivative) -> Result<Units> {
    if window.len() < 2 {
        return Err(candle_core::Error::wrap(LsmError::ShortWindow(window.len())));
    }
    let shape = window[0].dims4()?;
    for (i, f) in window.iter().enumerate() {
        if f.dims4()? != shape {
            return Err(candle_core::Error::wrap(LsmError::FrameShape {
                index: i,
                want: window[0].dims().to_vec(),
                got: f.dims().to_vec(),
            }));
        }
    }
    let (past, current) = window.split_at(window.len() - 1);
    let instant = current[0].clone();
    let mut sum = past[0].clone();
    for f in &past[1..] {
        sum = (sum + f)?;
    }
    let integral = sum.affine(1.0 / past.len() as f64, 0.0)?;
    let derivative = match derivative {
        Derivative::VsIntegral => (&instant - &integral)?,
        Derivative::BackwardDifference => (&instant - &past[past.len() - 1])?,
    };
    Ok(Units { instant, integral, derivative })
}
