//! Matrix products over CPU slices with any row and column strides, through the gemm crate
//! (the one candle's CPU matmul calls), for the conv kernels of `conv`: they read operands in
//! place (a weight as its transpose, an image as its own columns), accumulate into a result
//! (β = 1) and choose how many threads each product uses, which candle's matmul does not
//! let them. The one `unsafe` call of the crate's kernels is here, behind a safe function
//! that checks every index the product can touch. This module holds no public API.

use candle_core::{bail, Result};

use crate::cpu::Real;

/// A read-only matrix over a slice: element (i, j) at `data[i·rs + j·cs]`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Mat<'a, T> {
    pub data: &'a [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a, T> Mat<'a, T> {
    /// The `rows × cols` matrix stored row after row from the start of `data`.
    pub fn rows(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self { data, rows, cols, rs: cols, cs: 1 }
    }

    /// The transpose, reading the same memory.
    pub fn t(self) -> Self {
        Self { rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs, ..self }
    }
}

/// Whether a `rows × cols` matrix with strides `rs`, `cs` lies inside a slice of `len`.
fn fits(len: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> bool {
    rows == 0 || cols == 0 || (rows - 1) * rs + (cols - 1) * cs < len
}

/// `dst = a · b`, or `dst += a · b` with `accumulate`, `dst` the (a.rows × b.cols) matrix
/// stored row after row in `dst`, using `threads` threads of the current rayon pool (1: the
/// calling thread alone). Each result element is reduced over `k` in the same order whatever
/// `threads` is (gemm splits the rows and columns of the result among its threads, never `k`),
/// so results do not depend on it.
pub(crate) fn gemm<T: Real>(
    dst: &mut [T],
    accumulate: bool,
    a: Mat<'_, T>,
    b: Mat<'_, T>,
    threads: usize,
) -> Result<()> {
    gemm_ld(dst, b.cols, accumulate, a, b, threads)
}

/// [`gemm`] into a `dst` whose rows start `ld` ≥ b.cols cells apart (a block of columns of a
/// wider matrix).
pub(crate) fn gemm_ld<T: Real>(
    dst: &mut [T],
    ld: usize,
    accumulate: bool,
    a: Mat<'_, T>,
    b: Mat<'_, T>,
    threads: usize,
) -> Result<()> {
    let (m, n, k) = (a.rows, b.cols, a.cols);
    if b.rows != k {
        bail!("advent-nn gemm: ({m}×{k}) · ({}×{n}) do not chain", b.rows)
    }
    if ld < n
        || !fits(dst.len(), m, n, ld, 1)
        || !fits(a.data.len(), m, k, a.rs, a.cs)
        || !fits(b.data.len(), k, n, b.rs, b.cs)
    {
        bail!("advent-nn gemm: an operand of ({m}×{k}) · ({k}×{n}) lies outside its slice")
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            dst.chunks_mut(ld).take(m).for_each(|row| row[..n].fill(T::zero()));
        }
        return Ok(());
    }
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    let stride = |s: usize| s as isize;
    // SAFETY: every index the product reads, (i·rs + j·cs) for i < rows, j < cols, is inside
    // its operand's slice and every index it writes, i·ld + j, is inside `dst` (all checked
    // by `fits` above), which the `&mut` borrow keeps from aliasing `a` and `b`. `T` is f32
    // or f64 (`Real`), both of which gemm implements.
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            stride(ld),
            accumulate,
            a.data.as_ptr(),
            stride(a.cs),
            stride(a.rs),
            b.data.as_ptr(),
            stride(b.cs),
            stride(b.rs),
            T::one(),
            T::one(),
            false,
            false,
            false,
            parallelism,
        )
    };
    Ok(())
}
