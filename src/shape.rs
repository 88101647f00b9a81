//! Op validation and output-shape inference, written once and device-independent: every
//! [`crate::Backend`] op of both backends calls its rule here before computing, so the CPU
//! reference and the GPU launchers accept exactly the same shapes and refuse the rest with the
//! same error. The GPU launchers keep only their own binding / limit logic.

use crate::backend::{
    AttnScale, AttnSpec, Cols, ConvSpec, MaskUpsample, Qkv, TensorLike, WinGrid, WindowAttn,
    Windows,
};
use crate::ensure_shape;
use crate::error::Result;

/// Highest rank `permute` supports (the strided-copy kernel's parameter block).
pub const MAX_RANK: usize = 8;

fn numel(s: &[usize]) -> usize {
    s.iter().product()
}

/// An optional bias holds `n` values.
fn bias(op: &'static str, b: Option<&[usize]>, n: usize) -> Result<()> {
    if let Some(b) = b {
        ensure_shape!(numel(b) == n, op, "bias {b:?} does not have {n} elements");
    }
    Ok(())
}

/// `upload`: `n` values for `shape`.
pub fn upload(shape: &[usize], n: usize) -> Result<Vec<usize>> {
    let want = numel(shape);
    ensure_shape!(
        want == n,
        "upload",
        "shape {shape:?} holds {want} elements but {n} values were given"
    );
    Ok(shape.to_vec())
}

/// `reshape`: same element count.
pub fn reshape(x: &[usize], shape: &[usize]) -> Result<Vec<usize>> {
    ensure_shape!(
        numel(shape) == numel(x),
        "reshape",
        "cannot view {x:?} ({} elements) as {shape:?} ({} elements)",
        numel(x),
        numel(shape)
    );
    Ok(shape.to_vec())
}

/// `permute`: a permutation of `0..rank`, rank `1..=MAX_RANK`.
pub fn permute(x: &[usize], perm: &[usize]) -> Result<Vec<usize>> {
    let rank = x.len();
    ensure_shape!(
        perm.len() == rank && (1..=MAX_RANK).contains(&rank),
        "permute",
        "permutation {perm:?} does not match rank {rank} (ranks 1..={MAX_RANK} supported)"
    );
    let mut seen = [false; MAX_RANK];
    for &p in perm {
        ensure_shape!(
            p < rank && !seen[p],
            "permute",
            "{perm:?} is not a permutation of 0..{rank}"
        );
        seen[p] = true;
    }
    Ok(perm.iter().map(|&p| x[p]).collect())
}

/// `narrow`: `start..start+len` inside `axis`.
pub fn narrow(x: &[usize], axis: usize, start: usize, len: usize) -> Result<Vec<usize>> {
    ensure_shape!(
        axis < x.len(),
        "narrow",
        "axis {axis} out of range for shape {x:?}"
    );
    ensure_shape!(
        start.checked_add(len).is_some_and(|e| e <= x[axis]),
        "narrow",
        "range {start}..{start}+{len} out of bounds for axis {axis} of {x:?}"
    );
    let mut s = x.to_vec();
    s[axis] = len;
    Ok(s)
}

/// `concat`: at least one input, equal shapes off `axis`.
pub fn concat(xs: &[&[usize]], axis: usize) -> Result<Vec<usize>> {
    ensure_shape!(!xs.is_empty(), "concat", "no tensors given");
    let first = xs[0];
    ensure_shape!(
        axis < first.len(),
        "concat",
        "axis {axis} out of range for shape {first:?}"
    );
    let mut total = 0;
    for t in xs {
        ensure_shape!(
            t.len() == first.len()
                && t.iter()
                    .zip(first)
                    .enumerate()
                    .all(|(i, (a, b))| i == axis || a == b),
            "concat",
            "shape {t:?} does not match {first:?} outside axis {axis}"
        );
        total += t[axis];
    }
    let mut s = first.to_vec();
    s[axis] = total;
    Ok(s)
}

/// `binary`: `b` tiles `a` cyclically (a non-empty `b` whose size divides `a`'s).
pub fn binary(a: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    let (na, nb) = (numel(a), numel(b));
    ensure_shape!(
        nb > 0 && na % nb == 0,
        "binary",
        "b {b:?} ({nb} elements) does not tile a {a:?} ({na} elements)"
    );
    Ok(a.to_vec())
}

/// `softmax`: over the last axis (at least one axis).
pub fn softmax(x: &[usize]) -> Result<Vec<usize>> {
    ensure_shape!(!x.is_empty(), "softmax", "scalar input");
    Ok(x.to_vec())
}

/// `layer_norm`: over a non-empty last axis of `C` channels; `g`, `b` hold `C` values.
pub fn layer_norm(x: &[usize], g: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    ensure_shape!(
        x.last().is_some_and(|&c| c > 0),
        "layer_norm",
        "input {x:?} has no (or an empty) last axis"
    );
    let c = x[x.len() - 1];
    ensure_shape!(
        numel(g) == c && numel(b) == c,
        "layer_norm",
        "gamma {g:?} / beta {b:?} do not match {c} channels of {x:?}"
    );
    Ok(x.to_vec())
}

/// `layer_norm2d`: NCHW over `C`; `g`, `b` hold `C` values.
pub fn layer_norm2d(x: &[usize], g: &[usize], b: &[usize]) -> Result<Vec<usize>> {
    ensure_shape!(x.len() == 4, "layer_norm2d", "expected NCHW, got {x:?}");
    let c = x[1];
    ensure_shape!(
        numel(g) == c && numel(b) == c,
        "layer_norm2d",
        "gamma {g:?} / beta {b:?} do not match {c} channels of {x:?}"
    );
    Ok(x.to_vec())
}

/// `linear`: `x (…, K)`, `w (N, K)`, bias of `N`, residual shaped like the output `(…, N)`.
/// Grouped: `w (G, N, K)` gives each of the `G` slices of `x (G, …, K)` its own weight (and
/// its own bias row of a `(G, N)` bias): `y[g] = act(x[g]·w[g]ᵀ + b[g]) + residual[g]`, one
/// launch for `G` small linears (the decoder's per-token MLPs).
pub fn linear(
    x: &[usize],
    w: &[usize],
    b: Option<&[usize]>,
    residual: Option<&[usize]>,
) -> Result<Vec<usize>> {
    ensure_shape!(!x.is_empty(), "linear", "x is a scalar");
    ensure_shape!(
        w.len() == 2 || w.len() == 3,
        "linear",
        "weight must be (N, K) or grouped (G, N, K), got {w:?}"
    );
    let k = x[x.len() - 1];
    let (n, wk) = (w[w.len() - 2], w[w.len() - 1]);
    ensure_shape!(
        wk == k,
        "linear",
        "x {x:?} has K = {k} but weight {w:?} expects {wk}"
    );
    let g = if w.len() == 3 {
        ensure_shape!(
            x.len() >= 2 && x[0] == w[0],
            "linear",
            "grouped weight {w:?} has {} groups but x {x:?} does not lead with them",
            w[0]
        );
        w[0]
    } else {
        1
    };
    bias("linear", b, g * n)?;
    let mut out = x.to_vec();
    out[x.len() - 1] = n;
    residual_like("linear", residual, out)
}

/// `(groups, rows per group, n, k)` of a `linear` whose shapes passed [`linear`].
pub fn linear_dims(x: &[usize], w: &[usize]) -> (usize, usize, usize, usize) {
    let g = if w.len() == 3 { w[0] } else { 1 };
    let (n, k) = (w[w.len() - 2], w[w.len() - 1]);
    (g, numel(x) / (g * k).max(1), n, k)
}

/// `matmul`: `a (B, M, K)`, `b (B|1, K, N)` or `(B|1, N, K)` with `trans_b` → `(B, M, N)`.
pub fn matmul(a: &[usize], b: &[usize], trans_b: bool) -> Result<Vec<usize>> {
    ensure_shape!(
        a.len() == 3 && b.len() == 3,
        "matmul",
        "expected rank-3 operands, got a {a:?}, b {b:?}"
    );
    let (batch, m, k) = (a[0], a[1], a[2]);
    let (bb, bk, n) = if trans_b {
        (b[0], b[2], b[1])
    } else {
        (b[0], b[1], b[2])
    };
    ensure_shape!(
        bb == batch || bb == 1,
        "matmul",
        "b batch {bb} is neither 1 nor a's batch {batch} (a {a:?}, b {b:?})"
    );
    ensure_shape!(
        bk == k,
        "matmul",
        "inner dims differ: a {a:?}, b {b:?} (trans_b = {trans_b})"
    );
    Ok(vec![batch, m, n])
}

/// `conv2d`: NCHW `x`, `w (O, I, kh, kw)` with `kh, kw ≥ 1` fitting the padded input,
/// `stride ≥ 1`, bias of `O` → `(N, O, OH, OW)`.
pub fn conv2d<T: TensorLike>(
    x: &T,
    c: &ConvSpec<'_, T>,
    residual: Option<&T>,
) -> Result<Vec<usize>> {
    let (x, w, b) = (x.shape(), c.w.shape(), c.b.map(|b| b.shape()));
    let (stride, pad) = (c.stride, c.pad);
    ensure_shape!(x.len() == 4, "conv2d", "x must be NCHW, got {x:?}");
    ensure_shape!(
        w.len() == 4,
        "conv2d",
        "weight must be (O, I, kh, kw), got {w:?}"
    );
    ensure_shape!(stride >= 1, "conv2d", "stride must be ≥ 1");
    let (bn, ci, h, wd) = (x[0], x[1], x[2], x[3]);
    let (co, wi, kh, kw) = (w[0], w[1], w[2], w[3]);
    ensure_shape!(
        wi == ci,
        "conv2d",
        "x has {ci} channels but weight {w:?} expects {wi}"
    );
    let (ph, pw) = (h.checked_add(2 * pad), wd.checked_add(2 * pad));
    ensure_shape!(
        kh >= 1 && kw >= 1 && ph.is_some_and(|p| p >= kh) && pw.is_some_and(|p| p >= kw),
        "conv2d",
        "kernel {kh}×{kw} does not fit the padded input {x:?} (pad {pad})"
    );
    bias("conv2d", b, co)?;
    let oh = (h + 2 * pad - kh) / stride + 1;
    let ow = (wd + 2 * pad - kw) / stride + 1;
    residual_like("conv2d", residual.map(|r| r.shape()), vec![bn, co, oh, ow])
}

/// An optional residual (added in an op's epilogue) is shaped like the op's output `out`.
fn residual_like(
    op: &'static str,
    residual: Option<&[usize]>,
    out: Vec<usize>,
) -> Result<Vec<usize>> {
    if let Some(r) = residual {
        ensure_shape!(
            r == out.as_slice(),
            op,
            "residual {r:?} is not shaped like the output {out:?}"
        );
    }
    Ok(out)
}

/// `conv_transpose2x2` (stride 2): NCHW `x`, `w (I, O, 2, 2)`, bias of `O` → `(N, O, 2H, 2W)`;
/// a residual is shaped like the output.
pub fn conv_transpose2x2(
    x: &[usize],
    w: &[usize],
    b: Option<&[usize]>,
    residual: Option<&[usize]>,
) -> Result<Vec<usize>> {
    ensure_shape!(
        x.len() == 4,
        "conv_transpose2x2",
        "x must be NCHW, got {x:?}"
    );
    ensure_shape!(
        w.len() == 4 && w[2] == 2 && w[3] == 2,
        "conv_transpose2x2",
        "weight must be (I, O, 2, 2), got {w:?}"
    );
    let (bn, ci, h, wd) = (x[0], x[1], x[2], x[3]);
    let (wi, co) = (w[0], w[1]);
    ensure_shape!(
        wi == ci,
        "conv_transpose2x2",
        "x has {ci} channels but weight {w:?} expects {wi}"
    );
    bias("conv_transpose2x2", b, co)?;
    residual_like("conv_transpose2x2", residual, vec![bn, co, 2 * h, 2 * wd])
}

/// `window_partition`: channels-last `(B, H, W, C)`, non-empty grid, `ws ≥ 1` →
/// `(B·⌈H/ws⌉·⌈W/ws⌉, ws², C)`.
pub fn window_partition(x: &[usize], ws: usize) -> Result<Vec<usize>> {
    ensure_shape!(
        x.len() == 4,
        "window_partition",
        "expected channels-last (B, H, W, C), got {x:?}"
    );
    ensure_shape!(ws >= 1, "window_partition", "window size must be ≥ 1");
    let (b, h, w, c) = (x[0], x[1], x[2], x[3]);
    ensure_shape!(h > 0 && w > 0, "window_partition", "empty grid {x:?}");
    Ok(vec![b * h.div_ceil(ws) * w.div_ceil(ws), ws * ws, c])
}

/// `window_unpartition`: tokens `(B·nW, ws², C)` of a non-empty `h × w` grid → `(B, H, W, C)`.
pub fn window_unpartition(x: &[usize], win: Windows) -> Result<Vec<usize>> {
    let (b, WinGrid { h, w, ws }) = (win.batch, win.grid);
    ensure_shape!(
        x.len() == 3,
        "window_unpartition",
        "expected tokens (G, ws·ws, C), got {x:?}"
    );
    ensure_shape!(
        ws >= 1 && h > 0 && w > 0,
        "window_unpartition",
        "window size and grid must be non-empty"
    );
    let (nwh, nww) = (h.div_ceil(ws), w.div_ceil(ws));
    ensure_shape!(
        x[0] == b * nwh * nww && x[1] == ws * ws,
        "window_unpartition",
        "{x:?} is not {b}·{nwh}·{nww} windows of {ws}×{ws} tokens (grid {h}×{w})"
    );
    Ok(vec![b, h, w, x[2]])
}

/// `maxpool2x2`: channels-last `(B, H, W, C)` with `H, W ≥ 2` → `(B, H/2, W/2, C)` (floor).
pub fn maxpool2x2(x: &[usize]) -> Result<Vec<usize>> {
    ensure_shape!(
        x.len() == 4,
        "maxpool2x2",
        "expected channels-last (B, H, W, C), got {x:?}"
    );
    let (b, h, w, c) = (x[0], x[1], x[2], x[3]);
    ensure_shape!(
        h >= 2 && w >= 2,
        "maxpool2x2",
        "grid {h}×{w} smaller than 2×2"
    );
    Ok(vec![b, h / 2, w / 2, c])
}

/// `resize`: at least `(H, W)`, non-empty input and output planes → `(…, oh, ow)`.
pub fn resize(x: &[usize], oh: usize, ow: usize) -> Result<Vec<usize>> {
    let r = x.len();
    ensure_shape!(r >= 2, "resize", "need at least (H, W), got {x:?}");
    let (h, w) = (x[r - 2], x[r - 1]);
    ensure_shape!(
        h > 0 && w > 0 && oh > 0 && ow > 0,
        "resize",
        "empty spatial size: {x:?} → ({oh}, {ow})"
    );
    let mut s = x.to_vec();
    s[r - 2] = oh;
    s[r - 1] = ow;
    Ok(s)
}

/// `upsample_mask`: logits `(N, h, w)`, model size `s ≥ 1`, crop `(ch, cw)` in `1..=s`,
/// non-empty output → `(N, oh, ow)`.
pub fn upsample_mask(x: &[usize], m: &MaskUpsample) -> Result<Vec<usize>> {
    let (s, (ch, cw), (oh, ow)) = (m.square, m.crop, m.out);
    ensure_shape!(
        x.len() == 3,
        "upsample_mask",
        "expected (N, h, w), got {x:?}"
    );
    ensure_shape!(
        x[1] > 0 && x[2] > 0 && s > 0,
        "upsample_mask",
        "empty size: {x:?} → ({s}, {s})"
    );
    ensure_shape!(
        (1..=s).contains(&ch) && (1..=s).contains(&cw) && oh > 0 && ow > 0,
        "upsample_mask",
        "crop ({ch}, {cw}) must lie in 1..={s} and the output ({oh}, {ow}) must be non-empty"
    );
    Ok(vec![x[0], oh, ow])
}

/// `select_masks`: `masks (N, 4, HW)`, `iou (N, 4)` → the selected masks `(N, HW)`.
pub fn select_masks(masks: &[usize], iou: &[usize]) -> Result<Vec<usize>> {
    ensure_shape!(
        masks.len() == 3 && masks[1] == 4,
        "select_masks",
        "masks must be (N, 4, HW), got {masks:?}"
    );
    let n = masks[0];
    ensure_shape!(
        iou == [n, 4],
        "select_masks",
        "iou must be ({n}, 4), got {iou:?}"
    );
    Ok(vec![n, masks[2]])
}

/// A column range `start..start+len` of a `(G, N, C)` tensor (an attention operand).
#[derive(Clone, Copy, Debug)]
pub struct ColsShape<'a> {
    pub shape: &'a [usize],
    pub start: usize,
    pub len: usize,
}

/// `attention`: q, k, v column ranges `heads·head_dim` wide inside `(G, N, C)` tensors with
/// the same `G`, k and v the same `Nk ≥ 1`; `logit_scale` (cosine) one value per head; RoPE an
/// even head dim and `head_dim/2` frequencies; mask `(nW ≥ 1, Nq, Nk)` → `(G, Nq, heads·head_dim)`.
pub fn attention(
    q: ColsShape<'_>,
    k: ColsShape<'_>,
    v: ColsShape<'_>,
    heads: usize,
    head_dim: usize,
    logit_scale: Option<&[usize]>,
    rope_freqs: Option<usize>,
    mask: Option<&[usize]>,
) -> Result<Vec<usize>> {
    ensure_shape!(
        heads >= 1 && head_dim >= 1,
        "attention",
        "heads ({heads}) and head_dim ({head_dim}) must be ≥ 1"
    );
    let width = heads * head_dim;
    for (what, c) in [("q", &q), ("k", &k), ("v", &v)] {
        let s = c.shape;
        ensure_shape!(
            s.len() == 3,
            "attention",
            "{what} must be (G, N, C), got {s:?}"
        );
        ensure_shape!(
            c.len == width && c.start.checked_add(c.len).is_some_and(|e| e <= s[2]),
            "attention",
            "{what} columns {}..{}+{} must be {width} wide and lie inside {s:?}",
            c.start,
            c.start,
            c.len
        );
    }
    let (g, nq, nk) = (q.shape[0], q.shape[1], k.shape[1]);
    ensure_shape!(
        k.shape[0] == g && v.shape[0] == g && v.shape[1] == nk,
        "attention",
        "q {:?}, k {:?}, v {:?}: groups and key counts must agree",
        q.shape,
        k.shape,
        v.shape
    );
    ensure_shape!(nk >= 1, "attention", "no keys");
    if let Some(m) = mask {
        ensure_shape!(
            m.len() == 3 && m[0] >= 1 && m[1] == nq && m[2] == nk,
            "attention",
            "mask must be (nW, {nq}, {nk}), got {m:?}"
        );
    }
    if let Some(ls) = logit_scale {
        ensure_shape!(
            numel(ls) == heads,
            "attention",
            "logit_scale {ls:?} must hold one value per head ({heads})"
        );
    }
    if let Some(nf) = rope_freqs {
        ensure_shape!(
            head_dim.is_multiple_of(2),
            "attention",
            "RoPE needs an even head_dim, got {head_dim}"
        );
        ensure_shape!(
            nf == head_dim / 2,
            "attention",
            "{nf} RoPE frequencies for head dim {head_dim}"
        );
    }
    Ok(vec![g, nq, width])
}

/// `window_attention` ([`crate::backend::Backend::window_attention`]): q, k, v column ranges of
/// tensors holding `B·h·w` rows of their grid (any leading axes, the last is the row); grids
/// non-empty with `ws ≥ 1` and the same window count; a pad row as wide as every operand's
/// row; q on the doubled grid with `q_pool`; then the [`attention`] rules on the partitioned
/// shapes → `(B, q.h, q.w, heads·head_dim)`.
pub fn window_attention(
    q: ColsShape<'_>,
    k: ColsShape<'_>,
    v: ColsShape<'_>,
    a: AttnShapes<'_>,
    batch: usize,
    qg: WinGrid,
    kvg: WinGrid,
    q_pool: bool,
    pad: Option<&[usize]>,
) -> Result<Vec<usize>> {
    for (what, g) in [("q", qg), ("k/v", kvg)] {
        ensure_shape!(
            g.ws >= 1 && g.h > 0 && g.w > 0,
            "window_attention",
            "{what} grid {}×{} window {} must be non-empty",
            g.h,
            g.w,
            g.ws
        );
    }
    let nwin = |g: WinGrid| (g.h.div_ceil(g.ws), g.w.div_ceil(g.ws));
    ensure_shape!(
        nwin(qg) == nwin(kvg),
        "window_attention",
        "q grid {}×{} / window {} and k/v grid {}×{} / window {} have different window counts",
        qg.h,
        qg.w,
        qg.ws,
        kvg.h,
        kvg.w,
        kvg.ws
    );
    ensure_shape!(batch >= 1, "window_attention", "batch must be ≥ 1");
    let (nwh, nww) = nwin(qg);
    let groups = batch * nwh * nww;
    let mut part = Vec::with_capacity(3);
    let qsrc = if q_pool {
        WinGrid {
            h: 2 * qg.h,
            w: 2 * qg.w,
            ws: qg.ws,
        }
    } else {
        qg
    };
    for (what, c, g) in [("q", &q, qsrc), ("k", &k, kvg), ("v", &v, kvg)] {
        let s = c.shape;
        ensure_shape!(
            s.len() >= 2 && numel(&s[..s.len() - 1]) == batch * g.h * g.w,
            "window_attention",
            "{what} {s:?} must hold {batch}·{}·{} rows",
            g.h,
            g.w
        );
        let row = s[s.len() - 1];
        if let Some(p) = pad {
            ensure_shape!(
                numel(p) == row,
                "window_attention",
                "pad row {p:?} must be as wide as the {what} rows ({row})"
            );
        }
        part.push([groups, g.ws * g.ws, row]);
    }
    let cs = |c: &ColsShape<'_>, i: usize| ColsShape {
        shape: &part[i],
        start: c.start,
        len: c.len,
    };
    let o = attention(
        cs(&q, 0),
        cs(&k, 1),
        cs(&v, 2),
        a.heads,
        a.head_dim,
        a.logit_scale,
        a.rope_freqs,
        a.mask,
    )?;
    Ok(vec![batch, qg.h, qg.w, o[2]])
}

/// The non-operand parts of an attention problem, for [`window_attention`].
#[derive(Clone, Copy, Debug)]
pub struct AttnShapes<'a> {
    pub heads: usize,
    pub head_dim: usize,
    pub logit_scale: Option<&'a [usize]>,
    pub rope_freqs: Option<usize>,
    pub mask: Option<&'a [usize]>,
}

/// The shape of a backend's column range.
fn cols<'a, T: TensorLike>(c: &Cols<'a, T>) -> ColsShape<'a> {
    ColsShape {
        shape: c.t.shape(),
        start: c.start,
        len: c.len,
    }
}

/// [`window_attention`] on a backend's operands.
pub fn window_attention_of<T: TensorLike>(
    qkv: &Qkv<'_, T>,
    spec: &AttnSpec<'_, T>,
    win: &WindowAttn<'_, T>,
) -> Result<Vec<usize>> {
    let a = AttnShapes {
        heads: spec.heads,
        head_dim: spec.head_dim,
        logit_scale: match spec.scale {
            AttnScale::Cosine { logit_scale } => Some(logit_scale.shape()),
            AttnScale::Dot(_) => None,
        },
        rope_freqs: spec.rope.as_ref().map(|r| r.inv_freq.len()),
        mask: spec.mask.map(|m| m.shape()),
    };
    window_attention(
        cols(&qkv.q),
        cols(&qkv.k),
        cols(&qkv.v),
        a,
        win.batch,
        win.q,
        win.kv,
        win.q_pool,
        win.pad.map(|p| p.shape()),
    )
}

/// [`attention`] on a backend's operands.
pub fn attention_of<T: TensorLike>(qkv: &Qkv<'_, T>, spec: &AttnSpec<'_, T>) -> Result<Vec<usize>> {
    let ls = match spec.scale {
        AttnScale::Cosine { logit_scale } => Some(logit_scale.shape()),
        AttnScale::Dot(_) => None,
    };
    attention(
        cols(&qkv.q),
        cols(&qkv.k),
        cols(&qkv.v),
        spec.heads,
        spec.head_dim,
        ls,
        spec.rope.as_ref().map(|r| r.inv_freq.len()),
        spec.mask.map(|m| m.shape()),
    )
}
