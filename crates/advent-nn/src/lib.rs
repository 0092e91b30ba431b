//! What candle 0.11 lacks for training conv nets (the gaps, with their upstream issues, are
//! in `shared/design/CANDLE.md`): pooling with PyTorch's semantics and correct gradients,
//! differentiable bilinear and nearest resizing, masked and weighted pixel cross-entropy,
//! Adam/AdamW with parameter groups and a saved state, and convolutions with a gemm backward
//! and a real depthwise kernel. Every op exists as a composition of candle's own
//! differentiable ops (the `*_portable` functions), which is what non-CPU devices run; where
//! that is slow on CPU, a custom op with its own backward (module `cpu`, and `conv`) takes
//! over for CPU tensors in f32/f64. Both paths have finite-difference gradient tests in
//! `tests/`. ReLU, the residual `relu(a + b)` and BatchNorm followed by ReLU are single
//! passes with a one-pass backward (`act`, `norm`), because candle's ReLU backward alone is
//! five passes over the activations. Dropout draws its mask on the host from a seed (`dropout`), so that training is
//! reproducible. This crate knows nothing of models, data or the training loop.

/// `match dtype { F32 => f::<f32>(..), F64 => f::<f64>(..), other => error }` for the CPU kernels.
macro_rules! float_dispatch {
    ($dtype:expr, $name:expr, $f:ident :: <T> ( $($arg:expr),* )) => {
        match $dtype {
            DType::F32 => $f::<f32>($($arg),*),
            DType::F64 => $f::<f64>($($arg),*),
            d => bail!("{} CPU kernel: unsupported dtype {d:?}", $name),
        }
    };
}

pub mod act;
pub mod conv;
mod cpu;
pub mod dropout;
pub mod loss;
pub mod norm;
pub mod optim;
pub mod pool;
pub mod process;
pub mod resize;
