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

use super::image::{resize_cv, CvInterp, Grid, Image};
use super::matcher::{ColorInput, Detector, Features};
use crate::error::{Error, Result};

/// Runs `$body` compiled for AVX2 when the CPU has it, else for the baseline target. The body
/// is the same code either way and Rust never contracts `a * b + c` into a fused multiply-add,
/// so both builds perform the same IEEE operations in the same order: bit-identical results,
/// only wider vectors.
macro_rules! simd_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($arg: $ty),*) {
                    imp($($arg),*)
                }
                #[cfg(test)]
                let forced = $crate::guide::sift::FORCE_BASELINE.load(std::sync::atomic::Ordering::Relaxed);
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

mod descriptor;
mod detect;
mod scale_space;

use descriptor::*;
use detect::*;
use scale_space::*;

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

/// Tests: run the baseline build of every `simd_dispatch!` function even where AVX2 exists.
#[cfg(test)]
static FORCE_BASELINE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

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
                &resize_cv(&img, img.w * 2, img.h * 2, CvInterp::Linear)?,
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
