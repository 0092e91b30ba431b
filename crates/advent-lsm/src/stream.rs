//! The streaming form of the LSM units for prediction (`shared/design/SPEC.md` §1): a ring
//! buffer of the last D frames and their running sum, so each frame costs O(1) tensor ops
//! whatever D, never a recomputation over the window. Frames before the D-th are padded by
//! repeating the first frame of the stream, so every frame gets units. Invariant: after
//! pushing frame t, the result equals `units(&[I_{t-D} .. I_t])` of the padded window, to
//! float rounding (the sum is updated by subtracting the oldest frame and adding the newest;
//! it is kept in f64 for f32/f16/bf16 frames so that rounding does not build up over a long
//! stream).

use std::collections::VecDeque;

use candle_core::{DType, Result, Tensor};

use crate::units::{Derivative, Units};
use crate::LsmError;

/// LSM units of a stream of frames, one frame at a time.
#[derive(Clone, Debug)]
pub struct Stream {
    depth: usize,
    derivative: Derivative,
    /// The last D frames, oldest first (empty before the first push).
    past: VecDeque<Tensor>,
    /// Σ of `past`, in the accumulator dtype.
    sum: Option<Tensor>,
}

/// The dtype the running sum is kept in.
fn accumulator(dtype: DType) -> DType {
    match dtype {
        DType::F32 | DType::F16 | DType::BF16 => DType::F64,
        d => d,
    }
}

impl Stream {
    /// An empty stream of LSM depth `depth` (≥ 1; a depth of 0 makes [`Stream::push`] an
    /// error).
    pub fn new(depth: usize, derivative: Derivative) -> Self {
        Self { depth, derivative, past: VecDeque::with_capacity(depth), sum: None }
    }

    /// The LSM depth D.
    pub fn depth(&self) -> usize {
        self.depth
    }

    /// Pushes frame `I_t` (B, C, H, W) and returns its units from `I_{t-D} .. I_t`, the first
    /// frame of the stream standing in for those before it. Every frame of a stream must have
    /// the first one's shape and dtype.
    pub fn push(&mut self, frame: &Tensor) -> Result<Units> {
        if self.depth == 0 {
            return Err(candle_core::Error::wrap(LsmError::Depth));
        }
        frame.dims4()?;
        let acc = accumulator(frame.dtype());
        let sum = match &self.sum {
            None => {
                for _ in 0..self.depth {
                    self.past.push_back(frame.clone());
                }
                frame.to_dtype(acc)?.affine(self.depth as f64, 0.0)?
            }
            Some(sum) => {
                let first = &self.past[0];
                if first.dims() != frame.dims() || first.dtype() != frame.dtype() {
                    return Err(candle_core::Error::wrap(LsmError::StreamFrame {
                        want: format!("{:?} {:?}", first.dims(), first.dtype()),
                        got: format!("{:?} {:?}", frame.dims(), frame.dtype()),
                    }));
                }
                sum.clone()
            }
        };
        let integral = sum.affine(1.0 / self.depth as f64, 0.0)?.to_dtype(frame.dtype())?;
        let instant = frame.clone();
        let derivative = match self.derivative {
            Derivative::VsIntegral => (&instant - &integral)?,
            Derivative::BackwardDifference => (&instant - &self.past[self.depth - 1])?,
        };
        // Slide the window: drop I_{t-D}, keep I_t.
        let oldest = self.past.pop_front().expect("D ≥ 1 frames");
        self.past.push_back(frame.clone());
        self.sum = Some(((sum - oldest.to_dtype(acc)?)? + frame.to_dtype(acc)?)?);
        Ok(Units { instant, integral, derivative })
    }

    /// Forgets every frame: the next push starts a new stream (and is padded again).
    pub fn reset(&mut self) {
        self.past.clear();
        self.sum = None;
    }
}
