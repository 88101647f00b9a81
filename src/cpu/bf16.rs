//! bfloat16 operands for the CPU backend's `--precision bf16`.
//!
//! The arithmetic, whatever instructions run it: each operand of a product is rounded to
//! bfloat16 (round to nearest, ties to even: the weights once at load, stored as bf16; the
//! activations as each product reads them), and the products are summed in f32. A product of
//! two bf16 values is exact in f32 (8 + 8 significant bits), so every path computes the same
//! function up to the order of the f32 sums (and `vdpbf16ps`'s flushing of subnormals):
//! * CPUs with AVX512_BF16: the bf16 GEMM of [`super::sgemm`] (`vdpbf16ps`); linear weights
//!   are stored only as its packed pairs, packed once at load; the activations are rounded as
//!   the GEMM packs them;
//! * other CPUs (the portable path): the bf16 weight is widened to f32 for the duration of one
//!   call and the backend's f32 GEMM ([`super::dense::linear_rows`]) runs on the rounded
//!   activations, a few thousand rows at a time, so its transient memory is one weight in f32
//!   plus one block of rows.
//!
//! Resident weights are half their f32 size either way. AMX tiles are not used.
//!
//! Which layers: the linear and convolution layers of the trunk and neck (the model's loader
//! keeps the pair step, fuser and decoder, f32 through
//! [`crate::backend::Backend::upload_param_full`]); norms,
//! softmax, attention, RoPE, the elementwise ops, resampling and the post-processing are f32
//! whatever the precision.

use rayon::prelude::*;

use super::dense::{self, linear_rows, Weight};
#[cfg(target_arch = "x86_64")]
use super::sgemm::{self, Bf16x2, PackedB};
use super::CpuTensor;
use crate::backend::{Act, ConvSpec};
use crate::error::{Error, Result};

/// `x` rounded to bfloat16 (round to nearest, ties to even), as its 16 bits. NaN stays NaN
/// (quiet, sign kept); ±inf stay; finite values above bf16's largest round to ±inf.
#[inline]
pub(crate) fn bits(x: f32) -> u16 {
    let u = x.to_bits();
    if x.is_nan() {
        return ((u >> 16) as u16) | 0x0040;
    }
    let lsb = (u >> 16) & 1;
    (u.wrapping_add(0x7fff + lsb) >> 16) as u16
}

/// The f32 value of bf16 bits `h` (exact).
#[inline]
pub(crate) fn widen(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// `x` rounded to the nearest bf16 value, as an f32.
#[inline]
pub(crate) fn round(x: f32) -> f32 {
    widen(bits(x))
}

/// A weight stored in bf16: its bits (row-major, the tensor's shape), or, for a linear weight
/// on a CPU with AVX512_BF16, the bf16 GEMM's packed pairs (the only copy).
#[derive(Clone, Copy)]
pub(crate) enum Bf16Weight<'a> {
    Bits(&'a [u16]),
    #[cfg(target_arch = "x86_64")]
    Packed(&'a PackedB<Bf16x2>),
}

/// The weight's values widened to f32 (exact), row-major.
pub(crate) fn widened(w: Bf16Weight<'_>) -> Vec<f32> {
    #[cfg_attr(not(target_arch = "x86_64"), allow(unused_variables))]
    let unpacked: Vec<u16>;
    let bits = match w {
        Bf16Weight::Bits(h) => h,
        #[cfg(target_arch = "x86_64")]
        Bf16Weight::Packed(p) => {
            unpacked = p.unpack_weight_bits();
            &unpacked
        }
    };
    let mut out = super::out_buf(bits.len());
    widen_into(bits, &mut out);
    out
}

/// Elements per parallel task of the conversions.
const TASK: usize = 1 << 15;

/// `dst[i] = round(src[i])`.
pub(crate) fn round_into(src: &[f32], dst: &mut [f32]) {
    dst.par_chunks_mut(TASK)
        .zip(src.par_chunks(TASK))
        .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, &s)| *d = round(s)));
}

/// `v[i] = round(v[i])`, on the calling thread (for slices inside a parallel task).
pub(crate) fn round_in_place(v: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if super::vmath::avx512() {
        // SAFETY: the CPU has AVX-512F (checked just above).
        return unsafe { round_in_place_avx512(v) };
    }
    v.iter_mut().for_each(|x| *x = round(*x));
}

/// [`round_in_place`] 16 values at a time: the same bits as [`round`] (nearest, ties to even;
/// NaN quieted with its sign and upper payload kept).
///
/// # Safety
/// The CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn round_in_place_avx512(v: &mut [f32]) {
    use std::arch::x86_64::*;
    let (n, p) = (v.len(), v.as_mut_ptr());
    let hi = _mm512_set1_epi32(0xffff_0000u32 as i32);
    let bias = _mm512_set1_epi32(0x7fff);
    let one = _mm512_set1_epi32(1);
    let quiet = _mm512_set1_epi32(0x0040_0000);
    let mut i = 0;
    while i < n {
        let m = super::vmath::lanes(n - i);
        let x = _mm512_maskz_loadu_ps(m, p.add(i));
        let u = _mm512_castps_si512(x);
        let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(u), one);
        let r = _mm512_and_si512(_mm512_add_epi32(u, _mm512_add_epi32(bias, lsb)), hi);
        let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(x, x);
        let r = _mm512_mask_mov_epi32(r, nan, _mm512_and_si512(_mm512_or_si512(u, quiet), hi));
        _mm512_mask_storeu_ps(p.add(i), m, _mm512_castsi512_ps(r));
        i += 16;
    }
}

/// `dst[i] = widen(src[i])`.
pub(crate) fn widen_into(src: &[u16], dst: &mut [f32]) {
    dst.par_chunks_mut(TASK)
        .zip(src.par_chunks(TASK))
        .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, &s)| *d = widen(s)));
}

/// A parameter rounded to bf16 for storage. A value that is finite in f32 but not after
/// rounding (|x| above bf16's largest finite value, ≈ 3.39e38) is an error naming the element:
/// the bf16 model would compute with an infinity the f32 model does not have.
pub(crate) fn pack(shape: &[usize], data: &[f32]) -> Result<Vec<u16>> {
    let out: Vec<u16> = data.par_iter().map(|&v| bits(v)).collect();
    if let Some(i) = data
        .iter()
        .zip(&out)
        .position(|(&v, &h)| v.is_finite() && !widen(h).is_finite())
    {
        return Err(Error::Weights(format!(
            "a weight of shape {shape:?} cannot be represented in bf16: element {i} = {:e} rounds to infinity (bf16's largest finite value is {:e}; run this model with --precision f32)",
            data[i],
            widen(0x7f7f)
        )));
    }
    Ok(out)
}

/// Rows of activations rounded per block: at most this many floats at a time.
const ROW_BLOCK: usize = 1 << 21;

/// `act(round(x) (m×k) · W_bf16ᵀ + bias) + residual` with f32 accumulation, `W (n×k)` bf16.
/// `fast`: the AVX-512 GEMM where the CPU has it (the tests also run the portable path): with
/// AVX512_BF16 the bf16 GEMM (`vdpbf16ps`, the activations rounded as they are packed, a bits
/// weight packed for the call), else the f32 one on widened operands.
#[allow(clippy::too_many_arguments)]
pub(super) fn linear(
    xd: &[f32],
    (m, n, k): (usize, usize, usize),
    w: Bf16Weight<'_>,
    bias: Option<&[f32]>,
    act: Act,
    residual: Option<&[f32]>,
    fast: bool,
) -> Result<Vec<f32>> {
    #[cfg(target_arch = "x86_64")]
    if fast && sgemm::available_bf16() {
        let own;
        let pb = match w {
            Bf16Weight::Packed(p) => p,
            Bf16Weight::Bits(h) => {
                own = PackedB::pack_weight_bits(h, n, k)?;
                &own
            }
        };
        let mut out = super::out_buf(m * n);
        linear_rows(
            xd,
            (m, n, k),
            Weight::PackedBf16(pb.view()),
            bias,
            act,
            residual,
            &mut out,
        )?;
        return Ok(out);
    }
    let wf = widened(w);
    #[cfg(target_arch = "x86_64")]
    let packed;
    let wt = match () {
        #[cfg(target_arch = "x86_64")]
        () if fast && sgemm::available() => {
            packed = PackedB::pack_weight(&wf, n, k)?;
            Weight::Packed(packed.view())
        }
        () => Weight::Plain(&wf),
    };
    let _ = fast;
    let mut out = super::out_buf(m * n);
    let rows = (ROW_BLOCK / k.max(1)).clamp(1, m.max(1));
    let mut xr = super::out_buf(rows * k);
    for r0 in (0..m).step_by(rows) {
        let r1 = (r0 + rows).min(m);
        let xb = &mut xr[..(r1 - r0) * k];
        round_into(&xd[r0 * k..r1 * k], xb);
        linear_rows(
            xb,
            (r1 - r0, n, k),
            wt,
            bias,
            act,
            residual.map(|r| &r[r0 * n..r1 * n]),
            &mut out[r0 * n..r1 * n],
        )?;
    }
    for v in [xr, wf] {
        if v.capacity() >= super::POOL_MIN {
            super::pool_put(v);
        }
    }
    Ok(out)
}

/// A convolution with a bf16 weight where the CPU has no AVX512_BF16: the input rounded to
/// bf16, the weight widened, then the f32 convolution of [`dense::conv2d`] (f32 accumulation
/// for pointwise convolutions; the portable path sums k×k windows in f64, which is exact for
/// these products).
pub(super) fn conv2d(
    x: &CpuTensor,
    c: &ConvSpec<'_, CpuTensor>,
    wb: Bf16Weight<'_>,
) -> Result<CpuTensor> {
    let wf = CpuTensor::new(c.w.shape.clone(), widened(wb));
    let mut xr = super::out_buf(x.data().len());
    round_into(x.data(), &mut xr);
    let xr = CpuTensor::new(x.shape.clone(), xr);
    dense::conv2d(&xr, &ConvSpec { w: &wf, ..*c })
}
