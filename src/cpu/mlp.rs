//! The CPU backend's [`Backend::mlp`](crate::backend::Backend::mlp): a transformer block's
//! `fc2(act(fc1(norm(x)))) + residual`, row block by row block.
//!
//! The composition writes the pre-norm's output and the hidden activations (four times the
//! block's width: 151 MB per view at the trunk's first stage) to memory, faults their pages in
//! and reads them back. Here each task takes up to [`sgemm::MC`] rows of `x`: it normalises
//! them into a per-thread buffer, then walks the hidden width in chunks of one GEMM `KC` pass
//! (256 values in f32, 256 pairs in bf16): `H = act(U·W1[chunk]ᵀ + b1[chunk])` into a
//! per-thread buffer, then `out += H·W2[:, chunk]ᵀ` (the bias with the first chunk, the residual
//! with the last). The hidden chunk and the output rows stay in cache.
//!
//! The results are the composition's bit for bit: the LayerNorm rows are the same function
//! ([`super::ln_row`]), each hidden value is the same sum in the same order, and a chunk of
//! the second product is exactly one `KC` pass of the composed `fc2`, added to the partial sum
//! in C as the GEMM adds its passes (the bias with the first, the residual after the last).
//!
//! It runs where the AVX-512 GEMM does, on packed weights of one kind (f32, or bf16 pairs
//! with AVX512_BF16); anything else (the portable path, grouped weights) runs the
//! composition.

use super::{Cpu, CpuTensor};
use crate::backend::{mlp_composed, Mlp};
use crate::error::Result;

/// `Backend::mlp` on the CPU: the fused row blocks where `fast` and the weights allow it
/// (see the module docs), else the composition.
pub(super) fn mlp(
    be: &Cpu,
    x: &CpuTensor,
    m: &Mlp<'_, CpuTensor>,
    residual: Option<&CpuTensor>,
    fast: bool,
) -> Result<CpuTensor> {
    #[cfg(target_arch = "x86_64")]
    if fast {
        if let Some(y) = fused::run(x, m, residual)? {
            return Ok(y);
        }
    }
    let _ = fast;
    mlp_composed(be, x, m, residual)
}

#[cfg(target_arch = "x86_64")]
pub(super) mod fused {
    use std::cell::RefCell;

    use rayon::prelude::*;

    use super::super::gemm::Mat;
    use super::super::sgemm::{self, Bf16x2, Bias, Elem, Epilogue, PackedRef, KC, MC, MR};
    use super::super::{bf16::Bf16Weight, ln_row, numel, out_buf, CpuTensor};
    use crate::backend::{Act, Mlp};
    use crate::error::Result;

    thread_local! {
        /// A task's normalised rows and its hidden chunk.
        static BUFS: RefCell<(Vec<f32>, Vec<f32>)> = const { RefCell::new((Vec::new(), Vec::new())) };
    }

    /// The fused MLP, or `None` where it does not apply (then the caller composes). Shapes are
    /// checked as the composition checks them, with the same errors.
    pub(in crate::cpu) fn run(
        x: &CpuTensor,
        m: &Mlp<'_, CpuTensor>,
        residual: Option<&CpuTensor>,
    ) -> Result<Option<CpuTensor>> {
        if let Some(ln) = &m.ln {
            crate::shape::layer_norm(&x.shape, &ln.g.shape, &ln.b.shape)?;
        }
        let hshape = crate::shape::linear(
            &x.shape,
            &m.w1.shape,
            m.b1.map(|b| b.shape.as_slice()),
            None,
        )?;
        let shape = crate::shape::linear(
            &hshape,
            &m.w2.shape,
            m.b2.map(|b| b.shape.as_slice()),
            residual.map(|r| r.shape.as_slice()),
        )?;
        let k = x.shape[x.shape.len() - 1];
        let rows = numel(&x.shape[..x.shape.len() - 1]);
        // Grouped weights, and the degenerate widths (no product to run), compose.
        if m.w1.shape.len() != 2 || m.w2.shape.len() != 2 || k == 0 || m.w1.shape[0] == 0 {
            return Ok(None);
        }
        // Both weights packed for one GEMM, checked before the output is taken from the pool.
        let weights = match (m.w1.packed_weight(), m.w2.packed_weight()) {
            (Some(p1), Some(p2)) if sgemm::available() => Weights::F32(p1.view(), p2.view()),
            _ => match (m.w1.bf16_weight(), m.w2.bf16_weight()) {
                (Some(Bf16Weight::Packed(p1)), Some(Bf16Weight::Packed(p2)))
                    if sgemm::available_bf16() =>
                {
                    Weights::Bf16(p1.view(), p2.view())
                }
                _ => return Ok(None),
            },
        };
        let (n1, n2) = (m.w1.shape[0], m.w2.shape[0]);
        let dims = Dims { rows, k, n1, n2 };
        let ops = Ops {
            x: x.data(),
            ln: m.ln.map(|ln| (ln.g.data(), ln.b.data(), ln.eps)),
            b1: m.b1.map(|b| b.data()),
            act: m.act,
            b2: m.b2.map(|b| b.data()),
            residual: residual.map(|r| r.data()),
        };
        let mut out = out_buf(rows * n2);
        match weights {
            Weights::F32(p1, p2) => blocks(dims, &ops, (p1, p2), &mut out)?,
            Weights::Bf16(p1, p2) => blocks(dims, &ops, (p1, p2), &mut out)?,
        }
        Ok(Some(CpuTensor::new(shape, out)))
    }

    /// fc1's and fc2's packed weights, of one element kind.
    enum Weights<'a> {
        F32(PackedRef<'a>, PackedRef<'a>),
        Bf16(PackedRef<'a, Bf16x2>, PackedRef<'a, Bf16x2>),
    }

    #[derive(Clone, Copy)]
    struct Dims {
        rows: usize,
        k: usize,
        n1: usize,
        n2: usize,
    }

    /// The operands other than the weights, as plain values.
    struct Ops<'a> {
        x: &'a [f32],
        ln: Option<(&'a [f32], &'a [f32], f32)>,
        b1: Option<&'a [f32]>,
        act: Act,
        b2: Option<&'a [f32]>,
        residual: Option<&'a [f32]>,
    }

    /// Rows per task: at most `MC`, a multiple of `MR`, and enough tasks for every thread
    /// (a multiple of the thread count where the rows allow it).
    fn rows_per_task(rows: usize, threads: usize) -> usize {
        let tasks = rows.div_ceil(MC).div_ceil(threads).max(1) * threads;
        rows.div_ceil(tasks).div_ceil(MR).max(1) * MR
    }

    /// All row blocks, in parallel (or on the calling thread inside a rayon task).
    fn blocks<T: Elem>(
        d: Dims,
        ops: &Ops<'_>,
        (w1, w2): (PackedRef<'_, T>, PackedRef<'_, T>),
        out: &mut [f32],
    ) -> Result<()> {
        if d.rows == 0 || d.n2 == 0 {
            return Ok(());
        }
        let top = rayon::current_thread_index().is_none();
        let threads = if top { rayon::current_num_threads() } else { 1 };
        let per = rows_per_task(d.rows, threads);
        let task = |(t, o): (usize, &mut [f32])| block(d, ops, (w1, w2), t * per, o);
        if top {
            out.par_chunks_mut(per * d.n2)
                .enumerate()
                .try_for_each(task)
        } else {
            out.chunks_mut(per * d.n2).enumerate().try_for_each(task)
        }
    }

    /// Rows `r0..r0 + o.len()/n2` of the output into `o`.
    fn block<T: Elem>(
        d: Dims,
        ops: &Ops<'_>,
        (w1, w2): (PackedRef<'_, T>, PackedRef<'_, T>),
        r0: usize,
        o: &mut [f32],
    ) -> Result<()> {
        let Dims { k, n1, n2, .. } = d;
        let mr = o.len() / n2;
        let chunk = KC * T::PER;
        let xs = &ops.x[r0 * k..(r0 + mr) * k];
        BUFS.with(|bufs| {
            let (u, h) = &mut *bufs.borrow_mut();
            let a = match ops.ln {
                Some(ln) => {
                    if u.len() < mr * k {
                        u.resize(mr * k, 0.0);
                    }
                    let avx = super::super::avx512();
                    for (src, dst) in xs.chunks(k).zip(u.chunks_mut(k)) {
                        ln_row(src, ln, dst, avx);
                    }
                    &u[..mr * k]
                }
                None => xs,
            };
            if h.len() < mr * chunk.min(n1) {
                h.resize(mr * chunk.min(n1), 0.0);
            }
            let mut h0 = 0;
            while h0 < n1 {
                let w = chunk.min(n1 - h0);
                let hb = &mut h[..mr * w];
                let epi1 = Epilogue {
                    bias: ops.b1.map_or(Bias::None, |b| Bias::Col(&b[h0..h0 + w])),
                    act: ops.act,
                    ..Epilogue::default()
                };
                sgemm::sgemm(mr, w, k, Mat::rm(a, k), w1.cols(h0, w), hb, w, epi1, false)?;
                let (first, last) = (h0 == 0, h0 + w == n1);
                let epi2 = Epilogue {
                    accumulate: !first,
                    bias: match ops.b2 {
                        Some(b) if first => Bias::Col(b),
                        _ => Bias::None,
                    },
                    residual: ops
                        .residual
                        .filter(|_| last)
                        .map(|r| (&r[r0 * n2..(r0 + mr) * n2], n2)),
                    ..Epilogue::default()
                };
                sgemm::sgemm(
                    mr,
                    n2,
                    w,
                    Mat::rm(hb, w),
                    w2.rows(h0, w),
                    o,
                    n2,
                    epi2,
                    false,
                )?;
                h0 += w;
            }
            Ok(())
        })
    }
}
