//! Window partition / unpartition with cyclic roll and zero padding.

use super::{par_rows, CpuTensor};
use crate::error::Result;

pub(super) fn partition(x: &CpuTensor, ws: usize, shift: usize) -> Result<CpuTensor> {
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
            } else {
                d.fill(0.0);
            }
        }
    });
    Ok(CpuTensor::new(vec![b * nwh * nww, ws * ws, c], out))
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
