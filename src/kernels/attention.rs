//! `shaders/attention.wgsl`: flash-style multi-head attention over groups (windows), with
//! cosine/dot logits, 1-D RoPE and additive window masks. One pipeline per head dim. Groups are
//! split when q/k/v/out exceed the binding limit.

use super::{bytes_of, chunks, key_with, params, range, whole, Kernel};
use crate::backend::{AttnScale, AttnSpec, Cols, Rope, TensorLike};
use crate::ensure_shape;
use crate::error::{Error, Result};
use crate::gpu::roofline::{read_params, Work};
use crate::gpu::{Gpu, GpuTensor, Shader};

params! { Params {
    nq: u32,
    nk: u32,
    heads: u32,
    nw: u32,
    q_rs: u32,
    q_off: u32,
    k_rs: u32,
    k_off: u32,
    v_rs: u32,
    v_off: u32,
    o_rs: u32,
    g_off: u32,
    cosine: u32,
    rope: u32,
    scale: f32,
    dh: u32,
} }

const ATTENTION: Kernel = Kernel::new(
    Shader::Attention,
    "attention",
    &[true, true, true, true, true, true, false],
    Params::LAYOUT,
);
pub(crate) const KERNELS: [Kernel; 1] = [ATTENTION];

/// Largest head dim a pipeline is built for.
pub const MAX_HEAD_DIM: usize = 256;

/// Keys per workgroup-memory tile for a head dim: K and V tiles stay ≤ 16 KiB.
pub fn keys_per_tile(dh: usize) -> usize {
    let dhp = dh.div_ceil(4) * 4;
    let mut t = 64;
    while t > 4 && t * dhp * 8 > 16 * 1024 {
        t /= 2;
    }
    t
}

/// The RoPE table `(n, dh)`: `[cos θ | sin θ]` per position, the CPU reference's table
/// ([`crate::rope::RopeTable`]) laid out for the kernel.
pub fn rope_table(n: usize, dh: usize, r: &Rope) -> Vec<f32> {
    let rt = crate::rope::RopeTable::new(r, dh, n);
    let half = rt.half;
    let mut t = vec![0f32; n * dh];
    for p in 0..n {
        t[p * dh..p * dh + half].copy_from_slice(&rt.cos[p * half..(p + 1) * half]);
        t[p * dh + half..(p + 1) * dh].copy_from_slice(&rt.sin[p * half..(p + 1) * half]);
    }
    t
}

pub fn attention(
    gpu: &Gpu,
    q: Cols<'_, GpuTensor>,
    k: Cols<'_, GpuTensor>,
    v: Cols<'_, GpuTensor>,
    spec: &AttnSpec<'_, GpuTensor>,
) -> Result<GpuTensor> {
    crate::shape::attention_of(&q, &k, &v, spec)?;
    let (h, dh) = (spec.heads, spec.head_dim);
    let width = h * dh;
    ensure_shape!(
        dh <= MAX_HEAD_DIM,
        "attention",
        "head dim {dh} above {MAX_HEAD_DIM}"
    );
    let (g, nq, qrs) = (q.t.shape()[0], q.t.shape()[1], q.t.shape()[2]);
    let (nk, krs, vrs) = (k.t.shape()[1], k.t.shape()[2], v.t.shape()[2]);
    let nw = spec.mask.map_or(0, |m| m.shape()[0]);
    let (cosine, scale, ls) = match spec.scale {
        AttnScale::Dot(s) => (0u32, s, None),
        AttnScale::Cosine { logit_scale } => (1u32, 1.0, Some(logit_scale)),
    };
    let rope_t = match &spec.rope {
        Some(r) => Some(gpu.cached(
            &format!(
                "rope:{}:{dh}:{}:{}:{}",
                nq.max(nk),
                r.inv_freq
                    .iter()
                    .map(|f| format!("{:x}", f.to_bits()))
                    .collect::<Vec<_>>()
                    .join(","),
                r.offset_even,
                r.offset_odd
            ),
            || (vec![nq.max(nk), dh], rope_table(nq.max(nk), dh, r)),
        )?),
        None => None,
    };
    let y = gpu.empty(&[g, nq, width])?;
    let tk = keys_per_tile(dh);
    let kk = key_with(
        &ATTENTION,
        vec![
            ("DH4", (dh.div_ceil(4) as u32).into()),
            ("TK", (tk as u32).into()),
        ],
    );
    let dummy = gpu.dummy()?;
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    if nq.div_ceil(64) > maxd || h > maxd {
        return Err(Error::Device(format!(
            "attention grid for {nq} queries × {h} heads exceeds the dispatch limit"
        )));
    }
    let per = [nq * qrs, nk * krs, nk * vrs, nq * width];
    for (s, len) in chunks(gpu, g, &per, "attention")? {
        for (s2, len2) in split(s, len, maxd) {
            let p = Params {
                nq: nq as u32,
                nk: nk as u32,
                heads: h as u32,
                nw: nw as u32,
                q_rs: qrs as u32,
                q_off: q.start as u32,
                k_rs: krs as u32,
                k_off: k.start as u32,
                v_rs: vrs as u32,
                v_off: v.start as u32,
                o_rs: width as u32,
                g_off: s2 as u32,
                cosine,
                rope: rope_t.is_some() as u32,
                scale,
                dh: dh as u32,
            };
            gpu.dispatch(
                &kk,
                &[
                    range(q.t, s2 * per[0], len2 * per[0], true),
                    range(k.t, s2 * per[1], len2 * per[1], true),
                    range(v.t, s2 * per[2], len2 * per[2], true),
                    whole(ls.unwrap_or(&dummy), true),
                    whole(spec.mask.unwrap_or(&dummy), true),
                    whole(rope_t.as_ref().unwrap_or(&dummy), true),
                    range(&y, s2 * per[3], len2 * per[3], false),
                ],
                bytes_of(&p),
                [nq.div_ceil(64) as u32, h as u32, len2 as u32],
            )?;
        }
    }
    Ok(y)
}

/// Splits `[s, s+len)` into pieces of at most `max` (the z-dimension dispatch limit).
fn split(s: usize, len: usize, max: usize) -> Vec<(usize, usize)> {
    let mut v = Vec::new();
    let mut o = s;
    while o < s + len {
        let n = max.min(s + len - o);
        v.push((o, n));
        o += n;
    }
    v
}

/// FLOPs of an attention dispatch: Q·Kᵀ and P·V, 4·nq·nk·dh per head and group (the grid's z
/// is the group count); bytes are the bound ranges (q/k/v of a packed tensor count once).
pub(crate) fn cost(_entry: &str, imm: &[u8], groups: [u32; 3]) -> Work {
    let Some(p) = read_params::<Params>(imm) else {
        return Work::default();
    };
    Work::flops(4.0 * groups[2] as f64 * p.heads as f64 * p.nq as f64 * p.nk as f64 * p.dh as f64)
}
