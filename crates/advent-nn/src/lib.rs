//! What candle 0.11 lacks for training conv nets (the gaps, with their upstream issues, are
//! in `shared/design/CANDLE.md`): pooling with PyTorch's semantics and correct gradients,
//! differentiable bilinear and nearest resizing, masked, weighted and OHEM pixel cross-entropy,
//! Adam/AdamW with parameter groups and a saved state, and convolutions with a gemm backward
//! and a real depthwise kernel (with a channel multiplier for grouped convs of m outputs a
//! group). Every op exists as a composition of candle's own
//! differentiable ops (the `*_portable` functions), which is what non-CPU devices run; where
//! that is slow on CPU, a custom op with its own backward (modules `cpu`, `act`, `conv`,
//! `norm`, `optim`) takes over for CPU tensors in f32/f64, each kernel written the same way
//! (a generic `run` behind one `float_dispatch!` line, below), its loops compiled for AVX2
//! and AVX-512 as well and picked at run time ([`simd`]). Both paths have
//! finite-difference gradient tests in `tests/`. ReLU, the residual `relu(a + b)` and
//! BatchNorm followed by ReLU are single passes with a one-pass backward (`act`, `norm`),
//! because candle's ReLU backward alone is five passes over the activations. Dropout draws its
//! mask on the host from a seed (`dropout`, also channel dropout and drop path), so that
//! training is reproducible. For the transformer baselines: ReLU6, h_sigmoid and GELU (`act`),
//! LayerNorm (`norm`), multi-head attention (`attention`), adaptive average pooling (`pool`)
//! and 1-D linear resizing (`resize`), compositions of candle ops on every device (candle-nn's
//! own LayerNorm and last-dimension softmax have no backward). The logits' channel argmax
//! (`argmax`) is one vectorised pass on CPU, faster than candle's strided reduction
//! (docs/BENCHMARKS.md). This crate knows nothing of
//! models, data or the training loop.

/// The dtype dispatch of every CPU kernel: `$body` with `$t` standing for f32 or f64, as
/// `$dtype` says; any other dtype is an error naming the kernel. A kernel is an op struct with
/// an inherent `fn run<T: Real>(&self, ..)` (or `WithDType`) over its storages, and its
/// `cpu_fwd` is one line, e.g. `float_dispatch!(s.dtype(), "relu", |T| self.run::<T>(s, l))`.
/// (A macro because a closure cannot be generic; candle's `CustomOp` traits are foreign, so a
/// blanket impl over a kernel trait is not allowed.)
macro_rules! float_dispatch {
    ($dtype:expr, $name:expr, |$t:ident| $body:expr) => {
        match $dtype {
            candle_core::DType::F32 => {
                type $t = f32;
                $body
            }
            candle_core::DType::F64 => {
                type $t = f64;
                $body
            }
            d => candle_core::bail!("{} CPU kernel: unsupported dtype {d:?}", $name),
        }
    };
}

pub mod act;
pub mod argmax;
pub mod attention;
pub mod conv;
mod cpu;
pub mod dropout;
pub mod loss;
mod matmul;
pub mod norm;
pub mod optim;
pub mod pool;
pub mod process;
pub mod resize;
/// The run-time SIMD dispatch its CPU kernels run through (the `advent-simd` crate).
pub use advent_simd as simd;
