//! Multi-head attention per group with f64 logits (dot or cosine scale, RoPE, additive mask).

use gemm::Parallelism;
use rayon::prelude::*;

use super::gemm::{gemm, Mat};
use super::CpuTensor;
use crate::backend::{AttnScale, AttnSpec, Cols, Rope, TensorLike};
use crate::ensure_shape;
use crate::error::Result;

/// Queries per block: bounds the f64 logit block to `Q_BLOCK × Nk`.
const Q_BLOCK: usize = 64;

/// `(group, head, first query, output block)` of one task.
type TaskOut = Result<(usize, usize, usize, Vec<f32>)>;

fn check_cols(what: &str, c: &Cols<'_, CpuTensor>, width: usize) -> Result<(usize, usize, usize)> {
    let s = c.t.shape();
    ensure_shape!(
        s.len() == 3,
        "attention",
        "{what} must be (G, N, C), got {s:?}"
    );
    ensure_shape!(
        c.len == width && c.start + c.len <= s[2],
        "attention",
        "{what} columns {}..{} must be {width} wide and lie inside {s:?}",
        c.start,
        c.start + c.len
    );
    Ok((s[0], s[1], s[2]))
}

/// RoPE tables: `cos[p·half + i]`, `sin[..]` in f32, exactly as documented on [`Rope`].
pub(crate) struct RopeTable {
    pub(crate) half: usize,
    pub(crate) cos: Vec<f32>,
    pub(crate) sin: Vec<f32>,
}

impl RopeTable {
    pub(crate) fn new(r: &Rope, d: usize, n: usize) -> Result<Self> {
        let half = d / 2;
        ensure_shape!(
            r.inv_freq.len() == half,
            "attention",
            "{} RoPE frequencies for head dim {d}",
            r.inv_freq.len()
        );
        let inv = &r.inv_freq;
        let mut cos = vec![0f32; n * half];
        let mut sin = vec![0f32; n * half];
        for p in 0..n {
            let off = if p % 2 == 0 {
                r.offset_even
            } else {
                r.offset_odd
            };
            let t = p as f32 + off;
            for i in 0..half {
                let th = t * inv[i];
                cos[p * half + i] = th.cos();
                sin[p * half + i] = th.sin();
            }
        }
        Ok(RopeTable { half, cos, sin })
    }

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

/// Gathers rows `r0..r1` of one head of `c` into f64 `(rows, d)`, with optional RoPE and L2
/// normalisation (`x / max(‖x‖, 1e-12)`).
#[allow(clippy::too_many_arguments)]
fn gather(
    c: &Cols<'_, CpuTensor>,
    g: usize,
    n: usize,
    r0: usize,
    r1: usize,
    h: usize,
    d: usize,
    rope: Option<&RopeTable>,
    normalize: bool,
) -> Vec<f64> {
    let cw = c.t.shape()[2];
    let data = c.t.data();
    let mut out = vec![0f64; (r1 - r0) * d];
    let mut tmp = vec![0f32; d];
    for (ri, p) in (r0..r1).enumerate() {
        let s = (g * n + p) * cw + c.start + h * d;
        let src = &data[s..s + d];
        let row = &mut out[ri * d..(ri + 1) * d];
        match rope {
            Some(t) => {
                t.apply(p, src, &mut tmp);
                row.iter_mut().zip(&tmp).for_each(|(o, &v)| *o = v as f64);
            }
            None => row.iter_mut().zip(src).for_each(|(o, &v)| *o = v as f64),
        }
        if normalize {
            let norm = row.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
            row.iter_mut().for_each(|v| *v /= norm);
        }
    }
    out
}

pub(super) fn attention(
    q: Cols<'_, CpuTensor>,
    k: Cols<'_, CpuTensor>,
    v: Cols<'_, CpuTensor>,
    spec: &AttnSpec<'_, CpuTensor>,
) -> Result<CpuTensor> {
    let (heads, d) = (spec.heads, spec.head_dim);
    ensure_shape!(
        heads >= 1 && d >= 1,
        "attention",
        "heads ({heads}) and head_dim ({d}) must be ≥ 1"
    );
    let width = heads * d;
    let (g, nq, _) = check_cols("q", &q, width)?;
    let (gk, nk, _) = check_cols("k", &k, width)?;
    let (gv, nv, _) = check_cols("v", &v, width)?;
    ensure_shape!(
        gk == g && gv == g && nv == nk,
        "attention",
        "q {:?}, k {:?}, v {:?}: groups and key counts must agree",
        q.t.shape(),
        k.t.shape(),
        v.t.shape()
    );
    ensure_shape!(nk >= 1 || nq == 0, "attention", "no keys");
    if let Some(m) = spec.mask {
        let s = m.shape();
        ensure_shape!(
            s.len() == 3 && s[0] >= 1 && s[1] == nq && s[2] == nk,
            "attention",
            "mask must be (nW, {nq}, {nk}), got {s:?}"
        );
    }
    let rope = match &spec.rope {
        Some(r) => {
            ensure_shape!(
                d % 2 == 0,
                "attention",
                "RoPE needs an even head_dim, got {d}"
            );
            Some(RopeTable::new(r, d, nq.max(nk))?)
        }
        None => None,
    };
    // Per-head logit multiplier.
    let (scales, cosine): (Vec<f64>, bool) = match spec.scale {
        AttnScale::Dot(s) => (vec![s as f64; heads], false),
        AttnScale::Cosine { logit_scale } => {
            ensure_shape!(
                logit_scale.numel() == heads,
                "attention",
                "logit_scale {:?} must hold one value per head ({heads})",
                logit_scale.shape()
            );
            let max = 100f32.ln();
            (
                logit_scale
                    .data()
                    .iter()
                    .map(|&ls| ls.min(max).exp() as f64)
                    .collect(),
                true,
            )
        }
    };
    let mask = spec.mask.map(|m| (m.shape()[0], m.data()));
    if g == 0 || nq == 0 {
        return Ok(CpuTensor::new(vec![g, nq, width], Vec::new()));
    }
    // Tasks: (group, head, query range); K and V are gathered once per task, queries are
    // processed in blocks of Q_BLOCK so the f64 logit block stays cache-resident.
    let want_tasks = 2 * rayon::current_num_threads();
    let splits = want_tasks
        .div_ceil(g * heads)
        .clamp(1, nq.div_ceil(Q_BLOCK).max(1));
    let per = nq.div_ceil(splits).max(1);
    let tasks: Vec<(usize, usize, usize)> = (0..g)
        .flat_map(|gi| (0..heads).flat_map(move |h| (0..splits).map(move |c| (gi, h, c))))
        .collect();
    let results: Vec<TaskOut> = tasks
        .par_iter()
        .map(|&(gi, h, c)| {
            let (q0, q1) = ((c * per).min(nq), ((c + 1) * per).min(nq));
            let kh = gather(&k, gi, nk, 0, nk, h, d, rope.as_ref(), cosine);
            let vh = gather(&v, gi, nk, 0, nk, h, d, None, false);
            let sc = scales[h];
            let mut out = Vec::with_capacity((q1 - q0) * d);
            let mut s = vec![0f64; Q_BLOCK.min(q1 - q0) * nk];
            let mut o = vec![0f64; Q_BLOCK.min(q1 - q0) * d];
            let mut r0 = q0;
            while r0 < q1 {
                let r1 = (r0 + Q_BLOCK).min(q1);
                let m = r1 - r0;
                let qh = gather(&q, gi, nq, r0, r1, h, d, rope.as_ref(), cosine);
                let s = &mut s[..m * nk];
                gemm(
                    m,
                    nk,
                    d,
                    Mat::rm(&qh, d),
                    Mat::rm_t(&kh, d),
                    s,
                    nk,
                    1.0,
                    false,
                    Parallelism::None,
                )?;
                for (i, row) in s.chunks_mut(nk).enumerate() {
                    if let Some((nw, md)) = mask {
                        let base = ((gi % nw) * nq + r0 + i) * nk;
                        let ma = &md[base..base + nk];
                        for j in 0..nk {
                            row[j] = row[j] * sc + ma[j] as f64;
                        }
                    } else {
                        for x in row.iter_mut() {
                            *x *= sc;
                        }
                    }
                    let mut mx = f64::NEG_INFINITY;
                    for &x in row.iter() {
                        mx = mx.max(x);
                    }
                    let mut sum = 0f64;
                    for x in row.iter_mut() {
                        *x = (*x - mx).exp();
                        sum += *x;
                    }
                    let inv = 1.0 / sum;
                    for x in row.iter_mut() {
                        *x *= inv;
                    }
                }
                let o = &mut o[..m * d];
                gemm(
                    m,
                    d,
                    nk,
                    Mat::rm(s, nk),
                    Mat::rm(&vh, d),
                    o,
                    d,
                    1.0,
                    false,
                    Parallelism::None,
                )?;
                out.extend(o.iter().map(|&x| x as f32));
                r0 = r1;
            }
            Ok((gi, h, q0, out))
        })
        .collect();
    let mut out = vec![0f32; g * nq * width];
    for r in results {
        let (gi, h, r0, o) = r?;
        for (i, row) in o.chunks(d).enumerate() {
            let s = (gi * nq + r0 + i) * width + h * d;
            out[s..s + d].copy_from_slice(row);
        }
    }
    Ok(CpuTensor::new(vec![g, nq, width], out))
}
