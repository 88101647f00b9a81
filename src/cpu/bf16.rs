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
use crate::backend::Act;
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
    let unpacked;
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
    w: &CpuTensor,
    wb: Bf16Weight<'_>,
    b: Option<&CpuTensor>,
    stride: usize,
    pad: usize,
) -> Result<CpuTensor> {
    let wf = CpuTensor::new(w.shape.clone(), widened(wb));
    let mut xr = super::out_buf(x.data().len());
    round_into(x.data(), &mut xr);
    let xr = CpuTensor::new(x.shape.clone(), xr);
    dense::conv2d(&xr, &wf, b, stride, pad)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Round-to-nearest-even against an f64 reference over the interesting bit patterns
    /// (ties, near-ties, subnormals, the overflow edge, NaN, inf).
    #[test]
    fn rounding_is_nearest_even() {
        let mut seed = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(1);
        println!("rounding_is_nearest_even: seed {seed}");
        let mut next_u32 = || {
            // splitmix64
            seed = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = seed;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            ((z ^ (z >> 31)) >> 32) as u32
        };
        let mut cases: Vec<u32> = vec![
            0,
            0x8000_0000,
            0x0000_8000,
            0x0001_8000,
            0x3f80_8000,
            0x3f81_8000,
            0x3f80_8001,
            0x3f80_7fff,
            0x7f7f_ffff,
            0x7f7f_8000,
            0x7f7f_7fff,
            0xff7f_ffff,
            0x0000_0001,
            0x007f_ffff,
            0x7f80_0000,
            0xff80_0000,
        ];
        cases.extend((0..100_000).map(|_| next_u32()));
        for u in cases {
            let x = f32::from_bits(u);
            let got = round(x);
            if x.is_nan() {
                assert!(got.is_nan(), "{u:#x}");
                continue;
            }
            // The two bf16 neighbours of x and the nearer (even on a tie).
            let lo = f32::from_bits(u & 0xffff_0000);
            let hi_bits = (u & 0xffff_0000).wrapping_add(0x1_0000);
            let hi = f32::from_bits(hi_bits);
            // Past the largest finite value the upper neighbour is infinity, at 2^128 for
            // the purpose of rounding (IEEE 754 overflow).
            let hi64 = if hi.is_infinite() {
                hi.signum() as f64 * 2f64.powi(128)
            } else {
                hi as f64
            };
            let (dl, dh) = ((x as f64 - lo as f64).abs(), (hi64 - x as f64).abs());
            let want = if u & 0xffff == 0 {
                x
            } else if dl < dh || (dl == dh && (u >> 16) & 1 == 0) {
                lo
            } else {
                hi
            };
            assert_eq!(
                got.to_bits(),
                want.to_bits(),
                "{u:#010x}: {got:e} vs {want:e}"
            );
        }
    }

    #[test]
    fn unrepresentable_weights_are_refused() {
        assert!(pack(&[3], &[1.0, -2.5, f32::INFINITY]).is_ok());
        let e = pack(&[2, 2], &[1.0, 0.5, f32::MAX, 0.0])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bf16") && e.contains("element 2") && e.contains("[2, 2]"),
            "{e}"
        );
    }

    use crate::backend::{Backend, ParamRole};
    use crate::cpu::Cpu;

    fn seed(name: &str) -> u64 {
        let s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(1);
        println!("{name}: seed {s}");
        s
    }

    /// Values in [-1, 1) from a splitmix64 stream.
    fn values(seed: &mut u64, n: usize) -> Vec<f32> {
        (0..n)
            .map(|_| {
                *seed = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
                let mut z = *seed;
                z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
                ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// max|got − want| / max|want| (NaN never passes: [`crate::numerics`]).
    fn rel(got: &[f32], want: &[f64]) -> f64 {
        crate::numerics::max_rel_err(got, want)
    }

    /// Stale pooled buffers full of NaN: an op that leaves an output element unwritten fails.
    fn poison_pool(len: usize) {
        for _ in 0..3 {
            super::super::pool_put(vec![f32::NAN; len.max(super::super::POOL_MIN)]);
        }
    }

    /// bf16 `linear` (every epilogue) against an f64 evaluation on the bf16-rounded operands,
    /// at odd sizes and the model's shapes, on the portable path and (where the CPU has it)
    /// the AVX-512 one: the bf16 GEMM with AVX512_BF16, else the f32 GEMM on widened operands;
    /// the weights stay bf16 (never widened into the tensor).
    #[test]
    fn linear_matches_f64_on_rounded_operands() {
        let mut s = seed("bf16 linear");
        let cpu = Cpu::new()
            .with_precision(crate::gpu::Precision::Bf16)
            .unwrap();
        // (m, n, k): odd sizes, Hiera-L stage-1 MLP (fc1, fc2 in one block of rows and in
        // several), a stage-4 projection, one row.
        let shapes = [
            (37, 29, 53),
            (1, 5, 3),
            (3001, 576, 144),
            (2100, 144, 576),
            (65, 1152, 1152),
        ];
        for &(m, n, k) in &shapes {
            for (act, with_res) in [
                (Act::None, false),
                (Act::None, true),
                (Act::Gelu, true),
                (Act::Relu, false),
            ] {
                let x = values(&mut s, m * k);
                let w: Vec<f32> = values(&mut s, n * k).iter().map(|v| v * 0.2).collect();
                let b = values(&mut s, n);
                let r = values(&mut s, m * n);
                let xt = cpu.upload(&[m, k], &x).unwrap();
                let wt = cpu
                    .upload_param(&[n, k], &w, ParamRole::LinearWeight)
                    .unwrap();
                match wt.bf16_weight() {
                    // Where the CPU runs the bf16 GEMM, only its packed pairs are stored.
                    #[cfg(target_arch = "x86_64")]
                    Some(Bf16Weight::Packed(_)) => assert!(sgemm::available_bf16()),
                    Some(_) => assert!(!cfg!(target_arch = "x86_64") || !sgemm::available_bf16()),
                    None => panic!("the weight is not stored in bf16"),
                }
                let bt = cpu.upload(&[n], &b).unwrap();
                let rt = cpu.upload(&[m, n], &r).unwrap();
                let mut want = vec![0f64; m * n];
                for i in 0..m {
                    for j in 0..n {
                        let mut acc = b[j] as f64;
                        for p in 0..k {
                            acc += round(x[i * k + p]) as f64 * round(w[j * k + p]) as f64;
                        }
                        let v = crate::cpu::activation(act, acc as f32) as f64;
                        want[i * n + j] = v + if with_res { r[i * n + j] as f64 } else { 0.0 };
                    }
                }
                for fast in [false, true] {
                    poison_pool(m * n);
                    let y = crate::cpu::dense::linear_with(
                        &xt,
                        &wt,
                        Some(&bt),
                        act,
                        with_res.then_some(&rt),
                        fast,
                    )
                    .unwrap();
                    let e = rel(y.data(), &want);
                    // f32 sums of exact products against f64: a few ulp of the largest value.
                    assert!(
                        e <= 2e-5,
                        "({m},{n},{k}) {act:?} res {with_res} fast {fast}: {e:e}"
                    );
                }
                assert!(!wt.has_plain(), "linear widened the stored weight for good");
            }
        }
    }

    /// bf16 `conv2d` (the patch embedding's 7×7 stride 4, a 3×3, the neck's 1×1) against an
    /// f64 evaluation on rounded operands, on both paths.
    #[test]
    fn conv2d_matches_f64_on_rounded_operands() {
        let mut s = seed("bf16 conv2d");
        let cpu = Cpu::new()
            .with_precision(crate::gpu::Precision::Bf16)
            .unwrap();
        for &(bn, ci, co, h, wd, kk, stride, pad) in &[
            (
                1usize, 3usize, 24usize, 67usize, 61usize, 7usize, 4usize, 3usize,
            ),
            (2, 5, 7, 9, 11, 3, 1, 1),
            (1, 48, 32, 33, 35, 1, 1, 0),
        ] {
            let x = values(&mut s, bn * ci * h * wd);
            let w = values(&mut s, co * ci * kk * kk);
            let b = values(&mut s, co);
            let xt = cpu.upload(&[bn, ci, h, wd], &x).unwrap();
            let wt = cpu
                .upload_param(&[co, ci, kk, kk], &w, ParamRole::ConvWeight)
                .unwrap();
            assert!(wt.bf16_weight().is_some());
            let bt = cpu.upload(&[co], &b).unwrap();
            let oh = (h + 2 * pad - kk) / stride + 1;
            let ow = (wd + 2 * pad - kk) / stride + 1;
            let mut want = vec![0f64; bn * co * oh * ow];
            for n in 0..bn {
                for o in 0..co {
                    for oy in 0..oh {
                        for ox in 0..ow {
                            let mut acc = b[o] as f64;
                            for c in 0..ci {
                                for ky in 0..kk {
                                    for kx in 0..kk {
                                        let iy = (oy * stride + ky) as isize - pad as isize;
                                        let ix = (ox * stride + kx) as isize - pad as isize;
                                        if iy < 0 || ix < 0 || iy >= h as isize || ix >= wd as isize
                                        {
                                            continue;
                                        }
                                        let xv =
                                            x[((n * ci + c) * h + iy as usize) * wd + ix as usize];
                                        let wv = w[((o * ci + c) * kk + ky) * kk + kx];
                                        acc += round(xv) as f64 * round(wv) as f64;
                                    }
                                }
                            }
                            want[((n * co + o) * oh + oy) * ow + ox] = acc;
                        }
                    }
                }
            }
            // The backend's dispatch (the bf16 GEMM with AVX512_BF16), and the f32 convolution
            // on rounded operands that CPUs without it run.
            for portable in [false, true] {
                poison_pool(want.len());
                let y = if portable {
                    let wb = wt.bf16_weight().unwrap();
                    super::conv2d(&xt, &wt, wb, Some(&bt), stride, pad).unwrap()
                } else {
                    cpu.conv2d(&xt, &wt, Some(&bt), stride, pad, None).unwrap()
                };
                assert_eq!(y.shape, vec![bn, co, oh, ow]);
                let e = rel(y.data(), &want);
                assert!(
                    e <= 2e-5,
                    "conv ({ci}->{co}, {kk}x{kk}/{stride}) portable {portable}: {e:e}"
                );
            }
        }
    }

    /// The full-precision upload keeps f32 under bf16; other roles and shapes are never bf16;
    /// an f32 backend never stores bf16.
    #[test]
    fn only_linear_and_conv_weights_are_stored_in_bf16() {
        let bf = Cpu::new()
            .with_precision(crate::gpu::Precision::Bf16)
            .unwrap();
        let f32b = Cpu::new();
        let w = vec![0.1f32; 12];
        let t = bf
            .upload_param(&[3, 4], &w, ParamRole::LinearWeight)
            .unwrap();
        assert!(t.bf16_weight().is_some());
        assert_eq!(t.data()[0], round(0.1));
        for (be, shape, role) in [
            (&bf, &[3usize, 4][..], ParamRole::Other),
            (&bf, &[1, 3, 4][..], ParamRole::LinearWeight),
            (&bf, &[3, 4][..], ParamRole::ConvTransposeWeight),
            (&f32b, &[3, 4][..], ParamRole::LinearWeight),
        ] {
            let t = be.upload_param(shape, &w, role).unwrap();
            assert!(t.bf16_weight().is_none(), "{shape:?} {role:?}");
            assert_eq!(t.data()[0], 0.1);
        }
        let t = bf
            .upload_param_full(&[3, 4], &w, ParamRole::LinearWeight)
            .unwrap();
        assert!(t.bf16_weight().is_none());
        assert!(Cpu::new()
            .with_precision(crate::gpu::Precision::F16)
            .is_err());
    }
}
