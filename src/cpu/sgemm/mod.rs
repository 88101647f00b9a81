//! A pure-Rust AVX-512 f32 GEMM with a fused epilogue, for the CPU backend's products.
//!
//! `C (m×n) = epilogue(alpha · A (m×k) · B (k×n))`:
//! * micro-kernel 14×32: 28 zmm accumulators, B loaded as two vectors per `k`, A broadcast
//!   (embedded broadcast operands), edges masked (rows by count, columns by `__mmask16`); a
//!   tile at most 16 columns wide (the last panel of `n` = 72, every attention head's `P·V`, or
//!   `n` = 144, 432) multiplies only its first 16 columns;
//! * B comes pre-packed ([`PackedB`]: 32-column panels, `k`-major inside a panel, zero-padded
//!   to a multiple of 32 columns). The model's linear weights are packed once at load
//!   (`Backend::upload_param` with `ParamRole::LinearWeight`); other operands are packed per call;
//! * A is packed per task (an `MC = 168`-row block, all of `k`, 14-row micro-panels per `KC`
//!   pass, by 16×16 register transposes) into a reused thread-local buffer;
//! * blocking: `KC = 256` (a B micro-panel, 32 KiB, stays in L1 while the A micro-panels of the
//!   row block stream from L2); C is walked in 256-column slices with all `KC` passes of a
//!   slice back to back (the slice stays in L2); tasks are `(row block, column range)` pairs
//!   run on rayon, each owning its C tile for the whole `k` loop, so the epilogue (`+ bias`, the
//!   activation, `+ residual`) runs on the tile while it is in registers, in the last pass.
//!
//! Only x86-64 CPUs with AVX-512F run it ([`available`]); elsewhere the callers use the
//! `gemm` crate (see `super::gemm`).
//!
//! The same driver runs the `--precision bf16` products on CPUs with AVX512_BF16
//! ([`available_bf16`]): the packed operands then hold [`Bf16x2`] pairs (two consecutive `k`
//! of one row of A or column of B, rounded to nearest even), the micro-kernel steps over pairs
//! with `vdpbf16ps` (both products of a pair summed into the f32 accumulator; a product of two
//! bf16 values is exact in f32), `KC` counts pairs, and A is rounded as it is packed
//! (`vcvtne2ps2bf16`). Everything else (blocking, tasks, the epilogue) is shared, except that
//! the bf16 products' GELU epilogue is [`vmath::gelu_fast_ps`] (bf16 accuracy; the exact-erf
//! one costs as much as the product itself at the trunk's first stage, `k` = 144).

#![cfg(target_arch = "x86_64")]

use std::arch::x86_64::*;
use std::cell::RefCell;

use rayon::prelude::*;

use super::gemm::Mat;
use super::vmath;
use crate::backend::Act;
use crate::error::{Error, Result};

mod bf16;
pub(crate) use bf16::{available_bf16, Bf16x2};

/// Micro-tile rows (broadcast A) and columns (two zmm of B).
pub(crate) const MR: usize = 14;
pub(crate) const NR: usize = 32;
pub(crate) const KC: usize = 256;
pub(crate) const MC: usize = MR * 12;
/// Columns of C per L2-resident slice (a multiple of NR).
const NCB: usize = 256;

/// Whether this CPU runs this GEMM (AVX-512F, and `prefetchw`, which every AVX-512 CPU has).
pub(crate) fn available() -> bool {
    vmath::avx512() && prefetchw_supported()
}

/// What a packed operand holds: f32 values (one `k` each) or [`Bf16x2`] pairs.
pub(crate) trait Elem: Copy + Default + Send + Sync + 'static {
    /// `k` values per element.
    const PER: usize;
    /// Runs `f` on this thread's reused A-packing buffer, at least `need` elements long.
    fn with_apack<R>(need: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;
    /// Packs `blk` of `a` into 14-row micro-panels of `blk.steps` elements
    /// (`buf[ir·steps·14 + s·14 + i]`), zero past `mc` rows and past `kv` values.
    ///
    /// # Safety
    /// `a` covers those rows and values; the CPU runs this element's GEMM.
    unsafe fn pack_a(a: Mat<'_, f32>, blk: ABlock, buf: &mut [Self]);
    /// The 14×32 micro-kernel over the panels `p`, then the epilogue of `tile`.
    ///
    /// # Safety
    /// `p.a` holds `p.steps·14` elements, `p.b` `p.steps·32`; `tile` lies inside C (and the
    /// bias and residual) as [`sgemm`] checked; the CPU runs this element's GEMM.
    unsafe fn kernel(p: Panels<Self>, tile: Tile, ptrs: Ptrs, epi: &Epilogue<'_>);
}

/// The block of A one packing pass reads: rows `i0..i0+mc`, `k` values `p0..p0+kv`, packed
/// as `steps` elements per row (`kv ≤ steps·PER`).
#[derive(Clone, Copy)]
pub(crate) struct ABlock {
    i0: usize,
    mc: usize,
    p0: usize,
    kv: usize,
    steps: usize,
}

/// A packed A micro-panel (14 rows) and B micro-panel (32 columns) of `steps` elements.
#[derive(Clone, Copy)]
pub(crate) struct Panels<T> {
    a: *const T,
    b: *const T,
    steps: usize,
}

thread_local! {
    static APACK: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

fn with_buf<T: Clone + Default, R>(
    buf: &RefCell<Vec<T>>,
    need: usize,
    f: impl FnOnce(&mut [T]) -> R,
) -> R {
    let mut buf = buf.borrow_mut();
    if buf.len() < need {
        buf.resize(need, T::default());
    }
    f(&mut buf)
}

impl Elem for f32 {
    const PER: usize = 1;
    fn with_apack<R>(need: usize, f: impl FnOnce(&mut [Self]) -> R) -> R {
        APACK.with(|b| with_buf(b, need, f))
    }
    unsafe fn pack_a(a: Mat<'_, f32>, blk: ABlock, buf: &mut [Self]) {
        pack_a(a, blk, buf)
    }
    unsafe fn kernel(p: Panels<Self>, tile: Tile, ptrs: Ptrs, epi: &Epilogue<'_>) {
        kernel(p, tile, ptrs, epi)
    }
}

/// CPUID `0x8000_0001` ECX bit 8 (`PRFCHW`, "3DNowPrefetch"): the `prefetchw` instruction.
fn prefetchw_supported() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(|| {
        // CPUID is available on every x86-64 CPU; the extended leaf is checked first.
        __cpuid(0x8000_0000).eax >= 0x8000_0001 && __cpuid(0x8000_0001).ecx & (1 << 8) != 0
    })
}

/// `prefetchw [p]`: fetch the line holding `p` for writing (no architectural effect; never
/// faults). `std::arch`'s `_MM_HINT_ET0` emits a plain `prefetcht0` without the (unstable)
/// `prfchw` target feature, hence the asm.
///
/// # Safety
/// Only on a CPU where [`prefetchw_supported`] holds.
#[inline(always)]
unsafe fn prefetchw(p: *const i8) {
    std::arch::asm!("prefetchw [{}]", in(reg) p, options(nostack, preserves_flags, readonly));
}

/// `B (k×n)` packed for the micro-kernel: element `(s, j)` (values `s·PER..` of column `j`) at
/// `data[(j / 32)·panel + s·32 + j % 32]` with `panel = 32·⌈k / PER⌉`; columns `n..` of the last
/// panel and values `k..` of the last element are zero.
#[derive(Debug)]
pub(crate) struct PackedB<T = f32> {
    pub k: usize,
    pub n: usize,
    data: Vec<T>,
}

/// A view into a [`PackedB`] (a row range and a panel-aligned column range of it).
#[derive(Clone, Copy)]
pub(crate) struct PackedRef<'a, T = f32> {
    data: &'a [T],
    pub k: usize,
    pub n: usize,
    panel: usize,
}

impl<T: Elem> PackedB<T> {
    /// The packed elements, padding included (for the layout tests).
    #[cfg(test)]
    pub(crate) fn raw(&self) -> &[T] {
        &self.data
    }

    pub fn view(&self) -> PackedRef<'_, T> {
        PackedRef {
            data: &self.data,
            k: self.k,
            n: self.n,
            panel: self.k.div_ceil(T::PER) * NR,
        }
    }
}

impl PackedB<f32> {
    /// Packs the `k × n` view `b`.
    pub fn pack(b: Mat<'_, f32>, k: usize, n: usize) -> Result<Self> {
        if !b.fits(k, n) {
            return Err(Error::Other(format!(
                "internal sgemm pack bounds violation (k={k}, n={n}, len={})",
                b.data.len()
            )));
        }
        let panels = n.div_ceil(NR);
        let mut data = vec![0f32; panels * k * NR];
        if k > 0 && n > 0 {
            let fill = |(jp, dst): (usize, &mut [f32])| {
                let j0 = jp * NR;
                let w = NR.min(n - j0);
                if b.rs == 1 && b.cs != 1 {
                    // Columns contiguous in memory (e.g. the transpose of a weight (N, K), or
                    // of an attention head's keys): 16×16 register transposes when AVX-512
                    // is there, 16 columns at a time.
                    if available() {
                        for h in 0..w.div_ceil(16) {
                            let rows = 16.min(w - 16 * h);
                            let src = &b.data[(j0 + 16 * h) * b.cs..];
                            // In bounds: `b.fits(k, n)` covers column j0 + 16h + rows − 1
                            // up to row k − 1; the destination holds k·32 values.
                            // SAFETY: bounds as above; AVX-512F checked by `available`.
                            unsafe {
                                transpose_rows(
                                    src.as_ptr(),
                                    b.cs,
                                    rows,
                                    k,
                                    dst.as_mut_ptr().add(16 * h),
                                    NR,
                                )
                            };
                        }
                    } else {
                        for jj in 0..w {
                            let col = &b.data[(j0 + jj) * b.cs..];
                            for p in 0..k {
                                dst[p * NR + jj] = col[p];
                            }
                        }
                    }
                } else if b.cs == 1 {
                    // Rows contiguous: a straight copy of each row's 32-column stretch.
                    for p in 0..k {
                        let row = &b.data[p * b.rs + j0..p * b.rs + j0 + w];
                        dst[p * NR..p * NR + w].copy_from_slice(row);
                    }
                } else {
                    for p in 0..k {
                        let row = &b.data[p * b.rs..];
                        let d = &mut dst[p * NR..p * NR + w];
                        for (jj, v) in d.iter_mut().enumerate() {
                            *v = row[(j0 + jj) * b.cs];
                        }
                    }
                }
            };
            if k * n >= 1 << 16 && rayon::current_thread_index().is_none() {
                data.par_chunks_mut(k * NR).enumerate().for_each(fill);
            } else {
                data.chunks_mut(k * NR).enumerate().for_each(fill);
            }
        }
        Ok(PackedB { k, n, data })
    }

    /// Packs the linear weight `w (n, k)` (row-major) as `B = wᵀ`.
    pub fn pack_weight(w: &[f32], n: usize, k: usize) -> Result<Self> {
        Self::pack(Mat::rm_t(w, k), k, n)
    }

    /// Unpacks the weight back to `w (n, k)` row-major (what [`PackedB::pack_weight`] read).
    pub fn unpack_weight(&self) -> Vec<f32> {
        let (k, n) = (self.k, self.n);
        let mut w = vec![0f32; n * k];
        for j in 0..n {
            let (jp, jj) = (j / NR, j % NR);
            for p in 0..k {
                w[j * k + p] = self.data[jp * k * NR + p * NR + jj];
            }
        }
        w
    }
}

impl<'a, T: Elem> PackedRef<'a, T> {
    /// Rows `p0..p0+len` (a `k` range; `p0` a multiple of the element's `k` values).
    pub fn rows(&self, p0: usize, len: usize) -> PackedRef<'a, T> {
        assert!(
            p0 + len <= self.k && p0.is_multiple_of(T::PER),
            "packed rows out of range"
        );
        PackedRef {
            data: &self.data[(p0 / T::PER) * NR..],
            k: len,
            n: self.n,
            panel: self.panel,
        }
    }
    /// Columns `j0..j0+len`; `j0` must be a multiple of 32.
    pub fn cols(&self, j0: usize, len: usize) -> PackedRef<'a, T> {
        assert!(
            j0.is_multiple_of(NR) && j0 + len <= self.n,
            "packed columns out of range"
        );
        PackedRef {
            data: &self.data[(j0 / NR) * self.panel..],
            k: self.k,
            n: len,
            panel: self.panel,
        }
    }
    /// Whether every element the kernel reads lies inside `data`.
    fn in_bounds(&self) -> bool {
        if self.k == 0 || self.n == 0 {
            return true;
        }
        let panels = self.n.div_ceil(NR);
        (panels - 1) * self.panel + self.k.div_ceil(T::PER) * NR <= self.data.len()
    }
}

/// A bias added before the activation: one value per output column or per output row.
#[derive(Clone, Copy)]
pub(crate) enum Bias<'a> {
    None,
    Col(&'a [f32]),
    Row(&'a [f32]),
}

/// `C = act(alpha·A·B + bias + (C if accumulate)) + residual`.
#[derive(Clone, Copy)]
pub(crate) struct Epilogue<'a> {
    pub alpha: f32,
    pub accumulate: bool,
    pub bias: Bias<'a>,
    pub act: Act,
    /// `(data, row stride)` of an `m × n` residual.
    pub residual: Option<(&'a [f32], usize)>,
}

impl Default for Epilogue<'_> {
    fn default() -> Self {
        Epilogue {
            alpha: 1.0,
            accumulate: false,
            bias: Bias::None,
            act: Act::None,
            residual: None,
        }
    }
}

/// Raw pointers of one task (the slices were bounds-checked by [`sgemm`]).
#[derive(Clone, Copy)]
pub(crate) struct Ptrs {
    c: *mut f32,
    ldc: usize,
    bias_col: *const f32,
    bias_row: *const f32,
    res: *const f32,
    ldr: usize,
}
// SAFETY: tasks write disjoint C tiles; everything else is read-only.
unsafe impl Send for Ptrs {}
unsafe impl Sync for Ptrs {}

/// `C (m×n, row stride ldc) = epilogue(alpha · A·B)` with `b` packed. `parallel`: split over
/// rayon's pool (pass `false` from inside a rayon task).
#[allow(clippy::too_many_arguments)]
pub(crate) fn sgemm<T: Elem>(
    m: usize,
    n: usize,
    k: usize,
    a: Mat<'_, f32>,
    b: PackedRef<'_, T>,
    c: &mut [f32],
    ldc: usize,
    epi: Epilogue<'_>,
    parallel: bool,
) -> Result<()> {
    if !available() || (T::PER == 2 && !available_bf16()) {
        return Err(Error::Other(
            "internal: sgemm called without AVX-512 (or AVX512_BF16 for bf16 operands)".into(),
        ));
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    let c_fits = ldc >= n && (m - 1) * ldc + n <= c.len();
    let bias_ok = match epi.bias {
        Bias::None => true,
        Bias::Col(b) => b.len() >= n,
        Bias::Row(b) => b.len() >= m,
    };
    let res_ok = epi
        .residual
        .is_none_or(|(r, ld)| ld >= n && (m - 1) * ld + n <= r.len());
    if !a.fits(m, k) || b.k != k || b.n < n || !b.in_bounds() || !c_fits || !bias_ok || !res_ok {
        return Err(Error::Other(format!(
            "internal sgemm bounds violation (m={m}, n={n}, k={k}, a.len={}, b={}x{}, c.len={}, ldc={ldc})",
            a.data.len(),
            b.k,
            b.n,
            c.len()
        )));
    }
    let ptrs = Ptrs {
        c: c.as_mut_ptr(),
        ldc,
        bias_col: match epi.bias {
            Bias::Col(b) => b.as_ptr(),
            _ => std::ptr::null(),
        },
        bias_row: match epi.bias {
            Bias::Row(b) => b.as_ptr(),
            _ => std::ptr::null(),
        },
        res: epi.residual.map_or(std::ptr::null(), |(r, _)| r.as_ptr()),
        ldr: epi.residual.map_or(0, |(_, ld)| ld),
    };
    let mblocks = m.div_ceil(MC);
    let panels = n.div_ceil(NR);
    let threads = if parallel {
        rayon::current_num_threads()
    } else {
        1
    };
    // Enough tasks to balance the pool: split the columns when there are few row blocks.
    let nsplit = if threads > 1 {
        (4 * threads).div_ceil(mblocks).clamp(1, panels)
    } else {
        1
    };
    let per = panels.div_ceil(nsplit);
    let nsplit = panels.div_ceil(per);
    let task = |t: usize| {
        let (mb, ns) = (t / nsplit, t % nsplit);
        let i0 = mb * MC;
        let mc = MC.min(m - i0);
        let j0 = ns * per * NR;
        let j1 = ((ns + 1) * per * NR).min(n);
        let need = MC * KC * k.div_ceil(T::PER).div_ceil(KC).max(1);
        T::with_apack(need, |buf| {
            // SAFETY: bounds checked above; the task owns rows i0..i0+mc × cols j0..j1 of C.
            unsafe { block(i0, mc, j0, j1, k, a, b, buf, ptrs, &epi) }
        });
    };
    let tasks = mblocks * nsplit;
    if threads > 1 && tasks > 1 {
        (0..tasks).into_par_iter().for_each(task);
    } else {
        (0..tasks).for_each(task);
    }
    Ok(())
}

/// Packs `blk` of `a` (f32: `kc = kv = steps` columns) into 14-row micro-panels
/// (`buf[ir·kc·14 + p·14 + i]`), zero rows past `mc`.
///
/// # Safety
/// `a` covers rows `i0..i0+mc` and columns `p0..p0+kc`.
#[target_feature(enable = "avx512f")]
unsafe fn pack_a(a: Mat<'_, f32>, blk: ABlock, buf: &mut [f32]) {
    let ABlock {
        i0, mc, p0, kv: kc, ..
    } = blk;
    let src = a.data.as_ptr();
    for ir in 0..mc.div_ceil(MR) {
        let dst = &mut buf[ir * kc * MR..(ir + 1) * kc * MR];
        let rows = MR.min(mc - ir * MR);
        if rows < MR {
            dst.fill(0.0);
        }
        if a.cs == 1 {
            let base = src.add((i0 + ir * MR) * a.rs + p0);
            pack_rows_t(base, a.rs, rows, kc, dst.as_mut_ptr());
            continue;
        }
        for i in 0..rows {
            let row = src.add((i0 + ir * MR + i) * a.rs + p0 * a.cs);
            for p in 0..kc {
                *dst.get_unchecked_mut(p * MR + i) = *row.add(p * a.cs);
            }
        }
    }
}

/// `dst[p·14 + i] = src[i·ld + p]` for `i < rows ≤ 14`, `p < kc` (rows past `rows` are left
/// as they are).
///
/// # Safety
/// `src` rows `0..rows` hold `kc` values each; `dst` holds `kc·14` values.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn pack_rows_t(src: *const f32, ld: usize, rows: usize, kc: usize, dst: *mut f32) {
    transpose_rows(src, ld, rows.min(MR), kc, dst, MR)
}

/// `dst[p·dst_ld + i] = src[i·ld + p]` for `i < rows ≤ 16`, `p < kc` (the other values of
/// `dst` are left as they are): 16×16 register transposes, 16 values of `p` at a time. The
/// row loads and the column stores have constant trip counts (masks select the valid ones),
/// so the 16 vectors stay in registers instead of going through the stack.
///
/// # Safety
/// `src` rows `0..rows` hold `kc` values each; `dst` holds `(kc − 1)·dst_ld + rows` values.
#[target_feature(enable = "avx512f")]
unsafe fn transpose_rows(
    src: *const f32,
    ld: usize,
    rows: usize,
    kc: usize,
    dst: *mut f32,
    dst_ld: usize,
) {
    let rows = rows.min(16);
    let sm: __mmask16 = ((1u32 << rows) - 1) as u16;
    let mut p = 0;
    while p < kc {
        let w = (kc - p).min(16);
        let lm: __mmask16 = ((1u32 << w) - 1) as u16;
        let mut r = [_mm512_setzero_ps(); 16];
        #[allow(clippy::needless_range_loop)]
        for i in 0..16 {
            if i < rows {
                r[i] = _mm512_maskz_loadu_ps(lm, src.add(i * ld + p));
            }
        }
        let t = transpose16(r);
        if w == 16 {
            for (q, tq) in t.iter().enumerate() {
                _mm512_mask_storeu_ps(dst.add((p + q) * dst_ld), sm, *tq);
            }
        } else {
            for (q, tq) in t.iter().enumerate() {
                if q < w {
                    _mm512_mask_storeu_ps(dst.add((p + q) * dst_ld), sm, *tq);
                }
            }
        }
        p += 16;
    }
}

/// Transposes a 16×16 block held as 16 row vectors.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn transpose16(r: [__m512; 16]) -> [__m512; 16] {
    let mut t = [_mm512_setzero_ps(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    let mut u = [_mm512_setzero_ps(); 16];
    for g in 0..4 {
        let b = 4 * g;
        u[b] = _mm512_shuffle_ps::<0x44>(t[b], t[b + 2]);
        u[b + 1] = _mm512_shuffle_ps::<0xEE>(t[b], t[b + 2]);
        u[b + 2] = _mm512_shuffle_ps::<0x44>(t[b + 1], t[b + 3]);
        u[b + 3] = _mm512_shuffle_ps::<0xEE>(t[b + 1], t[b + 3]);
    }
    let mut v = [_mm512_setzero_ps(); 16];
    for h in 0..2 {
        let b = 8 * h;
        for j in 0..4 {
            v[b + j] = _mm512_shuffle_f32x4::<0x88>(u[b + j], u[b + 4 + j]);
            v[b + 4 + j] = _mm512_shuffle_f32x4::<0xDD>(u[b + j], u[b + 4 + j]);
        }
    }
    let mut o = [_mm512_setzero_ps(); 16];
    for j in 0..8 {
        o[j] = _mm512_shuffle_f32x4::<0x88>(v[j], v[8 + j]);
        o[8 + j] = _mm512_shuffle_f32x4::<0xDD>(v[j], v[8 + j]);
    }
    o
}

/// One task: C rows `i0..i0+mc`, columns `j0..j1`, all of `k`.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f")]
unsafe fn block<T: Elem>(
    i0: usize,
    mc: usize,
    j0: usize,
    j1: usize,
    k: usize,
    a: Mat<'_, f32>,
    b: PackedRef<'_, T>,
    buf: &mut [T],
    ptrs: Ptrs,
    epi: &Epilogue<'_>,
) {
    // The whole A row block is packed once (pass by pass, MC·KC elements each); then for each
    // NCB-column slice of C all KC passes run back to back, so that slice (≤ 168×256 floats)
    // stays in L2 between passes instead of being reloaded from L3.
    let steps = k.div_ceil(T::PER);
    let kpasses = steps.div_ceil(KC).max(1);
    let pass_steps = |pass: usize| KC.min(steps - (pass * KC).min(steps));
    for pass in 0..kpasses {
        let p0 = pass * KC * T::PER;
        let kv = (pass_steps(pass) * T::PER).min(k - p0.min(k));
        let blk = ABlock {
            i0,
            mc,
            p0,
            kv,
            steps: pass_steps(pass),
        };
        T::pack_a(a, blk, &mut buf[pass * MC * KC..]);
    }
    let mut jc = j0;
    while jc < j1 {
        let jce = (jc + NCB).min(j1);
        for pass in 0..kpasses {
            let kc = pass_steps(pass);
            let (first, last) = (pass == 0, pass + 1 == kpasses);
            let abase = buf.as_ptr().add(pass * MC * KC);
            let mut j = jc;
            while j < jce {
                let nr = NR.min(jce - j);
                let bp = b.data.as_ptr().add((j / NR) * b.panel + pass * KC * NR);
                let mut ir = 0;
                while ir < mc {
                    let mr = MR.min(mc - ir);
                    // Micro-panel ir / MR starts at (ir / MR)·kc·MR = ir·kc.
                    let ap = abase.add(ir * kc);
                    let tile = Tile {
                        i: i0 + ir,
                        j,
                        mr,
                        nr,
                        first,
                        last,
                    };
                    let p = Panels {
                        a: ap,
                        b: bp,
                        steps: kc,
                    };
                    T::kernel(p, tile, ptrs, epi);
                    ir += MR;
                }
                j += NR;
            }
        }
        jc = jce;
    }
}

/// One micro-tile of C: rows `i..i+mr`, columns `j..j+nr`, in the first and/or last `KC` pass.
#[derive(Clone, Copy)]
pub(crate) struct Tile {
    i: usize,
    j: usize,
    mr: usize,
    nr: usize,
    first: bool,
    last: bool,
}

/// Column masks of a tile `nr` wide.
#[inline(always)]
fn masks(nr: usize) -> (__mmask16, __mmask16) {
    let lo = if nr >= 16 {
        0xFFFF
    } else {
        ((1u32 << nr) - 1) as u16
    };
    let hi = if nr >= 32 {
        0xFFFF
    } else if nr > 16 {
        ((1u32 << (nr - 16)) - 1) as u16
    } else {
        0
    };
    (lo, hi)
}

/// A micro-kernel's `kc` steps (`$step`), the first `mr` of them each after a [`prefetch_row`].
macro_rules! steps {
    ($kc:expr, $t:expr, $ptrs:expr, $step:expr) => {{
        let pre = $t.mr.min($kc);
        for r in 0..pre {
            prefetch_row($t, $ptrs, r);
            $step;
        }
        for _ in pre..$kc {
            $step;
        }
    }};
}
pub(super) use steps;

/// The first `mr` steps of a micro-kernel each prefetch one row of the C tile (for writing:
/// its lines are then owned by the time the epilogue stores, instead of each store waiting for
/// a read-for-ownership from memory) and, in the last pass, of the residual. A row of the tile
/// spans at most three 64-byte lines (`j`, `j + 16`, `j + 31`).
#[inline(always)]
unsafe fn prefetch_row(t: Tile, ptrs: Ptrs, r: usize) {
    let cp = ptrs.c.wrapping_add((t.i + r) * ptrs.ldc + t.j) as *const i8;
    prefetchw(cp);
    prefetchw(cp.wrapping_add(64));
    prefetchw(cp.wrapping_add(124));
    if t.last && !ptrs.res.is_null() {
        let rp = ptrs.res.wrapping_add((t.i + r) * ptrs.ldr + t.j) as *const i8;
        _mm_prefetch::<_MM_HINT_T0>(rp);
        _mm_prefetch::<_MM_HINT_T0>(rp.wrapping_add(64));
        _mm_prefetch::<_MM_HINT_T0>(rp.wrapping_add(124));
    }
}

/// A copy of a micro-kernel's accumulators, row by row with constant indices, for
/// [`store_tile`]. Passing the accumulator array itself would let its address escape (a
/// by-reference or large by-value argument), and LLVM then keeps it in memory and stores
/// every accumulator to the stack after each step of the `k` loop: 28 extra stores per 28
/// multiply-adds, which halved the kernel's speed.
macro_rules! detach {
    ($acc:ident) => {
        detach!($acc; 0 1 2 3 4 5 6 7 8 9 10 11 12 13)
    };
    ($acc:ident; $($r:literal)*) => {{
        let mut out = [[_mm512_setzero_ps(); 2]; MR];
        $(out[$r] = $acc[$r];)*
        out
    }};
}
pub(super) use detach;
const _: () = assert!(MR == 14, "detach! copies MR rows by name");

/// The 14×32 f32 micro-kernel plus the epilogue of `t`.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn kernel(p: Panels<f32>, t: Tile, ptrs: Ptrs, epi: &Epilogue<'_>) {
    let kc = p.steps;
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    let mut ap = p.a;
    let mut bp = p.b;
    macro_rules! rows {
        ($b0:ident, $b1:ident; $($r:literal)*) => {$(
            let av = _mm512_set1_ps(*ap.add($r));
            acc[$r][0] = _mm512_fmadd_ps(av, $b0, acc[$r][0]);
            acc[$r][1] = _mm512_fmadd_ps(av, $b1, acc[$r][1]);
        )*};
    }
    macro_rules! step {
        () => {
            let b0 = _mm512_loadu_ps(bp);
            let b1 = _mm512_loadu_ps(bp.add(16));
            rows!(b0, b1; 0 1 2 3 4 5 6 7 8 9 10 11 12 13);
            ap = ap.add(MR);
            bp = bp.add(NR);
        };
    }
    // A tile at most 16 columns wide (a last panel) multiplies only its first half of B.
    macro_rules! rows_lo {
        ($b0:ident; $($r:literal)*) => {$(
            acc[$r][0] = _mm512_fmadd_ps(_mm512_set1_ps(*ap.add($r)), $b0, acc[$r][0]);
        )*};
    }
    macro_rules! step_lo {
        () => {
            let b0 = _mm512_loadu_ps(bp);
            rows_lo!(b0; 0 1 2 3 4 5 6 7 8 9 10 11 12 13);
            ap = ap.add(MR);
            bp = bp.add(NR);
        };
    }
    if t.nr <= 16 {
        steps!(kc, t, ptrs, step_lo!());
    } else {
        steps!(kc, t, ptrs, step!());
    }
    store_tile(&detach!(acc), t, ptrs, epi, false)
}

/// The epilogue of tile `t` (`mr × nr` valid) from its accumulators. `fast_gelu`: GELU as
/// [`vmath::gelu_fast_ps`] (the bf16 products, whose outputs are rounded to bf16 next), else
/// the exact-erf [`vmath::gelu_ps`].
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn store_tile(
    acc: &[[__m512; 2]; MR],
    t: Tile,
    ptrs: Ptrs,
    epi: &Epilogue<'_>,
    fast_gelu: bool,
) {
    let Tile {
        i,
        j,
        mr,
        nr,
        first,
        last,
    } = t;
    let (m0, m1) = masks(nr);
    let alpha = _mm512_set1_ps(epi.alpha);
    let scale = epi.alpha != 1.0;
    let (bc0, bc1) = if first && !ptrs.bias_col.is_null() {
        (
            _mm512_maskz_loadu_ps(m0, ptrs.bias_col.add(j)),
            _mm512_maskz_loadu_ps(m1, ptrs.bias_col.wrapping_add(j + 16)),
        )
    } else {
        (_mm512_setzero_ps(), _mm512_setzero_ps())
    };
    let zero = _mm512_setzero_ps();
    for (r, acc) in acc.iter().enumerate().take(mr) {
        let cp = ptrs.c.add((i + r) * ptrs.ldc + j);
        let mut v0 = acc[0];
        let mut v1 = acc[1];
        if scale {
            v0 = _mm512_mul_ps(v0, alpha);
            v1 = _mm512_mul_ps(v1, alpha);
        }
        if !first || epi.accumulate {
            v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, cp));
            v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, cp.wrapping_add(16)));
        }
        if first {
            if !ptrs.bias_col.is_null() {
                v0 = _mm512_add_ps(v0, bc0);
                v1 = _mm512_add_ps(v1, bc1);
            } else if !ptrs.bias_row.is_null() {
                let bv = _mm512_set1_ps(*ptrs.bias_row.add(i + r));
                v0 = _mm512_add_ps(v0, bv);
                v1 = _mm512_add_ps(v1, bv);
            }
        }
        if last {
            match epi.act {
                Act::None => {}
                // `max(0, v)` returns `v` when it is NaN (second operand), like `torch.relu`.
                Act::Relu => {
                    v0 = _mm512_max_ps(zero, v0);
                    v1 = _mm512_max_ps(zero, v1);
                }
                Act::Gelu if fast_gelu => {
                    v0 = vmath::gelu_fast_ps(v0);
                    v1 = vmath::gelu_fast_ps(v1);
                }
                Act::Gelu => {
                    v0 = vmath::gelu_ps(v0);
                    v1 = vmath::gelu_ps(v1);
                }
                // Scalar, in f64 as the sigmoid `unary` (only the decoder's tiny heads use it).
                Act::Sigmoid => {
                    let mut t = [0f32; 32];
                    _mm512_storeu_ps(t.as_mut_ptr(), v0);
                    _mm512_storeu_ps(t.as_mut_ptr().add(16), v1);
                    for v in &mut t {
                        *v = super::sigmoid(*v as f64) as f32;
                    }
                    v0 = _mm512_loadu_ps(t.as_ptr());
                    v1 = _mm512_loadu_ps(t.as_ptr().add(16));
                }
            }
            if !ptrs.res.is_null() {
                let rp = ptrs.res.add((i + r) * ptrs.ldr + j);
                v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, rp));
                v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, rp.wrapping_add(16)));
            }
        }
        // Masked lanes are neither read nor written (no fault past the slice end).
        _mm512_mask_storeu_ps(cp, m0, v0);
        _mm512_mask_storeu_ps(cp.wrapping_add(16), m1, v1);
    }
}
