//! Unit tests of the CPU reference ops against small hand-computed values and naive loops.
#![allow(clippy::excessive_precision)]

use super::*;
use crate::backend::{AttnScale, Cols, Rope};
use crate::numerics::{rel_err, Norm};
use crate::Error;

mod attention;
mod bf16;
mod conv;
mod elementwise;
mod gemm;
mod masks;
mod mlp;
mod resample;
mod window;

pub(super) fn t(shape: &[usize], data: Vec<f32>) -> CpuTensor {
    CpuTensor::from_vec(shape, data).unwrap()
}

pub(super) fn close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len(), "length mismatch");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "element {i}: {x} vs {y}\n got {a:?}\nwant {b:?}"
        );
    }
}

/// Deterministic pseudo-random values in [-1, 1).
pub(super) fn rnd(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

pub(super) fn is_shape_err<T: std::fmt::Debug>(r: Result<T>) {
    match r {
        Err(Error::Shape { .. }) => {}
        other => panic!("expected a shape error, got {other:?}"),
    }
}

/// A fresh seed per run, printed; `SAMATCHER_SEED=<seed>` replays a failure.
pub(super) fn fresh_seed(name: &str) -> u64 {
    let s = crate::numerics::fresh_seed();
    println!("{name}: seed {s}");
    s
}

/// `act(alpha·a·b + bias + init) + res` in f64 (the AVX-512 GEMM's contract), and per element
/// the magnitude its rounding error scales with: `|alpha·a·b + bias + init| + |act(·)| + |res|`.
/// (A relative error against the result alone is unbounded where `act(·)` and `res` cancel:
/// a 1×1 GELU plus residual once came out 1e-3 "wrong" for an absolute error of 1e-9.)
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
pub(super) fn naive_epilogue(
    a: &[f32],
    b: &[f32],
    (m, n, k): (usize, usize, usize),
    alpha: f32,
    bias: &super::sgemm::Bias<'_>,
    act: Act,
    init: Option<&[f32]>,
    res: Option<&[f32]>,
    ldc: usize,
) -> (Vec<f64>, Vec<f64>) {
    use super::sgemm::Bias;
    let mut out = vec![0f64; m * n];
    let mut mag = vec![0f64; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0f64;
            for p in 0..k {
                s += a[i * k + p] as f64 * b[p * n + j] as f64;
            }
            s *= alpha as f64;
            s += match bias {
                Bias::None => 0.0,
                Bias::Col(v) => v[j] as f64,
                Bias::Row(v) => v[i] as f64,
            };
            if let Some(c) = init {
                s += c[i * ldc + j] as f64;
            }
            let pre = s.abs();
            s = match act {
                Act::None => s,
                Act::Relu => s.max(0.0),
                Act::Gelu => 0.5 * s * libm::erfc(-s * std::f64::consts::FRAC_1_SQRT_2),
                Act::Sigmoid => 1.0 / (1.0 + (-s).exp()),
            };
            let mut m_ij = pre + s.abs();
            if let Some(r) = res {
                s += r[i * n + j] as f64;
                m_ij += (r[i * n + j] as f64).abs();
            }
            out[i * n + j] = s;
            mag[i * n + j] = m_ij;
        }
    }
    (out, mag)
}

/// `‖got − want‖₂ / ‖mag‖₂` over an `m × n` block of `got` with row stride `ldc` (`want`, `mag`
/// from [`naive_epilogue`]); NaN or infinity in `got` gives infinity (never passes).
#[cfg(target_arch = "x86_64")]
pub(super) fn block_rel_err(
    got: &[f32],
    ldc: usize,
    (want, mag): &(Vec<f64>, Vec<f64>),
    m: usize,
    n: usize,
) -> f64 {
    let (mut num, mut den) = (0f64, 0f64);
    for i in 0..m {
        for j in 0..n {
            let g = got[i * ldc + j] as f64;
            if !g.is_finite() {
                return f64::INFINITY;
            }
            num += (g - want[i * n + j]).powi(2);
            den += mag[i * n + j].powi(2);
        }
    }
    if den == 0.0 {
        if num == 0.0 {
            0.0
        } else {
            f64::INFINITY
        }
    } else {
        (num / den).sqrt()
    }
}
