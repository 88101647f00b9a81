//! Thin, bounds-checked wrappers around `gemm::gemm` (f32 and f64).

use gemm::Parallelism;

use crate::error::{Error, Result};

/// A read-only strided matrix view: element `(i, j)` is `data[i·rs + j·cs]`.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a, T> {
    pub data: &'a [T],
    pub rs: usize,
    pub cs: usize,
}

impl<'a, T> Mat<'a, T> {
    /// Row-major `rows × cols` matrix.
    pub fn rm(data: &'a [T], cols: usize) -> Self {
        Mat {
            data,
            rs: cols,
            cs: 1,
        }
    }
    /// The transpose of a row-major `rows × cols` matrix (so a `cols × rows` view).
    pub fn rm_t(data: &'a [T], cols: usize) -> Self {
        Mat {
            data,
            rs: 1,
            cs: cols,
        }
    }
    fn fits(&self, rows: usize, cols: usize) -> bool {
        if rows == 0 || cols == 0 {
            return true;
        }
        (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// Worker count for a gemm call made outside of any rayon task.
pub(crate) fn par() -> Parallelism {
    let n = rayon::current_num_threads();
    if n > 1 {
        Parallelism::Rayon(n)
    } else {
        Parallelism::None
    }
}

pub(crate) trait GemmScalar: Copy + Default + 'static {
    fn one() -> Self;
}
impl GemmScalar for f32 {
    fn one() -> Self {
        1.0
    }
}
impl GemmScalar for f64 {
    fn one() -> Self {
        1.0
    }
}

/// `c (m×n, row-major with row stride ldc) = scale · a (m×k) · b (k×n)` (+ `c` if `accumulate`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm<T: GemmScalar>(
    m: usize,
    n: usize,
    k: usize,
    a: Mat<'_, T>,
    b: Mat<'_, T>,
    c: &mut [T],
    ldc: usize,
    scale: T,
    accumulate: bool,
    parallelism: Parallelism,
) -> Result<()> {
    if m == 0 || n == 0 {
        return Ok(());
    }
    let c_fits = (m - 1) * ldc + (n - 1) < c.len() && ldc >= n;
    if !a.fits(m, k) || !b.fits(k, n) || !c_fits {
        return Err(Error::Other(format!(
            "internal gemm bounds violation (m={m}, n={n}, k={k}, a.len={}, b.len={}, c.len={}, ldc={ldc})",
            a.data.len(),
            b.data.len(),
            c.len()
        )));
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                c[i * ldc..i * ldc + n].fill(T::default());
            }
        }
        return Ok(());
    }
    // SAFETY: every index the kernel touches was bounds-checked above (the largest offsets of
    // the three strided views lie inside their slices), and `c` is borrowed mutably.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            ldc as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            T::one(),
            scale,
            false,
            false,
            false,
            parallelism,
        );
    }
    Ok(())
}
