//! Single-channel f32 grids (masks, grey images, depth) and planar multi-channel images, with the
//! resampling conventions the official pipeline relies on:
//!
//! * [`resize_cv`]: `cv2.resize` on float data, `INTER_LINEAR` or `INTER_CUBIC` (A = −0.75),
//!   half-pixel centres, border-replicated taps, no antialiasing, `dsize == ssize` is a copy.
//! * [`resize_bilinear_torch`]: `F.interpolate(mode="bilinear", align_corners=False)` (f32 index
//!   arithmetic, source index clamped below at 0).

use crate::error::{Error, Result};
use image::RgbImage;

/// A row-major single-channel f32 grid.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    pub w: usize,
    pub h: usize,
    pub data: Vec<f32>,
}

impl Grid {
    pub fn new(w: usize, h: usize, fill: f32) -> Self {
        Grid {
            w,
            h,
            data: vec![fill; w * h],
        }
    }

    pub fn from_vec(w: usize, h: usize, data: Vec<f32>) -> Result<Self> {
        if w.checked_mul(h) != Some(data.len()) {
            return Err(Error::Input(format!(
                "grid data has {} values, expected {w}×{h}",
                data.len(),
            )));
        }
        Ok(Grid { w, h, data })
    }

    #[inline]
    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.w + x]
    }

    #[inline]
    pub fn set(&mut self, x: usize, y: usize, v: f32) {
        self.data[y * self.w + x] = v;
    }

    #[inline]
    pub fn row(&self, y: usize) -> &[f32] {
        &self.data[y * self.w..(y + 1) * self.w]
    }

    pub fn is_empty(&self) -> bool {
        self.w == 0 || self.h == 0
    }

    /// Crop rows `[y0, y1)` and columns `[x0, x1)`; the ends are clipped to the grid like a
    /// Python slice. Errors if the result would be empty.
    pub fn crop(&self, x0: usize, y0: usize, x1: usize, y1: usize) -> Result<Grid> {
        let x1 = x1.min(self.w);
        let y1 = y1.min(self.h);
        if x1 <= x0 || y1 <= y0 {
            return Err(Error::Input(format!(
                "empty crop [{x0},{x1})×[{y0},{y1}) of a {}×{} grid",
                self.w, self.h
            )));
        }
        let mut data = Vec::with_capacity((x1 - x0) * (y1 - y0));
        for y in y0..y1 {
            data.extend_from_slice(&self.row(y)[x0..x1]);
        }
        Ok(Grid {
            w: x1 - x0,
            h: y1 - y0,
            data,
        })
    }

    pub fn map(&self, f: impl Fn(f32) -> f32) -> Grid {
        Grid {
            w: self.w,
            h: self.h,
            data: self.data.iter().map(|&v| f(v)).collect(),
        }
    }

    /// Maximum value (NaN is ignored); −∞ for an empty grid.
    pub fn max(&self) -> f32 {
        self.data
            .iter()
            .copied()
            .filter(|v| !v.is_nan())
            .fold(f32::NEG_INFINITY, f32::max)
    }

    /// Sum in f64.
    pub fn sum(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum()
    }
}

/// Planar image: one [`Grid`] per channel, values nominally in [0, 1] (dloc's `image / 255`).
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub channels: Vec<Grid>,
}

/// Weights (for R, G, B) of a grey conversion.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GrayWeights(pub [f32; 3]);

impl GrayWeights {
    /// ITU-R BT.601 as `cv2.COLOR_RGB2GRAY` applies it to an RGB array.
    pub const BT601: GrayWeights = GrayWeights([0.299, 0.587, 0.114]);
    /// What dloc gets by applying `COLOR_BGR2GRAY` to an RGB array (official quirk).
    pub const SWAPPED: GrayWeights = GrayWeights([0.114, 0.587, 0.299]);
}

impl Image {
    pub fn w(&self) -> usize {
        self.channels.first().map_or(0, |g| g.w)
    }
    pub fn h(&self) -> usize {
        self.channels.first().map_or(0, |g| g.h)
    }
    pub fn from_gray(g: Grid) -> Self {
        Image { channels: vec![g] }
    }

    /// RGB u8 → three planes divided by 255.
    pub fn from_rgb8(img: &RgbImage) -> Result<Self> {
        let (w, h) = (img.width() as usize, img.height() as usize);
        if w == 0 || h == 0 {
            return Err(Error::Input("image has zero size".into()));
        }
        let mut ch = [
            Vec::with_capacity(w * h),
            Vec::with_capacity(w * h),
            Vec::with_capacity(w * h),
        ];
        for p in img.pixels() {
            for c in 0..3 {
                ch[c].push(p.0[c] as f32 / 255.0);
            }
        }
        let [r, g, b] = ch;
        Ok(Image {
            channels: vec![
                Grid { w, h, data: r },
                Grid { w, h, data: g },
                Grid { w, h, data: b },
            ],
        })
    }

    /// Grey conversion of an RGB image (a one-channel image is returned as is).
    pub fn to_gray(&self, wts: GrayWeights) -> Grid {
        if self.channels.len() == 1 {
            return self.channels[0].clone();
        }
        let (r, g, b) = (&self.channels[0], &self.channels[1], &self.channels[2]);
        let [wr, wg, wb] = wts.0;
        let data = (0..r.data.len())
            .map(|i| wr * r.data[i] + wg * g.data[i] + wb * b.data[i])
            .collect();
        Grid {
            w: r.w,
            h: r.h,
            data,
        }
    }

    pub fn map_channels(&self, f: impl Fn(&Grid) -> Result<Grid>) -> Result<Image> {
        Ok(Image {
            channels: self.channels.iter().map(f).collect::<Result<_>>()?,
        })
    }
}

/// Load an image file as RGB planes in [0, 1].
/// Decoded by the product's one image loader ([`crate::decode::decode_file`]: EXIF
/// orientation applied, as `cv2.imread`; the same limits and refusals).
pub fn load_rgb(path: &std::path::Path) -> Result<Image> {
    let img = crate::decode::decode_file(path)?.rgb;
    Image::from_rgb8(&img).map_err(|e| Error::Image {
        path: path.display().to_string(),
        msg: e.to_string(),
    })
}

/// Interpolation kernels of [`resize_cv`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CvInterp {
    Linear,
    Cubic,
}

/// OpenCV's `interpolateCubic` with A = −0.75.
#[inline]
pub fn cubic_coeffs(x: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let c0 = ((A * (x + 1.0) - 5.0 * A) * (x + 1.0) + 8.0 * A) * (x + 1.0) - 4.0 * A;
    let c1 = ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = ((A + 2.0) * (1.0 - x) - (A + 3.0)) * (1.0 - x) * (1.0 - x) + 1.0;
    let c3 = 1.0 - c0 - c1 - c2;
    [c0, c1, c2, c3]
}

/// Per output index: 4 source indices (already border-clamped) and 4 weights (`cv2.resize`'s
/// coefficient tables; shared with the model preprocessing).
pub(crate) fn cv_axis(src: usize, dst: usize, interp: CvInterp) -> Vec<([usize; 4], [f32; 4])> {
    let inv_scale = dst as f64 / src as f64;
    let scale = 1.0 / inv_scale;
    let last = src as i64 - 1;
    (0..dst)
        .map(|d| {
            let mut fx = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut sx = fx.floor() as i64;
            fx -= sx as f32;
            match interp {
                CvInterp::Linear => {
                    if sx < 0 {
                        fx = 0.0;
                        sx = 0;
                    }
                    if sx >= last {
                        fx = 0.0;
                        sx = last;
                    }
                    let i0 = sx as usize;
                    let i1 = (sx + 1).min(last) as usize;
                    ([i0, i1, i1, i1], [1.0 - fx, fx, 0.0, 0.0])
                }
                CvInterp::Cubic => {
                    let c = cubic_coeffs(fx);
                    let idx = [-1i64, 0, 1, 2].map(|k| (sx + k).clamp(0, last) as usize);
                    (idx, c)
                }
            }
        })
        .collect()
}

/// `cv2.resize(src, (dw, dh), interpolation)` on a float grid.
pub fn resize_cv(src: &Grid, dw: usize, dh: usize, interp: CvInterp) -> Result<Grid> {
    if src.is_empty() || dw == 0 || dh == 0 {
        return Err(Error::Input(format!(
            "resize of a {}×{} grid to {dw}×{dh}: sizes must be positive",
            src.w, src.h
        )));
    }
    if dw == src.w && dh == src.h {
        return Ok(src.clone());
    }
    let xt = cv_axis(src.w, dw, interp);
    let yt = cv_axis(src.h, dh, interp);
    let ntaps = if interp == CvInterp::Linear { 2 } else { 4 };
    // horizontal pass for every source row that is needed (all of them, simply)
    let mut tmp = vec![0f32; src.h * dw];
    for y in 0..src.h {
        let row = src.row(y);
        let out = &mut tmp[y * dw..(y + 1) * dw];
        for (o, (idx, wt)) in out.iter_mut().zip(&xt) {
            let mut v = 0f32;
            for k in 0..ntaps {
                v += row[idx[k]] * wt[k];
            }
            *o = v;
        }
    }
    let mut data = vec![0f32; dw * dh];
    for (y, (idx, wt)) in yt.iter().enumerate() {
        let out = &mut data[y * dw..(y + 1) * dw];
        for k in 0..ntaps {
            let r = &tmp[idx[k] * dw..(idx[k] + 1) * dw];
            let wk = wt[k];
            for (o, &v) in out.iter_mut().zip(r) {
                *o += v * wk;
            }
        }
    }
    Ok(Grid { w: dw, h: dh, data })
}

fn torch_axis(src: usize, dst: usize) -> Vec<(usize, usize, f32)> {
    let scale = src as f32 / dst as f32;
    (0..dst)
        .map(|d| {
            let s = (scale * (d as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (s.floor() as usize).min(src - 1);
            let i1 = (i0 + 1).min(src - 1);
            let l = s - i0 as f32;
            (i0, i1, l)
        })
        .collect()
}

/// `F.interpolate(x, size=(dh, dw), mode="bilinear", align_corners=False)`.
pub fn resize_bilinear_torch(src: &Grid, dw: usize, dh: usize) -> Result<Grid> {
    if src.is_empty() || dw == 0 || dh == 0 {
        return Err(Error::Input(format!(
            "bilinear resize of a {}×{} grid to {dw}×{dh}: sizes must be positive",
            src.w, src.h
        )));
    }
    let xt = torch_axis(src.w, dw);
    let yt = torch_axis(src.h, dh);
    let mut data = Vec::with_capacity(dw * dh);
    for &(y0, y1, ly) in &yt {
        let (r0, r1) = (src.row(y0), src.row(y1));
        for &(x0, x1, lx) in &xt {
            let top = (1.0 - lx) * r0[x0] + lx * r0[x1];
            let bot = (1.0 - lx) * r1[x0] + lx * r1[x1];
            data.push((1.0 - ly) * top + ly * bot);
        }
    }
    Ok(Grid { w: dw, h: dh, data })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cubic_coeffs_sum_to_one_and_interpolate() {
        for i in 0..=10 {
            let c = cubic_coeffs(i as f32 / 10.0);
            assert!((c.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        assert_eq!(cubic_coeffs(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn cv_linear_upsample_matches_hand_values() {
        // 2 → 4: src = (d + 0.5)/2 − 0.5 = −0.25, 0.25, 0.75, 1.25 → clamp, 0.25, 0.75, clamp.
        let g = Grid::from_vec(2, 1, vec![0.0, 1.0]).unwrap();
        let r = resize_cv(&g, 4, 1, CvInterp::Linear).unwrap();
        assert_eq!(r.data, vec![0.0, 0.25, 0.75, 1.0]);
    }

    #[test]
    fn cv_cubic_preserves_linear_ramp_inside_and_overshoots_steps() {
        let g = Grid::from_vec(8, 1, (0..8).map(|v| v as f32).collect()).unwrap();
        let r = resize_cv(&g, 16, 1, CvInterp::Cubic).unwrap();
        // interior samples of a ramp: src = (d+0.5)/2 − 0.5 has fraction 0.25 or 0.75, where the
        // A = −0.75 kernel gives frac + 0.046875·sign (A = −0.5 would reproduce the ramp exactly)
        for d in 4..12 {
            let s = (d as f32 + 0.5) / 2.0 - 0.5;
            let fr = s - s.floor();
            let want = s.floor() + if fr < 0.5 { 0.296875 } else { 0.703125 };
            assert!(
                (r.data[d] - want).abs() < 1e-5,
                "{d}: {} vs {want}",
                r.data[d]
            );
        }
        let step = Grid::from_vec(8, 1, vec![0., 0., 0., 0., 1., 1., 1., 1.]).unwrap();
        let r = resize_cv(&step, 32, 1, CvInterp::Cubic).unwrap();
        assert!(
            r.max() > 1.0 && r.data.iter().any(|&v| v < 0.0),
            "bicubic rings on a step"
        );
    }

    #[test]
    fn torch_bilinear_matches_hand_values() {
        let g = Grid::from_vec(2, 1, vec![0.0, 1.0]).unwrap();
        let r = resize_bilinear_torch(&g, 4, 1).unwrap();
        assert_eq!(r.data, vec![0.0, 0.25, 0.75, 1.0]);
        // downsample 4 → 2: src = 2(d+0.5) − 0.5 = 0.5, 2.5
        let g = Grid::from_vec(4, 1, vec![0.0, 1.0, 2.0, 3.0]).unwrap();
        let r = resize_bilinear_torch(&g, 2, 1).unwrap();
        assert_eq!(r.data, vec![0.5, 2.5]);
    }

    #[test]
    fn gray_weights() {
        let img = image::RgbImage::from_pixel(1, 1, image::Rgb([255, 0, 0]));
        let im = Image::from_rgb8(&img).unwrap();
        assert!((im.to_gray(GrayWeights::BT601).data[0] - 0.299).abs() < 1e-6);
        assert!((im.to_gray(GrayWeights::SWAPPED).data[0] - 0.114).abs() < 1e-6);
    }

    #[test]
    fn empty_inputs_error() {
        let g = Grid::new(0, 3, 0.0);
        assert!(resize_cv(&g, 2, 2, CvInterp::Cubic).is_err());
        let g = Grid::new(3, 3, 0.0);
        assert!(g.crop(2, 0, 2, 3).is_err());
        assert!(Grid::from_vec(2, 2, vec![0.0]).is_err());
    }
}
