//! `shaders/attention.wgsl`: flash-style multi-head attention over groups (windows), with
//! cosine/dot logits, 1-D RoPE and additive window masks. One pipeline per head dim. Groups are
//! split when q/k/v/out exceed the binding limit.

use super::{bytes_of, chunks, range, whole};
use crate::backend::{AttnScale, AttnSpec, Cols, Rope, TensorLike};
use crate::ensure_shape;
use crate::error::{Error, Result};
use crate::gpu::{Gpu, GpuTensor};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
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
}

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
/// ([`crate::cpu::attention::RopeTable`]) laid out for the kernel.
pub fn rope_table(n: usize, dh: usize, r: &Rope) -> Result<Vec<f32>> {
    let rt = crate::cpu::attention::RopeTable::new(r, dh, n)?;
    let half = rt.half;
    let mut t = vec![0f32; n * dh];
    for p in 0..n {
        t[p * dh..p * dh + half].copy_from_slice(&rt.cos[p * half..(p + 1) * half]);
        t[p * dh + half..(p + 1) * dh].copy_from_slice(&rt.sin[p * half..(p + 1) * half]);
    }
    Ok(t)
}

fn view_dims(c: &Cols<'_, GpuTensor>, what: &str) -> Result<(usize, usize, usize)> {
    let s = c.t.shape();
    ensure_shape!(
        s.len() == 3,
        "attention",
        "{what} must be (G, N, C), got {:?}",
        s
    );
    ensure_shape!(
        c.start + c.len <= s[2],
        "attention",
        "{what} columns {}..{} outside {:?}",
        c.start,
        c.start + c.len,
        s
    );
    Ok((s[0], s[1], s[2]))
}

pub fn attention(
    gpu: &Gpu,
    q: Cols<'_, GpuTensor>,
    k: Cols<'_, GpuTensor>,
    v: Cols<'_, GpuTensor>,
    spec: &AttnSpec<'_, GpuTensor>,
) -> Result<GpuTensor> {
    let (h, dh) = (spec.heads, spec.head_dim);
    let width = h * dh;
    ensure_shape!(h > 0 && dh > 0, "attention", "heads {h}, head dim {dh}");
    ensure_shape!(
        dh <= MAX_HEAD_DIM,
        "attention",
        "head dim {dh} above {MAX_HEAD_DIM}"
    );
    ensure_shape!(
        q.len == width && k.len == width && v.len == width,
        "attention",
        "q/k/v widths {}/{}/{} ≠ heads·head_dim = {width}",
        q.len,
        k.len,
        v.len
    );
    let (g, nq, qrs) = view_dims(&q, "q")?;
    let (gk, nk, krs) = view_dims(&k, "k")?;
    let (gv, nv, vrs) = view_dims(&v, "v")?;
    ensure_shape!(
        gk == g && gv == g && nv == nk,
        "attention",
        "groups/keys differ: q {:?}, k {:?}, v {:?}",
        q.t.shape(),
        k.t.shape(),
        v.t.shape()
    );
    ensure_shape!(nk > 0, "attention", "no keys");
    let mut nw = 0;
    if let Some(m) = spec.mask {
        let ms = m.shape();
        ensure_shape!(
            ms.len() == 3 && ms[1] == nq && ms[2] == nk && ms[0] > 0,
            "attention",
            "mask {:?} is not (nW, {nq}, {nk})",
            ms
        );
        nw = ms[0];
    }
    let (cosine, scale, ls) = match spec.scale {
        AttnScale::Dot(s) => (0u32, s, None),
        AttnScale::Cosine { logit_scale } => {
            ensure_shape!(
                logit_scale.numel() == h,
                "attention",
                "logit_scale {:?} for {h} heads",
                logit_scale.shape()
            );
            (1u32, 1.0, Some(logit_scale))
        }
    };
    let rope_t = match &spec.rope {
        Some(r) => {
            ensure_shape!(
                dh % 2 == 0,
                "attention",
                "RoPE needs an even head dim, got {dh}"
            );
            let freqs: Vec<String> = r
                .inv_freq
                .iter()
                .map(|f| format!("{:x}", f.to_bits()))
                .collect();
            let table = rope_table(nq.max(nk), dh, r)?;
            Some(gpu.cached(
                &format!(
                    "rope:{}:{dh}:{}:{}:{}",
                    nq.max(nk),
                    freqs.join(","),
                    r.offset_even,
                    r.offset_odd
                ),
                || (vec![nq.max(nk), dh], table),
            )?)
        }
        None => None,
    };
    let y = gpu.empty(&[g, nq, width])?;
    let tk = keys_per_tile(dh);
    let kk = crate::gpu::PipelineKey {
        shader: "attention",
        entry: "attention",
        defines: vec![("DH4", dh.div_ceil(4) as u32), ("TK", tk as u32)],
        overrides: vec![],
        read_only: vec![true, true, true, true, true, true, false],
    };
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
