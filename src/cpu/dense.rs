//! Dense algebra: linear, batched matmul, conv2d, conv-transpose 2×2.

use gemm::Parallelism;
use rayon::prelude::*;

use super::gemm::{gemm, par, Mat, Product};
#[cfg(target_arch = "x86_64")]
use super::sgemm::{self, Bf16x2, Bias, Elem, Epilogue, PackedB};
use super::{numel, par_rows, CpuTensor};
use crate::backend::{Act, ConvSpec};
use crate::error::Result;

/// Above this many multiply-adds per matrix product, one product uses all threads; below it,
/// independent products of a batch run in parallel with one thread each.
const BIG_GEMM: usize = 1 << 20;

/// Whether this CPU runs the AVX-512 GEMM ([`linear`]'s `fast`).
pub(super) fn fast() -> bool {
    #[cfg(target_arch = "x86_64")]
    return sgemm::available();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `Backend::linear` on the AVX-512 GEMM (`fast`, x86-64 with AVX-512 only) or on the portable
/// path (the `gemm` crate, then the f64 activation pass); the tests run both.
pub(super) fn linear(
    x: &CpuTensor,
    w: &CpuTensor,
    b: Option<&CpuTensor>,
    act: Act,
    residual: Option<&CpuTensor>,
    fast: bool,
) -> Result<CpuTensor> {
    crate::shape::linear(
        &x.shape,
        &w.shape,
        b.map(|b| b.shape.as_slice()),
        residual.map(|r| r.shape.as_slice()),
    )?;
    if w.shape.len() == 3 {
        return grouped((x, w), b, residual, |x, w, b, r| {
            linear(x, w, b, act, r, fast)
        });
    }
    let k = *x.shape.last().unwrap_or(&0);
    let n = w.shape[0];
    let mut shape = x.shape.clone();
    *shape.last_mut().unwrap_or(&mut 0) = n;
    let m = numel(&x.shape[..x.shape.len() - 1]);
    if let Some(wb) = w.bf16_weight() {
        let y = super::bf16::linear(
            x.data(),
            (m, n, k),
            wb,
            b.map(|b| b.data()),
            act,
            residual.map(|r| r.data()),
            fast,
        )?;
        return Ok(CpuTensor::new(shape, y));
    }
    let _ = fast;
    #[cfg(target_arch = "x86_64")]
    let packed;
    let wt = match () {
        #[cfg(target_arch = "x86_64")]
        () if fast && sgemm::available() => match w.packed_weight() {
            Some(p) => Weight::Packed(p.view()),
            None => {
                packed = PackedB::pack_weight(w.data(), n, k)?;
                Weight::Packed(packed.view())
            }
        },
        () => Weight::Plain(w.data()),
    };
    // Every element is written (no accumulation into stale values): a pooled buffer will do.
    let mut out = super::out_buf(m * n);
    linear_rows(
        x.data(),
        (m, n, k),
        wt,
        b.map(|b| b.data()),
        act,
        residual.map(|r| r.data()),
        &mut out,
    )?;
    Ok(CpuTensor::new(shape, out))
}

/// The `(N, K)` weight of one linear as a GEMM operand: plain row-major values (the portable
/// path, the `gemm` crate) or the AVX-512 GEMM's packed panels.
#[derive(Clone, Copy)]
pub(super) enum Weight<'a> {
    Plain(&'a [f32]),
    #[cfg(target_arch = "x86_64")]
    Packed(sgemm::PackedRef<'a>),
    /// The bf16 GEMM's packed pairs (AVX512_BF16): the activations are rounded as packed.
    #[cfg(target_arch = "x86_64")]
    PackedBf16(sgemm::PackedRef<'a, Bf16x2>),
}

/// [`linear_rows`] on the AVX-512 GEMM with the epilogue fused (f32 or bf16 pairs).
#[cfg(target_arch = "x86_64")]
fn linear_packed<T: Elem>(
    xd: &[f32],
    (m, n, k): (usize, usize, usize),
    pb: sgemm::PackedRef<'_, T>,
    bias: Option<&[f32]>,
    act: Act,
    residual: Option<&[f32]>,
    out: &mut [f32],
) -> Result<()> {
    let epi = Epilogue {
        bias: bias.map_or(Bias::None, Bias::Col),
        act,
        residual: residual.map(|r| (r, n)),
        ..Epilogue::default()
    };
    let top = rayon::current_thread_index().is_none();
    sgemm::sgemm(m, n, k, Mat::rm(xd, k), pb, out, n, epi, top)
}

/// `out (m×n) = act(x (m×k) · Wᵀ + bias) + residual`, every element written. Packed weights
/// run on the AVX-512 GEMM with the epilogue fused; plain ones on the portable path: without an
/// activation, bias and residual go into the GEMM's initial accumulator; with one, only the
/// bias does and the activation (then the residual) follows in one pass.
pub(super) fn linear_rows(
    xd: &[f32],
    (m, n, k): (usize, usize, usize),
    w: Weight<'_>,
    bias: Option<&[f32]>,
    act: Act,
    residual: Option<&[f32]>,
    out: &mut [f32],
) -> Result<()> {
    let wd = match w {
        #[cfg(target_arch = "x86_64")]
        Weight::Packed(pb) => return linear_packed(xd, (m, n, k), pb, bias, act, residual, out),
        #[cfg(target_arch = "x86_64")]
        Weight::PackedBf16(pb) => {
            return linear_packed(xd, (m, n, k), pb, bias, act, residual, out)
        }
        Weight::Plain(wd) => wd,
    };
    let fuse_res = act == Act::None && residual.is_some();
    match (bias, residual) {
        (Some(bias), Some(r)) if fuse_res => par_rows(out, n, |i, dst| {
            let r = &r[i * n..(i + 1) * n];
            dst.iter_mut()
                .zip(r.iter().zip(bias))
                .for_each(|(o, (&r, &b))| *o = r + b)
        }),
        (None, Some(r)) if fuse_res => out.copy_from_slice(&r[..m * n]),
        (Some(bias), _) => par_rows(out, n, |_, dst| dst.copy_from_slice(bias)),
        (None, _) => {}
    }
    let accumulate = bias.is_some() || fuse_res;
    gemm(
        Product::new((m, n, k), Mat::rm(xd, k), Mat::rm_t(wd, k)).accumulate(accumulate),
        out,
        n,
        par(),
    )?;
    let res = if fuse_res { None } else { residual };
    if res.is_some() || act != Act::None {
        par_rows(out, n, |row, dst| {
            let r = res.map(|r| &r[row * n..(row + 1) * n]);
            if act != Act::None {
                for v in dst.iter_mut() {
                    *v = super::activation(act, *v);
                }
            }
            if let Some(r) = r {
                for j in 0..dst.len() {
                    dst[j] += r[j];
                }
            }
        });
    }
    Ok(())
}

/// A grouped `linear` (`w (G, N, K)`): group `g`'s rows of `x`, its weight, bias row and
/// residual rows through `one` (the plain linear), one group after the other (the reference:
/// the groups are the decoder's few per-token MLPs).
fn grouped(
    (x, w): (&CpuTensor, &CpuTensor),
    b: Option<&CpuTensor>,
    residual: Option<&CpuTensor>,
    one: impl Fn(&CpuTensor, &CpuTensor, Option<&CpuTensor>, Option<&CpuTensor>) -> Result<CpuTensor>,
) -> Result<CpuTensor> {
    let (g, m, n, k) = crate::shape::linear_dims(&x.shape, &w.shape);
    let part = |t: &CpuTensor, i: usize, shape: Vec<usize>| {
        let len = numel(&shape);
        CpuTensor::new(shape, t.data()[i * len..(i + 1) * len].to_vec())
    };
    let mut out = Vec::with_capacity(g * m * n);
    for i in 0..g {
        let y = one(
            &part(x, i, vec![m, k]),
            &part(w, i, vec![n, k]),
            b.map(|b| part(b, i, vec![n])).as_ref(),
            residual.map(|r| part(r, i, vec![m, n])).as_ref(),
        )?;
        out.extend_from_slice(y.data());
    }
    let mut shape = x.shape.clone();
    *shape.last_mut().unwrap_or(&mut 0) = n;
    Ok(CpuTensor::new(shape, out))
}

pub(super) fn matmul(a: &CpuTensor, b: &CpuTensor, trans_b: bool, alpha: f32) -> Result<CpuTensor> {
    crate::shape::matmul(&a.shape, &b.shape, trans_b)?;
    let (batch, m, k) = (a.shape[0], a.shape[1], a.shape[2]);
    let (bb, n) = (b.shape[0], if trans_b { b.shape[1] } else { b.shape[2] });
    let mut out = vec![0f32; batch * m * n];
    let (ad, bd) = (a.data(), b.data());
    #[cfg(target_arch = "x86_64")]
    if sgemm::available() && m * n > 0 {
        let bmat = |bi: usize| {
            let bs = &bd[bi * k * n..(bi + 1) * k * n];
            if trans_b {
                Mat::rm_t(bs, k)
            } else {
                Mat::rm(bs, n)
            }
        };
        let shared = if bb == 1 {
            Some(PackedB::pack(bmat(0), k, n)?)
        } else {
            None
        };
        let epi = Epilogue {
            alpha,
            ..Epilogue::default()
        };
        let one = |i: usize, dst: &mut [f32], par: bool| -> Result<()> {
            let am = Mat::rm(&ad[i * m * k..(i + 1) * m * k], k);
            let own;
            let pb = match &shared {
                Some(p) => p.view(),
                None => {
                    own = PackedB::pack(bmat(i), k, n)?;
                    own.view()
                }
            };
            sgemm::sgemm(m, n, k, am, pb, dst, n, epi, par)
        };
        let top = rayon::current_thread_index().is_none();
        if m * n * k >= BIG_GEMM || batch == 1 || !top {
            for (i, dst) in out.chunks_mut(m * n).enumerate() {
                one(i, dst, top)?;
            }
        } else {
            out.par_chunks_mut(m * n)
                .enumerate()
                .try_for_each(|(i, dst)| one(i, dst, false))?;
        }
        return Ok(CpuTensor::new(vec![batch, m, n], out));
    }
    let one = |i: usize, dst: &mut [f32], p: Parallelism| -> Result<()> {
        let am = Mat::rm(&ad[i * m * k..(i + 1) * m * k], k);
        let bi = if bb == 1 { 0 } else { i };
        let bs = &bd[bi * k * n..(bi + 1) * k * n];
        let bm = if trans_b {
            Mat::rm_t(bs, k)
        } else {
            Mat::rm(bs, n)
        };
        gemm(Product::new((m, n, k), am, bm).scale(alpha), dst, n, p)
    };
    if m * n == 0 {
        return Ok(CpuTensor::new(vec![batch, m, n], out));
    }
    if m * n * k >= BIG_GEMM || batch == 1 {
        for (i, dst) in out.chunks_mut(m * n).enumerate() {
            one(i, dst, par())?;
        }
    } else {
        out.par_chunks_mut(m * n)
            .enumerate()
            .try_for_each(|(i, dst)| one(i, dst, Parallelism::None))?;
    }
    Ok(CpuTensor::new(vec![batch, m, n], out))
}

pub(super) fn conv2d(x: &CpuTensor, c: &ConvSpec<'_, CpuTensor>) -> Result<CpuTensor> {
    crate::shape::conv2d(x, c, None)?;
    let ConvSpec { w, b, stride, pad } = *c;
    // A bf16 weight: the bf16 GEMM where the CPU has AVX512_BF16 (below), else the f32
    // convolution on rounded operands.
    let bf = w.bf16_weight();
    #[cfg(target_arch = "x86_64")]
    let bf16_gemm = bf.is_some() && sgemm::available_bf16();
    #[cfg(not(target_arch = "x86_64"))]
    let bf16_gemm = false;
    if let (Some(wb), false) = (bf, bf16_gemm) {
        return super::bf16::conv2d(x, c, wb);
    }
    let (bn, ci, h, wd) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
    let (co, kh, kw) = (w.shape[0], w.shape[2], w.shape[3]);
    let oh = (h + 2 * pad - kh) / stride + 1;
    let ow = (wd + 2 * pad - kw) / stride + 1;
    let (ohw, hw) = (oh * ow, h * wd);
    let mut out = vec![0f32; bn * co * ohw];
    if out.is_empty() {
        return Ok(CpuTensor::new(vec![bn, co, oh, ow], out));
    }
    let xd = x.data();
    let pointwise = kh == 1 && kw == 1 && stride == 1 && pad == 0;
    let kk = ci * kh * kw;
    let g = Im2col::new(x, c);
    #[cfg(target_arch = "x86_64")]
    if sgemm::available() {
        // On the AVX-512 GEMM (f32 accumulation, the bias in its epilogue): a `kh × kw` conv
        // pixel-major ([`conv_pixel_major`]); a pointwise one as out[b] (O × HW) = W (O × I) ·
        // x[b] (I × HW), the image itself the B operand. bf16: the weight widened (exact), both
        // operands rounded to bf16 pairs as they are packed.
        let widened;
        let wdata: &[f32] = match bf {
            Some(wb) if bf16_gemm => {
                widened = super::bf16::widened(wb);
                &widened
            }
            _ => w.data(),
        };
        if !pointwise {
            let bias = b.map(|b| b.data());
            return if bf16_gemm {
                conv_pixel_major::<Bf16x2>(x, (wdata, co), bias, &g, &mut out)
                    .map(|()| CpuTensor::new(vec![bn, co, oh, ow], out))
            } else {
                conv_pixel_major::<f32>(x, (wdata, co), bias, &g, &mut out)
                    .map(|()| CpuTensor::new(vec![bn, co, oh, ow], out))
            };
        }
        let epi = Epilogue {
            bias: b.map_or(Bias::None, |b| Bias::Row(b.data())),
            ..Epilogue::default()
        };
        let top = rayon::current_thread_index().is_none();
        for (s, dst) in out.chunks_mut(co * ohw).enumerate() {
            let src = &xd[s * ci * hw..(s + 1) * ci * hw];
            let a = Mat::rm(wdata, kk);
            if bf16_gemm {
                let pb = PackedB::<Bf16x2>::pack_rounded(Mat::rm(src, ohw), kk, ohw)?;
                sgemm::sgemm(co, ohw, kk, a, pb.view(), dst, ohw, epi, top)?;
            } else {
                let pb = PackedB::pack(Mat::rm(src, ohw), kk, ohw)?;
                sgemm::sgemm(co, ohw, kk, a, pb.view(), dst, ohw, epi, top)?;
            }
        }
        return Ok(CpuTensor::new(vec![bn, co, oh, ow], out));
    }
    if pointwise {
        // Pointwise: out[b] (O × HW) = W (O × I) · x[b] (I × HW), f32 GEMM.
        for (s, dst) in out.chunks_mut(co * ohw).enumerate() {
            let xs = &xd[s * ci * hw..(s + 1) * ci * hw];
            if let Some(b) = b {
                for (o, row) in dst.chunks_mut(ohw).enumerate() {
                    row.fill(b.data()[o]);
                }
            }
            gemm(
                Product::new((co, ohw, ci), Mat::rm(w.data(), ci), Mat::rm(xs, hw))
                    .accumulate(b.is_some()),
                dst,
                ohw,
                par(),
            )?;
        }
    } else {
        // Elsewhere: im2col in f64, then an f64 GEMM (the portable path).
        let wf: Vec<f64> = w.data().iter().map(|&v| v as f64).collect();
        let mut cols = vec![0f64; kk * ohw];
        let mut acc = vec![0f64; co * ohw];
        for (s, dst) in out.chunks_mut(co * ohw).enumerate() {
            g.fill(&xd[s * ci * hw..(s + 1) * ci * hw], &mut cols);
            gemm(
                Product::new((co, ohw, kk), Mat::rm(&wf, kk), Mat::rm(&cols, ohw)),
                &mut acc,
                ohw,
                par(),
            )?;
            for (o, (drow, arow)) in dst.chunks_mut(ohw).zip(acc.chunks(ohw)).enumerate() {
                let bv = b.map(|b| b.data()[o] as f64).unwrap_or(0.0);
                for (d, a) in drow.iter_mut().zip(arow) {
                    *d = (*a + bv) as f32;
                }
            }
        }
    }
    Ok(CpuTensor::new(vec![bn, co, oh, ow], out))
}

/// Output pixels per task of [`conv_pixel_major`]: a block's patch rows (`ROWS × K` f32, at
/// most 256 KiB for the model's K ≤ 576) stay in L2 between the copy and the GEMM.
#[cfg(target_arch = "x86_64")]
const CONV_ROWS: usize = 112;

/// A `kh × kw` convolution (any stride, zero padding) as pixel-major GEMMs on the AVX-512
/// kernel: `outᵀ (OH·OW × O) = P (OH·OW × K) · W'ᵀ (K × O)`, with `K = kh·kw·I` ordered
/// `(ky, kx, c)`. The input goes once into a zero-padded NHWC copy, so each patch row `P[p]` is
/// `kh` contiguous runs of `kw·I` values; blocks of [`CONV_ROWS`] output pixels run as
/// independent tasks (one thread each: build the block's patch rows, one GEMM with the bias in
/// its epilogue), and a last pass transposes `outᵀ` to NCHW. Compared with the channel-major
/// im2col (`O × OH·OW` outputs from a `K × OH·OW` column matrix) it never materialises the
/// whole patch matrix nor packs it, and keeps the GEMM's long axis on the pixels: the decoder's
/// small-channel 3×3 convs at S/4 (32 → 64 → 32 channels) ran at a few % of the FMA peak that
/// way. f32 accumulation; `T` = [`Bf16x2`] rounds both operands to bf16 as they are packed.
#[cfg(target_arch = "x86_64")]
fn conv_pixel_major<T: Elem>(
    x: &CpuTensor,
    (w, co): (&[f32], usize),
    bias: Option<&[f32]>,
    g: &Im2col,
    out: &mut [f32],
) -> Result<()>
where
    PackedB<T>: PackRows,
{
    let (h, wd, kh, kw, stride, pad) = (g.h, g.wd, g.kh, g.kw, g.stride, g.pad);
    let (ci, oh, ow) = (x.shape[1], g.oh, g.ow);
    let (hp, wp) = (h + 2 * pad, wd + 2 * pad);
    let k = kh * kw * ci;
    let ohw = oh * ow;
    // W (O, I, kh, kw) → W' (O, kh, kw, I): the patch rows' (ky, kx, c) order; B = W'ᵀ.
    let mut wp_t = vec![0f32; co * k];
    for o in 0..co {
        for c in 0..ci {
            for ky in 0..kh {
                for kx in 0..kw {
                    wp_t[o * k + (ky * kw + kx) * ci + c] = w[((o * ci + c) * kh + ky) * kw + kx];
                }
            }
        }
    }
    let pb = PackedB::<T>::pack_rows(Mat::rm_t(&wp_t, k), k, co)?;
    let epi = Epilogue {
        bias: bias.map_or(Bias::None, Bias::Col),
        ..Epilogue::default()
    };
    let mut padded = vec![0f32; hp * wp * ci];
    let mut t = vec![0f32; ohw * co];
    let xd = x.data();
    for (s, dst) in out.chunks_mut(co * ohw).enumerate() {
        let xs = &xd[s * ci * h * wd..(s + 1) * ci * h * wd];
        // NCHW → zero-padded NHWC (the border stays zero from the allocation).
        padded
            .par_chunks_mut(wp * ci)
            .skip(pad)
            .take(h)
            .enumerate()
            .for_each(|(y, row)| {
                for c in 0..ci {
                    let src = &xs[(c * h + y) * wd..(c * h + y + 1) * wd];
                    for (xx, &v) in src.iter().enumerate() {
                        row[(xx + pad) * ci + c] = v;
                    }
                }
            });
        let padded = &padded;
        t.par_chunks_mut(CONV_ROWS * co)
            .enumerate()
            .try_for_each_init(
                || vec![0f32; CONV_ROWS * k],
                |patch, (blk, tb)| -> Result<()> {
                    let p0 = blk * CONV_ROWS;
                    let rows = tb.len() / co;
                    for r in 0..rows {
                        let (oy, ox) = ((p0 + r) / ow, (p0 + r) % ow);
                        let prow = &mut patch[r * k..(r + 1) * k];
                        for ky in 0..kh {
                            let at = ((oy * stride + ky) * wp + ox * stride) * ci;
                            prow[ky * kw * ci..(ky + 1) * kw * ci]
                                .copy_from_slice(&padded[at..at + kw * ci]);
                        }
                    }
                    sgemm::sgemm(
                        rows,
                        co,
                        k,
                        Mat::rm(&patch[..rows * k], k),
                        pb.view(),
                        tb,
                        co,
                        epi,
                        false,
                    )
                },
            )?;
        // outᵀ (OH·OW × O) → out (O × OH·OW).
        let t = &t;
        dst.par_chunks_mut(ohw).enumerate().for_each(|(o, row)| {
            for (p, d) in row.iter_mut().enumerate() {
                *d = t[p * co + o];
            }
        });
    }
    Ok(())
}

/// The weight packing of [`conv_pixel_major`] for either operand element.
#[cfg(target_arch = "x86_64")]
trait PackRows: Sized {
    fn pack_rows(b: Mat<'_, f32>, k: usize, n: usize) -> Result<Self>;
}
#[cfg(target_arch = "x86_64")]
impl PackRows for PackedB<f32> {
    fn pack_rows(b: Mat<'_, f32>, k: usize, n: usize) -> Result<Self> {
        PackedB::pack(b, k, n)
    }
}
#[cfg(target_arch = "x86_64")]
impl PackRows for PackedB<Bf16x2> {
    fn pack_rows(b: Mat<'_, f32>, k: usize, n: usize) -> Result<Self> {
        PackedB::<Bf16x2>::pack_rounded(b, k, n)
    }
}

/// The im2col of one image of a `kh × kw` convolution: row `(c, ky, kx)` of `cols`
/// (`I·kh·kw × OH·OW`) holds input channel `c` at offset `(ky, kx)` of every output position
/// (zero where the window overhangs the zero padding).
struct Im2col {
    h: usize,
    wd: usize,
    kh: usize,
    kw: usize,
    oh: usize,
    ow: usize,
    stride: usize,
    pad: usize,
}

impl Im2col {
    /// The im2col of conv `c` on the NCHW input `x` (shapes checked by the caller).
    fn new(x: &CpuTensor, c: &ConvSpec<'_, CpuTensor>) -> Self {
        let (h, wd) = (x.shape[2], x.shape[3]);
        let (kh, kw) = (c.w.shape[2], c.w.shape[3]);
        let (stride, pad) = (c.stride, c.pad);
        Im2col {
            oh: (h + 2 * pad - kh) / stride + 1,
            ow: (wd + 2 * pad - kw) / stride + 1,
            h,
            wd,
            kh,
            kw,
            stride,
            pad,
        }
    }
    fn fill<T: Copy + Send + Sync + From<f32>>(&self, xs: &[f32], cols: &mut [T]) {
        let Im2col {
            h,
            wd,
            kh,
            kw,
            oh,
            ow,
            stride,
            pad,
        } = *self;
        let hw = h * wd;
        let zero = T::from(0.0);
        cols.par_chunks_mut(oh * ow)
            .enumerate()
            .for_each(|(r, row)| {
                let (c, ky, kx) = (r / (kh * kw), (r / kw) % kh, r % kw);
                for oy in 0..oh {
                    let iy = (oy * stride + ky) as isize - pad as isize;
                    let dst = &mut row[oy * ow..(oy + 1) * ow];
                    if iy < 0 || iy >= h as isize {
                        dst.fill(zero);
                        continue;
                    }
                    let src = &xs[c * hw + iy as usize * wd..c * hw + (iy as usize + 1) * wd];
                    for (ox, d) in dst.iter_mut().enumerate() {
                        let ix = (ox * stride + kx) as isize - pad as isize;
                        *d = if ix < 0 || ix >= wd as isize {
                            zero
                        } else {
                            T::from(src[ix as usize])
                        };
                    }
                }
            });
    }
}

pub(super) fn conv_transpose2x2(
    x: &CpuTensor,
    w: &CpuTensor,
    b: Option<&CpuTensor>,
) -> Result<CpuTensor> {
    crate::shape::conv_transpose2x2(&x.shape, &w.shape, b.map(|b| b.shape.as_slice()), None)?;
    let (bn, ci, h, wd) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
    let co = w.shape[1];
    let hw = h * wd;
    let (oh, ow) = (2 * h, 2 * wd);
    // Y (O·4 × HW) = Wᵀ (O·4 × I) · X (I × HW), in f64; W viewed as (I, O·4) row-major.
    let r = co * 4;
    let wf: Vec<f64> = w.data().iter().map(|&v| v as f64).collect();
    let bias = b.map(|b| b.data());
    let mut out = vec![0f32; bn * co * oh * ow];
    if out.is_empty() {
        return Ok(CpuTensor::new(vec![bn, co, oh, ow], out));
    }
    let mut y = vec![0f64; r * hw];
    for (s, dst) in out.chunks_mut(co * oh * ow).enumerate() {
        let xs: Vec<f64> = x.data()[s * ci * hw..(s + 1) * ci * hw]
            .iter()
            .map(|&v| v as f64)
            .collect();
        gemm(
            Product::new((r, hw, ci), Mat::rm_t(&wf, r), Mat::rm(&xs, hw)),
            &mut y,
            hw,
            par(),
        )?;
        par_rows(dst, oh * ow, |o, plane| {
            let bv = bias.map(|b| b[o] as f64).unwrap_or(0.0);
            for yy in 0..h {
                for xx in 0..wd {
                    for i in 0..2 {
                        for j in 0..2 {
                            let v = y[(o * 4 + i * 2 + j) * hw + yy * wd + xx];
                            plane[(2 * yy + i) * ow + 2 * xx + j] = (v + bv) as f32;
                        }
                    }
                }
            }
        });
    }
    Ok(CpuTensor::new(vec![bn, co, oh, ow], out))
}
