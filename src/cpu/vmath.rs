//! AVX-512 f32 math for the CPU backend's fused epilogues and elementwise passes: `exp`, the
//! exact-erf GELU, and LayerNorm rows. Every function here is `unsafe` with
//! `#[target_feature(enable = "avx512f")]`: callers check [`avx512`] first, and CPUs without
//! AVX-512 use the portable f64 paths in `super` (same results to a few f32 ulp).
//!
//! GELU: `gelu(x) = x·Φ(x)` with `Φ(x) = ½·erfc(−x/√2)`, and `erfc(z) = t·exp(−z² + P(t))`,
//! `t = 1/(1 + z/2)` (the Chebyshev-fitted form of Numerical Recipes' `erfcc`, fractional error
//! < 1.2e-7 for every `z ≥ 0`). `Φ(−|x|)` is computed directly (no cancellation in the negative
//! tail) and `Φ(|x|) = 1 − Φ(−|x|)`; `z² = x²/2` is formed exactly as `h + l` with an FMA so the
//! exponent carries no rounding of `x/√2`. The test `gelu_f32_avx512_dense_sweep` measures the
//! error against an f64 `erfc` over `[−10, 10]`.

#![cfg(target_arch = "x86_64")]
#![allow(clippy::excessive_precision)]

use std::arch::x86_64::*;

/// Whether this CPU runs the AVX-512 paths (checked once by the std macro's cache).
#[inline]
pub(crate) fn avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

/// `e^x`, 16 lanes, ~2 ulp for results in the normal range, gradual underflow below
/// `e^−87.3` (to 0 below about −103.9), `+∞` above 88.72; NaN propagates.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn exp_ps(x: __m512) -> __m512 {
    // `max/min(bound, x)` return `x` when it is NaN (the second operand), so NaN survives.
    let x = _mm512_max_ps(_mm512_set1_ps(-104.0), x);
    let x = _mm512_min_ps(_mm512_set1_ps(88.72), x);
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
        _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
    );
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_359_4), x);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.121_944_4e-4), r);
    exp_finish(r, n)
}

/// `e^(hi + lo)` with `|lo|` small (≲ 2): the Cody–Waite reduction subtracts `n·ln2` from `hi`
/// exactly before `lo` is added, so a large `hi` loses no bits to rounding `hi + lo` first.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn exp_hilo(hi: __m512, lo: __m512) -> __m512 {
    // Below −104 the result rounds to 0 anyway; clamping `hi` keeps `r` in range.
    let hi = _mm512_max_ps(_mm512_set1_ps(-104.0), hi);
    let hi = _mm512_min_ps(_mm512_set1_ps(88.72), hi);
    let x = _mm512_add_ps(hi, lo);
    let x = _mm512_max_ps(_mm512_set1_ps(-104.0), x);
    let x = _mm512_min_ps(_mm512_set1_ps(88.72), x);
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
        _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
    );
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_359_4), hi);
    let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.121_944_4e-4), r);
    let r = _mm512_add_ps(r, lo);
    exp_finish(r, n)
}

/// The shared tail of [`exp_ps`] and [`exp_hilo`]: `e^r · 2^n` for the reduced argument
/// `|r| ≤ ln2/2` and the integral `n` (as f32).
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn exp_finish(r: __m512, n: __m512) -> __m512 {
    let mut y = _mm512_set1_ps(1.987_569_1e-4);
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.398_199_9e-3));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(8.333_452e-3));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(4.166_579_6e-2));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(1.666_666_5e-1));
    y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(5.000_000_1e-1));
    let r2 = _mm512_mul_ps(r, r);
    y = _mm512_fmadd_ps(y, r2, _mm512_add_ps(r, _mm512_set1_ps(1.0)));
    // 2^n as two factors so that n down to −150 stays representable (gradual underflow).
    let ni = _mm512_cvtps_epi32(n);
    let n1 = _mm512_srai_epi32::<1>(ni);
    let n2 = _mm512_sub_epi32(ni, n1);
    let bias = _mm512_set1_epi32(127);
    let s1 = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(n1, bias)));
    let s2 = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(n2, bias)));
    _mm512_mul_ps(_mm512_mul_ps(y, s1), s2)
}

/// Exact-erf GELU `0.5·x·(1 + erf(x/√2))`, 16 lanes (see the module docs). `gelu(+∞) = +∞`,
/// `gelu(−∞) = NaN` (as `x·Φ(x)` in f64 gives), NaN propagates.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn gelu_ps(x: __m512) -> __m512 {
    // Φ saturates (to 1 in f32, or to a product that rounds to 0) beyond |x| = 20.
    let xc = _mm512_max_ps(_mm512_set1_ps(-20.0), x);
    let xc = _mm512_min_ps(_mm512_set1_ps(20.0), xc);
    let ax = _mm512_abs_ps(xc);
    let z = _mm512_mul_ps(ax, _mm512_set1_ps(std::f32::consts::FRAC_1_SQRT_2));
    let one = _mm512_set1_ps(1.0);
    // t = 1/den: a 14-bit reciprocal and one Newton step (~1 ulp; a division is ~10× slower).
    let den = _mm512_fmadd_ps(z, _mm512_set1_ps(0.5), one);
    let r0 = _mm512_rcp14_ps(den);
    let t = _mm512_fmadd_ps(r0, _mm512_fnmadd_ps(den, r0, one), r0);
    let mut p = _mm512_set1_ps(0.170_872_77);
    for c in [
        -0.822_152_23f32,
        1.488_515_87,
        -1.135_203_98,
        0.278_868_07,
        -0.186_288_06,
        0.096_784_18,
        0.374_091_96,
        1.000_023_68,
        -1.265_512_23,
    ] {
        p = _mm512_fmadd_ps(p, t, _mm512_set1_ps(c));
    }
    // x² = h + l exactly; −z² = −h/2 − l/2.
    let h = _mm512_mul_ps(ax, ax);
    let l = _mm512_fmsub_ps(ax, ax, h);
    let half = _mm512_set1_ps(0.5);
    let e = exp_hilo(
        _mm512_mul_ps(h, _mm512_set1_ps(-0.5)),
        _mm512_fnmadd_ps(l, half, p),
    );
    // c = Φ(−|x|) = ½·erfc(|x|/√2).
    let c = _mm512_mul_ps(_mm512_mul_ps(t, half), e);
    let neg = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(xc, _mm512_setzero_ps());
    let phi = _mm512_mask_blend_ps(neg, _mm512_sub_ps(one, c), c);
    _mm512_mul_ps(x, phi)
}

/// The GELU of the bf16 products' epilogue (`--precision bf16`, where the value is rounded to
/// bf16 next, a relative error of up to 2⁻⁸): `½x·(1 + erf(x/√2))` with `erf(z)` as the odd
/// rational `z·P(z²)/Q(z²)` on `z` clamped to `[−4, 4]` (degrees 13/8, the fit Eigen uses for
/// f32), the division a 14-bit reciprocal and one Newton step. About 20 operations against
/// [`gelu_ps`]'s 55; absolute error ≤ 3e-7·max(|x|, 1) (the negative tail loses relative
/// accuracy below |gelu| ≈ 1e-3, by cancellation in `1 + erf`). The test
/// `gelu_fast_avx512_dense_sweep` measures it against f64. `gelu(+∞) = +∞`, `gelu(−∞) = NaN`
/// (as [`gelu_ps`]), NaN propagates.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn gelu_fast_ps(x: __m512) -> __m512 {
    let z = _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::FRAC_1_SQRT_2));
    // `max/min(bound, z)` return `z` when it is NaN (the second operand).
    let z = _mm512_max_ps(_mm512_set1_ps(-4.0), z);
    let z = _mm512_min_ps(_mm512_set1_ps(4.0), z);
    let z2 = _mm512_mul_ps(z, z);
    let mut p = _mm512_set1_ps(-2.726_142_3e-10);
    for c in [
        2.770_681_4e-8f32,
        -2.101_024e-6,
        -5.692_506_4e-5,
        -7.349_906_3e-4,
        -2.954_600e-3,
        -1.609_603_3e-2,
    ] {
        p = _mm512_fmadd_ps(p, z2, _mm512_set1_ps(c));
    }
    let p = _mm512_mul_ps(p, z);
    let mut q = _mm512_set1_ps(-1.456_607_2e-5);
    for c in [
        -2.133_740_6e-4f32,
        -1.682_827e-3,
        -7.373_329_2e-3,
        -1.426_474e-2,
    ] {
        q = _mm512_fmadd_ps(q, z2, _mm512_set1_ps(c));
    }
    // Q < 0 everywhere (every coefficient is negative): the reciprocal is finite.
    let one = _mm512_set1_ps(1.0);
    let r0 = _mm512_rcp14_ps(q);
    let r = _mm512_fmadd_ps(r0, _mm512_fnmadd_ps(q, r0, one), r0);
    let erf = _mm512_mul_ps(p, r);
    let h = _mm512_mul_ps(x, _mm512_set1_ps(0.5));
    _mm512_fmadd_ps(h, erf, h)
}

/// `v ← gelu(v)` over a slice (masked tail).
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn gelu_slice(v: &mut [f32]) {
    let mut chunks = v.chunks_exact_mut(16);
    for c in &mut chunks {
        let p = c.as_mut_ptr();
        _mm512_storeu_ps(p, gelu_ps(_mm512_loadu_ps(p)));
    }
    let rest = chunks.into_remainder();
    if !rest.is_empty() {
        let m: __mmask16 = ((1u32 << rest.len()) - 1) as __mmask16;
        let p = rest.as_mut_ptr();
        _mm512_mask_storeu_ps(p, m, gelu_ps(_mm512_maskz_loadu_ps(m, p)));
    }
}

/// `dst = src → gelu` (same lengths).
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn gelu_into(src: &[f32], dst: &mut [f32]) {
    dst.copy_from_slice(src);
    gelu_slice(dst);
}

/// Horizontal sum of 16 lanes, in f64 (the lanes are partial sums).
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn hsum_f64(v: __m512) -> f64 {
    let lo = _mm512_cvtps_pd(_mm512_castps512_ps256(v));
    let hi = _mm512_cvtps_pd(_mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(
        _mm512_castps_pd(v),
    )));
    _mm512_reduce_add_pd(_mm512_add_pd(lo, hi))
}

/// Sum and centred sum of squares of a row in 16 f32 lanes (partial sums combined in f64):
/// the two passes of LayerNorm's statistics. Returns `(mean, biased variance)`.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn row_stats(row: &[f32]) -> (f64, f64) {
    let c = row.len();
    let n16 = c / 16 * 16;
    let tail: __mmask16 = ((1u32 << (c - n16)) - 1) as __mmask16;
    let p = row.as_ptr();
    let mut s = _mm512_setzero_ps();
    let mut i = 0;
    while i < n16 {
        s = _mm512_add_ps(s, _mm512_loadu_ps(p.add(i)));
        i += 16;
    }
    s = _mm512_add_ps(s, _mm512_maskz_loadu_ps(tail, p.add(n16)));
    let mean = hsum_f64(s) / c as f64;
    let mv = _mm512_set1_ps(mean as f32);
    let mut q = _mm512_setzero_ps();
    i = 0;
    while i < n16 {
        let d = _mm512_sub_ps(_mm512_loadu_ps(p.add(i)), mv);
        q = _mm512_fmadd_ps(d, d, q);
        i += 16;
    }
    let d = _mm512_maskz_sub_ps(tail, _mm512_maskz_loadu_ps(tail, p.add(n16)), mv);
    q = _mm512_fmadd_ps(d, d, q);
    // The centre is `mean` rounded to f32; correct the second moment for that offset.
    let off = mean - mean as f32 as f64;
    let var = (hsum_f64(q) / c as f64 - off * off).max(0.0);
    (mean, var)
}

/// `dst[i] = (src[i] − mean)·inv·g[i] + b[i]` (one LayerNorm row, f32 arithmetic).
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn norm_row(
    src: &[f32],
    g: &[f32],
    b: &[f32],
    mean: f32,
    inv: f32,
    dst: &mut [f32],
) {
    let c = src.len();
    debug_assert!(g.len() == c && b.len() == c && dst.len() == c);
    let (mv, iv) = (_mm512_set1_ps(mean), _mm512_set1_ps(inv));
    let mut i = 0;
    while i < c {
        let m: __mmask16 = if c - i >= 16 {
            0xFFFF
        } else {
            ((1u32 << (c - i)) - 1) as __mmask16
        };
        let x = _mm512_maskz_loadu_ps(m, src.as_ptr().add(i));
        let gv = _mm512_maskz_loadu_ps(m, g.as_ptr().add(i));
        let bv = _mm512_maskz_loadu_ps(m, b.as_ptr().add(i));
        let y = _mm512_fmadd_ps(_mm512_mul_ps(_mm512_sub_ps(x, mv), iv), gv, bv);
        _mm512_mask_storeu_ps(dst.as_mut_ptr().add(i), m, y);
        i += 16;
    }
}

/// Lane mask of the first `len.min(16)` lanes.
#[inline]
pub(crate) fn lanes(len: usize) -> __mmask16 {
    if len >= 16 {
        0xFFFF
    } else {
        ((1u32 << len) - 1) as __mmask16
    }
}

/// `row ← row·sc (+ mask)`; returns `(max of the row, whether any value is NaN)`.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn scale_mask_max(row: &mut [f32], sc: f32, mask: Option<&[f32]>) -> (f32, bool) {
    let n = row.len();
    let scv = _mm512_set1_ps(sc);
    let mut mx = _mm512_set1_ps(f32::NEG_INFINITY);
    let mut nan: __mmask16 = 0;
    let p = row.as_mut_ptr();
    let mut i = 0;
    while i < n {
        let m = lanes(n - i);
        let mut v = _mm512_mul_ps(_mm512_maskz_loadu_ps(m, p.add(i)), scv);
        if let Some(ma) = mask {
            debug_assert!(ma.len() >= n);
            v = _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, ma.as_ptr().add(i)));
        }
        nan |= _mm512_mask_cmp_ps_mask::<_CMP_UNORD_Q>(m, v, v);
        mx = _mm512_mask_max_ps(mx, m, mx, v);
        _mm512_mask_storeu_ps(p.add(i), m, v);
        i += 16;
    }
    (_mm512_reduce_max_ps(mx), nan != 0)
}

/// `row ← exp(row − mx)`; returns `Σ row` (16 f32 partial sums combined in f64).
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn exp_sub_sum(row: &mut [f32], mx: f32) -> f32 {
    let n = row.len();
    let mv = _mm512_set1_ps(mx);
    let mut s = _mm512_setzero_ps();
    let p = row.as_mut_ptr();
    let mut i = 0;
    while i < n {
        let m = lanes(n - i);
        let e = exp_ps(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, p.add(i)), mv));
        s = _mm512_mask_add_ps(s, m, s, e);
        _mm512_mask_storeu_ps(p.add(i), m, e);
        i += 16;
    }
    hsum_f64(s) as f32
}

/// `row ← row·f`.
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn scale(row: &mut [f32], f: f32) {
    let n = row.len();
    let fv = _mm512_set1_ps(f);
    let p = row.as_mut_ptr();
    let mut i = 0;
    while i < n {
        let m = lanes(n - i);
        _mm512_mask_storeu_ps(
            p.add(i),
            m,
            _mm512_mul_ps(_mm512_maskz_loadu_ps(m, p.add(i)), fv),
        );
        i += 16;
    }
}
