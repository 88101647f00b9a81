//! The scale space: Gaussian kernels and the register-blocked separable blur (BORDER_REFLECT_101),
//! octave downsampling and differences of Gaussians.

use super::*;

#[inline]
pub(super) fn reflect101(mut p: i64, n: i64) -> usize {
    if n == 1 {
        return 0;
    }
    loop {
        if p < 0 {
            p = -p;
        } else if p >= n {
            p = 2 * n - 2 - p;
        } else {
            return p as usize;
        }
    }
}

/// `getGaussianKernel(cvRound(σ·8 + 1) | 1, σ)` for float images.
pub(super) fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    let ks = (((sigma as f64) * 8.0 + 1.0).round() as usize) | 1;
    let c = (ks / 2) as f64;
    let s2 = -0.5 / (sigma as f64 * sigma as f64);
    let v: Vec<f64> = (0..ks)
        .map(|i| ((i as f64 - c).powi(2) * s2).exp())
        .collect();
    let sum: f64 = v.iter().sum();
    v.iter().map(|x| (x / sum) as f32).collect()
}

/// Columns per register-blocked step of the blur: 32 accumulators stay in vector registers
/// while every tap is added, in tap order, exactly like a plain `out += v * w` loop over taps.
pub(super) const BLUR_BLOCK: usize = 32;

simd_dispatch! {
    pub(super) fn blur_rows(src: &[f32], w: usize, k: &[f32], xidx: &[usize], buf: &mut [f32], dst: &mut [f32]) {
        // horizontal pass, one row at a time, from a reflected copy of the row
        let r = (k.len() - 1) / 2;
        for (row, out) in src.chunks_exact(w).zip(dst.chunks_exact_mut(w)) {
            buf[r..r + w].copy_from_slice(row);
            for b in (0..r).chain(r + w..buf.len()) {
                buf[b] = row[xidx[b]];
            }
            let mut x = 0;
            while x + BLUR_BLOCK <= w {
                let mut acc = [0f32; BLUR_BLOCK];
                for (kk, &wk) in k.iter().enumerate() {
                    let s = &buf[x + kk..x + kk + BLUR_BLOCK];
                    for l in 0..BLUR_BLOCK {
                        acc[l] += s[l] * wk;
                    }
                }
                out[x..x + BLUR_BLOCK].copy_from_slice(&acc);
                x += BLUR_BLOCK;
            }
            for (x, o) in out.iter_mut().enumerate().skip(x) {
                let mut a = 0f32;
                for (kk, &wk) in k.iter().enumerate() {
                    a += buf[x + kk] * wk;
                }
                *o = a;
            }
        }
    }
}

simd_dispatch! {
    pub(super) fn blur_cols(src: &[f32], w: usize, h: usize, k: &[f32], ys: &mut [usize], dst: &mut Vec<f32>) {
        let r = (k.len() / 2) as i64;
        for y in 0..h {
            for (kk, sy) in ys.iter_mut().enumerate() {
                *sy = reflect101(y as i64 + kk as i64 - r, h as i64) * w;
            }
            let mut x = 0;
            while x + BLUR_BLOCK <= w {
                let mut acc = [0f32; BLUR_BLOCK];
                for (&wk, &sy) in k.iter().zip(ys.iter()) {
                    let s = &src[sy + x..sy + x + BLUR_BLOCK];
                    for l in 0..BLUR_BLOCK {
                        acc[l] += s[l] * wk;
                    }
                }
                dst.extend_from_slice(&acc);
                x += BLUR_BLOCK;
            }
            for x in x..w {
                let mut a = 0f32;
                for (&wk, &sy) in k.iter().zip(ys.iter()) {
                    a += src[sy + x] * wk;
                }
                dst.push(a);
            }
        }
    }
}

/// Separable Gaussian blur, BORDER_REFLECT_101 (OpenCV's `GaussianBlur` default). Each output
/// is `((0 + v₀w₀) + v₁w₁) + …` over the taps in order, first along rows, then along columns.
/// `tmp` is scratch space for the row pass (reused across calls).
pub(super) fn gaussian_blur(src: &Grid, sigma: f32, tmp: &mut Vec<f32>) -> Grid {
    let k = gaussian_kernel(sigma);
    let r = (k.len() / 2) as i64;
    let (w, h) = (src.w, src.h);
    if w == 0 || h == 0 {
        return src.clone();
    }
    tmp.resize(w * h, 0.0);
    let tmp = &mut tmp[..w * h];
    let mut buf = vec![0f32; w + 2 * r as usize];
    let xidx: Vec<usize> = (0..buf.len() as i64)
        .map(|i| reflect101(i - r, w as i64))
        .collect();
    blur_rows(&src.data, w, &k, &xidx, &mut buf, tmp);
    let mut data = Vec::with_capacity(w * h);
    let mut ys = vec![0usize; k.len()];
    blur_cols(tmp, w, h, &k, &mut ys, &mut data);
    Grid { w, h, data }
}

/// Every second pixel (`INTER_NEAREST` to half size).
pub(super) fn downsample(src: &Grid) -> Grid {
    let (w, h) = (src.w / 2, src.h / 2);
    let mut data = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = src.row(2 * y);
        data.extend((0..w).map(|x| row[2 * x]));
    }
    Grid { w, h, data }
}

pub(super) fn sub(a: &Grid, b: &Grid) -> Grid {
    Grid {
        w: a.w,
        h: a.h,
        data: a.data.iter().zip(&b.data).map(|(x, y)| x - y).collect(),
    }
}
