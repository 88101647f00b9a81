//! The products of an attention with few keys (at most [`MAX_KEYS`]: the trunk's 4×4 and 8×8
//! windows, the fuser's 8×8 windows, the decoder's token keys), straight from L1-resident
//! operands in AVX-512 registers: `S = Q·Kᵀ` with a score row of up to 64 keys in four
//! registers, four queries at a time, and `O = P·V` with up to 80 output columns in five
//! registers, four queries at a time. At these sizes a GEMM's packing and blocking cost more
//! than the products (a 16-key window's `Q·Kᵀ` is 16×16×72). f32 multiply-adds, summed over
//! the head dimension (`Q·Kᵀ`) and over the keys (`P·V`) in order.

use std::arch::x86_64::*;

/// The most keys [`qk`] takes: four 16-lane registers per score row.
pub(crate) const MAX_KEYS: usize = 64;

/// Queries per register block.
const R: usize = 4;

/// `s[i·ldk + j] = Σ_c q[i·ldq + c] · kt[c·ldk + j]` for `i < nq`, `c < d`, `j < ldk` (`ldk` a
/// multiple of 16, at most [`MAX_KEYS`]); `kt` is the keys transposed (`d × ldk`).
///
/// # Safety
/// The CPU has AVX-512F; the slices hold the sizes above.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn qk(
    q: &[f32],
    ldq: usize,
    (nq, d): (usize, usize),
    kt: &[f32],
    ldk: usize,
    s: &mut [f32],
) {
    assert!(ldk.is_multiple_of(16) && (16..=MAX_KEYS).contains(&ldk) && d <= ldq);
    assert!(nq == 0 || q.len() >= (nq - 1) * ldq + d);
    assert!(kt.len() >= d * ldk && s.len() >= nq * ldk);
    let q = Rows {
        p: q.as_ptr(),
        ld: ldq,
        d,
    };
    match ldk / 16 {
        1 => qk_n::<1>(q, nq, kt, s),
        2 => qk_n::<2>(q, nq, kt, s),
        3 => qk_n::<3>(q, nq, kt, s),
        _ => qk_n::<4>(q, nq, kt, s),
    }
}

/// Query rows: `d` values each, `ld` apart.
#[derive(Clone, Copy)]
struct Rows {
    p: *const f32,
    ld: usize,
    d: usize,
}

#[target_feature(enable = "avx512f")]
unsafe fn qk_n<const NC: usize>(q: Rows, nq: usize, kt: &[f32], s: &mut [f32]) {
    let (kp, sp) = (kt.as_ptr(), s.as_mut_ptr());
    let ldk = NC * 16;
    let at = |i: usize| Rows {
        p: q.p.add(i * q.ld),
        ..q
    };
    let mut i = 0;
    while i + R <= nq {
        qk_block::<R, NC>(at(i), kp, sp.add(i * ldk));
        i += R;
    }
    match nq - i {
        1 => qk_block::<1, NC>(at(i), kp, sp.add(i * ldk)),
        2 => qk_block::<2, NC>(at(i), kp, sp.add(i * ldk)),
        3 => qk_block::<3, NC>(at(i), kp, sp.add(i * ldk)),
        _ => {}
    }
}

/// `M` query rows against `NC·16` keys; the accumulators are indexed by constants only (so
/// they stay in registers).
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn qk_block<const M: usize, const NC: usize>(q: Rows, kt: *const f32, s: *mut f32) {
    let ldk = NC * 16;
    let mut acc = [[_mm512_setzero_ps(); NC]; M];
    for c in 0..q.d {
        let mut kv = [_mm512_setzero_ps(); NC];
        for (j, k) in kv.iter_mut().enumerate() {
            *k = _mm512_loadu_ps(kt.add(c * ldk + j * 16));
        }
        for (r, row) in acc.iter_mut().enumerate() {
            let qb = _mm512_set1_ps(*q.p.add(r * q.ld + c));
            for (a, k) in row.iter_mut().zip(&kv) {
                *a = _mm512_fmadd_ps(qb, *k, *a);
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        for (j, a) in row.iter().enumerate() {
            _mm512_storeu_ps(s.add(r * ldk + j * 16), *a);
        }
    }
}

/// `o[i][c] = inv[i] · Σ_{j < nk} p[i·ldp + j] · v[j·ldv + c]` for `i < m`, `c < d`, `o` the
/// output row pointers (null: row `i` is not written). The columns of `v` are
/// read in whole registers: up to `d` rounded up to 16 (those past `d` are read, not written
/// out), so `v` holds `(nk − 1)·ldv + ⌈d/16⌉·16` values.
///
/// # Safety
/// The CPU has AVX-512F; the slices hold the sizes above; each non-null `o[i]` is valid for
/// `d` writes that no other thread makes.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn pv(
    p: &[f32],
    ldp: usize,
    m: usize,
    nk: usize,
    v: &[f32],
    ldv: usize,
    d: usize,
    inv: &[f32],
    o: &[*mut f32],
) {
    let chunks = d.div_ceil(16);
    assert!(ldv >= d && nk <= ldp);
    assert!(m == 0 || p.len() >= (m - 1) * ldp + nk);
    assert!(nk == 0 || v.len() >= (nk - 1) * ldv + chunks * 16);
    assert!(inv.len() >= m && o.len() >= m);
    // Column groups of up to five registers (80 columns).
    let mut c0 = 0;
    while c0 < chunks {
        let n = (chunks - c0).min(5);
        let g = PvGroup {
            p: p.as_ptr(),
            ldp,
            nk,
            v: v.as_ptr().add(c0 * 16),
            ldv,
            o: o.as_ptr(),
            d,
            col0: c0 * 16,
        };
        match n {
            1 => pv_n::<1>(g, m, inv),
            2 => pv_n::<2>(g, m, inv),
            3 => pv_n::<3>(g, m, inv),
            4 => pv_n::<4>(g, m, inv),
            _ => pv_n::<5>(g, m, inv),
        }
        c0 += n;
    }
}

/// One column group of [`pv`]: `v` points at the group's first column, `col0` is that
/// column's index in `o`'s rows.
#[derive(Clone, Copy)]
struct PvGroup {
    p: *const f32,
    ldp: usize,
    nk: usize,
    v: *const f32,
    ldv: usize,
    o: *const *mut f32,
    d: usize,
    col0: usize,
}

#[target_feature(enable = "avx512f")]
unsafe fn pv_n<const NC: usize>(g: PvGroup, m: usize, inv: &[f32]) {
    let mut i = 0;
    while i + R <= m {
        pv_block::<R, NC>(g, i, inv);
        i += R;
    }
    match m - i {
        1 => pv_block::<1, NC>(g, i, inv),
        2 => pv_block::<2, NC>(g, i, inv),
        3 => pv_block::<3, NC>(g, i, inv),
        _ => {}
    }
}

/// Rows `i0..i0 + M` of one column group.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn pv_block<const M: usize, const NC: usize>(g: PvGroup, i0: usize, inv: &[f32]) {
    let mut acc = [[_mm512_setzero_ps(); NC]; M];
    let p = g.p.add(i0 * g.ldp);
    for j in 0..g.nk {
        let mut vv = [_mm512_setzero_ps(); NC];
        for (c, x) in vv.iter_mut().enumerate() {
            *x = _mm512_loadu_ps(g.v.add(j * g.ldv + c * 16));
        }
        for (r, row) in acc.iter_mut().enumerate() {
            let pb = _mm512_set1_ps(*p.add(r * g.ldp + j));
            for (a, x) in row.iter_mut().zip(&vv) {
                *a = _mm512_fmadd_ps(pb, *x, *a);
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        let dst = *g.o.add(i0 + r);
        if dst.is_null() {
            continue;
        }
        let f = _mm512_set1_ps(inv[i0 + r]);
        for (c, a) in row.iter().enumerate() {
            let col = g.col0 + c * 16;
            if col >= g.d {
                break;
            }
            let lanes = super::vmath::lanes(g.d - col);
            _mm512_mask_storeu_ps(dst.add(col), lanes, _mm512_mul_ps(*a, f));
        }
    }
}
