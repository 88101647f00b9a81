//! Thin, bounds-checked wrappers around `gemm::gemm` (f32 and f64).
//!
//! With the cargo feature `openblas`, the f32 products that use every thread (the model's
//! large linears and 1×1 convolutions, called outside any rayon task) go to the system
//! OpenBLAS' `cblas_sgemm` instead (AVX-512 kernels where the CPU has them; the `gemm` crate
//! on stable Rust has AVX2 kernels only). Products inside parallel tasks (attention, batched
//! small matmuls) stay on the `gemm` crate, single-threaded.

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
    pub(crate) fn fits(&self, rows: usize, cols: usize) -> bool {
        if rows == 0 || cols == 0 {
            return true;
        }
        (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// One product `scale · a·b` of an `m × k` view `a` and a `k × n` view `b` (`mnk`), written
/// into or added to (`accumulate`) a row-major output (see [`gemm`]).
#[derive(Clone, Copy)]
pub(crate) struct Product<'a, T> {
    pub mnk: (usize, usize, usize),
    pub a: Mat<'a, T>,
    pub b: Mat<'a, T>,
    pub scale: T,
    pub accumulate: bool,
}

impl<'a, T: GemmScalar> Product<'a, T> {
    /// `a·b`, scale 1, overwriting the output.
    pub fn new(mnk: (usize, usize, usize), a: Mat<'a, T>, b: Mat<'a, T>) -> Self {
        Product {
            mnk,
            a,
            b,
            scale: T::one(),
            accumulate: false,
        }
    }
    pub fn scale(self, scale: T) -> Self {
        Product { scale, ..self }
    }
    pub fn accumulate(self, accumulate: bool) -> Self {
        Product { accumulate, ..self }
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
    /// Runs the product on a BLAS when one is built in and the views suit it; `false` if not
    /// (the caller then uses the `gemm` crate).
    fn blas(_p: &Product<'_, Self>, _c: &mut [Self], _ldc: usize) -> bool {
        false
    }
}
impl GemmScalar for f32 {
    fn one() -> Self {
        1.0
    }
    #[cfg(feature = "openblas")]
    fn blas(p: &Product<'_, f32>, c: &mut [f32], ldc: usize) -> bool {
        openblas::sgemm(p, c, ldc)
    }
}
impl GemmScalar for f64 {
    fn one() -> Self {
        1.0
    }
}

#[cfg(feature = "openblas")]
mod openblas {
    use super::{Mat, Product};
    use std::os::raw::c_int;

    const ROW_MAJOR: c_int = 101;
    const NO_TRANS: c_int = 111;
    const TRANS: c_int = 112;

    #[link(name = "openblas")]
    extern "C" {
        fn cblas_sgemm(
            order: c_int,
            transa: c_int,
            transb: c_int,
            m: c_int,
            n: c_int,
            k: c_int,
            alpha: f32,
            a: *const f32,
            lda: c_int,
            b: *const f32,
            ldb: c_int,
            beta: f32,
            c: *mut f32,
            ldc: c_int,
        );
        fn openblas_set_num_threads(n: c_int);
    }

    /// `(transpose flag, leading dimension)` of a view with one unit stride.
    fn layout(v: &Mat<'_, f32>, cols: usize) -> Option<(c_int, usize)> {
        if v.cs == 1 && v.rs >= cols.max(1) {
            Some((NO_TRANS, v.rs))
        } else if v.rs == 1 && v.cs >= 1 {
            Some((TRANS, v.cs))
        } else {
            None
        }
    }

    /// `cblas_sgemm` on bounds-checked views; `false` when a view has no unit stride or a
    /// size does not fit a C int.
    pub(super) fn sgemm(p: &Product<'_, f32>, c: &mut [f32], ldc: usize) -> bool {
        let Product {
            mnk: (m, n, k),
            a,
            b,
            scale,
            accumulate,
        } = *p;
        let (Some((ta, lda)), Some((tb, ldb))) = (layout(&a, k), layout(&b, n)) else {
            return false;
        };
        let fits = |x: usize| x <= c_int::MAX as usize;
        if ![m, n, k, lda, ldb, ldc].into_iter().all(fits) {
            return false;
        }
        static THREADS: std::sync::Once = std::sync::Once::new();
        // SAFETY: a plain setter of OpenBLAS' thread count.
        THREADS.call_once(|| unsafe {
            openblas_set_num_threads(rayon::current_num_threads() as c_int)
        });
        // SAFETY: the caller bounds-checked all three views for these m, n, k, strides.
        unsafe {
            cblas_sgemm(
                ROW_MAJOR,
                ta,
                tb,
                m as c_int,
                n as c_int,
                k as c_int,
                scale,
                a.data.as_ptr(),
                lda as c_int,
                b.data.as_ptr(),
                ldb as c_int,
                if accumulate { 1.0 } else { 0.0 },
                c.as_mut_ptr(),
                ldc as c_int,
            );
        }
        true
    }
}

/// `c (m×n, row-major with row stride ldc) = scale · a (m×k) · b (k×n)` (+ `c` if `accumulate`).
pub(crate) fn gemm<T: GemmScalar>(
    p: Product<'_, T>,
    c: &mut [T],
    ldc: usize,
    parallelism: Parallelism,
) -> Result<()> {
    let Product {
        mnk: (m, n, k),
        a,
        b,
        scale,
        accumulate,
    } = p;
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
    // Top-level calls (not from inside a rayon task) may go to a BLAS.
    if rayon::current_thread_index().is_none() && T::blas(&p, c, ldc) {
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

#[cfg(all(test, feature = "openblas"))]
mod tests {
    use super::*;

    /// OpenBLAS against an f64 triple loop: both transpose layouts, scale, accumulation, a
    /// row stride wider than the row (odd sizes).
    #[test]
    fn openblas_sgemm_matches_naive() {
        let (m, n, k, ldc) = (37, 29, 53, 31);
        let a: Vec<f32> = (0..m * k)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0)
            .collect();
        let b: Vec<f32> = (0..k * n)
            .map(|i| ((i * 53 % 97) as f32 - 48.0) / 48.0)
            .collect();
        for (bt, acc) in [(false, false), (true, true)] {
            let bm = if bt { Mat::rm_t(&b, k) } else { Mat::rm(&b, n) };
            let mut c = vec![0.5f32; m * ldc];
            let init = c.clone();
            let p = Product::new((m, n, k), Mat::rm(&a, k), bm)
                .scale(0.75)
                .accumulate(acc);
            assert!(f32::blas(&p, &mut c, ldc));
            for i in 0..m {
                for j in 0..n {
                    let mut s = 0f64;
                    for p in 0..k {
                        let bv = if bt { b[j * k + p] } else { b[p * n + j] };
                        s += a[i * k + p] as f64 * bv as f64;
                    }
                    let want = 0.75 * s + if acc { init[i * ldc + j] as f64 } else { 0.0 };
                    let got = c[i * ldc + j] as f64;
                    assert!((got - want).abs() < 1e-4, "({i},{j}) {got} vs {want}");
                }
                for j in n..ldc {
                    assert_eq!(c[i * ldc + j], 0.5, "padding column written");
                }
            }
        }
    }
}
