//! Window partition / unpartition with cyclic roll and zero padding.

use super::attention::{TokenMap, Windowed, PAD};
use super::{par_rows, CpuTensor};
use crate::backend::{AttnSpec, Cols, Qkv, WinGrid, WindowAttn, Windows};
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
    let mut out = super::out_buf(b * nwh * nww * ws * ws * c);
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

/// [`crate::backend::Backend::window_attention`]: the definition (max-pool q for q-pool,
/// partition q, k, v on their grids with padded tokens = the pad row, attention per window,
/// reassemble) evaluated without the partition and reassembly copies: the attention reads each
/// window's tokens through a row map of its grid ([`token_rows`], the index arithmetic of
/// [`partition_padded`]) and writes each output row back to its grid row (that of
/// [`unpartition`]). The q-pool stays an explicit max-pool. `tests` checks this against the
/// explicit composition.
pub(super) fn window_attention(
    qkv: Qkv<'_, CpuTensor>,
    spec: &AttnSpec<'_, CpuTensor>,
    win: &WindowAttn<'_, CpuTensor>,
    bf16: bool,
) -> Result<CpuTensor> {
    window_attention_on(qkv, spec, win, bf16, super::attention::Path::Fast)
}

/// [`window_attention`] on a given attention path (the tests compare them).
pub(super) fn window_attention_on(
    qkv: Qkv<'_, CpuTensor>,
    spec: &AttnSpec<'_, CpuTensor>,
    win: &WindowAttn<'_, CpuTensor>,
    bf16: bool,
    path: super::attention::Path,
) -> Result<CpuTensor> {
    let out_shape = crate::shape::window_attention_of(&qkv, spec, win)?;
    let Qkv { q, k, v } = qkv;
    let pad = win.pad.map(|p| p.data());
    // Pooled queries: only Q's columns are pooled.
    let pooled;
    let (qt, qstart): (&CpuTensor, usize) = if win.q_pool {
        let c = q.t.shape[q.t.shape.len() - 1];
        let full = CpuTensor {
            shape: vec![win.batch, 2 * win.q.h, 2 * win.q.w, c],
            data: q.t.data.clone(),
        };
        pooled = super::resample::maxpool2x2_cols(&full, q.start, q.len)?;
        (&pooled, 0)
    } else {
        (q.t, q.start)
    };
    let qrows = token_rows(win.batch, win.q, win.shift)?;
    let kvrows = if win.kv == win.q {
        None
    } else {
        Some(token_rows(win.batch, win.kv, win.shift)?)
    };
    let groups = win.batch * win.q.h.div_ceil(win.q.ws) * win.q.w.div_ceil(win.q.ws);
    let (nq, nk) = (win.q.ws * win.q.ws, win.kv.ws * win.kv.ws);
    let w = Windowed {
        q: TokenMap { rows: &qrows, pad },
        kv: TokenMap {
            rows: kvrows.as_deref().unwrap_or(&qrows),
            pad,
        },
        out_rows: win.batch * win.q.h * win.q.w,
    };
    let qc = Cols::new(qt, qstart, q.len);
    let data = super::attention::attend(&qc, &k, &v, spec, groups, nq, nk, Some(w), bf16, path)?;
    Ok(CpuTensor::new(out_shape, data))
}

/// The grid row that holds token `p` of window `g` (windows row-major per batch item, tokens
/// row-major inside a window), as `rows[g·ws² + p]`, after the cyclic roll by `shift`: what
/// [`partition_padded`] copies from; [`PAD`] where a window overhangs the grid.
fn token_rows(b: usize, g: WinGrid, shift: usize) -> Result<Vec<u32>> {
    let (nwh, nww, ws) = (g.h.div_ceil(g.ws), g.w.div_ceil(g.ws), g.ws);
    if b * g.h * g.w >= PAD as usize {
        return Err(crate::error::Error::shape(
            "window_attention",
            format!(
                "a grid of {b}·{}·{} rows is too large for the CPU row map",
                g.h, g.w
            ),
        ));
    }
    let mut rows = Vec::with_capacity(b * nwh * nww * ws * ws);
    for bi in 0..b {
        for wy in 0..nwh {
            for wx in 0..nww {
                for r in 0..ws {
                    for col in 0..ws {
                        let (y, x) = (wy * ws + r, wx * ws + col);
                        rows.push(if y < g.h && x < g.w {
                            let (sy, sx) = ((y + shift) % g.h, (x + shift) % g.w);
                            ((bi * g.h + sy) * g.w + sx) as u32
                        } else {
                            PAD
                        });
                    }
                }
            }
        }
    }
    Ok(rows)
}

pub(super) fn unpartition(x: &CpuTensor, win: Windows) -> Result<CpuTensor> {
    crate::shape::window_unpartition(&x.shape, win)?;
    let (b, WinGrid { h, w, ws }, shift) = (win.batch, win.grid, win.shift);
    let (nwh, nww) = (h.div_ceil(ws), w.div_ceil(ws));
    let (n, c) = (x.shape[1], x.shape[2]);
    let src = x.data();
    let mut out = super::out_buf(b * h * w * c);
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
