//! SIFT (Lowe 2004) following the structure and constants of OpenCV's `cv::SIFT`: image doubled
//! (first octave −1), 3 layers per octave, σ = 1.6, contrast threshold 0.04, edge threshold 10,
//! 36-bin orientation histograms with peaks ≥ 0.8·max, 4×4×8 descriptors clipped at 0.2 and
//! quantised like OpenCV (×512, saturated to u8), then L2-normalised for cosine matching.
//!
//! Differences from OpenCV, on purpose: exact `atan2`/`exp` instead of the vectorised
//! approximations, and keypoints are reported in true pixel-centre coordinates (OpenCV's doubled
//! base image puts its keypoints 0.25 px off; see [`SiftParams::centre_fix`]).
//!
//! Speed without changing a bit of the output: the blur is register-blocked and, like the other
//! hot loops, compiled for AVX2 when the CPU has it (`simd_dispatch!`: the same IEEE operations
//! in the same order, no fused multiply-adds); gradients are computed on demand in 8×8 tiles
//! that orientation histograms and descriptors share; Gaussian weights are tabled by symmetry;
//! the extremum scan prefilters each row with the contrast and left/right tests. The bench
//! (`benches/sift.rs`) prints a hash of the outputs to show that they stay identical.

use super::image::{resize_cv, Grid, Image, Interp};
use super::matcher::{ColorInput, Detector, Features};
use crate::error::{Error, Result};

#[derive(Clone, Debug, PartialEq)]
pub struct SiftParams {
    /// Keep the best N by response (0 = all), like `nfeatures`.
    pub max_features: usize,
    pub n_octave_layers: usize,
    pub contrast_threshold: f32,
    pub edge_threshold: f32,
    pub sigma: f32,
    /// Double the image first (OpenCV does).
    pub upsample: bool,
    /// Correct OpenCV's 0.25 px offset of keypoints found on the doubled image.
    pub centre_fix: bool,
    /// [`Detector`] output: RootSIFT (L1-normalise, square root; Arandjelović & Zisserman 2012)
    /// instead of L2-normalised descriptors.
    pub root_sift: bool,
}

impl Default for SiftParams {
    fn default() -> Self {
        SiftParams {
            max_features: 0,
            n_octave_layers: 3,
            contrast_threshold: 0.04,
            edge_threshold: 10.0,
            sigma: 1.6,
            upsample: true,
            centre_fix: true,
            root_sift: false,
        }
    }
}

/// One SIFT keypoint (OpenCV `KeyPoint` fields, in input-image pixels).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SiftKeypoint {
    pub x: f32,
    pub y: f32,
    pub size: f32,
    /// Degrees, OpenCV convention (360 − histogram angle).
    pub angle: f32,
    pub response: f32,
    /// Pyramid octave index (0 = the doubled image when upsampling).
    pub octave: usize,
    pub layer: usize,
    /// Sub-pixel position and scale inside its octave image.
    oct_x: f32,
    oct_y: f32,
    scl: f32,
}

const IMG_BORDER: i64 = 5;
const MAX_INTERP_STEPS: usize = 5;
const ORI_HIST_BINS: usize = 36;
const ORI_SIG_FCTR: f32 = 1.5;
const ORI_RADIUS: f32 = 3.0 * ORI_SIG_FCTR;
const ORI_PEAK_RATIO: f32 = 0.8;
const DESCR_WIDTH: usize = 4;
const DESCR_HIST_BINS: usize = 8;
const DESCR_SCL_FCTR: f32 = 3.0;
const DESCR_MAG_THR: f32 = 0.2;
const INT_DESCR_FCTR: f32 = 512.0;
const INIT_SIGMA: f32 = 0.5;
pub const DESCR_DIM: usize = DESCR_WIDTH * DESCR_WIDTH * DESCR_HIST_BINS;

#[inline]
fn reflect101(mut p: i64, n: i64) -> usize {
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
fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    let ks = (((sigma as f64) * 8.0 + 1.0).round() as usize) | 1;
    let c = (ks / 2) as f64;
    let s2 = -0.5 / (sigma as f64 * sigma as f64);
    let v: Vec<f64> = (0..ks)
        .map(|i| ((i as f64 - c).powi(2) * s2).exp())
        .collect();
    let sum: f64 = v.iter().sum();
    v.iter().map(|x| (x / sum) as f32).collect()
}

/// Runs `$body` compiled for AVX2 when the CPU has it, else for the baseline target. The body
/// is the same code either way and Rust never contracts `a * b + c` into a fused multiply-add,
/// so both builds perform the same IEEE operations in the same order: bit-identical results,
/// only wider vectors.
macro_rules! simd_dispatch {
    ($(#[$m:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($arg: $ty),*) {
                    imp($($arg),*)
                }
                #[cfg(test)]
                let forced = FORCE_BASELINE.load(std::sync::atomic::Ordering::Relaxed);
                #[cfg(not(test))]
                let forced = false;
                if !forced && std::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU supports AVX2 (checked at run time just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            imp($($arg),*)
        }
    };
}

/// Tests: run the baseline build of every `simd_dispatch!` function even where AVX2 exists.
#[cfg(test)]
static FORCE_BASELINE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Columns per register-blocked step of the blur: 32 accumulators stay in vector registers
/// while every tap is added, in tap order, exactly like a plain `out += v * w` loop over taps.
const BLUR_BLOCK: usize = 32;

simd_dispatch! {
    fn blur_rows(src: &[f32], w: usize, k: &[f32], xidx: &[usize], buf: &mut [f32], dst: &mut [f32]) {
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
    fn blur_cols(src: &[f32], w: usize, h: usize, k: &[f32], ys: &mut [usize], dst: &mut Vec<f32>) {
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
fn gaussian_blur(src: &Grid, sigma: f32, tmp: &mut Vec<f32>) -> Grid {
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
fn downsample(src: &Grid) -> Grid {
    let (w, h) = (src.w / 2, src.h / 2);
    let mut data = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = src.row(2 * y);
        data.extend((0..w).map(|x| row[2 * x]));
    }
    Grid { w, h, data }
}

fn sub(a: &Grid, b: &Grid) -> Grid {
    Grid {
        w: a.w,
        h: a.h,
        data: a.data.iter().zip(&b.data).map(|(x, y)| x - y).collect(),
    }
}

/// Side of the square tiles in which [`GradCache`] computes gradients.
const GRAD_TILE: usize = 8;

const GRAD_TILE_LEN: usize = GRAD_TILE * GRAD_TILE;
const NO_TILE: u32 = u32::MAX;

/// Gradient magnitude and orientation (degrees in [0, 360)) of one pyramid image, with OpenCV's
/// differences dx = I(x+1) − I(x−1), dy = I(y−1) − I(y+1), computed on demand in
/// [`GRAD_TILE`]² tiles stored one after the other as they are first needed: only the pixels
/// that orientation histograms and descriptors read pay for the `atan2`. Only interior pixels
/// (1 ≤ x < w − 1, 1 ≤ y < h − 1) may be asked for.
struct GradCache {
    w: usize,
    h: usize,
    tiles_x: usize,
    /// Per tile: its slot in `mag` / `ori` (units of [`GRAD_TILE_LEN`]), or [`NO_TILE`].
    slot: Vec<u32>,
    mag: Vec<f32>,
    ori: Vec<f32>,
}

impl GradCache {
    fn new(w: usize, h: usize) -> Self {
        let tiles_x = w.div_ceil(GRAD_TILE);
        GradCache {
            w,
            h,
            tiles_x,
            slot: vec![NO_TILE; tiles_x * h.div_ceil(GRAD_TILE)],
            mag: Vec::new(),
            ori: Vec::new(),
        }
    }

    /// Makes pixel (x, y) available; returns its index into `mag` / `ori`.
    #[inline]
    fn at(&mut self, img: &Grid, x: usize, y: usize) -> usize {
        let t = (y / GRAD_TILE) * self.tiles_x + x / GRAD_TILE;
        let mut s = self.slot[t];
        if s == NO_TILE {
            s = self.fill(img, t);
        }
        s as usize * GRAD_TILE_LEN + (y % GRAD_TILE) * GRAD_TILE + x % GRAD_TILE
    }

    #[cold]
    fn fill(&mut self, img: &Grid, t: usize) -> u32 {
        let s = self.mag.len() / GRAD_TILE_LEN;
        let (x0, y0) = (
            (t % self.tiles_x) * GRAD_TILE,
            (t / self.tiles_x) * GRAD_TILE,
        );
        self.mag.resize((s + 1) * GRAD_TILE_LEN, 0.0);
        self.ori.resize((s + 1) * GRAD_TILE_LEN, 0.0);
        grad_tile(
            img,
            x0,
            y0,
            (self.w, self.h),
            &mut self.mag[s * GRAD_TILE_LEN..],
            &mut self.ori[s * GRAD_TILE_LEN..],
        );
        self.slot[t] = s as u32;
        s as u32
    }
}

simd_dispatch! {
    /// One tile of [`GradCache`]: the differences and magnitudes row-vectorised, then the angles.
    fn grad_tile(img: &Grid, x0: usize, y0: usize, wh: (usize, usize), mag: &mut [f32], ori: &mut [f32]) {
        let (w, h) = wh;
        let (xa, xb) = (x0.max(1), (x0 + GRAD_TILE).min(w - 1));
        for y in y0.max(1)..(y0 + GRAD_TILE).min(h - 1) {
            let (up, row, down) = (img.row(y - 1), img.row(y), img.row(y + 1));
            let o = (y - y0) * GRAD_TILE;
            let mut dx = [0f32; GRAD_TILE];
            let mut dy = [0f32; GRAD_TILE];
            for x in xa..xb {
                dx[x - x0] = row[x + 1] - row[x - 1];
                dy[x - x0] = up[x] - down[x];
            }
            for l in 0..GRAD_TILE {
                mag[o + l] = (dx[l] * dx[l] + dy[l] * dy[l]).sqrt();
            }
            for x in xa..xb {
                let l = x - x0;
                let mut a = dy[l].atan2(dx[l]).to_degrees();
                if a < 0.0 {
                    a += 360.0;
                }
                if a >= 360.0 {
                    a -= 360.0;
                }
                ori[o + l] = a;
            }
        }
    }
}

fn solve3(h: [[f32; 3]; 3], b: [f32; 3]) -> [f32; 3] {
    let m = nalgebra::Matrix3::new(
        h[0][0], h[0][1], h[0][2], h[1][0], h[1][1], h[1][2], h[2][0], h[2][1], h[2][2],
    );
    let v = nalgebra::Vector3::new(b[0], b[1], b[2]);
    match m.lu().solve(&v) {
        Some(x) if x.iter().all(|c| c.is_finite()) => [x[0], x[1], x[2]],
        _ => [0.0; 3],
    }
}

pub struct Sift {
    pub params: SiftParams,
}

impl Sift {
    pub fn new(params: SiftParams) -> Self {
        Sift { params }
    }

    /// Detect and describe on a grey image with values in [0, 1]. Returns keypoints sorted like
    /// OpenCV (x, y, size desc, angle, response desc) and raw u8-range descriptors (128 each).
    pub fn detect_and_compute(&self, gray: &Grid) -> Result<(Vec<SiftKeypoint>, Vec<f32>)> {
        let p = &self.params;
        if p.n_octave_layers == 0 || !(p.sigma > 0.0) {
            return Err(Error::Config(
                "SIFT needs ≥ 1 octave layer and σ > 0".into(),
            ));
        }
        if gray.is_empty() {
            return Err(Error::Input("SIFT on an empty image".into()));
        }
        let nl = p.n_octave_layers;
        let img = gray.map(|v| if v.is_finite() { v * 255.0 } else { 0.0 });
        let mut tmp = Vec::new();
        let base = if p.upsample {
            let sd = (p.sigma * p.sigma - INIT_SIGMA * INIT_SIGMA * 4.0)
                .max(0.01)
                .sqrt();
            gaussian_blur(
                &resize_cv(&img, img.w * 2, img.h * 2, Interp::Linear)?,
                sd,
                &mut tmp,
            )
        } else {
            let sd = (p.sigma * p.sigma - INIT_SIGMA * INIT_SIGMA)
                .max(0.01)
                .sqrt();
            gaussian_blur(&img, sd, &mut tmp)
        };
        let min_side = base.w.min(base.h) as f64;
        let first_octave: i64 = if p.upsample { -1 } else { 0 };
        let n_oct = ((min_side.log2() - 2.0).round() as i64 - first_octave).max(0) as usize;
        // octaves whose images are too small to hold a keypoint inside the border are skipped
        if n_oct == 0 || min_side < (2 * IMG_BORDER + 1) as f64 {
            return Ok((Vec::new(), Vec::new()));
        }
        // Gaussian pyramid
        let k = 2f64.powf(1.0 / nl as f64);
        let mut sig = vec![p.sigma as f64; nl + 3];
        for (i, s) in sig.iter_mut().enumerate().skip(1) {
            let prev = k.powi(i as i32 - 1) * p.sigma as f64;
            let total = prev * k;
            *s = (total * total - prev * prev).sqrt();
        }
        let mut gpyr: Vec<Vec<Grid>> = Vec::with_capacity(n_oct);
        let mut base = Some(base);
        for o in 0..n_oct {
            let mut oct: Vec<Grid> = Vec::with_capacity(nl + 3);
            for i in 0..nl + 3 {
                let g = if i == 0 {
                    match base.take() {
                        Some(b) => b,
                        None => downsample(&gpyr[o - 1][nl]),
                    }
                } else {
                    gaussian_blur(&oct[i - 1], sig[i] as f32, &mut tmp)
                };
                oct.push(g);
            }
            let small = oct[0].w.min(oct[0].h) < 2;
            gpyr.push(oct);
            if small {
                break;
            }
        }
        let dog: Vec<Vec<Grid>> = gpyr
            .iter()
            .map(|oct| (0..nl + 2).map(|i| sub(&oct[i + 1], &oct[i])).collect())
            .collect();

        let threshold = (0.5 * p.contrast_threshold as f64 / nl as f64 * 255.0).floor() as f32;
        // gradients of the pyramid images, computed where orientation histograms and
        // descriptors read them (once per pixel)
        let mut grads: Vec<Vec<Option<GradCache>>> = gpyr
            .iter()
            .map(|o| (0..o.len()).map(|_| None).collect())
            .collect();
        let mut ori_weights = Vec::new();
        let mut cand = Vec::new();
        let mut kps: Vec<SiftKeypoint> = Vec::new();
        for (o, doct) in dog.iter().enumerate() {
            let (w, h) = (doct[0].w as i64, doct[0].h as i64);
            if w <= 2 * IMG_BORDER || h <= 2 * IMG_BORDER {
                continue;
            }
            for layer in 1..=nl {
                let (prev, cur, next) = (&doct[layer - 1], &doct[layer], &doct[layer + 1]);
                for r in IMG_BORDER..h - IMG_BORDER {
                    let row = cur.row(r as usize);
                    row_candidates(row, threshold, &mut cand);
                    for c in IMG_BORDER..w - IMG_BORDER {
                        if !cand[c as usize] {
                            continue;
                        }
                        let val = row[c as usize];
                        if !is_extremum(prev, cur, next, c as usize, r as usize, val) {
                            continue;
                        }
                        if let Some(mut kp) = self.adjust(doct, o, layer, r, c) {
                            let img = &gpyr[o][kp.layer];
                            let g = grads[o][kp.layer]
                                .get_or_insert_with(|| GradCache::new(img.w, img.h));
                            orientations(img, g, &mut ori_weights, &mut kp, &mut kps);
                        }
                    }
                }
            }
        }
        // OpenCV: removeDuplicatedSorted, then retainBest
        let scale_out = if p.upsample { 0.5f32 } else { 1.0 };
        for kp in kps.iter_mut() {
            let f = (1u64 << kp.octave) as f32 * scale_out;
            kp.x = kp.oct_x * f;
            kp.y = kp.oct_y * f;
            kp.size = kp.scl * 2.0 * f;
        }
        kps.sort_by(|a, b| {
            a.x.total_cmp(&b.x)
                .then(a.y.total_cmp(&b.y))
                .then(b.size.total_cmp(&a.size))
                .then(a.angle.total_cmp(&b.angle))
                .then(b.response.total_cmp(&a.response))
                .then(b.octave.cmp(&a.octave))
        });
        kps.dedup_by(|b, a| a.x == b.x && a.y == b.y && a.size == b.size && a.angle == b.angle);
        if p.max_features > 0 && kps.len() > p.max_features {
            let mut resp: Vec<f32> = kps.iter().map(|k| k.response).collect();
            resp.sort_by(|a, b| b.total_cmp(a));
            let cut = resp[p.max_features - 1];
            kps.retain(|k| k.response >= cut);
        }
        let mut desc = vec![0f32; kps.len() * DESCR_DIM];
        for (i, kp) in kps.iter().enumerate() {
            let img = &gpyr[kp.octave][kp.layer];
            let g = grads[kp.octave][kp.layer].get_or_insert_with(|| GradCache::new(img.w, img.h));
            let mut ang = 360.0 - kp.angle;
            if (ang - 360.0).abs() < f32::EPSILON {
                ang = 0.0;
            }
            describe(
                img,
                g,
                kp.oct_x,
                kp.oct_y,
                ang,
                kp.scl,
                &mut desc[i * DESCR_DIM..(i + 1) * DESCR_DIM],
            );
        }
        if p.upsample && p.centre_fix {
            for kp in kps.iter_mut() {
                kp.x -= 0.25;
                kp.y -= 0.25;
            }
        }
        Ok((kps, desc))
    }

    /// `adjustLocalExtrema`: sub-pixel/sub-scale refinement, contrast and edge tests.
    fn adjust(
        &self,
        doct: &[Grid],
        o: usize,
        layer0: usize,
        r0: i64,
        c0: i64,
    ) -> Option<SiftKeypoint> {
        let p = &self.params;
        let nl = p.n_octave_layers;
        let img_scale = 1.0 / 255.0f32;
        let deriv = img_scale * 0.5;
        let second = img_scale;
        let cross = img_scale * 0.25;
        let (mut r, mut c, mut layer) = (r0, c0, layer0 as i64);
        let (w, h) = (doct[0].w as i64, doct[0].h as i64);
        let (mut xi, mut xr, mut xc) = (0f32, 0f32, 0f32);
        let at = |l: i64, y: i64, x: i64| doct[l as usize].get(x as usize, y as usize);
        let mut converged = false;
        for _ in 0..MAX_INTERP_STEPS {
            let v2 = at(layer, r, c) * 2.0;
            let dd = [
                (at(layer, r, c + 1) - at(layer, r, c - 1)) * deriv,
                (at(layer, r + 1, c) - at(layer, r - 1, c)) * deriv,
                (at(layer + 1, r, c) - at(layer - 1, r, c)) * deriv,
            ];
            let dxx = (at(layer, r, c + 1) + at(layer, r, c - 1) - v2) * second;
            let dyy = (at(layer, r + 1, c) + at(layer, r - 1, c) - v2) * second;
            let dss = (at(layer + 1, r, c) + at(layer - 1, r, c) - v2) * second;
            let dxy = (at(layer, r + 1, c + 1) - at(layer, r + 1, c - 1) - at(layer, r - 1, c + 1)
                + at(layer, r - 1, c - 1))
                * cross;
            let dxs = (at(layer + 1, r, c + 1) - at(layer + 1, r, c - 1) - at(layer - 1, r, c + 1)
                + at(layer - 1, r, c - 1))
                * cross;
            let dys = (at(layer + 1, r + 1, c) - at(layer + 1, r - 1, c) - at(layer - 1, r + 1, c)
                + at(layer - 1, r - 1, c))
                * cross;
            let x = solve3([[dxx, dxy, dxs], [dxy, dyy, dys], [dxs, dys, dss]], dd);
            xi = -x[2];
            xr = -x[1];
            xc = -x[0];
            if xi.abs() < 0.5 && xr.abs() < 0.5 && xc.abs() < 0.5 {
                converged = true;
                break;
            }
            let big = (i32::MAX / 3) as f32;
            if xi.abs() > big || xr.abs() > big || xc.abs() > big {
                return None;
            }
            c += xc.round() as i64;
            r += xr.round() as i64;
            layer += xi.round() as i64;
            if layer < 1
                || layer > nl as i64
                || c < IMG_BORDER
                || c >= w - IMG_BORDER
                || r < IMG_BORDER
                || r >= h - IMG_BORDER
            {
                return None;
            }
        }
        if !converged {
            return None;
        }
        let dd = [
            (at(layer, r, c + 1) - at(layer, r, c - 1)) * deriv,
            (at(layer, r + 1, c) - at(layer, r - 1, c)) * deriv,
            (at(layer + 1, r, c) - at(layer - 1, r, c)) * deriv,
        ];
        let t = dd[0] * xc + dd[1] * xr + dd[2] * xi;
        let contr = at(layer, r, c) * img_scale + t * 0.5;
        if contr.abs() * (nl as f32) < p.contrast_threshold {
            return None;
        }
        let v2 = at(layer, r, c) * 2.0;
        let dxx = (at(layer, r, c + 1) + at(layer, r, c - 1) - v2) * second;
        let dyy = (at(layer, r + 1, c) + at(layer, r - 1, c) - v2) * second;
        let dxy = (at(layer, r + 1, c + 1) - at(layer, r + 1, c - 1) - at(layer, r - 1, c + 1)
            + at(layer, r - 1, c - 1))
            * cross;
        let tr = dxx + dyy;
        let det = dxx * dyy - dxy * dxy;
        let e = p.edge_threshold;
        if det <= 0.0 || tr * tr * e >= (e + 1.0) * (e + 1.0) * det {
            return None;
        }
        let scl = p.sigma * 2f32.powf((layer as f32 + xi) / nl as f32);
        Some(SiftKeypoint {
            x: 0.0,
            y: 0.0,
            size: 0.0,
            angle: 0.0,
            response: contr.abs(),
            octave: o,
            layer: layer as usize,
            oct_x: c as f32 + xc,
            oct_y: r as f32 + xr,
            scl,
        })
    }
}

simd_dispatch! {
/// `calcOrientationHist` + peak interpolation: pushes one keypoint per dominant orientation.
/// `weights` is scratch space for the Gaussian weights, which depend on i² + j² only: each is
/// computed once per (|i|, |j|) pair instead of once per pixel (the same `exp` of the same
/// argument).
fn orientations(
    img: &Grid,
    g: &mut GradCache,
    weights: &mut Vec<f32>,
    kp: &mut SiftKeypoint,
    out: &mut Vec<SiftKeypoint>,
) {
    let n = ORI_HIST_BINS;
    let radius = (ORI_RADIUS * kp.scl).round() as i64;
    let sigma = ORI_SIG_FCTR * kp.scl;
    let expf_scale = -1.0 / (2.0 * sigma * sigma);
    let (pc, pr) = (kp.oct_x.round() as i64, kp.oct_y.round() as i64);
    // OpenCV uses the integer extremum position (c, r), which `oct_x − xc` rounds back to.
    let side = (radius + 1) as usize;
    weights.clear();
    weights.resize(side * side, 0.0);
    for a in 0..side {
        for b in 0..=a {
            let v = (((a * a + b * b) as f32) * expf_scale).exp();
            weights[a * side + b] = v;
            weights[b * side + a] = v;
        }
    }
    let mut temp = [0f32; ORI_HIST_BINS + 4];
    let (w, h) = (img.w as i64, img.h as i64);
    for i in -radius..=radius {
        let y = pr + i;
        if y <= 0 || y >= h - 1 {
            continue;
        }
        let wrow = &weights[i.unsigned_abs() as usize * side..][..side];
        for j in -radius..=radius {
            let x = pc + j;
            if x <= 0 || x >= w - 1 {
                continue;
            }
            let idx = g.at(img, x as usize, y as usize);
            let wgt = wrow[j.unsigned_abs() as usize];
            // the cached angle is in [0, 360): OpenCV's angle only wraps negatives, but an angle
            // of exactly 360 falls in bin 36 → 0 either way
            let a = g.ori[idx];
            let mag = g.mag[idx];
            let mut bin = ((n as f32 / 360.0) * a).round() as i64;
            if bin >= n as i64 {
                bin -= n as i64;
            }
            if bin < 0 {
                bin += n as i64;
            }
            temp[bin as usize + 2] += wgt * mag;
        }
    }
    temp[1] = temp[n + 1];
    temp[0] = temp[n];
    temp[n + 2] = temp[2];
    temp[n + 3] = temp[3];
    let hist: Vec<f32> = (0..n)
        .map(|i| {
            let t = |d: i64| temp[(i as i64 + 2 + d) as usize];
            (t(-2) + t(2)) * (1.0 / 16.0) + (t(-1) + t(1)) * (4.0 / 16.0) + t(0) * (6.0 / 16.0)
        })
        .collect();
    let omax = hist.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let thr = omax * ORI_PEAK_RATIO;
    for j in 0..n {
        let l = if j > 0 { j - 1 } else { n - 1 };
        let r2 = if j < n - 1 { j + 1 } else { 0 };
        if hist[j] > hist[l] && hist[j] > hist[r2] && hist[j] >= thr {
            let mut bin =
                j as f32 + 0.5 * (hist[l] - hist[r2]) / (hist[l] - 2.0 * hist[j] + hist[r2]);
            bin = if bin < 0.0 {
                n as f32 + bin
            } else if bin >= n as f32 {
                bin - n as f32
            } else {
                bin
            };
            let mut angle = 360.0 - (360.0 / n as f32) * bin;
            if (angle - 360.0).abs() < f32::EPSILON {
                angle = 0.0;
            }
            kp.angle = angle;
            out.push(*kp);
        }
    }
}
}

simd_dispatch! {
    /// Per pixel of a DoG row: whether it passes the contrast threshold and is not beaten by
    /// its left and right neighbours (the first tests of the scan, vectorised; the border
    /// pixels are never candidates). NaNs stay candidates, as in the plain scan.
    fn row_candidates(row: &[f32], threshold: f32, cand: &mut Vec<bool>) {
        let w = row.len();
        cand.clear();
        cand.resize(w, false);
        if w < 3 {
            return;
        }
        for (k, m) in cand[1..w - 1].iter_mut().enumerate() {
            let (l, v, r) = (row[k], row[k + 1], row[k + 2]);
            let pos = !(v < l) & !(v < r);
            let neg = !(v > l) & !(v > r);
            *m = !(v.abs() <= threshold) & if v > 0.0 { pos } else { neg };
        }
    }
}

/// `val` (the centre of `cur` at (c, r)) is ≥ (val > 0) or ≤ (val ≤ 0) all 26 neighbours. The
/// centre layer's row neighbours are compared first: most candidates fail there.
fn is_extremum(prev: &Grid, cur: &Grid, next: &Grid, c: usize, r: usize, val: f32) -> bool {
    let w = cur.w;
    let i = r * w + c;
    let ring = [
        i - 1,
        i + 1,
        i - w - 1,
        i - w,
        i - w + 1,
        i + w - 1,
        i + w,
        i + w + 1,
    ];
    let (p, q, n) = (&prev.data, &cur.data, &next.data);
    // written as "not beaten" (!(val < v)) so that NaNs behave exactly as in the plain scan
    if val > 0.0 {
        ring.iter().all(|&k| !(val < q[k]))
            && !(val < p[i])
            && !(val < n[i])
            && ring.iter().all(|&k| !(val < p[k]) && !(val < n[k]))
    } else {
        ring.iter().all(|&k| !(val > q[k]))
            && !(val > p[i])
            && !(val > n[i])
            && ring.iter().all(|&k| !(val > p[k]) && !(val > n[k]))
    }
}

/// The columns j ∈ [−radius, radius] of descriptor row i whose rotated coordinates
/// (j·cos − i·sin, j·sin + i·cos) can lie within ±`half` (the histogram window), widened by one
/// column each side: the exact per-pixel test still decides, this only skips columns that
/// cannot pass it.
fn window_span(i: i64, radius: i64, cos_t: f32, sin_t: f32, half: f64) -> (i64, i64) {
    let (mut lo, mut hi) = (-radius as f64, radius as f64);
    let (fi, c, s) = (i as f64, cos_t as f64, sin_t as f64);
    // a·j + b ∈ (−half, half) for (a, b) = (cos, −i·sin) and (sin, i·cos). The f32 products
    // of the exact test differ from these f64 ones by far less than ERR (|values| ≲ 2·radius /
    // hist_width < 20, f32 ulp ≈ 2e-6): the span is widened by ERR / |a| columns more.
    const ERR: f64 = 1e-3;
    for (a, b) in [(c, -fi * s), (s, fi * c)] {
        if a.abs() > 1e-12 {
            let (p, q) = ((-half - b) / a, (half - b) / a);
            let m = ERR / a.abs() + 1.0;
            lo = lo.max((p.min(q) - m).floor());
            hi = hi.min((p.max(q) + m).ceil());
        } else if b.abs() >= half + ERR {
            return (0, -1);
        }
    }
    if lo > hi {
        return (0, -1);
    }
    (lo as i64, hi as i64)
}

simd_dispatch! {
/// `calcSIFTDescriptor` (d = 4, n = 8) on cached gradients.
fn describe(
    img: &Grid,
    g: &mut GradCache,
    ptx: f32,
    pty: f32,
    ori: f32,
    scl: f32,
    dst: &mut [f32],
) {
    let (w, h) = (img.w, img.h);
    let d = DESCR_WIDTH as i64;
    let n = DESCR_HIST_BINS;
    let (px, py) = (ptx.round() as i64, pty.round() as i64);
    let rad = ori * (std::f32::consts::PI / 180.0);
    let (mut cos_t, mut sin_t) = (rad.cos(), rad.sin());
    let bins_per_rad = n as f32 / 360.0;
    let exp_scale = -1.0 / (d as f32 * d as f32 * 0.5);
    let hist_width = DESCR_SCL_FCTR * scl;
    let mut radius =
        (hist_width * std::f32::consts::SQRT_2 * (d as f32 + 1.0) * 0.5).round() as i64;
    radius = radius.min(((w * w + h * h) as f64).sqrt() as i64);
    cos_t /= hist_width;
    sin_t /= hist_width;
    let hd = (d + 2) as usize;
    let mut hist = [0f32; (DESCR_WIDTH + 2) * (DESCR_WIDTH + 2) * (DESCR_HIST_BINS + 2)];
    let (wi, hi) = (w as i64, h as i64);
    // the Gaussian weight only depends on i² + j² (rotation keeps the norm)
    let wk: Vec<f32> = (-radius..=radius)
        .map(|i| ((i * i) as f32 / (hist_width * hist_width) * exp_scale).exp())
        .collect();
    for i in -radius..=radius {
        let r = py + i;
        if r <= 0 || r >= hi - 1 {
            continue;
        }
        let (ja, jb) = window_span(i, radius, cos_t, sin_t, d as f64 / 2.0 + 0.5);
        for j in ja.max(1 - px)..=jb.min(wi - 2 - px) {
            let c = px + j;
            let c_rot = j as f32 * cos_t - i as f32 * sin_t;
            let r_rot = j as f32 * sin_t + i as f32 * cos_t;
            let rbin = r_rot + (d / 2) as f32 - 0.5;
            let cbin = c_rot + (d / 2) as f32 - 0.5;
            if !(rbin > -1.0 && rbin < d as f32 && cbin > -1.0 && cbin < d as f32) {
                continue;
            }
            let idx = g.at(img, c as usize, r as usize);
            let weight = wk[(i + radius) as usize] * wk[(j + radius) as usize];
            let mag = g.mag[idx] * weight;
            let obin = (g.ori[idx] - ori) * bins_per_rad;
            let (r0, c0, o0) = (rbin.floor(), cbin.floor(), obin.floor());
            let (rf, cf, of) = (rbin - r0, cbin - c0, obin - o0);
            let mut o0 = o0 as i64;
            if o0 < 0 {
                o0 += n as i64;
            }
            if o0 >= n as i64 {
                o0 -= n as i64;
            }
            let (r0, c0) = (r0 as i64, c0 as i64);
            let v_r1 = mag * rf;
            let v_r0 = mag - v_r1;
            let v_rc11 = v_r1 * cf;
            let v_rc10 = v_r1 - v_rc11;
            let v_rc01 = v_r0 * cf;
            let v_rc00 = v_r0 - v_rc01;
            let v_rco111 = v_rc11 * of;
            let v_rco110 = v_rc11 - v_rco111;
            let v_rco101 = v_rc10 * of;
            let v_rco100 = v_rc10 - v_rco101;
            let v_rco011 = v_rc01 * of;
            let v_rco010 = v_rc01 - v_rco011;
            let v_rco001 = v_rc00 * of;
            let v_rco000 = v_rc00 - v_rco001;
            let n2 = n + 2;
            let base = (((r0 + 1) as usize * hd) + (c0 + 1) as usize) * n2 + o0 as usize;
            hist[base] += v_rco000;
            hist[base + 1] += v_rco001;
            hist[base + n2] += v_rco010;
            hist[base + n2 + 1] += v_rco011;
            hist[base + hd * n2] += v_rco100;
            hist[base + hd * n2 + 1] += v_rco101;
            hist[base + (hd + 1) * n2] += v_rco110;
            hist[base + (hd + 1) * n2 + 1] += v_rco111;
        }
    }
    let du = d as usize;
    for i in 0..du {
        for j in 0..du {
            let idx = ((i + 1) * hd + (j + 1)) * (n + 2);
            hist[idx] += hist[idx + n];
            hist[idx + 1] += hist[idx + n + 1];
            for k in 0..n {
                dst[(i * du + j) * n + k] = hist[idx + k];
            }
        }
    }
    let nrm2: f32 = dst.iter().map(|v| v * v).sum();
    let thr = nrm2.sqrt() * DESCR_MAG_THR;
    let mut nrm2 = 0f32;
    for v in dst.iter_mut() {
        *v = v.min(thr);
        nrm2 += *v * *v;
    }
    let s = INT_DESCR_FCTR / nrm2.sqrt().max(f32::EPSILON);
    for v in dst.iter_mut() {
        *v = (*v * s).round().clamp(0.0, 255.0);
    }
}
}

/// SIFT as a [`Detector`]: descriptors L2-normalised (cosine similarity for dloc's `NN`) or
/// RootSIFT (unit L2 norm too), scores = responses.
impl Detector for Sift {
    fn name(&self) -> String {
        if self.params.root_sift {
            "rootsift".into()
        } else {
            "sift".into()
        }
    }
    fn input(&self) -> ColorInput {
        ColorInput::Gray
    }
    fn detect(&self, img: &Image) -> Result<Features> {
        if img.channels.len() != 1 {
            return Err(Error::Input(format!(
                "SIFT expects one grey channel, got {}",
                img.channels.len()
            )));
        }
        let (kps, mut desc) = self.detect_and_compute(&img.channels[0])?;
        for d in desc.chunks_mut(DESCR_DIM) {
            if self.params.root_sift {
                // entries are ≥ 0: sqrt of the L1-normalised vector has unit L2 norm
                let n = d.iter().sum::<f32>();
                if n > 0.0 {
                    d.iter_mut().for_each(|v| *v = (*v / n).sqrt());
                }
            } else {
                let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
                if n > 0.0 {
                    d.iter_mut().for_each(|v| *v /= n);
                }
            }
        }
        Ok(Features {
            kpts: kps.iter().map(|k| [k.x, k.y]).collect(),
            scores: kps.iter().map(|k| k.response).collect(),
            desc,
            dim: DESCR_DIM,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob_image(w: usize, h: usize, blobs: &[(f32, f32, f32)]) -> Grid {
        let mut g = Grid::new(w, h, 0.2);
        for y in 0..h {
            for x in 0..w {
                let mut v = 0.2;
                for &(bx, by, s) in blobs {
                    let d2 = (x as f32 - bx).powi(2) + (y as f32 - by).powi(2);
                    v += 0.6 * (-d2 / (2.0 * s * s)).exp();
                }
                g.set(x, y, v);
            }
        }
        g
    }

    #[test]
    fn kernel_and_reflect() {
        let k = gaussian_kernel(1.0);
        assert_eq!(k.len(), 9);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert_eq!(reflect101(-1, 5), 1);
        assert_eq!(reflect101(5, 5), 3);
        assert_eq!(reflect101(-7, 3), 1);
    }

    #[test]
    fn finds_blobs_at_their_centres_and_scale() {
        let g = blob_image(96, 96, &[(30.0, 40.0, 4.0), (70.0, 60.0, 3.0)]);
        let s = Sift::new(SiftParams::default());
        let (kps, desc) = s.detect_and_compute(&g).unwrap();
        assert_eq!(desc.len(), kps.len() * DESCR_DIM);
        for &(bx, by, sg) in &[(30.0f32, 40.0f32, 4.0f32), (70.0, 60.0, 3.0)] {
            let best = kps
                .iter()
                .min_by(|a, b| ((a.x - bx).hypot(a.y - by)).total_cmp(&(b.x - bx).hypot(b.y - by)))
                .unwrap();
            assert!(
                (best.x - bx).hypot(best.y - by) < 0.6,
                "blob at ({bx},{by}) found at ({},{})",
                best.x,
                best.y
            );
            // the scale-normalised LoG of a blob of std s peaks at σ = s; the DoG between σ and kσ
            // is centred near σ·√k, and SIFT reports the lower σ → about s / 1.12; size = 2σ
            let sigma = best.size / 2.0;
            assert!(
                sigma > 0.8 * sg && sigma < 1.1 * sg,
                "size {} for blob σ {sg}",
                best.size
            );
        }
    }

    #[test]
    fn descriptors_are_rotation_and_shift_invariant() {
        // a textured patch and its copy rotated by 90° and shifted
        let w = 80;
        let mut a = Grid::new(w, w, 0.0);
        for y in 0..w {
            for x in 0..w {
                let (fx, fy) = (x as f32 - 40.0, y as f32 - 40.0);
                let v = 0.5
                    + 0.3
                        * (-(fx * fx + fy * fy) / 200.0).exp()
                        * ((fx * 0.3).sin() + (fy * 0.17 + fx * 0.05).cos());
                a.set(x, y, v);
            }
        }
        let mut b = Grid::new(w, w, 0.0);
        for y in 0..w {
            for x in 0..w {
                // b(x, y) = a(y, w−1−x): rotation by 90°
                b.set(x, y, a.get(y, w - 1 - x));
            }
        }
        let s = Sift::new(SiftParams::default());
        let fa = s.detect(&Image::from_gray(a)).unwrap();
        let fb = s.detect(&Image::from_gray(b)).unwrap();
        assert!(
            fa.len() >= 3 && fb.len() >= 3,
            "{} / {}",
            fa.len(),
            fb.len()
        );
        let (m, _) = super::super::matcher::nn_match(&fa, &fb, &Default::default()).unwrap();
        let mut good = 0;
        let mut total = 0;
        for (i, &j) in m.iter().enumerate() {
            if j < 0 {
                continue;
            }
            total += 1;
            let [ax, ay] = fa.kpts[i];
            let [bx, by] = fb.kpts[j as usize];
            // a(x, y) = b(w−1−y, x)
            let (ex, ey) = ((w - 1) as f32 - ay, ax);
            if (bx - ex).hypot(by - ey) < 1.5 {
                good += 1;
            }
        }
        assert!(
            total >= 3 && good * 10 >= total * 8,
            "{good}/{total} correct rotated matches"
        );
    }

    /// A textured odd-sized image (smooth blobs plus a seeded hash pattern).
    fn textured(w: usize, h: usize, seed: u64) -> Grid {
        let mut g = Grid::new(w, h, 0.0);
        let mut st = seed | 1;
        for y in 0..h {
            for x in 0..w {
                st ^= st << 13;
                st ^= st >> 7;
                st ^= st << 17;
                let noise = (st >> 40) as f32 / (1u64 << 24) as f32;
                let (fx, fy) = (x as f32 * 0.11, y as f32 * 0.07);
                g.set(x, y, 0.4 + 0.25 * (fx.sin() * fy.cos()) + 0.15 * noise);
            }
        }
        g
    }

    #[test]
    fn simd_build_is_bit_identical_to_baseline() {
        use std::sync::atomic::Ordering;
        let seed = rand::random::<u64>();
        eprintln!("seed {seed}");
        let g = textured(203, 157, seed);
        let s = Sift::new(SiftParams::default());
        let (ka, da) = s.detect_and_compute(&g).unwrap();
        FORCE_BASELINE.store(true, Ordering::Relaxed);
        let b = s.detect_and_compute(&g);
        FORCE_BASELINE.store(false, Ordering::Relaxed);
        let (kb, db) = b.unwrap();
        assert!(ka.len() > 20, "{} keypoints", ka.len());
        assert_eq!(ka, kb);
        assert_eq!(
            da.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            db.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn window_span_holds_every_column_the_exact_test_accepts() {
        let seed = rand::random::<u64>();
        eprintln!("seed {seed}");
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed);
        let d = DESCR_WIDTH as i64;
        for t in 0..4000 {
            // include the exact axis angles and angles a hair away from them
            let ori: f32 = match t % 4 {
                0 => [0.0, 90.0, 180.0, 270.0][t / 4 % 4],
                1 => [0.0f32, 90.0, 180.0, 270.0][t / 4 % 4] + 1e-4,
                _ => rand::Rng::gen_range(&mut rng, 0.0..360.0),
            };
            let scl: f32 = rand::Rng::gen_range(&mut rng, 1.0..8.0);
            let hist_width = DESCR_SCL_FCTR * scl;
            let radius =
                (hist_width * std::f32::consts::SQRT_2 * (d as f32 + 1.0) * 0.5).round() as i64;
            let rad = ori * (std::f32::consts::PI / 180.0);
            let (cos_t, sin_t) = (rad.cos() / hist_width, rad.sin() / hist_width);
            for i in -radius..=radius {
                let (ja, jb) = window_span(i, radius, cos_t, sin_t, d as f64 / 2.0 + 0.5);
                for j in -radius..=radius {
                    let c_rot = j as f32 * cos_t - i as f32 * sin_t;
                    let r_rot = j as f32 * sin_t + i as f32 * cos_t;
                    let rbin = r_rot + (d / 2) as f32 - 0.5;
                    let cbin = c_rot + (d / 2) as f32 - 0.5;
                    if rbin > -1.0 && rbin < d as f32 && cbin > -1.0 && cbin < d as f32 {
                        assert!(
                            ja <= j && j <= jb,
                            "ori {ori} scl {scl} row {i}: column {j} outside [{ja}, {jb}]"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn degenerate_images() {
        let s = Sift::new(SiftParams::default());
        let (k, _) = s.detect_and_compute(&Grid::new(4, 4, 0.5)).unwrap();
        assert!(k.is_empty());
        let (k, _) = s.detect_and_compute(&Grid::new(64, 64, 0.5)).unwrap();
        assert!(k.is_empty(), "flat image has no keypoints");
        let (k, _) = s.detect_and_compute(&Grid::new(64, 64, f32::NAN)).unwrap();
        assert!(k.is_empty());
        assert!(s.detect_and_compute(&Grid::new(0, 0, 0.0)).is_err());
        assert!(s.detect(&Image { channels: vec![] }).is_err());
    }
}
