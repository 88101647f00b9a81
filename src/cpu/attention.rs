//! Multi-head attention per group in f32 (dot or cosine scale, RoPE, additive mask).
//!
//! One task per `(group, head, query range)`. Q, K and V are read in place through strided GEMM
//! views (a head is `d` columns of the packed `(G, N, width)` tensor); only RoPE or cosine
//! normalisation gather a head into a contiguous copy. Queries go in blocks whose `m × Nk` f32
//! score block stays cache-resident (the full score matrix never exists): `S = Q·Kᵀ` (GEMM), one
//! pass of scale + mask + row max, one vectorised `exp` pass with its row sum, `O = P·V` (GEMM),
//! and the `1/Σ` scaling on the `m × d` output, which the task then writes straight into its
//! rows and head columns of the result (the output and score blocks, the large per-task
//! buffers, are per-thread and reused across tasks). Accumulation is f32 throughout; the test
//! `attention_f32_long_rows_against_f64` bounds the error against an f64 evaluation at the
//! model's longest rows (4096 keys).

use std::cell::RefCell;

use gemm::Parallelism;
use rayon::prelude::*;

use super::gemm::{gemm, Mat, Product};
use super::CpuTensor;
use crate::backend::{AttnScale, AttnSpec, Cols, Qkv, TensorLike};
use crate::error::Result;
use crate::rope::RopeTable;

/// Score-block budget in f32 elements (256 KiB): a block of `m` queries has `m·Nk ≤` this.
const BLOCK_ELEMS: usize = 64 * 1024;

thread_local! {
    /// Per-thread buffers of the attention tasks, reused from task to task: the output block
    /// and the score block. Allocating them per task made a many-window attention spend much
    /// of its time in page faults (tens of MiB of short-lived blocks a call, returned to the OS
    /// and faulted in again by the next call).
    static SCRATCH: RefCell<[Vec<f32>; 2]> = const { RefCell::new([Vec::new(), Vec::new()]) };
}

/// Runs `f` on this thread's output-block buffer (resized to `len`, stale contents: `f`
/// writes before it reads) and score-block buffer (`f` sizes it). A re-entrant call (none is
/// expected) gets fresh buffers.
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32], &mut Vec<f32>) -> R) -> R {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut bufs) => {
            let [o, s] = &mut *bufs;
            if o.len() < len {
                o.resize(len, 0.0);
            }
            f(&mut o[..len], s)
        }
        Err(_) => f(&mut vec![0f32; len], &mut Vec::new()),
    })
}

/// Fills this thread's scratch buffers with NaN (for the tests: a task that reads a value it
/// did not write fails).
#[cfg(test)]
pub(super) fn poison_scratch(len: usize) {
    SCRATCH.with(|cell| {
        for v in cell.borrow_mut().iter_mut() {
            v.clear();
            v.resize(len, f32::NAN);
        }
    });
}

/// The attention output shared by its tasks: each writes only its own rows × head columns.
#[derive(Clone, Copy)]
struct OutPtr {
    p: *mut f32,
    len: usize,
}
// SAFETY: the tasks write disjoint elements (see `attend`).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// Copies `src` to elements `at..at + src.len()`.
    ///
    /// # Safety
    /// No other task writes those elements.
    unsafe fn write(&self, at: usize, src: &[f32]) {
        assert!(
            at + src.len() <= self.len,
            "attention output row out of range"
        );
        std::ptr::copy_nonoverlapping(src.as_ptr(), self.p.add(at), src.len());
    }
}

impl RopeTable {
    /// Rotates one head vector (f32 arithmetic, like the reference implementation).
    fn apply(&self, p: usize, x: &[f32], out: &mut [f32]) {
        let h = self.half;
        for i in 0..h {
            let (c, s) = (self.cos[p * h + i], self.sin[p * h + i]);
            let (x1, x2) = (x[i], x[i + h]);
            out[i] = x1 * c - x2 * s;
            out[i + h] = x1 * s + x2 * c;
        }
    }
}

/// Which rows of an operand one attention head reads: rows `r0..r1` of group `g` (`n` tokens
/// per group), head `h` of width `d`; with RoPE, L2 normalisation (`x / max(‖x‖, 1e-12)`, the
/// norm summed in f64) and through a token map where those apply.
#[derive(Clone, Copy)]
struct HeadRows<'a> {
    g: usize,
    n: usize,
    r0: usize,
    r1: usize,
    h: usize,
    d: usize,
    rope: Option<&'a RopeTable>,
    normalize: bool,
    map: Option<TokenMap<'a>>,
    /// Rounded to bf16 (after RoPE and normalisation): a reduced-precision attention.
    bf16: bool,
}

impl<'a> HeadRows<'a> {
    /// All `n` rows of group `g`, head `h`, as they are (no RoPE, normalisation, map or
    /// rounding).
    fn all(g: usize, n: usize, h: usize, d: usize) -> Self {
        HeadRows {
            g,
            n,
            r0: 0,
            r1: n,
            h,
            d,
            rope: None,
            normalize: false,
            map: None,
            bf16: false,
        }
    }
}

impl<'a> HeadRows<'a> {
    /// The same head and treatment for rows `r0..r1` of groups of `n` tokens through `map`
    /// (the q operand of a k operand's rows).
    fn rows(self, n: usize, (r0, r1): (usize, usize), map: Option<TokenMap<'a>>) -> Self {
        HeadRows {
            n,
            r0,
            r1,
            map,
            ..self
        }
    }
}

/// The rows `hr` of one head of `c` as a contiguous f32 `(rows, d)` block.
fn gather(c: &Cols<'_, CpuTensor>, hr: &HeadRows<'_>) -> Vec<f32> {
    let mut out = vec![0f32; (hr.r1 - hr.r0) * hr.d];
    gather_into(c, hr, 1, &mut out, hr.d);
    out
}

/// The rows `hr` of `heads` consecutive heads from `hr.h` (each treated as `hr` says) into
/// `dst`, row `i` at `dst[i·stride..]` (its first `heads·d` values).
fn gather_into(
    c: &Cols<'_, CpuTensor>,
    hr: &HeadRows<'_>,
    heads: usize,
    dst: &mut [f32],
    stride: usize,
) {
    let HeadRows {
        g,
        n,
        r0,
        r1,
        h,
        d,
        rope,
        normalize,
        map,
        bf16,
    } = *hr;
    let w = heads * d;
    let cw = c.t.shape()[c.t.shape().len() - 1];
    let data = c.t.data();
    let col = c.start + h * d;
    for (ri, p) in (r0..r1).enumerate() {
        let src = match map {
            None => Some(&data[(g * n + p) * cw + col..][..w]),
            Some(m) => match m.rows[g * n + p] {
                PAD => m.pad.map(|pr| &pr[col..col + w]),
                r => Some(&data[r as usize * cw + col..][..w]),
            },
        };
        let row = &mut dst[ri * stride..ri * stride + w];
        let Some(src) = src else {
            // A padded token without a pad row: zeros, as RoPE, the normalisation and the
            // rounding leave them.
            row.fill(0.0);
            continue;
        };
        match rope {
            Some(t) => {
                for (x, o) in src.chunks_exact(d).zip(row.chunks_exact_mut(d)) {
                    t.apply(p, x, o);
                }
            }
            None => row.copy_from_slice(src),
        }
        if normalize {
            row.chunks_exact_mut(d).for_each(l2_normalize);
        }
        if bf16 {
            super::bf16::round_in_place(row);
        }
    }
}

/// `x / max(‖x‖, 1e-12)`, the norm summed in f64 (the cosine attention's normalisation).
fn l2_normalize(x: &mut [f32]) {
    let norm = x
        .iter()
        .map(|&v| v as f64 * v as f64)
        .sum::<f64>()
        .sqrt()
        .max(1e-12);
    x.iter_mut().for_each(|v| *v = (*v as f64 / norm) as f32);
}

/// A padded token in a [`TokenMap`].
pub(super) const PAD: u32 = u32::MAX;

/// Where the tokens of windowed attention live when the windows are not partitioned into copies:
/// token `p` of window `g` is row `rows[g·n + p]` of the (un-partitioned) tensor, or [`PAD`]: a
/// padded token, whose values are the `pad` row (a full tensor row), or zeros.
#[derive(Clone, Copy)]
pub(super) struct TokenMap<'a> {
    pub rows: &'a [u32],
    pub pad: Option<&'a [f32]>,
}

/// The windowed form of [`attend`]: the q map also places each output row (padded q tokens
/// are computed and dropped, as the reference's unpartition drops them); `out_rows` rows out.
#[derive(Clone, Copy)]
pub(super) struct Windowed<'a> {
    pub q: TokenMap<'a>,
    pub kv: TokenMap<'a>,
    pub out_rows: usize,
}

/// One head of `c` for rows `r0..r1`: a contiguous copy when RoPE or normalisation apply,
/// else a strided view straight into the tensor.
enum Head<'a> {
    Owned(Vec<f32>),
    View(&'a [f32], usize),
}

impl Head<'_> {
    fn mat(&self, d: usize) -> Mat<'_, f32> {
        match self {
            Head::Owned(v) => Mat::rm(v, d),
            Head::View(s, rs) => Mat {
                data: s,
                rs: *rs,
                cs: 1,
            },
        }
    }
    /// The transpose (a `d × rows` view).
    fn mat_t(&self, d: usize) -> Mat<'_, f32> {
        let m = self.mat(d);
        Mat {
            data: m.data,
            rs: m.cs,
            cs: m.rs,
        }
    }
}

fn head<'a>(c: &Cols<'a, CpuTensor>, hr: &HeadRows<'_>) -> Head<'a> {
    if hr.rope.is_some() || hr.normalize || hr.map.is_some() || hr.bf16 {
        return Head::Owned(gather(c, hr));
    }
    let HeadRows {
        g, n, r0, r1, h, d, ..
    } = *hr;
    let cw = c.t.shape()[2];
    let t: &'a CpuTensor = c.t;
    let data: &'a [f32] = t.data();
    let s = (g * n + r0) * cw + c.start + h * d;
    let e = if r1 > r0 {
        (g * n + r1 - 1) * cw + c.start + h * d + d
    } else {
        s
    };
    Head::View(&data[s..e], cw)
}

/// `e^x` for `x ≤ 0` in f32, branch-free so that loops over it vectorise (Cephes `expf`:
/// `x = n·ln2 + r`, a degree-6 polynomial in `r`, `2^n` through the exponent bits; relative
/// error ~2 ulp). Below −87.3 the result is `e^−87.3 ≈ 1e-38` instead of a denormal or 0 —
/// ≤ 1e-38 relative to a softmax row whose maximum contributes 1. NaN propagates.
#[inline(always)]
fn exp_nonpos(x: f32) -> f32 {
    const LO: f32 = -87.3;
    let x = if x < LO { LO } else { x };
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut y = 1.987_569_1e-4f32;
    y = y * r + 1.398_199_9e-3;
    y = y * r + 8.333_452e-3;
    y = y * r + 4.166_579_6e-2;
    y = y * r + 1.666_666_5e-1;
    y = y * r + 5e-1;
    y = y * r * r + r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    y * scale
}

#[cfg(test)]
pub(super) fn exp_nonpos_for_test(x: f32) -> f32 {
    exp_nonpos(x)
}

/// `row ← exp(row − max)`; returns `Σ row` (eight f32 partial sums, combined in f64).
#[inline(always)]
fn exp_rows_body(row: &mut [f32], mx: f32) -> f32 {
    let mut acc = [0f32; 8];
    let mut chunks = row.chunks_exact_mut(8);
    for c in &mut chunks {
        for (a, x) in acc.iter_mut().zip(c.iter_mut()) {
            *x = exp_nonpos(*x - mx);
            *a += *x;
        }
    }
    let mut tail = 0f32;
    for x in chunks.into_remainder() {
        *x = exp_nonpos(*x - mx);
        tail += *x;
    }
    (acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64) as f32
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn exp_rows_avx512(row: &mut [f32], mx: f32) -> f32 {
    exp_rows_body(row, mx)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_rows_avx2(row: &mut [f32], mx: f32) -> f32 {
    exp_rows_body(row, mx)
}

/// [`exp_rows_body`] compiled for the widest vector unit the CPU has.
fn exp_rows(row: &mut [f32], mx: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the enabled target feature (checked just above).
            return unsafe { exp_rows_avx512(row, mx) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            return unsafe { exp_rows_avx2(row, mx) };
        }
    }
    exp_rows_body(row, mx)
}

/// `row ← row·sc + mask`; returns `(row max, whether a logit is NaN)`.
fn scale_mask_max(row: &mut [f32], sc: f32, mask: Option<&[f32]>) -> (f32, bool) {
    let mut mx = f32::NEG_INFINITY;
    let mut nan = false;
    match mask {
        Some(ma) => {
            for (x, &m) in row.iter_mut().zip(ma) {
                *x = *x * sc + m;
                nan |= x.is_nan();
                mx = if *x > mx { *x } else { mx };
            }
        }
        None => {
            for x in row.iter_mut() {
                *x *= sc;
                nan |= x.is_nan();
                mx = if *x > mx { *x } else { mx };
            }
        }
    }
    (mx, nan)
}

/// Softmax numerators of one logit row, in place: `row ← exp(row·sc + mask − max)`; returns
/// the row sum. NaN logits give a NaN sum (so a NaN output), never a silent 0.
fn softmax_numerators(row: &mut [f32], sc: f32, mask: Option<&[f32]>) -> f32 {
    let (mx, nan) = scale_mask_max(row, sc, mask);
    if nan {
        return f32::NAN;
    }
    if mx == f32::NEG_INFINITY {
        // Every logit is −∞ (a fully masked row): torch's softmax gives NaN.
        return f32::NAN;
    }
    exp_rows(row, mx)
}

/// What every task of one attention reads: the operands, `nq` queries and `nk` keys per group,
/// head width `d`, and how the rows are treated.
#[derive(Clone, Copy)]
struct Operands<'a> {
    q: &'a Cols<'a, CpuTensor>,
    k: &'a Cols<'a, CpuTensor>,
    v: &'a Cols<'a, CpuTensor>,
    nq: usize,
    nk: usize,
    d: usize,
    rope: Option<&'a RopeTable>,
    cosine: bool,
    mask: Option<(usize, &'a [f32])>,
    qmap: Option<TokenMap<'a>>,
    kvmap: Option<TokenMap<'a>>,
    /// Reduced precision: Q, K, V and the softmax numerators rounded to bf16 (the heads come
    /// rounded; the numerators are rounded as the bf16 GEMM packs them, or in place).
    bf16: bool,
}

impl Operands<'_> {
    /// The rows of K and of V of group `gi`, head `h` (`rounded`: as bf16 values), K's with
    /// RoPE and the cosine normalisation where they apply (its rows also describe Q's).
    fn kv_rows(&self, gi: usize, h: usize, rounded: bool) -> (HeadRows<'_>, HeadRows<'_>) {
        let vr = HeadRows {
            map: self.kvmap,
            bf16: rounded,
            ..HeadRows::all(gi, self.nk, h, self.d)
        };
        let kr = HeadRows {
            rope: self.rope,
            normalize: self.cosine,
            ..vr
        };
        (kr, vr)
    }
}

/// One `(group, head)` of an attention, on the AVX-512 GEMM or the portable path.
struct Task<'a> {
    ops: Operands<'a>,
    gi: usize,
    h: usize,
    sc: f32,
    /// Queries per block of the portable path.
    q_block: usize,
}

impl<'a> std::ops::Deref for Task<'a> {
    type Target = Operands<'a>;
    fn deref(&self) -> &Operands<'a> {
        &self.ops
    }
}

impl Task<'_> {
    /// Queries `q0..q1` into `out ((q1−q0) × d)`, `s` the score-block buffer: on the AVX-512
    /// GEMM unless `path` is [`Path::Portable`] or the CPU lacks it ([`Task::run_with`]: the
    /// bf16 GEMM (`vdpbf16ps`) where the attention is reduced, the CPU has AVX512_BF16 and
    /// `path` is [`Path::Fast`], else the f32 GEMM, on rounded operands where reduced), else
    /// on the `gemm` crate ([`Task::run_portable`]).
    fn run(
        &self,
        q0: usize,
        q1: usize,
        out: &mut [f32],
        s: &mut Vec<f32>,
        path: Path,
    ) -> Result<()> {
        #[cfg(target_arch = "x86_64")]
        if super::sgemm::available() && path != Path::Portable {
            use super::sgemm::{available_bf16, Bf16x2, PackedB};
            return if self.bf16 && available_bf16() && path == Path::Fast {
                self.run_with::<Bf16x2>(q0, q1, out, s, PackedB::pack_rounded, false)
            } else {
                self.run_with::<f32>(q0, q1, out, s, PackedB::pack, self.bf16)
            };
        }
        // Only the AVX-512 GEMM paths differ by `path`.
        #[cfg(not(target_arch = "x86_64"))]
        let _ = path;
        self.run_portable(q0, q1, out, s)
    }

    /// [`Task::run`] on the `gemm` crate: query blocks of `q_block` rows against all keys.
    fn run_portable(&self, q0: usize, q1: usize, o: &mut [f32], sbuf: &mut Vec<f32>) -> Result<()> {
        let (gi, nq, nk, d, q_block) = (self.gi, self.nq, self.nk, self.d, self.q_block);
        let (kr, vr) = self.kv_rows(self.gi, self.h, self.bf16);
        let (kh, vh) = (head(self.k, &kr), head(self.v, &vr));
        let rows = q_block.min(q1 - q0);
        if sbuf.len() < rows * nk {
            sbuf.resize(rows * nk, 0.0);
        }
        let mut r0 = q0;
        while r0 < q1 {
            let r1 = (r0 + q_block).min(q1);
            let m = r1 - r0;
            let qr = kr.rows(nq, (r0, r1), self.qmap);
            let qh = head(self.q, &qr);
            let s = &mut sbuf[..m * nk];
            gemm(
                Product::new((m, nk, d), qh.mat(d), kh.mat_t(d)),
                s,
                nk,
                Parallelism::None,
            )?;
            let mut inv = vec![0f32; m];
            for (i, row) in s.chunks_mut(nk).enumerate() {
                let ma = self.mask.map(|(nw, md)| {
                    let base = ((gi % nw) * nq + r0 + i) * nk;
                    &md[base..base + nk]
                });
                inv[i] = 1.0 / softmax_numerators(row, self.sc, ma);
                if self.bf16 {
                    super::bf16::round_in_place(row);
                }
            }
            let ob = &mut o[(r0 - q0) * d..(r1 - q0) * d];
            gemm(
                Product::new((m, d, nk), Mat::rm(s, nk), vh.mat(d)),
                ob,
                d,
                Parallelism::None,
            )?;
            for (row, &f) in ob.chunks_mut(d).zip(&inv) {
                row.iter_mut().for_each(|x| *x *= f);
            }
            r0 = r1;
        }
        Ok(())
    }

    /// Queries `q0..q1` into `out ((q1−q0) × d)`: K and V packed once for the AVX-512 GEMM,
    /// query blocks of up to 252 rows (multiples of the 14-row micro-tile), keys in blocks of
    /// 512 when there are more than 1024 (online softmax: running row max and sum in f32, the
    /// output rows rescaled when the max grows), so the score block stays ≤ 256 KiB. K and V
    /// are packed by `pack` as GEMM operands `E`; `round_p`: round the numerators in place
    /// before `P·V` (a bf16 GEMM rounds its A operand itself).
    #[cfg(target_arch = "x86_64")]
    fn run_with<E: super::sgemm::Elem>(
        &self,
        q0: usize,
        q1: usize,
        out: &mut [f32],
        s: &mut Vec<f32>,
        pack: fn(Mat<'_, f32>, usize, usize) -> Result<super::sgemm::PackedB<E>>,
        round_p: bool,
    ) -> Result<()> {
        use super::sgemm::{sgemm, Epilogue, MR};
        use super::vmath;
        let (gi, nq, nk, d) = (self.gi, self.nq, self.nk, self.d);
        let (q, k, v) = (self.q, self.k, self.v);
        // Rounded heads only where the products run on the f32 GEMM: the bf16 GEMM rounds
        // its operands as it packs them (no copy of each head first).
        let (kr, vr) = self.kv_rows(self.gi, self.h, round_p);
        let (kh, vh) = (head(k, &kr), head(v, &vr));
        let pk = pack(kh.mat_t(d), d, nk)?;
        let pv = pack(vh.mat(d), nk, d)?;
        let kb = if nk <= 1024 { nk.max(1) } else { 512 };
        let qb = (BLOCK_ELEMS / kb / MR * MR).clamp(MR, 18 * MR);
        let rows = qb.min(q1 - q0);
        // Stale contents: each block's `Q·Kᵀ` writes it before anything reads it.
        if s.len() < rows * kb {
            s.resize(rows * kb, 0.0);
        }
        let (mut mx, mut l, mut fac) = (vec![0f32; rows], vec![0f32; rows], vec![1f32; rows]);
        let mut nan = vec![false; rows];
        let mut r0 = q0;
        while r0 < q1 {
            let r1 = (r0 + qb).min(q1);
            let m = r1 - r0;
            let qr = kr.rows(nq, (r0, r1), self.qmap);
            let qh = head(q, &qr);
            let o = &mut out[(r0 - q0) * d..(r1 - q0) * d];
            mx[..m].fill(f32::NEG_INFINITY);
            l[..m].fill(0.0);
            nan[..m].fill(false);
            let mut c0 = 0;
            while c0 < nk {
                let c1 = (c0 + kb).min(nk);
                let w = c1 - c0;
                let sb = &mut s[..m * w];
                let pkv = pk.view().cols(c0, w);
                sgemm(m, w, d, qh.mat(d), pkv, sb, w, Epilogue::default(), false)?;
                for (i, row) in sb.chunks_mut(w).enumerate() {
                    let ma = self.mask.map(|(nw, md)| {
                        let base = ((gi % nw) * nq + r0 + i) * nk + c0;
                        &md[base..base + w]
                    });
                    // SAFETY: the AVX-512 path runs only where the CPU has AVX-512F.
                    let (bm, bn) = unsafe { vmath::scale_mask_max(row, self.sc, ma) };
                    nan[i] |= bn;
                    let new = if bm > mx[i] { bm } else { mx[i] };
                    if new == f32::NEG_INFINITY {
                        // Every logit so far is −∞: no weight yet.
                        row.fill(0.0);
                        fac[i] = 1.0;
                        continue;
                    }
                    fac[i] = if mx[i] == f32::NEG_INFINITY {
                        0.0
                    } else {
                        exp_nonpos(mx[i] - new)
                    };
                    // SAFETY: as above.
                    let sum = unsafe { vmath::exp_sub_sum(row, new) };
                    l[i] = l[i] * fac[i] + sum;
                    mx[i] = new;
                    if round_p {
                        super::bf16::round_in_place(row);
                    }
                }
                if c0 > 0 {
                    for (row, &f) in o.chunks_mut(d).zip(&fac[..m]) {
                        if f != 1.0 {
                            // SAFETY: as above.
                            unsafe { vmath::scale(row, f) };
                        }
                    }
                }
                let epi = Epilogue {
                    accumulate: c0 > 0,
                    ..Epilogue::default()
                };
                sgemm(
                    m,
                    d,
                    w,
                    Mat::rm(sb, w),
                    pv.view().rows(c0, w),
                    o,
                    d,
                    epi,
                    false,
                )?;
                c0 = c1;
            }
            for (i, row) in o.chunks_mut(d).enumerate() {
                // NaN logits, or a fully masked row (torch's softmax gives NaN there too).
                let inv = if nan[i] || mx[i] == f32::NEG_INFINITY {
                    f32::NAN
                } else {
                    1.0 / l[i]
                };
                // SAFETY: as above.
                unsafe { vmath::scale(row, inv) };
            }
            r0 = r1;
        }
        Ok(())
    }
}

/// What [`attend_small`] shares with its tasks: the operands, the heads and their logit
/// multipliers.
#[cfg(target_arch = "x86_64")]
struct Small<'a> {
    ops: Operands<'a>,
    heads: usize,
    scales: &'a [f32],
}

#[cfg(target_arch = "x86_64")]
impl<'a> std::ops::Deref for Small<'a> {
    type Target = Operands<'a>;
    fn deref(&self) -> &Operands<'a> {
        &self.ops
    }
}

/// Queries per task of [`attend_small`].
#[cfg(target_arch = "x86_64")]
const SMALL_QB: usize = 64;

/// [`attend`] with at most [`MAX_KEYS`](super::small_attn::MAX_KEYS) keys on AVX-512: one task
/// per `(group, block of up to 64 queries)` and all heads, so a window's token rows are copied
/// once (all heads' columns; RoPE, the cosine normalisation and the bf16 rounding applied in
/// place), each head's products run from those copies in registers
/// ([`super::small_attn`]), the softmax rows as on the GEMM path, and the output rows are
/// written in place. Many small windows cost their products, not a GEMM's set-up per
/// `(window, head)`.
#[cfg(target_arch = "x86_64")]
fn attend_small(t: &Small<'_>, g: usize, out: &mut [f32]) -> Result<()> {
    let (nq, heads) = (t.nq, t.heads);
    let width = heads * t.d;
    let chunks = nq.div_ceil(SMALL_QB);
    let dst = OutPtr {
        p: out.as_mut_ptr(),
        len: out.len(),
    };
    (0..g * chunks).into_par_iter().for_each(|task| {
        let (gi, c) = (task / chunks, task % chunks);
        let (q0, q1) = (c * SMALL_QB, ((c + 1) * SMALL_QB).min(nq));
        with_scratch(0, |_, sbuf| small_task(t, gi, (q0, q1), width, dst, sbuf));
    });
    Ok(())
}

/// One task of [`attend_small`]: queries `q0..q1` of group `gi`, every head.
#[cfg(target_arch = "x86_64")]
fn small_task(
    t: &Small<'_>,
    gi: usize,
    (q0, q1): (usize, usize),
    width: usize,
    dst: OutPtr,
    sbuf: &mut Vec<f32>,
) {
    use super::{small_attn, vmath};
    let (nq, nk, heads, d) = (t.nq, t.nk, t.heads, t.d);
    let (m, w) = (q1 - q0, width);
    let ldk = nk.div_ceil(16).max(1) * 16;
    // V's last head is read in whole registers: 16 values of slack past its last row.
    let need = m * w + nk * w + (nk * w + 16) + d * ldk + m * ldk;
    if sbuf.len() < need {
        sbuf.resize(need, 0.0);
    }
    // Stale contents: every region is written before it is read (V's slack is read into
    // lanes that are never stored).
    let (qb, rest) = sbuf.split_at_mut(m * w);
    let (kb, rest) = rest.split_at_mut(nk * w);
    let (vb, rest) = rest.split_at_mut(nk * w + 16);
    let (kt, rest) = rest.split_at_mut(d * ldk);
    let sb = &mut rest[..m * ldk];
    // Every head's rows at once (from head 0), as the GEMM path's tasks build one head's.
    let (kr, vr) = t.kv_rows(gi, 0, t.bf16);
    gather_into(t.q, &kr.rows(nq, (q0, q1), t.qmap), heads, qb, w);
    gather_into(t.k, &kr, heads, kb, w);
    gather_into(t.v, &vr, heads, vb, w);
    // Each kept query's output row (null: a padded query token, computed and dropped).
    let mut rows = [std::ptr::null_mut::<f32>(); SMALL_QB];
    for (i, r) in rows[..m].iter_mut().enumerate() {
        let at = match t.qmap {
            None => gi * nq + q0 + i,
            Some(map) => match map.rows[gi * nq + q0 + i] {
                PAD => continue,
                r => r as usize,
            },
        };
        assert!(
            (at + 1) * width <= dst.len,
            "attention output row out of range"
        );
        // SAFETY: in bounds (checked just above).
        *r = unsafe { dst.p.add(at * width) };
    }
    let mut inv = [0f32; SMALL_QB];
    let mut heads_rows = [std::ptr::null_mut::<f32>(); SMALL_QB];
    for h in 0..heads {
        for (j, krow) in kb.chunks_exact(w).enumerate() {
            for (c, &x) in krow[h * d..(h + 1) * d].iter().enumerate() {
                kt[c * ldk + j] = x;
            }
        }
        // SAFETY: this path runs only where the CPU has AVX-512F; the buffers are sized
        // above.
        unsafe { small_attn::qk(&qb[h * d..], w, (m, d), kt, ldk, sb) };
        for (i, iv) in inv[..m].iter_mut().enumerate() {
            let row = &mut sb[i * ldk..i * ldk + nk];
            let ma = t.mask.map(|(nw, md)| {
                let base = ((gi % nw) * nq + q0 + i) * nk;
                &md[base..base + nk]
            });
            // SAFETY: as above.
            let (mx, nan) = unsafe { vmath::scale_mask_max(row, t.scales[h], ma) };
            // NaN logits, or a fully masked row (torch's softmax gives NaN there too): a
            // NaN output row.
            *iv = if nan || mx == f32::NEG_INFINITY {
                row.fill(0.0);
                f32::NAN
            } else {
                // SAFETY: as above.
                let l = unsafe { vmath::exp_sub_sum(row, mx) };
                if t.bf16 {
                    super::bf16::round_in_place(row);
                }
                1.0 / l
            };
        }
        for (o, r) in heads_rows[..m].iter_mut().zip(&rows[..m]) {
            // SAFETY: a row pointer plus the head's column offset stays inside that row.
            *o = if r.is_null() {
                std::ptr::null_mut()
            } else {
                unsafe { r.add(h * d) }
            };
        }
        // SAFETY: as above; row `i`'s columns `h·d..(h+1)·d` belong to this task alone
        // (distinct (group, query block) tasks; a token map sends every kept query token of
        // every window to its own row).
        unsafe { small_attn::pv(sb, ldk, m, nk, &vb[h * d..], w, d, &inv, &heads_rows[..m]) };
    }
}

/// Which code runs an attention: the fastest this CPU has, or (for the tests) the AVX-512
/// f32 GEMM even where AVX512_BF16 is there, or the portable path.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(not(test), allow(dead_code))]
pub(crate) enum Path {
    Fast,
    F32Gemm,
    Portable,
}

/// `bf16`: the reduced-precision products ([`AttnSpec::reduced`] in bf16 precision).
pub(super) fn attention(
    qkv: Qkv<'_, CpuTensor>,
    spec: &AttnSpec<'_, CpuTensor>,
    bf16: bool,
) -> Result<CpuTensor> {
    let out = crate::shape::attention_of(&qkv, spec)?;
    let Qkv { q, k, v } = qkv;
    let (g, nq) = (out[0], out[1]);
    let nk = k.t.shape()[1];
    let data = attend(&q, &k, &v, spec, g, nq, nk, None, bf16, Path::Fast)?;
    Ok(CpuTensor::new(out, data))
}

/// Multi-head attention of `g` groups of `nq` queries and `nk` keys: `(g·nq, heads·d)` values,
/// or with `win` the windowed form (tokens addressed through its maps; `out_rows` rows out).
/// The operands' shapes were checked by the caller.
#[allow(clippy::too_many_arguments)]
pub(super) fn attend(
    q: &Cols<'_, CpuTensor>,
    k: &Cols<'_, CpuTensor>,
    v: &Cols<'_, CpuTensor>,
    spec: &AttnSpec<'_, CpuTensor>,
    g: usize,
    nq: usize,
    nk: usize,
    win: Option<Windowed<'_>>,
    bf16: bool,
    path: Path,
) -> Result<Vec<f32>> {
    let (heads, d) = (spec.heads, spec.head_dim);
    let width = heads * d;
    let (qmap, kvmap) = (win.map(|w| w.q), win.map(|w| w.kv));
    let rope = spec.rope.as_ref().map(|r| RopeTable::new(r, d, nq.max(nk)));
    // Per-head logit multiplier.
    let (scales, cosine): (Vec<f32>, bool) = match spec.scale {
        AttnScale::Dot(s) => (vec![s; heads], false),
        AttnScale::Cosine { logit_scale } => {
            let max = 100f32.ln();
            (
                logit_scale
                    .data()
                    .iter()
                    .map(|&ls| ls.min(max).exp())
                    .collect(),
                true,
            )
        }
    };
    let mask = spec.mask.map(|m| (m.shape()[0], m.data()));
    let out_rows = win.map_or(g * nq, |w| w.out_rows);
    if g == 0 || nq == 0 {
        return Ok(vec![0f32; out_rows * width]);
    }
    let ops = Operands {
        q,
        k,
        v,
        nq,
        nk,
        d,
        rope: rope.as_ref(),
        cosine,
        mask,
        qmap,
        kvmap,
        bf16,
    };
    #[cfg(target_arch = "x86_64")]
    if path == Path::Fast
        && nk <= super::small_attn::MAX_KEYS
        && d <= 256
        && super::sgemm::available()
    {
        let mut out = super::out_buf(out_rows * width);
        let t = Small {
            ops,
            heads,
            scales: &scales,
        };
        attend_small(&t, g, &mut out)?;
        return Ok(out);
    }
    let q_block = (BLOCK_ELEMS / nk.max(1)).clamp(8, 256);
    // Tasks: (group, head, query range); K and V are prepared once per task.
    let want_tasks = 2 * rayon::current_num_threads();
    let splits = want_tasks
        .div_ceil(g * heads)
        .clamp(1, nq.div_ceil(q_block).max(1));
    let per = nq.div_ceil(splits).max(1);
    let tasks: Vec<(usize, usize, usize)> = (0..g)
        .flat_map(|gi| (0..heads).flat_map(move |h| (0..splits).map(move |c| (gi, h, c))))
        .collect();
    // Every element is written by one task (the heads tile the width; with windows, every grid
    // row is one window token): a pooled buffer will do.
    let mut out = super::out_buf(out_rows * width);
    let dst = OutPtr {
        p: out.as_mut_ptr(),
        len: out.len(),
    };
    tasks.par_iter().try_for_each(|&(gi, h, c)| -> Result<()> {
        let (q0, q1) = ((c * per).min(nq), ((c + 1) * per).min(nq));
        if q1 == q0 {
            return Ok(());
        }
        with_scratch((q1 - q0) * d, |o, sbuf| {
            Task {
                ops,
                gi,
                h,
                sc: scales[h],
                q_block,
            }
            .run(q0, q1, o, sbuf, path)?;
            for (i, row) in o.chunks(d).enumerate() {
                let r = match qmap {
                    None => gi * nq + q0 + i,
                    Some(m) => match m.rows[gi * nq + q0 + i] {
                        PAD => continue,
                        r => r as usize,
                    },
                };
                // SAFETY: row r's columns h·d.. belong to this task alone: (group, head,
                // query range) tasks are distinct, and a token map sends every kept query
                // token of every window to its own row.
                unsafe { dst.write(r * width + h * d, row) };
            }
            Ok(())
        })
    })?;
    Ok(out)
}
