//! Scalar helpers of the CPU backend: the f64 softmax row, the activations and erf, row-parallel
//! loops and shape arithmetic.

use rayon::prelude::*;

use crate::backend::Act;

/// Softmax of one row, in f64.
#[inline]
pub(super) fn softmax_row(row: &[f32], dst: &mut [f32]) {
    let mut m = f64::NEG_INFINITY;
    for &v in row {
        m = m.max(v as f64);
    }
    let mut sum = 0f64;
    for &v in row {
        sum += (v as f64 - m).exp();
    }
    let inv = 1.0 / sum;
    for i in 0..row.len() {
        dst[i] = ((row[i] as f64 - m).exp() * inv) as f32;
    }
}

/// Elements per parallel task of the elementwise ops.
pub(super) const CHUNK: usize = 1 << 14;

pub(crate) fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// Runs `f(row_index, row)` over the `row_len`-sized rows of `out` in parallel (no-op when empty).
pub(crate) fn par_rows<F>(out: &mut [f32], row_len: usize, f: F)
where
    F: Fn(usize, &mut [f32]) + Sync + Send,
{
    if row_len == 0 || out.is_empty() {
        return;
    }
    out.par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(i, r)| f(i, r));
}

/// `1 + erf(a)`, evaluated without cancellation for negative `a`. The polynomials are
/// N. Juffa's single-precision erf approximations (≤ 1 ulp in f32), evaluated in f64:
/// `erf(a) = a + a·p(a²)` for `|a| ≤ 0.927734375`, else `sign(a)·(1 − exp(q(|a|)))`; in the
/// negative tail `a < −1.5`, where `exp(q)` loses relative accuracy, libm's `erfc`.
#[inline]
pub(crate) fn one_plus_erf(a: f64) -> f64 {
    if a < -1.5 {
        return libm::erfc(-a);
    }
    let t = a.abs();
    let s = a * a;
    if t > 0.927734375 {
        let mut r = -1.72853470e-5 * t + 3.83197126e-4;
        let u = -3.88396438e-3 * t + 2.42546219e-2;
        r = r * s + u;
        r = r * t - 1.06777877e-1;
        r = r * t - 6.34846687e-1;
        r = r * t - 1.28717512e-1;
        r = r * t - t;
        let e = r.exp(); // erfc(|a|)
        if a > 0.0 {
            2.0 - e
        } else {
            e
        }
    } else {
        let mut r = -5.96761703e-4;
        r = r * s + 4.99119423e-3;
        r = r * s - 2.67681349e-2;
        r = r * s + 1.12819925e-1;
        r = r * s - 3.76125336e-1;
        r = r * s + 1.28379166e-1;
        1.0 + (r * a + a)
    }
}

/// `act` of an f32 value, as the unfused ops compute it (GELU and sigmoid in f64).
pub(crate) fn activation(act: Act, v: f32) -> f32 {
    match act {
        Act::None => v,
        Act::Gelu => gelu(v),
        Act::Relu => relu(v),
        Act::Sigmoid => sigmoid(v as f64) as f32,
    }
}

/// Exact erf GELU, `0.5·x·(1 + erf(x/√2))` (f64 evaluation, ~1 ulp in f32; see
/// [`one_plus_erf`]; unit-tested against a double-precision erf).
#[inline]
pub(crate) fn gelu(x: f32) -> f32 {
    let x = x as f64;
    (0.5 * x * one_plus_erf(x * std::f64::consts::FRAC_1_SQRT_2)) as f32
}

/// `torch.relu`: NaN propagates (`f32::max(NaN, 0)` would return 0).
#[inline]
pub(crate) fn relu(x: f32) -> f32 {
    if x < 0.0 {
        0.0
    } else {
        x
    }
}

pub(crate) fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// `(outer, n, inner)` for splitting `shape` around `axis`.
pub(super) fn split_axis(shape: &[usize], axis: usize) -> (usize, usize, usize) {
    (
        numel(&shape[..axis]),
        shape[axis],
        numel(&shape[axis + 1..]),
    )
}
