//! The bf16 products of the AVX-512 GEMM (`--precision bf16` on CPUs with AVX512_BF16): the
//! [`Bf16x2`] operand element, its packing (B once per weight at load or per call, A rounded
//! by `vcvtne2ps2bf16` as it is packed) and the `vdpbf16ps` micro-kernel. The blocking, tasks
//! and epilogue are the parent module's.

use std::arch::x86_64::*;
use std::cell::RefCell;

use rayon::prelude::*;

use super::{
    detach, prefetch_row, steps, store_tile, transpose16, with_buf, ABlock, Elem, Epilogue, Mat,
    PackedB, Panels, Ptrs, Tile, MR, NR,
};
use crate::cpu::vmath::lanes;
use crate::error::{Error, Result};

thread_local! {
    static APACK_BF16: RefCell<Vec<Bf16x2>> = const { RefCell::new(Vec::new()) };
}

/// Whether this CPU runs the bf16 products ([`Bf16x2`] operands): [`super::available`] and AVX512_BF16.
pub(crate) fn available_bf16() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(|| super::available() && std::arch::is_x86_feature_detected!("avx512bf16"))
}

/// Two bfloat16 values of consecutive `k` (the lower `k` in the low 16 bits): the operand
/// element of the bf16 products.
#[derive(Clone, Copy, Default, Debug, PartialEq, Eq)]
#[repr(transparent)]
pub(crate) struct Bf16x2(pub u32);

impl Bf16x2 {
    fn new(lo: u16, hi: u16) -> Self {
        Bf16x2(lo as u32 | (hi as u32) << 16)
    }
}

impl Elem for Bf16x2 {
    const PER: usize = 2;
    fn with_apack<R>(need: usize, f: impl FnOnce(&mut [Self]) -> R) -> R {
        APACK_BF16.with(|b| with_buf(b, need, f))
    }
    unsafe fn pack_a(a: Mat<'_, f32>, blk: ABlock, buf: &mut [Self]) {
        pack_a_bf16(a, blk, buf)
    }
    unsafe fn kernel(p: Panels<Self>, tile: Tile, ptrs: Ptrs, epi: &Epilogue<'_>) {
        kernel_bf16(p, tile, ptrs, epi)
    }
}

impl PackedB<Bf16x2> {
    /// A zeroed packed `k × n` operand with `fill(panel index, panel)` run on every 32-column
    /// panel (`⌈k/2⌉·32` elements), in parallel for a large operand outside rayon's pool.
    fn with_panels(
        k: usize,
        n: usize,
        fill: impl Fn((usize, &mut [Bf16x2])) + Send + Sync,
    ) -> Self {
        let steps = k.div_ceil(2);
        let mut data = vec![Bf16x2(0); n.div_ceil(NR) * steps * NR];
        if steps > 0 {
            if k * n >= 1 << 16 && rayon::current_thread_index().is_none() {
                data.par_chunks_mut(steps * NR).enumerate().for_each(fill);
            } else {
                data.chunks_mut(steps * NR).enumerate().for_each(fill);
            }
        }
        PackedB { k, n, data }
    }

    /// Packs element by element: `get(p, j)` the bf16 bits of value `(p, j)` (`p < k`, `j < n`).
    fn pack_bits(k: usize, n: usize, get: impl Fn(usize, usize) -> u16 + Sync) -> Self {
        Self::with_panels(k, n, |(jp, dst)| {
            let j0 = jp * NR;
            for (s, row) in dst.chunks_mut(NR).enumerate() {
                let (p0, p1) = (2 * s, 2 * s + 1);
                for (jj, d) in row.iter_mut().enumerate().take(NR.min(n - j0)) {
                    let hi = if p1 < k { get(p1, j0 + jj) } else { 0 };
                    *d = Bf16x2::new(get(p0, j0 + jj), hi);
                }
            }
        })
    }

    /// Packs the `k × n` view `b`, each value rounded to bf16 (nearest, ties to even).
    pub fn pack_rounded(b: Mat<'_, f32>, k: usize, n: usize) -> Result<Self> {
        if !b.fits(k, n) {
            return Err(Error::Other(format!(
                "internal bf16 sgemm pack bounds violation (k={k}, n={n}, len={})",
                b.data.len()
            )));
        }
        if (b.rs == 1 || b.cs == 1) && available_bf16() {
            // The layouts attention packs per head (Kᵀ: columns contiguous; V: rows
            // contiguous) and the convolutions' patch matrices, rounded by `vcvtne2ps2bf16` /
            // `vcvtneps2bf16` 16 values at a time (the same bits as `bits` for every normal
            // value; a subnormal input becomes zero, as `vdpbf16ps` reads it anyway).
            let cols_contiguous = b.rs == 1 && b.cs != 1;
            return Ok(Self::with_panels(k, n, |(jp, dst)| {
                // SAFETY: `b.fits(k, n)` covers every value read (masked lanes are not read);
                // `dst` holds `⌈k/2⌉·32` elements; AVX512_BF16 checked above.
                unsafe {
                    if cols_contiguous {
                        pack_panel_cols(b, k, n, jp * NR, dst)
                    } else {
                        pack_panel_rows(b, k, n, jp * NR, dst)
                    }
                }
            }));
        }
        Ok(Self::pack_bits(k, n, |p, j| {
            crate::cpu::bf16::bits(b.data[p * b.rs + j * b.cs])
        }))
    }

    /// Packs the linear weight `w (n, k)` (row-major bf16 bits) as `B = wᵀ`.
    pub fn pack_weight_bits(w: &[u16], n: usize, k: usize) -> Result<Self> {
        if w.len() != n * k {
            return Err(Error::Other(format!(
                "internal bf16 weight pack: {} values for ({n}, {k})",
                w.len()
            )));
        }
        Ok(Self::pack_bits(k, n, |p, j| w[j * k + p]))
    }

    /// The weight back as `w (n, k)` bf16 bits (what [`PackedB::pack_weight_bits`] read).
    pub fn unpack_weight_bits(&self) -> Vec<u16> {
        let (k, n) = (self.k, self.n);
        let panel = k.div_ceil(2) * NR;
        let mut w = vec![0u16; n * k];
        for j in 0..n {
            let (jp, jj) = (j / NR, j % NR);
            for p in 0..k {
                let e = self.data[jp * panel + (p / 2) * NR + jj].0;
                w[j * k + p] = (e >> (16 * (p % 2))) as u16;
            }
        }
        w
    }
}

/// Up to 16 rows × 32 values (16 pairs) rounded and transposed: row `i < rows` starts at
/// `src + i·ld` and holds `nv ≤ 32` values (the rest read as zero); pair `q < live` of every
/// row goes to `dst + q·dst_ld` (a 16-lane vector, lane `i` = row `i`, lanes past `rows` left
/// as they are). The loops have constant trip counts (rows and pairs past the ends masked by
/// `if`), so the 16 vectors stay in registers instead of going through the stack.
///
/// # Safety
/// The `rows` rows hold `nv` readable values each; `dst` holds `(live − 1)·dst_ld + rows`
/// elements; the CPU has AVX512_BF16.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn round_transpose_pairs(
    src: *const f32,
    ld: usize,
    rows: usize,
    nv: usize,
    dst: *mut Bf16x2,
    dst_ld: usize,
    live: usize,
) {
    let (mlo, mhi) = (lanes(nv), lanes(nv.saturating_sub(16)));
    let mut r = [_mm512_setzero_ps(); 16];
    #[allow(clippy::needless_range_loop)]
    for i in 0..16 {
        if i < rows {
            let p = src.add(i * ld);
            // Masked lanes are not read (no fault past the slice end).
            let lo = _mm512_maskz_loadu_ps(mlo, p);
            let hi = _mm512_maskz_loadu_ps(mhi, p.wrapping_add(16));
            r[i] = std::mem::transmute::<__m512bh, __m512>(_mm512_cvtne2ps_pbh(hi, lo));
        }
    }
    let t = transpose16(r);
    let sm = lanes(rows);
    #[allow(clippy::needless_range_loop)]
    for q in 0..16 {
        if q < live {
            _mm512_mask_storeu_ps(dst.add(q * dst_ld) as *mut f32, sm, t[q]);
        }
    }
}

/// One 32-column panel of a packed bf16 B whose columns are contiguous (`b.rs == 1`: value
/// `(p, j)` at `j·cs + p`, so a pair `(2s, 2s + 1)` of a column is two adjacent floats): each
/// column's values rounded 32 at a time, then 16 columns × 16 pairs transposed.
///
/// # Safety
/// `b` covers `k × n`; `dst` holds `⌈k/2⌉·32` elements; the CPU has AVX512_BF16.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pack_panel_cols(b: Mat<'_, f32>, k: usize, n: usize, j0: usize, dst: &mut [Bf16x2]) {
    let steps = k.div_ceil(2);
    let w = NR.min(n - j0);
    for h in 0..w.div_ceil(16) {
        let cols = 16.min(w - 16 * h);
        let mut s0 = 0;
        while s0 < steps {
            round_transpose_pairs(
                b.data.as_ptr().add((j0 + 16 * h) * b.cs + 2 * s0),
                b.cs,
                cols,
                k.saturating_sub(2 * s0).min(32),
                dst.as_mut_ptr().add(s0 * NR + 16 * h),
                NR,
                (steps - s0).min(16),
            );
            s0 += 16;
        }
    }
}

/// One 32-column panel of a packed bf16 B whose rows are contiguous (`b.cs == 1`): rows `2s`
/// and `2s + 1` rounded 16 columns at a time and interleaved into pairs.
///
/// # Safety
/// As [`pack_panel_cols`].
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pack_panel_rows(b: Mat<'_, f32>, k: usize, n: usize, j0: usize, dst: &mut [Bf16x2]) {
    let w = NR.min(n - j0);
    let round16 = |v: __m512| -> __m512i {
        _mm512_cvtepu16_epi32(std::mem::transmute::<__m256bh, __m256i>(
            _mm512_cvtneps_pbh(v),
        ))
    };
    for s in 0..k.div_ceil(2) {
        let (p0, p1) = (2 * s, 2 * s + 1);
        for h in 0..w.div_ceil(16) {
            let m = lanes(w - 16 * h);
            let col = j0 + 16 * h;
            let lo = round16(_mm512_maskz_loadu_ps(
                m,
                b.data.as_ptr().add(p0 * b.rs + col),
            ));
            let hi = if p1 < k {
                round16(_mm512_maskz_loadu_ps(
                    m,
                    b.data.as_ptr().add(p1 * b.rs + col),
                ))
            } else {
                _mm512_setzero_si512()
            };
            let pair = _mm512_or_si512(lo, _mm512_slli_epi32::<16>(hi));
            _mm512_storeu_si512(dst.as_mut_ptr().add(s * NR + 16 * h) as *mut _, pair);
        }
    }
}

/// [`pack_a`] for the bf16 products: element `(s, i)` of a micro-panel holds values
/// `p0 + 2s` and `p0 + 2s + 1` of row `i`, rounded to bf16 (nearest, ties to even); values past
/// `kv` and rows past `mc` are zero. Contiguous rows go 32 values at a time through
/// `vcvtne2ps2bf16` and a 16×16 transpose of the pairs.
///
/// # Safety
/// `a` covers rows `i0..i0+mc` and values `p0..p0+kv`; `kv ≤ 2·steps`; the CPU has AVX512_BF16.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pack_a_bf16(a: Mat<'_, f32>, blk: ABlock, buf: &mut [Bf16x2]) {
    let ABlock {
        i0,
        mc,
        p0,
        kv,
        steps,
    } = blk;
    for ir in 0..mc.div_ceil(MR) {
        let dst = &mut buf[ir * steps * MR..(ir + 1) * steps * MR];
        let rows = MR.min(mc - ir * MR);
        if rows < MR {
            dst.fill(Bf16x2(0));
        }
        let row0 = i0 + ir * MR;
        if a.cs != 1 {
            for i in 0..rows {
                let get = |p: usize| {
                    if p < kv {
                        crate::cpu::bf16::bits(a.data[(row0 + i) * a.rs + (p0 + p) * a.cs])
                    } else {
                        0
                    }
                };
                for (s, d) in dst.chunks_mut(MR).enumerate() {
                    d[i] = Bf16x2::new(get(2 * s), get(2 * s + 1));
                }
            }
            continue;
        }
        let mut s = 0;
        while s < steps {
            round_transpose_pairs(
                a.data.as_ptr().add(row0 * a.rs + p0 + 2 * s),
                a.rs,
                rows,
                kv.saturating_sub(2 * s).min(32),
                dst.as_mut_ptr().add(s * MR),
                MR,
                (steps - s).min(16),
            );
            s += 16;
        }
    }
}

/// The 14×32 bf16 micro-kernel (`vdpbf16ps` over [`Bf16x2`] pairs) plus the epilogue of `t`.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn kernel_bf16(p: Panels<Bf16x2>, t: Tile, ptrs: Ptrs, epi: &Epilogue<'_>) {
    let kc = p.steps;
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    let mut ap = p.a as *const i32;
    let mut bp = p.b as *const __m512bh;
    macro_rules! rows {
        ($b0:ident, $b1:ident; $($r:literal)*) => {$(
            let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*ap.add($r)));
            acc[$r][0] = _mm512_dpbf16_ps(acc[$r][0], av, $b0);
            acc[$r][1] = _mm512_dpbf16_ps(acc[$r][1], av, $b1);
        )*};
    }
    macro_rules! step {
        () => {
            let b0 = bp.read_unaligned();
            let b1 = bp.add(1).read_unaligned();
            rows!(b0, b1; 0 1 2 3 4 5 6 7 8 9 10 11 12 13);
            ap = ap.add(MR);
            bp = bp.add(2);
        };
    }
    // A tile at most 16 columns wide (a last panel) multiplies only its first half of B.
    macro_rules! rows_lo {
        ($b0:ident; $($r:literal)*) => {$(
            let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*ap.add($r)));
            acc[$r][0] = _mm512_dpbf16_ps(acc[$r][0], av, $b0);
        )*};
    }
    macro_rules! step_lo {
        () => {
            let b0 = bp.read_unaligned();
            rows_lo!(b0; 0 1 2 3 4 5 6 7 8 9 10 11 12 13);
            ap = ap.add(MR);
            bp = bp.add(2);
        };
    }
    if t.nr <= 16 {
        steps!(kc, t, ptrs, step_lo!());
    } else {
        steps!(kc, t, ptrs, step!());
    }
    // GELU to bf16 accuracy: in the model only the trunk MLP's first product has it, and the
    // second product rounds that output to bf16 as it packs it.
    store_tile(&detach!(acc), t, ptrs, epi, true)
}
