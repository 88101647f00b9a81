//! Resampling with PyTorch `F.interpolate` semantics, the mask upsampling chain and max-pooling.

use super::{numel, par_rows, sigmoid, CpuTensor};
use crate::backend::{Interp, MaskPost, MaskUpsample};
use crate::error::Result;

/// Up to four `(source index, weight)` taps of one output coordinate along one axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Taps {
    pub idx: [usize; 4],
    pub w: [f64; 4],
    pub n: usize,
}

/// PyTorch's cubic convolution kernels with `A = −0.75`.
pub(crate) fn cubic_weights(t: f64) -> [f64; 4] {
    const A: f64 = -0.75;
    let c1 = |d: f64| ((A + 2.0) * d - (A + 3.0)) * d * d + 1.0;
    let c2 = |d: f64| ((A * d - 5.0 * A) * d + 8.0 * A) * d - 4.0 * A;
    [c2(t + 1.0), c1(t), c1(1.0 - t), c2(2.0 - t)]
}

/// The taps of output index `o` when resampling an axis of length `inn` to `out`.
pub(crate) fn taps(mode: Interp, inn: usize, out: usize, o: usize) -> Taps {
    let last = inn - 1;
    match mode {
        Interp::Nearest => Taps {
            idx: [((o * inn) / out).min(last), 0, 0, 0],
            w: [1.0, 0.0, 0.0, 0.0],
            n: 1,
        },
        Interp::Bilinear { align_corners } => {
            let src = if align_corners {
                let scale = if out > 1 {
                    last as f64 / (out - 1) as f64
                } else {
                    0.0
                };
                o as f64 * scale
            } else {
                ((o as f64 + 0.5) * (inn as f64 / out as f64) - 0.5).max(0.0)
            };
            let i0 = (src.floor() as usize).min(last);
            let l1 = src - i0 as f64;
            let i1 = if i0 < last { i0 + 1 } else { i0 };
            Taps {
                idx: [i0, i1, 0, 0],
                w: [1.0 - l1, l1, 0.0, 0.0],
                n: 2,
            }
        }
        Interp::Bicubic => {
            let s = (o as f64 + 0.5) * (inn as f64 / out as f64) - 0.5;
            let i = s.floor();
            let w = cubic_weights(s - i);
            let i = i as isize;
            let c = |k: isize| (i - 1 + k).clamp(0, last as isize) as usize;
            Taps {
                idx: [c(0), c(1), c(2), c(3)],
                w,
                n: 4,
            }
        }
    }
}

fn resize_planes(
    src: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    mode: Interp,
) -> Vec<f32> {
    let ty: Vec<Taps> = (0..oh).map(|o| taps(mode, h, oh, o)).collect();
    let tx: Vec<Taps> = (0..ow).map(|o| taps(mode, w, ow, o)).collect();
    let mut out = vec![0f32; planes * oh * ow];
    par_rows(&mut out, ow, |r, dst| {
        let (p, oy) = (r / oh, r % oh);
        let plane = &src[p * h * w..(p + 1) * h * w];
        let t = &ty[oy];
        for (ox, d) in dst.iter_mut().enumerate() {
            let u = &tx[ox];
            let mut acc = 0f64;
            for a in 0..t.n {
                let row = &plane[t.idx[a] * w..(t.idx[a] + 1) * w];
                let mut racc = 0f64;
                for b in 0..u.n {
                    racc += u.w[b] * row[u.idx[b]] as f64;
                }
                acc += t.w[a] * racc;
            }
            *d = acc as f32;
        }
    });
    out
}

pub(super) fn resize(x: &CpuTensor, oh: usize, ow: usize, mode: Interp) -> Result<CpuTensor> {
    crate::shape::resize(&x.shape, oh, ow)?;
    let r = x.shape.len();
    let (h, w) = (x.shape[r - 2], x.shape[r - 1]);
    let planes = numel(&x.shape[..r - 2]);
    let out = resize_planes(x.data(), planes, h, w, oh, ow, mode);
    let mut shape = x.shape.clone();
    shape[r - 2] = oh;
    shape[r - 1] = ow;
    Ok(CpuTensor::new(shape, out))
}

pub(super) fn upsample_mask(x: &CpuTensor, m: &MaskUpsample) -> Result<CpuTensor> {
    crate::shape::upsample_mask(&x.shape, m)?;
    let (s, (ch, cw), (oh, ow), post) = (m.square, m.crop, m.out, m.post);
    let (n, h, w) = (x.shape[0], x.shape[1], x.shape[2]);
    let bil = Interp::Bilinear {
        align_corners: false,
    };
    let big = resize_planes(x.data(), n, h, w, s, s, bil);
    let mut crop = vec![0f32; n * ch * cw];
    par_rows(&mut crop, cw, |r, dst| {
        let (p, y) = (r / ch, r % ch);
        let st = p * s * s + y * s;
        dst.copy_from_slice(&big[st..st + cw]);
    });
    drop(big);
    let mut out = resize_planes(&crop, n, ch, cw, oh, ow, bil);
    match post {
        MaskPost::None => {}
        MaskPost::Sigmoid => par_rows(&mut out, ow, |_, r| {
            r.iter_mut().for_each(|v| *v = sigmoid(*v as f64) as f32)
        }),
        MaskPost::Threshold(t) => par_rows(&mut out, ow, |_, r| {
            r.iter_mut().for_each(|v| {
                *v = if (sigmoid(*v as f64) as f32) > t {
                    1.0
                } else {
                    0.0
                }
            })
        }),
    }
    Ok(CpuTensor::new(vec![n, oh, ow], out))
}

pub(super) fn maxpool2x2(x: &CpuTensor) -> Result<CpuTensor> {
    crate::shape::maxpool2x2(&x.shape)?;
    maxpool2x2_cols(x, 0, x.shape[3])
}

/// [`maxpool2x2`] of channels `start..start + len` only (`(B, H/2, W/2, len)`): the pooled
/// queries of a packed qkv tensor without pooling its keys and values.
pub(super) fn maxpool2x2_cols(x: &CpuTensor, start: usize, len: usize) -> Result<CpuTensor> {
    crate::shape::maxpool2x2(&x.shape)?;
    let (b, h, w, c) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
    if start + len > c {
        return Err(crate::error::Error::shape(
            "maxpool2x2",
            format!("channels {start}..{} of {c}", start + len),
        ));
    }
    let (oh, ow) = (h / 2, w / 2);
    let src = x.data();
    let mut out = super::out_buf(b * oh * ow * len);
    par_rows(&mut out, ow * len, |r, dst| {
        let (bi, oy) = (r / oh, r % oh);
        for ox in 0..ow {
            let at = |dy: usize, dx: usize| {
                let s = ((bi * h + 2 * oy + dy) * w + 2 * ox + dx) * c + start;
                &src[s..s + len]
            };
            let (a, bb, cc, dd) = (at(0, 0), at(0, 1), at(1, 0), at(1, 1));
            let o = &mut dst[ox * len..(ox + 1) * len];
            for (i, m) in o.iter_mut().enumerate() {
                let mut v = f32::NEG_INFINITY;
                for x in [a[i], bb[i], cc[i], dd[i]] {
                    // NaN propagates, as in PyTorch's max-pool.
                    if x > v || x.is_nan() {
                        v = x;
                    }
                }
                *m = v;
            }
        }
    });
    Ok(CpuTensor::new(vec![b, oh, ow, len], out))
}
