//! `shaders/layout.wgsl`: strided copies (permute, narrow, concat), window partition/reverse
//! with cyclic shift and zero padding, 2×2 max-pool on channels-last grids. Split along the
//! leading axis when a tensor exceeds the binding limit and the op keeps that axis.

use super::{bytes_of, chunks, grid, key, params, range, Kernel, X_Y};
use crate::backend::{TensorLike, WinGrid, Windows};
use crate::ensure_shape;
use crate::error::Result;
use crate::gpu::roofline::{read_params, Work};
use crate::gpu::{Gpu, GpuTensor, Shader};

params! { Params {
    shape: [u32; 8],
    in_st: [u32; 8],
    out_st: [u32; 8],
    in_off: u32,
    out_off: u32,
    n: u32,
    rank: u32,
} }

const COPY_ROWS: Kernel = Kernel::new(Shader::Layout, "copy_rows", X_Y, Params::LAYOUT);
const COPY_TRANSPOSE: Kernel = Kernel::new(Shader::Layout, "copy_transpose", X_Y, Params::LAYOUT);
const WINDOW_PARTITION: Kernel =
    Kernel::new(Shader::Layout, "window_partition", X_Y, Params::LAYOUT);
const WINDOW_UNPARTITION: Kernel =
    Kernel::new(Shader::Layout, "window_unpartition", X_Y, Params::LAYOUT);
const MAXPOOL2X2: Kernel = Kernel::new(Shader::Layout, "maxpool2x2", X_Y, Params::LAYOUT);
pub(crate) const KERNELS: [Kernel; 5] = [
    COPY_ROWS,
    COPY_TRANSPOSE,
    WINDOW_PARTITION,
    WINDOW_UNPARTITION,
    MAXPOOL2X2,
];

use crate::shape::MAX_RANK;

fn strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// One side of a strided [`copy`]: the element range of `t` bound to the kernel, the strides
/// of the copied region in it and the region's first element (relative to the range).
#[derive(Clone, Copy)]
struct Side<'a> {
    t: &'a GpuTensor,
    range: (usize, usize),
    st: &'a [usize],
    off: usize,
}

impl<'a> Side<'a> {
    /// All of `t` bound.
    fn new(t: &'a GpuTensor, st: &'a [usize], off: usize) -> Self {
        Side {
            t,
            range: (0, t.numel()),
            st,
            off,
        }
    }
    /// Only elements `start..start+len` of `t` bound.
    fn part(self, start: usize, len: usize) -> Self {
        Side {
            range: (start, len),
            ..self
        }
    }
}

/// Copies the region `shape` from `from` into `to`.
fn copy(gpu: &Gpu, shape: &[usize], from: Side<'_>, to: Side<'_>) -> Result<()> {
    let (in_st, out_st) = (from.st, to.st);
    ensure_shape!(
        shape.len() <= MAX_RANK,
        "copy",
        "rank {} above {MAX_RANK}",
        shape.len()
    );
    let n: usize = shape.iter().product();
    if n == 0 {
        return Ok(());
    }
    let (mut shape, mut in_st, mut out_st) = collapse(shape, in_st, out_st);
    let r = shape.len();
    // Tiled transpose when the input-contiguous axis is not the output-contiguous one (permutes
    // that move the innermost axis) on GPUs; rows of 4-element runs of the output otherwise (on
    // CPU adapters those beat the tile: lavapipe's barriers are expensive). The iteration order
    // of a copy is free, so the input-contiguous axis moves next to the innermost.
    let a = (0..r.saturating_sub(1)).find(|&a| in_st[a] == 1 && shape[a] > 1);
    let transpose =
        gpu.tiled_copy() && r >= 2 && out_st[r - 1] == 1 && in_st[r - 1] != 1 && a.is_some();
    if let (true, Some(a)) = (transpose, a) {
        for v in [&mut shape, &mut in_st, &mut out_st] {
            let t = v.remove(a);
            v.insert(r - 2, t);
        }
    }
    let groups = if transpose {
        let outer: usize = shape[..r - 2].iter().product();
        outer * shape[r - 2].div_ceil(16) * shape[r - 1].div_ceil(16)
    } else {
        n / shape[r - 1] * shape[r - 1].div_ceil(4)
    };
    let mut p = Params {
        shape: [1; 8],
        in_st: [0; 8],
        out_st: [0; 8],
        in_off: from.off as u32,
        out_off: to.off as u32,
        n: groups as u32,
        rank: r as u32,
    };
    for i in 0..r {
        p.shape[i] = shape[i] as u32;
        p.in_st[i] = in_st[i] as u32;
        p.out_st[i] = out_st[i] as u32;
    }
    let (k, wgs) = if transpose {
        (key(&COPY_TRANSPOSE), groups)
    } else {
        (key(&COPY_ROWS), groups.div_ceil(256))
    };
    gpu.dispatch(
        &k,
        &[
            range(from.t, from.range.0, from.range.1, true),
            range(to.t, to.range.0, to.range.1, false),
        ],
        bytes_of(&p),
        grid(gpu, wgs)?,
    )
}

/// [`copy`] of the region `shape` (whose axis 0 is the input's and the output's axis 0 when
/// `split_lead`), in chunks of whole axis-0 items where a binding needs that.
fn copy_split(
    gpu: &Gpu,
    shape: &[usize],
    (from, to): (Side<'_>, Side<'_>),
    split_lead: bool,
    what: &'static str,
) -> Result<()> {
    if !split_lead {
        return copy(gpu, shape, from, to);
    }
    let lead = shape[0];
    let (pi, po) = (from.t.numel() / lead.max(1), to.t.numel() / lead.max(1));
    for (s, l) in chunks(gpu, lead, &[pi, po], what)? {
        let mut it = shape.to_vec();
        it[0] = l;
        copy(gpu, &it, from.part(s * pi, l * pi), to.part(s * po, l * po))?;
    }
    Ok(())
}

/// The same copy over fewer axes: size-1 axes dropped, and an axis merged into the next inner
/// one wherever both sides step through them contiguously (fewer index divisions per element).
fn collapse(
    shape: &[usize],
    in_st: &[usize],
    out_st: &[usize],
) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let (mut sh, mut is, mut os): (Vec<usize>, Vec<usize>, Vec<usize>) = (vec![], vec![], vec![]);
    for i in 0..shape.len() {
        if shape[i] == 1 {
            continue;
        }
        if let (Some(&li), Some(&lo)) = (is.last(), os.last()) {
            // The outer axis (last pushed) merges into axis i when it steps by a whole axis i.
            if li == in_st[i] * shape[i] && lo == out_st[i] * shape[i] {
                let k = sh.len() - 1;
                sh[k] *= shape[i];
                is[k] = in_st[i];
                os[k] = out_st[i];
                continue;
            }
        }
        sh.push(shape[i]);
        is.push(in_st[i]);
        os.push(out_st[i]);
    }
    if sh.is_empty() {
        return (vec![1], vec![1], vec![1]);
    }
    (sh, is, os)
}

/// Whether `perm` keeps the order of every axis longer than 1 (it moves only size-1 axes), so
/// that the permuted tensor has the same element order: a reshape.
pub(crate) fn order_preserving(shape: &[usize], perm: &[usize]) -> bool {
    let kept: Vec<usize> = perm.iter().copied().filter(|&a| shape[a] > 1).collect();
    kept.windows(2).all(|w| w[0] < w[1])
}

pub fn permute(gpu: &Gpu, x: &GpuTensor, perm: &[usize]) -> Result<GpuTensor> {
    let osh = crate::shape::permute(x.shape(), perm)?;
    let ish = x.shape();
    if x.dtype() == crate::gpu::DType::F32 && order_preserving(ish, perm) {
        // Only size-1 axes move (e.g. `(2, 1, k)` → `(1, 2, k)`): same storage, no copy.
        return Ok(x.with_shape(osh));
    }
    let ist = strides(ish);
    let ost = strides(&osh);
    let y = gpu.empty(&osh)?;
    let in_st: Vec<usize> = perm.iter().map(|&a| ist[a]).collect();
    let sides = (Side::new(x, &in_st, 0), Side::new(&y, &ost, 0));
    copy_split(gpu, &osh, sides, perm.first() == Some(&0), "permute")?;
    Ok(y)
}

pub fn narrow(
    gpu: &Gpu,
    x: &GpuTensor,
    axis: usize,
    start: usize,
    len: usize,
) -> Result<GpuTensor> {
    let sh = x.shape();
    let osh = crate::shape::narrow(sh, axis, start, len)?;
    let y = gpu.empty(&osh)?;
    let ist = strides(sh);
    let ost = strides(&osh);
    let sides = (
        Side::new(x, &ist, start * ist[axis]),
        Side::new(&y, &ost, 0),
    );
    copy_split(gpu, &osh, sides, axis > 0, "narrow")?;
    Ok(y)
}

pub fn concat(gpu: &Gpu, xs: &[&GpuTensor], axis: usize) -> Result<GpuTensor> {
    let shapes: Vec<&[usize]> = xs.iter().map(|x| x.shape()).collect();
    let osh = crate::shape::concat(&shapes, axis)?;
    let y = gpu.empty(&osh)?;
    // `n` copies of one tensor along axis 0 (the decoder's prompt tokens for every sample):
    // one broadcast copy (input stride 0 on the copy axis) instead of `n`.
    let x0 = xs[0];
    if axis == 0
        && xs.len() > 1
        && x0.shape().len() < MAX_RANK
        && xs
            .iter()
            .all(|x| x.same_storage(x0) && x.shape() == x0.shape())
    {
        let sh = x0.shape();
        let it: Vec<usize> = std::iter::once(xs.len())
            .chain(sh.iter().copied())
            .collect();
        let ist: Vec<usize> = std::iter::once(0).chain(strides(sh)).collect();
        let ost: Vec<usize> = std::iter::once(x0.numel()).chain(strides(sh)).collect();
        copy(gpu, &it, Side::new(x0, &ist, 0), Side::new(&y, &ost, 0))?;
        return Ok(y);
    }
    let ost = strides(&osh);
    let mut off = 0;
    for x in xs {
        let sh = x.shape();
        let ist = strides(sh);
        copy(
            gpu,
            sh,
            Side::new(x, &ist, 0),
            Side::new(&y, &ost, off * ost[axis]),
        )?;
        off += sh[axis];
    }
    Ok(y)
}

/// Dispatches `kernel` once per chunk of the batch of `b` items (`pi` input and `po` output
/// elements per item) with the window parameters `[items, h, w, c, ws, shift, nwh, nww]`
/// (`dims` = the last seven) in the copy block's `shape`.
fn per_batch(
    gpu: &Gpu,
    kernel: &Kernel,
    (x, y): (&GpuTensor, &GpuTensor),
    (b, pi, po): (usize, usize, usize),
    dims: [usize; 7],
) -> Result<()> {
    let k = key(kernel);
    for (s, len) in chunks(gpu, b, &[pi, po], kernel.entry)? {
        let n = len * po;
        let mut p = Params {
            shape: [0; 8],
            in_st: [0; 8],
            out_st: [0; 8],
            in_off: 0,
            out_off: 0,
            n: n as u32,
            rank: 0,
        };
        p.shape[0] = len as u32;
        for (d, v) in p.shape[1..].iter_mut().zip(dims) {
            *d = v as u32;
        }
        gpu.dispatch(
            &k,
            &[
                range(x, s * pi, len * pi, true),
                range(y, s * po, len * po, false),
            ],
            bytes_of(&p),
            grid(gpu, n.div_ceil(256))?,
        )?;
    }
    Ok(())
}

pub fn window_partition(gpu: &Gpu, x: &GpuTensor, ws: usize, shift: usize) -> Result<GpuTensor> {
    crate::shape::window_partition(x.shape(), ws)?;
    let (b, h, w, c) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
    let (nwh, nww) = (h.div_ceil(ws), w.div_ceil(ws));
    let y = gpu.empty(&[b * nwh * nww, ws * ws, c])?;
    let (pi, po) = (h * w * c, nwh * nww * ws * ws * c);
    let dims = [h, w, c, ws, shift, nwh, nww];
    per_batch(gpu, &WINDOW_PARTITION, (x, &y), (b, pi, po), dims)?;
    Ok(y)
}

pub fn window_unpartition(gpu: &Gpu, x: &GpuTensor, win: Windows) -> Result<GpuTensor> {
    crate::shape::window_unpartition(x.shape(), win)?;
    let (b, WinGrid { h, w, ws }, shift) = (win.batch, win.grid, win.shift);
    let (nwh, nww) = (h.div_ceil(ws), w.div_ceil(ws));
    let c = x.shape()[2];
    let y = gpu.empty(&[b, h, w, c])?;
    let (pi, po) = (nwh * nww * ws * ws * c, h * w * c);
    let dims = [h, w, c, ws, shift, nwh, nww];
    per_batch(gpu, &WINDOW_UNPARTITION, (x, &y), (b, pi, po), dims)?;
    Ok(y)
}

pub fn maxpool2x2(gpu: &Gpu, x: &GpuTensor) -> Result<GpuTensor> {
    crate::shape::maxpool2x2(x.shape())?;
    let (b, h, w, c) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
    let y = gpu.empty(&[b, h / 2, w / 2, c])?;
    let (pi, po) = (h * w * c, (h / 2) * (w / 2) * c);
    per_batch(
        gpu,
        &MAXPOOL2X2,
        (x, &y),
        (b, pi, po),
        [h, w, c, 0, 0, 0, 0],
    )?;
    Ok(y)
}

/// Layout kernels do no arithmetic; a strided copy moves the elements of its iteration shape
/// once each way (its bindings may span more than it touches: narrow, concat).
pub(crate) fn cost(entry: &str, imm: &[u8], _groups: [u32; 3]) -> Work {
    match (entry, read_params::<Params>(imm)) {
        ("copy_rows" | "copy_transpose", Some(p)) => {
            let n: f64 = p.shape[..(p.rank as usize).min(8)]
                .iter()
                .map(|&s| s as f64)
                .product();
            Work {
                flops: 0.0,
                bytes: Some(8.0 * n),
            }
        }
        _ => Work::default(),
    }
}
