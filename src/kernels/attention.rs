//! `shaders/attention*.wgsl`: flash-style multi-head attention over groups (windows), with
//! cosine/dot logits, 1-D RoPE and additive window masks, in four variants sharing one
//! parameter block and one copy of the address code (`attn_common`): the scalar kernel (one
//! query per invocation), the subgroup kernel (one 8-lane subgroup per workgroup, operands
//! shared by broadcast; CPU adapters), and the flash-attention-2 tile kernel (`attn_tile`)
//! with register-tiled f32 products (SIMT; GPUs) or cooperative-matrix products (f16 operands,
//! f32 accumulation; GPUs in f16 precision). One pipeline per head dim and tile shape. Groups
//! are split when q/k/v/out exceed the binding limit.

use super::{bytes_of, chunks, key_with, params, range, whole, Binding, Kernel};
use crate::backend::{AttnScale, AttnSpec, Cols, Qkv, Rope, TensorLike, WinGrid, WindowAttn};
use crate::ensure_shape;
use crate::error::{Error, Result};
use crate::gpu::device::{AttnChoice, DeviceKind};
use crate::gpu::roofline::{read_params, Work};
use crate::gpu::{Gpu, GpuTensor, Precision, Shader};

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
    // Groups in this dispatch (the tile kernels pack several small ones per workgroup).
    ng: u32,
} }

/// Every attention kernel's bindings (`attn_common.wgsl`): q, k, v, logit scale, mask, RoPE
/// table read, output written, pad row read.
const fn attn_kernel(shader: Shader, entry: &'static str) -> Kernel {
    const BINDINGS: &[Binding] = &[
        Binding::read("Q"),
        Binding::read("K"),
        Binding::read("V"),
        Binding::read("LS"),
        Binding::read("MASK"),
        Binding::read("ROPE"),
        Binding::write("O"),
        Binding::read("PAD"),
    ];
    Kernel::new(shader, entry, BINDINGS, Params::LAYOUT)
}
const ATTENTION: Kernel = attn_kernel(Shader::Attention, "attention");
const ATTENTION_SIMT: Kernel = attn_kernel(Shader::AttentionSimt, "attention_simt");
const ATTENTION_COOP: Kernel = attn_kernel(Shader::AttentionCoop, "attention_coop");
const ATTENTION_SG: Kernel = attn_kernel(Shader::AttentionSg, "attention_sg8");
pub(crate) const KERNELS: [Kernel; 4] = [ATTENTION, ATTENTION_SG, ATTENTION_SIMT, ATTENTION_COOP];

/// Which attention kernel serves a problem on this adapter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// One query per invocation, 64 per workgroup (`attention.wgsl`).
    Scalar,
    /// One 8-lane subgroup per workgroup, `8·rpl` query rows, keys in tiles of 32
    /// (`attention_sg8.wgsl`).
    Subgroup { rpl: u32 },
    /// Tile kernel, f32 register-tiled products: `bq` query rows, `tk` keys per tile.
    Simt { bq: u32, tk: u32 },
    /// Tile kernel, `cm`×`cm` cooperative matrices (f16 operands, f32 accumulation), `nsg`
    /// subgroups of `sg` lanes (`bq` = `nsg`·`cm` query rows), `tk` keys per tile.
    Coop { cm: u32, sg: u32, nsg: u32, tk: u32 },
}

impl Variant {
    /// The `SAMATCHER_ATTN` name of this variant.
    pub fn choice(self) -> AttnChoice {
        match self {
            Variant::Scalar => AttnChoice::Scalar,
            Variant::Subgroup { .. } => AttnChoice::Subgroup,
            Variant::Simt { .. } => AttnChoice::Simt,
            Variant::Coop { .. } => AttnChoice::Coop,
        }
    }

    /// Query rows per workgroup.
    pub fn rows(self) -> usize {
        match self {
            Variant::Scalar => 64,
            Variant::Subgroup { rpl } => 8 * rpl as usize,
            Variant::Simt { bq, .. } => bq as usize,
            Variant::Coop { cm, nsg, .. } => (cm * nsg) as usize,
        }
    }
}

/// Groups of at most this many keys are packed several per tile-kernel workgroup (the
/// shaders' `PACK_KEYS`, set from here): small windows fill the query tile, while packing
/// groups with long key streams would multiply the keys each workgroup reads.
pub const PACK_KEYS: usize = 256;

/// Groups per workgroup of variant `v` for `nq` queries and `nk` keys per group (as
/// `packed()` in `attn_tile.wgsl` computes it): ⌊rows / nq⌋ for small groups, else 1.
pub fn packed(v: Variant, nq: usize, nk: usize) -> usize {
    let rows = v.rows();
    if matches!(v, Variant::Scalar | Variant::Subgroup { .. }) || nq >= rows || nk > PACK_KEYS {
        1
    } else {
        rows / nq.max(1)
    }
}

/// The tile kernels' workgroup memory in bytes (as `attn_tile.wgsl` declares it, plus the coop
/// kernel's f32 output tile): Q, K, V, P tiles of `es`-byte elements, the f32 logit tile, and
/// per row / per key bookkeeping.
pub fn tile_bytes(es: usize, bq: usize, tk: usize, dhp: usize, coop: bool) -> usize {
    es * (bq * dhp + 2 * tk * dhp + bq * tk)
        + 4 * bq * tk
        + 24 * bq
        + 8 * tk
        + if coop { 4 * bq * dhp } else { 0 }
}

/// The SIMT tile shape `(bq, tk)` for head dim `dh` under `limit` bytes of workgroup memory
/// (the largest tile that fits), `None` when none does.
pub fn simt_config(dh: usize, limit: usize) -> Option<(u32, u32)> {
    let dhp = dh.div_ceil(4) * 4;
    [(64, 32), (64, 16), (32, 32), (32, 16), (16, 16), (16, 8)]
        .into_iter()
        .find(|&(bq, tk)| tile_bytes(4, bq, tk, dhp, false) <= limit)
        .map(|(bq, tk)| (bq as u32, tk as u32))
}

/// The coop tile shape `(nsg, tk)` for head dim `dh`, `cm`×`cm` matrices and subgroups of
/// `sg` lanes under `limit` bytes of workgroup memory and `max_inv` invocations.
pub fn coop_config(dh: usize, cm: u32, sg: u32, limit: usize, max_inv: u32) -> Option<(u32, u32)> {
    let dhp = dh.div_ceil(cm as usize) * cm as usize;
    [(4u32, 32u32), (4, 16), (2, 32), (2, 16), (1, 16), (1, 8)]
        .into_iter()
        .filter(|&(nsg, tk)| tk >= cm && tk % cm == 0 && nsg * sg <= max_inv)
        .find(|&(nsg, tk)| tile_bytes(2, (nsg * cm) as usize, tk as usize, dhp, true) <= limit)
}

/// The simt kernel's output micro-tiles per invocation (4×4 each, 64 invocations).
fn simt_opt(bq: u32, dh: usize) -> u32 {
    ((bq as usize / 4) * dh.div_ceil(4)).div_ceil(64) as u32
}

/// The `// @define`s of a variant's pipeline for head dim `dh`.
pub fn defines(v: Variant, dh: usize) -> Vec<(&'static str, crate::gpu::Def)> {
    match v {
        Variant::Scalar => vec![
            ("DH4", (dh.div_ceil(4) as u32).into()),
            ("TK", (keys_per_tile(dh) as u32).into()),
        ],
        Variant::Subgroup { rpl } => {
            vec![("DH4", (dh.div_ceil(4) as u32).into()), ("RPL", rpl.into())]
        }
        Variant::Simt { bq, tk } => vec![
            ("DH4", (dh.div_ceil(4) as u32).into()),
            ("BQ", bq.into()),
            ("TK", tk.into()),
            ("OPT", simt_opt(bq, dh).into()),
            ("PACK_KEYS", (PACK_KEYS as u32).into()),
        ],
        Variant::Coop { cm, sg, nsg, tk } => {
            let mut d = super::gemm::coop_defines(cm, sg);
            d.retain(|(n, _)| *n != "CM" && *n != "SG");
            let dhp = dh.div_ceil(cm as usize) * cm as usize;
            d.extend([
                ("DH4", ((dhp / 4) as u32).into()),
                ("TK", tk.into()),
                ("CM", cm.into()),
                ("SG", sg.into()),
                ("NSG", nsg.into()),
                ("PACK_KEYS", (PACK_KEYS as u32).into()),
            ]);
            d
        }
    }
}

/// The variant for head dim `dh` on `gpu`. Automatic: on CPU adapters the subgroup kernel
/// where subgroups are exactly 8 lanes (llvmpipe: loads inside loops are per-lane gathers,
/// broadcasts from a constant lane are splats, so sharing operands by broadcast is what pays;
/// the tile kernels' barriers and emulated matrix ops do not), else the scalar kernel; on GPUs
/// the coop kernel in f16 precision where the adapter has cooperative matrices (it rounds Q,
/// K, P, V to f16: f32 precision keeps exact parity), else the SIMT tile kernel.
/// `SAMATCHER_ATTN=scalar|subgroup|simt|coop` ([`Gpu::attn_choice`]) forces one (`coop` needs
/// the adapter's support: the device refuses to open without it); `subgroup` without 8-lane
/// subgroups, or a tile variant whose tile does not fit the workgroup memory for this head
/// dim, falls back to the scalar kernel. The subgroup kernel takes at most [`sg_max_keys`]
/// keys (llvmpipe's loop limit; the launcher refuses more with a clear error).
pub fn variant(gpu: &Gpu, dh: usize) -> Variant {
    let info = &gpu.info;
    let limit = info.max_workgroup_storage as usize;
    let simt = simt_config(dh, limit).map(|(bq, tk)| Variant::Simt { bq, tk });
    let coop = match (info.coop_f16_size(), info.coop_unsupported()) {
        (Some(cm), None) => {
            let sg = info.subgroup_min_size;
            coop_config(dh, cm, sg, limit, info.max_invocations_per_workgroup)
                .map(|(nsg, tk)| Variant::Coop { cm, sg, nsg, tk })
        }
        _ => None,
    };
    let sg = (info.subgroups
        && info.subgroup_min_size == 8
        && info.subgroup_max_size == 8
        && sg_bytes(dh, SG_RPL) <= limit)
        .then_some(Variant::Subgroup { rpl: SG_RPL });
    match gpu.attn_choice() {
        Some(AttnChoice::Scalar) => Variant::Scalar,
        Some(AttnChoice::Subgroup) => sg.unwrap_or(Variant::Scalar),
        Some(AttnChoice::Simt) => simt.unwrap_or(Variant::Scalar),
        Some(AttnChoice::Coop) => coop.unwrap_or(Variant::Scalar),
        None if info.adapter.device_type == DeviceKind::Cpu => sg.unwrap_or(Variant::Scalar),
        None if gpu.precision() == Precision::F16 && coop.is_some() => {
            coop.unwrap_or(Variant::Scalar)
        }
        None => simt.unwrap_or(Variant::Scalar),
    }
}

/// Query rows per lane of the subgroup kernel (`RPL`: 8·RPL rows per workgroup).
pub const SG_RPL: u32 = 4;

/// One invocation's loop iterations in the subgroup kernel for `nk` keys at head dim `dh`
/// (llvmpipe stops an invocation after 65535 in total): its runtime-bounded loops — the query
/// rows' preparation once (per row: load, RoPE, norm, scale over ⌈dh / 4⌉ or dh / 2 trips),
/// and per tile of 32 keys the tile loop, the score loop (⌈dh / 4⌉ trips) and the P·V loop
/// (≤ 8), plus, with `prep` (RoPE or padded key windows: keys prepared in workgroup memory),
/// the key load and RoPE loops — and the final rows; the constant-bound loops index register
/// arrays and are unrolled. Counted twice over as a margin; `tests/kernels_gpu.rs` runs the
/// longest stream this admits on both paths. (The scalar kernel is no way out past it: its
/// own bound, [`scalar_max_keys`], is lower.)
pub fn sg_loop_iters(nk: usize, dh: usize, prep: bool) -> usize {
    let (dh4, half, rpl) = (dh.div_ceil(4), dh / 2, SG_RPL as usize);
    let per_tile = 1 + dh4 + 8 + if prep { dh4 + half } else { 0 };
    2 * (nk.div_ceil(32) * per_tile + rpl * (1 + 3 * dh4 + half) + 64)
}

/// The most keys the subgroup kernel takes at head dim `dh` (`prep`: as in [`sg_loop_iters`]):
/// whole tiles while [`sg_loop_iters`] stays under 65535.
pub fn sg_max_keys(dh: usize, prep: bool) -> usize {
    let base = sg_loop_iters(0, dh, prep);
    let per_tile = sg_loop_iters(32, dh, prep) - base;
    (65534 - base) / per_tile * 32
}

/// An upper bound on one invocation's loop iterations in the scalar kernel for `nk` keys at head
/// dim `dh`, as llvmpipe counts them (65535 in total per invocation). Per tile of TK keys the
/// tile and load loops, TK key steps, and the element loops over ⌈dh / 4⌉ that llvmpipe keeps
/// rolled from about 18 trips on (load, store, norm); once the query row's. Measured on
/// lavapipe (the longest stream that still came out right, dot attention): 69 iterations per
/// tile at head dims 16 and 32, 66 at 72, 96 at 128; this counts 81, 86 and 128, times 1.5.
pub fn scalar_loop_iters(nk: usize, dh: usize) -> usize {
    let dh4 = dh.div_ceil(4);
    let per_tile = keys_per_tile(dh) + 3 * dh4 + 16;
    3 * (nk.div_ceil(keys_per_tile(dh)) * per_tile + 4 * dh4 + 64) / 2
}

/// The most keys the scalar kernel takes at head dim `dh` on CPU adapters: whole tiles while
/// [`scalar_loop_iters`] stays under 65535.
pub fn scalar_max_keys(dh: usize) -> usize {
    let tk = keys_per_tile(dh);
    let mut tiles = 65534 / tk;
    while scalar_loop_iters(tiles * tk, dh) >= 65535 {
        tiles -= 1;
    }
    tiles * tk
}

/// The subgroup kernel's workgroup memory in bytes for head dim `dh` (as
/// `attention_sg8.wgsl` declares it): prepared Q rows, prepared keys of a tile, P of a tile.
pub fn sg_bytes(dh: usize, rpl: u32) -> usize {
    let dh4 = dh.div_ceil(4);
    let rq = 8 * rpl as usize;
    16 * (rq * dh4 + 32 * dh4 + rq * 8)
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
    var: Variant,
    rope_t: Option<GpuTensor>,
    cosine: u32,
    scale: f32,
    nw: usize,
}

/// `kpad`: window mode with padded key windows (the subgroup kernel then prepares its keys).
fn setup(
    gpu: &Gpu,
    spec: &AttnSpec<'_, GpuTensor>,
    nq: usize,
    nk: usize,
    kpad: bool,
) -> Result<Setup> {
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
    let var = variant(gpu, dh);
    if var == Variant::Scalar && gpu.info.adapter.device_type == DeviceKind::Cpu {
        ensure_shape!(
            nk <= scalar_max_keys(dh),
            "attention",
            "{nk} keys at head dim {dh}: the scalar kernel streams at most {} under llvmpipe's loop limit (65535 iterations per invocation)",
            scalar_max_keys(dh)
        );
    }
    if let Variant::Subgroup { .. } = var {
        let prep = spec.rope.is_some() || kpad;
        ensure_shape!(
            nk <= sg_max_keys(dh, prep),
            "attention",
            "{nk} keys at head dim {dh}{}: the subgroup kernel streams at most {} under llvmpipe's loop limit (65535 iterations per invocation)",
            if prep { " with RoPE or padded windows" } else { "" },
            sg_max_keys(dh, prep)
        );
    }
    let kernel = match var {
        Variant::Scalar => &ATTENTION,
        Variant::Subgroup { .. } => &ATTENTION_SG,
        Variant::Simt { .. } => &ATTENTION_SIMT,
        Variant::Coop { .. } => &ATTENTION_COOP,
    };
    let kk = key_with(kernel, defines(var, dh));
    if let Variant::Simt { tk, .. } | Variant::Coop { tk, .. } = var {
        if gpu.info.adapter.device_type == DeviceKind::Cpu {
            // llvmpipe stops an invocation's loops after 65535 iterations in total: per key
            // tile the tile kernels run a few runtime-bounded loops and element loops of DH4
            // trips (unrolled when short); bound both.
            let keys = packed(var, nq, nk) * nk;
            let per_tile = 16 + 4 * dh.div_ceil(4);
            ensure_shape!(
                keys.div_ceil(tk as usize) * per_tile < 65535,
                "attention",
                "{keys} keys per workgroup at head dim {dh}: the {} kernel would exceed llvmpipe's loop limit (65535 iterations per invocation; SAMATCHER_ATTN=scalar runs it)",
                var.choice().name()
            );
        }
    }
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    if nq.div_ceil(var.rows()) > maxd || spec.heads > maxd {
        return Err(Error::Device(format!(
            "attention grid for {nq} queries × {} heads exceeds the dispatch limit",
            spec.heads
        )));
    }
    Ok(Setup {
        kk,
        var,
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
        ng: 0,
    }
}

/// The q, k, v and output tensors of a launch, their elements per item (a group or a batch
/// item) and the items `(start, len)` bound.
struct Bound<'a> {
    t: [&'a GpuTensor; 4],
    per: [usize; 4],
    items: (usize, usize),
}

/// Binds the problem's eight buffers: q, k, v ranges, logit scale, mask, RoPE table, output
/// range, pad row.
fn dispatch(
    gpu: &Gpu,
    st: &Setup,
    spec: &AttnSpec<'_, GpuTensor>,
    io: &Bound<'_>,
    (pad, p): (Option<&GpuTensor>, &Params),
    groups: usize,
) -> Result<()> {
    let r = |i: usize| {
        range(
            io.t[i],
            io.items.0 * io.per[i],
            io.items.1 * io.per[i],
            i < 3,
        )
    };
    let mut p = *p;
    p.ng = groups as u32;
    let p = &p;
    let rows = st.var.rows();
    let pk = packed(st.var, p.nq as usize, p.nk as usize);
    let dummy = gpu.dummy()?;
    let ls = match spec.scale {
        AttnScale::Cosine { logit_scale } => logit_scale,
        AttnScale::Dot(_) => &dummy,
    };
    gpu.dispatch(
        &st.kk,
        &[
            r(0),
            r(1),
            r(2),
            whole(ls, true),
            whole(spec.mask.unwrap_or(&dummy), true),
            whole(st.rope_t.as_ref().unwrap_or(&dummy), true),
            r(3),
            whole(pad.unwrap_or(&dummy), true),
        ],
        bytes_of(p),
        [
            if pk > 1 {
                1
            } else {
                (p.nq as usize).div_ceil(rows) as u32
            },
            spec.heads as u32,
            groups.div_ceil(pk) as u32,
        ],
    )
}

pub fn attention(
    gpu: &Gpu,
    qkv: Qkv<'_, GpuTensor>,
    spec: &AttnSpec<'_, GpuTensor>,
) -> Result<GpuTensor> {
    crate::shape::attention_of(&qkv, spec)?;
    let Qkv { q, k, v } = qkv;
    let width = spec.heads * spec.head_dim;
    let (g, nq, qrs) = (q.t.shape()[0], q.t.shape()[1], q.t.shape()[2]);
    let (nk, krs, vrs) = (k.t.shape()[1], k.t.shape()[2], v.t.shape()[2]);
    let st = setup(gpu, spec, nq, nk, false)?;
    let y = gpu.empty(&[g, nq, width])?;
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    let per = [nq * qrs, nk * krs, nk * vrs, nq * width];
    for (s, len) in chunks(gpu, g, &per, "attention")? {
        for (s2, len2) in split(s, len, maxd) {
            let p = base_params(&st, spec, &q, &k, &v, (nq, nk), [qrs, krs, vrs], s2);
            let io = Bound {
                t: [q.t, k.t, v.t, &y],
                per,
                items: (s2, len2),
            };
            dispatch(gpu, &st, spec, &io, (None, &p), len2)?;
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
    qkv: Qkv<'_, GpuTensor>,
    spec: &AttnSpec<'_, GpuTensor>,
    win: &WindowAttn<'_, GpuTensor>,
) -> Result<GpuTensor> {
    let osh = crate::shape::window_attention_of(&qkv, spec, win)?;
    let Qkv { q, k, v } = qkv;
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
            let y = window_attention(gpu, Qkv { q, k, v }, spec, &bands)?;
            return Ok(y.with_shape(osh));
        }
    };
    let st = setup(gpu, spec, nq, nk, kg.h % kg.ws != 0 || kg.w % kg.ws != 0)?;
    let y = gpu.empty(&osh)?;
    for (s, len) in pieces {
        let mut p = base_params(&st, spec, &q, &k, &v, (nq, nk), [qrs, krs, vrs], s * nwin);
        p.win = if win.pad.is_some() { 2 } else { 1 };
        p.shift = win.shift as u32;
        (p.nwh, p.nww) = (nwh as u32, nww as u32);
        (p.qh, p.qw, p.qws) = (qg.h as u32, qg.w as u32, qg.ws as u32);
        (p.kh, p.kw, p.kws) = (kg.h as u32, kg.w as u32, kg.ws as u32);
        p.qpool = win.q_pool as u32;
        let io = Bound {
            t: [q.t, k.t, v.t, &y],
            per,
            items: (s, len),
        };
        // The z dimension covers whole windows; pieces of the chunk step `g_base`.
        for (g0, gl) in split(0, len * nwin, maxd) {
            p.g_base = g0 as u32;
            dispatch(gpu, &st, spec, &io, (win.pad, &p), gl)?;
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

/// FLOPs of an attention dispatch: Q·Kᵀ and P·V, 4·nq·nk·dh per head and group (`ng` groups;
/// the tile kernels' packing and padding are not counted); bytes are the bound ranges (q/k/v
/// of a packed tensor count once).
pub(crate) fn cost(_entry: &str, imm: &[u8], _groups: [u32; 3]) -> Work {
    let Some(p) = read_params::<Params>(imm) else {
        return Work::default();
    };
    Work::flops(4.0 * p.ng as f64 * p.heads as f64 * p.nq as f64 * p.nk as f64 * p.dh as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The subgroup kernel's key bound is the last whole tile under llvmpipe's loop limit,
    /// and it covers the model's longest stream (4096 keys, Hiera-L's global attention).
    #[test]
    fn subgroup_key_bound_sits_at_the_loop_limit() {
        for prep in [false, true] {
            for dh in [4usize, 16, 24, 32, 48, 72, 96, 128] {
                let max = sg_max_keys(dh, prep);
                assert_eq!(max % 32, 0);
                assert!(sg_loop_iters(max, dh, prep) < 65535, "dh {dh}");
                assert!(sg_loop_iters(max + 32, dh, prep) >= 65535, "dh {dh}");
                assert!(max >= 4096, "dh {dh} prep {prep}: {max}");
            }
        }
        assert_eq!(sg_max_keys(72, false), 38304);
        assert_eq!(sg_max_keys(72, true), 12768);
    }

    /// The scalar kernel's bound: whole tiles under the limit, 40–55 % of the longest stream
    /// measured to come out right on lavapipe (15871 keys at head dim 72, 10909 at 128, 60786 at
    /// 16 and 32), and the model's longest stream at its head dims.
    #[test]
    fn scalar_key_bound_sits_under_the_measured_limit() {
        for (dh, measured) in [
            (16usize, 60786usize),
            (32, 60786),
            (72, 15871),
            (128, 10909),
        ] {
            let max = scalar_max_keys(dh);
            assert_eq!(max % keys_per_tile(dh), 0);
            assert!(scalar_loop_iters(max, dh) < 65535, "dh {dh}");
            assert!(
                scalar_loop_iters(max + keys_per_tile(dh), dh) >= 65535,
                "dh {dh}"
            );
            assert!(
                max * 20 <= measured * 11 && max * 5 >= measured * 2,
                "dh {dh}: {max}"
            );
        }
        for dh in [16usize, 24, 32, 72] {
            assert!(scalar_max_keys(dh) >= 4096, "dh {dh}");
        }
    }
}
