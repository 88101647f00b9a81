//! Window partition / unpartition with cyclic roll and zero padding.

use std::sync::Arc;

use super::{par_rows, CpuTensor};
use crate::backend::{AttnSpec, Cols, WinGrid, WindowAttn};
use crate::error::Result;

pub(super) fn partition(x: &CpuTensor, ws: usize, shift: usize) -> Result<CpuTensor> {
    partition_padded(x, ws, shift, None)
}

/// [`partition`] with padded tokens set to `pad` (a row of `C` values) instead of zeros.
pub(super) fn partition_padded(
    x: &CpuTensor,
    ws: usize,
    shift: usize,
    pad: Option<&[f32]>,
) -> Result<CpuTensor> {
    crate::shape::window_partition(&x.shape, ws)?;
    let (b, h, w, c) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
    let (nwh, nww) = (h.div_ceil(ws), w.div_ceil(ws));
    let src = x.data();
    let mut out = vec![0f32; b * nwh * nww * ws * ws * c];
    // One row per (window, token row r): ws tokens of c channels.
    par_rows(&mut out, ws * c, |row, dst| {
        let (win, r) = (row / ws, row % ws);
        let (bi, wy, wx) = (win / (nwh * nww), (win / nww) % nwh, win % nww);
        let y = wy * ws + r;
        for col in 0..ws {
            let xx = wx * ws + col;
            let d = &mut dst[col * c..(col + 1) * c];
            if y < h && xx < w {
                let (sy, sx) = ((y + shift) % h, (xx + shift) % w);
                let s = ((bi * h + sy) * w + sx) * c;
                d.copy_from_slice(&src[s..s + c]);
            } else if let Some(p) = pad {
                d.copy_from_slice(p);
            } else {
                d.fill(0.0);
            }
        }
    });
    Ok(CpuTensor::new(vec![b * nwh * nww, ws * ws, c], out))
}

/// The reference of [`crate::backend::Backend::window_attention`], its definition spelled out:
/// max-pool q (q-pool), partition q, k, v on their grids (padded tokens = the pad row), the plain
/// attention, reassemble.
pub(super) fn window_attention(
    q: Cols<'_, CpuTensor>,
    k: Cols<'_, CpuTensor>,
    v: Cols<'_, CpuTensor>,
    spec: &AttnSpec<'_, CpuTensor>,
    win: &WindowAttn<'_, CpuTensor>,
) -> Result<CpuTensor> {
    crate::shape::window_attention_of(&q, &k, &v, spec, win)?;
    let pad = win.pad.map(|p| p.data());
    let part = |t: &CpuTensor, g: WinGrid| -> Result<CpuTensor> {
        let c = t.shape[t.shape.len() - 1];
        let grid = CpuTensor {
            shape: vec![win.batch, g.h, g.w, c],
            data: t.data.clone(),
        };
        partition_padded(&grid, g.ws, win.shift, pad)
    };
    let qp = if win.q_pool {
        let c = q.t.shape[q.t.shape.len() - 1];
        let full = CpuTensor {
            shape: vec![win.batch, 2 * win.q.h, 2 * win.q.w, c],
            data: q.t.data.clone(),
        };
        part(&super::resample::maxpool2x2(&full)?, win.q)?
    } else {
        part(q.t, win.q)?
    };
    let kp = part(k.t, win.kv)?;
    // v is usually the same tensor as k (a packed qkv): partition it once.
    let vp = if Arc::ptr_eq(&k.t.data, &v.t.data) && k.t.shape == v.t.shape {
        kp.clone()
    } else {
        part(v.t, win.kv)?
    };
    let o = super::attention::attention(
        Cols::new(&qp, q.start, q.len),
        Cols::new(&kp, k.start, k.len),
        Cols::new(&vp, v.start, v.len),
        spec,
    )?;
    unpartition(&o, win.batch, win.q.h, win.q.w, win.q.ws, win.shift)
}

pub(super) fn unpartition(
    x: &CpuTensor,
    b: usize,
    h: usize,
    w: usize,
    ws: usize,
    shift: usize,
) -> Result<CpuTensor> {
    crate::shape::window_unpartition(&x.shape, b, h, w, ws)?;
    let (nwh, nww) = (h.div_ceil(ws), w.div_ceil(ws));
    let (n, c) = (x.shape[1], x.shape[2]);
    let src = x.data();
    let mut out = vec![0f32; b * h * w * c];
    par_rows(&mut out, w * c, |row, dst| {
        let (bi, y) = (row / h, row % h);
        // Roll by +shift: out[y, x] = grid[(y − shift) mod h, (x − shift) mod w].
        let gy = (y + h - shift % h) % h;
        let (wy, r) = (gy / ws, gy % ws);
        for xx in 0..w {
            let gx = (xx + w - shift % w) % w;
            let (wx, col) = (gx / ws, gx % ws);
            let win = (bi * nwh + wy) * nww + wx;
            let s = (win * n + r * ws + col) * c;
            dst[xx * c..(xx + 1) * c].copy_from_slice(&src[s..s + c]);
        }
    });
    Ok(CpuTensor::new(vec![b, h, w, c], out))
}
