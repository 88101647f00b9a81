//! `shaders/attention.wgsl`: flash-style multi-head attention over groups (windows), with
//! cosine/dot logits, 1-D RoPE and additive window masks. One pipeline per head dim. Groups are
//! split when q/k/v/out exceed the binding limit.

use super::{bytes_of, chunks, key_with, params, range, whole, Kernel};
use crate::backend::{AttnScale, AttnSpec, Cols, Rope, TensorLike, WinGrid, WindowAttn};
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
    // win 0: grouped `(G, N, C)` operands; 1: un-partitioned grids (window arithmetic in the
    // loads and the store), padded tokens zero; 2: the same, padded tokens read the pad row.
    win: u32,
    // First group of this dispatch inside the bound ranges (window mode).
    g_base: u32,
    shift: u32,
    nwh: u32,
    nww: u32,
    qh: u32,
    qw: u32,
    qws: u32,
    kh: u32,
    kw: u32,
    kws: u32,
    // 1: q tokens are the 2×2 max-pool of the (2·qh, 2·qw) grid the q binding holds.
    qpool: u32,
} }

const ATTENTION: Kernel = Kernel::new(
    Shader::Attention,
    "attention",
    &[true, true, true, true, true, true, false, true],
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

/// What every dispatch of one attention problem shares: pipeline, logit/RoPE/mask setup.
struct Setup {
    kk: crate::gpu::PipelineKey,
    rope_t: Option<GpuTensor>,
    cosine: u32,
    scale: f32,
    nw: usize,
}

fn setup(gpu: &Gpu, spec: &AttnSpec<'_, GpuTensor>, nq: usize, nk: usize) -> Result<Setup> {
    let dh = spec.head_dim;
    ensure_shape!(
        dh <= MAX_HEAD_DIM,
        "attention",
        "head dim {dh} above {MAX_HEAD_DIM}"
    );
    let nw = spec.mask.map_or(0, |m| m.shape()[0]);
    let (cosine, scale) = match spec.scale {
        AttnScale::Dot(s) => (0u32, s),
        AttnScale::Cosine { .. } => (1u32, 1.0),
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
    let tk = keys_per_tile(dh);
    let kk = key_with(
        &ATTENTION,
        vec![
            ("DH4", (dh.div_ceil(4) as u32).into()),
            ("TK", (tk as u32).into()),
        ],
    );
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    if nq.div_ceil(64) > maxd || spec.heads > maxd {
        return Err(Error::Device(format!(
            "attention grid for {nq} queries × {} heads exceeds the dispatch limit",
            spec.heads
        )));
    }
    Ok(Setup {
        kk,
        rope_t,
        cosine,
        scale,
        nw,
    })
}

/// The parameter block of a grouped (`win = 0`) dispatch; window launches fill the rest.
#[allow(clippy::too_many_arguments)]
fn base_params(
    st: &Setup,
    spec: &AttnSpec<'_, GpuTensor>,
    q: &Cols<'_, GpuTensor>,
    k: &Cols<'_, GpuTensor>,
    v: &Cols<'_, GpuTensor>,
    (nq, nk): (usize, usize),
    rs: [usize; 3],
    g_off: usize,
) -> Params {
    Params {
        nq: nq as u32,
        nk: nk as u32,
        heads: spec.heads as u32,
        nw: st.nw as u32,
        q_rs: rs[0] as u32,
        q_off: q.start as u32,
        k_rs: rs[1] as u32,
        k_off: k.start as u32,
        v_rs: rs[2] as u32,
        v_off: v.start as u32,
        o_rs: (spec.heads * spec.head_dim) as u32,
        g_off: g_off as u32,
        cosine: st.cosine,
        rope: st.rope_t.is_some() as u32,
        scale: st.scale,
        dh: spec.head_dim as u32,
        win: 0,
        g_base: 0,
        shift: 0,
        nwh: 0,
        nww: 0,
        qh: 0,
        qw: 0,
        qws: 0,
        kh: 0,
        kw: 0,
        kws: 0,
        qpool: 0,
    }
}

/// Binds the problem's eight buffers: q, k, v ranges, logit scale, mask, RoPE table, output
/// range, pad row.
#[allow(clippy::too_many_arguments)]
fn dispatch(
    gpu: &Gpu,
    st: &Setup,
    spec: &AttnSpec<'_, GpuTensor>,
    qkv: [(&GpuTensor, usize, usize); 3],
    y: (&GpuTensor, usize, usize),
    pad: Option<&GpuTensor>,
    p: &Params,
    groups: usize,
) -> Result<()> {
    let dummy = gpu.dummy()?;
    let ls = match spec.scale {
        AttnScale::Cosine { logit_scale } => logit_scale,
        AttnScale::Dot(_) => &dummy,
    };
    gpu.dispatch(
        &st.kk,
        &[
            range(qkv[0].0, qkv[0].1, qkv[0].2, true),
            range(qkv[1].0, qkv[1].1, qkv[1].2, true),
            range(qkv[2].0, qkv[2].1, qkv[2].2, true),
            whole(ls, true),
            whole(spec.mask.unwrap_or(&dummy), true),
            whole(st.rope_t.as_ref().unwrap_or(&dummy), true),
            range(y.0, y.1, y.2, false),
            whole(pad.unwrap_or(&dummy), true),
        ],
        bytes_of(p),
        [
            (p.nq as usize).div_ceil(64) as u32,
            spec.heads as u32,
            groups as u32,
        ],
    )
}

pub fn attention(
    gpu: &Gpu,
    q: Cols<'_, GpuTensor>,
    k: Cols<'_, GpuTensor>,
    v: Cols<'_, GpuTensor>,
    spec: &AttnSpec<'_, GpuTensor>,
) -> Result<GpuTensor> {
    crate::shape::attention_of(&q, &k, &v, spec)?;
    let width = spec.heads * spec.head_dim;
    let (g, nq, qrs) = (q.t.shape()[0], q.t.shape()[1], q.t.shape()[2]);
    let (nk, krs, vrs) = (k.t.shape()[1], k.t.shape()[2], v.t.shape()[2]);
    let st = setup(gpu, spec, nq, nk)?;
    let y = gpu.empty(&[g, nq, width])?;
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    let per = [nq * qrs, nk * krs, nk * vrs, nq * width];
    for (s, len) in chunks(gpu, g, &per, "attention")? {
        for (s2, len2) in split(s, len, maxd) {
            let p = base_params(&st, spec, &q, &k, &v, (nq, nk), [qrs, krs, vrs], s2);
            let r = |i: usize| (s2 * per[i], len2 * per[i]);
            dispatch(
                gpu,
                &st,
                spec,
                [
                    (q.t, r(0).0, r(0).1),
                    (k.t, r(1).0, r(1).1),
                    (v.t, r(2).0, r(2).1),
                ],
                (&y, r(3).0, r(3).1),
                None,
                &p,
                len2,
            )?;
        }
    }
    Ok(y)
}

/// Windowed attention on un-partitioned grids: the kernel maps (window, token) to a grid row
/// (roll, padding) in its loads and its store, so no partition / reassembly copies run. Chunks
/// whole batch items under the binding limit, or bands of window rows when one item is larger
/// (no roll, no bottom padding; otherwise a clear error, as `window_partition` gives).
pub fn window_attention(
    gpu: &Gpu,
    q: Cols<'_, GpuTensor>,
    k: Cols<'_, GpuTensor>,
    v: Cols<'_, GpuTensor>,
    spec: &AttnSpec<'_, GpuTensor>,
    win: &WindowAttn<'_, GpuTensor>,
) -> Result<GpuTensor> {
    let osh = crate::shape::window_attention_of(&q, &k, &v, spec, win)?;
    let (qg, kg, b) = (win.q, win.kv, win.batch);
    // The kernel divides token indices by the window in f32 (exact below 256).
    ensure_shape!(
        qg.ws < 256 && kg.ws < 256,
        "window_attention",
        "windows of {} / {} tokens a side: the kernel supports up to 255",
        qg.ws,
        kg.ws
    );
    let (nwh, nww) = (qg.h.div_ceil(qg.ws), qg.w.div_ceil(qg.ws));
    let nwin = nwh * nww;
    let (nq, nk) = (qg.ws * qg.ws, kg.ws * kg.ws);
    let last = |c: &Cols<'_, GpuTensor>| c.t.shape()[c.t.shape().len() - 1];
    let (qrs, krs, vrs) = (last(&q), last(&k), last(&v));
    let width = spec.heads * spec.head_dim;
    let qn = if win.q_pool { 4 } else { 1 } * qg.h * qg.w;
    let kn = kg.h * kg.w;
    let per = [qn * qrs, kn * krs, kn * vrs, qg.h * qg.w * width];
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    let pieces = match chunks(gpu, b, &per, "window_attention") {
        Ok(p) => p,
        Err(e) => {
            // One batch item's grid exceeds a binding. Without roll and with whole window rows
            // (padding only at the right), every band of window rows is an item of its own:
            // the same windows in the same order, so the mask index is unchanged.
            if win.shift != 0 || qg.h % qg.ws != 0 || kg.h % kg.ws != 0 || nwh == 1 {
                return Err(e);
            }
            let bands = WindowAttn {
                batch: b * nwh,
                q: WinGrid { h: qg.ws, ..qg },
                kv: WinGrid { h: kg.ws, ..kg },
                shift: 0,
                q_pool: win.q_pool,
                pad: win.pad,
            };
            let y = window_attention(gpu, q, k, v, spec, &bands)?;
            return Ok(y.with_shape(osh));
        }
    };
    let st = setup(gpu, spec, nq, nk)?;
    let y = gpu.empty(&osh)?;
    for (s, len) in pieces {
        let mut p = base_params(&st, spec, &q, &k, &v, (nq, nk), [qrs, krs, vrs], s * nwin);
        p.win = if win.pad.is_some() { 2 } else { 1 };
        p.shift = win.shift as u32;
        (p.nwh, p.nww) = (nwh as u32, nww as u32);
        (p.qh, p.qw, p.qws) = (qg.h as u32, qg.w as u32, qg.ws as u32);
        (p.kh, p.kw, p.kws) = (kg.h as u32, kg.w as u32, kg.ws as u32);
        p.qpool = win.q_pool as u32;
        let r = |i: usize| (s * per[i], len * per[i]);
        // The z dimension covers whole windows; pieces of the chunk step `g_base`.
        for (g0, gl) in split(0, len * nwin, maxd) {
            p.g_base = g0 as u32;
            dispatch(
                gpu,
                &st,
                spec,
                [
                    (q.t, r(0).0, r(0).1),
                    (k.t, r(1).0, r(1).1),
                    (v.t, r(2).0, r(2).1),
                ],
                (&y, r(3).0, r(3).1),
                win.pad,
                &p,
                gl,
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
