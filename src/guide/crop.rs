//! `tensor_overlap_crop` + `patch_resize` (MATCHING.md a.1 step 8) and the keypoint mapping back
//! to original pixels (step 10).

use super::image::{resize_cv, CvInterp, Grid, Image};
use super::region::BoxF;
use super::Mode;
use crate::error::{Error, Result};
use glam::Vec2;
use serde::{Deserialize, Serialize};

/// How a crop is fitted into the reference size.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Fit {
    /// Non-DISK extractors: isotropic fit inside the reference (binding side exact, other floored).
    Isotropic,
    /// DISK: stretched to exactly the reference size.
    Stretch,
}

/// What a matcher needs from the crop geometry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CropPolicy {
    pub fit: Fit,
    /// 8 for LoFTR, 16 for DISK, 1 otherwise.
    pub size_divisor: usize,
}

impl Default for CropPolicy {
    fn default() -> Self {
        CropPolicy {
            fit: Fit::Isotropic,
            size_divisor: 1,
        }
    }
}

/// One view's crop: the integer source rectangle (end exclusive), the output size (and the
/// intermediate size of the official double resize), the ratio and the back-mapping origin.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CropPlan {
    /// `[x0, y0, x1, y1)` in original pixels.
    pub src: [usize; 4],
    /// Size of the first bicubic resize (equal to `out` unless the official double resize applies).
    pub first: (usize, usize),
    /// Final crop-image size.
    pub out: (usize, usize),
    /// `(out_w / w, out_h / h)`.
    pub ratio: (f32, f32),
    /// Added after dividing by the ratio: the float refined box origin (Official) or the integer
    /// crop origin (Clean).
    pub origin: (f32, f32),
    /// Clean mode maps pixel centres: `(x + 0.5) / ratio − 0.5 + origin`.
    pub half_pixel: bool,
}

impl CropPlan {
    pub fn crop_w(&self) -> usize {
        self.src[2] - self.src[0]
    }
    pub fn crop_h(&self) -> usize {
        self.src[3] - self.src[1]
    }

    /// The ratio and origin as vectors.
    fn ratio_origin(&self) -> (Vec2, Vec2) {
        (Vec2::from(self.ratio), Vec2::from(self.origin))
    }

    /// Crop-image pixel → original pixel.
    pub fn to_original(&self, p: [f32; 2]) -> [f32; 2] {
        let (p, (r, o)) = (Vec2::from(p), self.ratio_origin());
        if self.half_pixel {
            (p + 0.5) / r - 0.5 + o
        } else {
            p / r + o
        }
        .to_array()
    }

    /// Original pixel → crop-image pixel (inverse of [`CropPlan::to_original`]).
    pub fn to_crop(&self, p: [f32; 2]) -> [f32; 2] {
        let (p, (r, o)) = (Vec2::from(p), self.ratio_origin());
        if self.half_pixel {
            (p - o + 0.5) * r - 0.5
        } else {
            (p - o) * r
        }
        .to_array()
    }

    /// Crop a grid and resize it as planned (`interp` for each resize).
    pub fn apply(&self, g: &Grid, interp: CvInterp) -> Result<Grid> {
        let [x0, y0, x1, y1] = self.src;
        let c = g.crop(x0, y0, x1, y1)?;
        let mut r = resize_cv(&c, self.first.0, self.first.1, interp)?;
        if self.first != self.out {
            r = resize_cv(&r, self.out.0, self.out.1, interp)?;
        }
        Ok(r)
    }

    pub fn apply_image(&self, img: &Image, interp: CvInterp) -> Result<Image> {
        img.map_channels(|g| self.apply(g, interp))
    }
}

/// `patch_resize`: new size of a `w×h` crop for a `ref_w×ref_h` reference (Python f64 semantics).
pub fn patch_resize(ref_w: usize, ref_h: usize, w: usize, h: usize, fit: Fit) -> (usize, usize) {
    match fit {
        Fit::Stretch => (ref_w, ref_h),
        Fit::Isotropic => {
            let (rw, rh, w, h) = (ref_w as f64, ref_h as f64, w as f64, h as f64);
            if rw / w > rh / h {
                let r = rh / h;
                (((r * w) as usize).max(1), ref_h)
            } else {
                let r = rw / w;
                (ref_w, ((r * h) as usize).max(1))
            }
        }
    }
}

/// Plan both crops (`tensor_overlap_crop`). `sizes` are the original image sizes (W, H).
pub fn plan_crops(
    boxes: &[BoxF; 2],
    sizes: [(usize, usize); 2],
    policy: CropPolicy,
    mode: Mode,
) -> Result<[CropPlan; 2]> {
    let area = |s: (usize, usize)| s.0 * s.1;
    let (ref_w, ref_h) = if area(sizes[0]) >= area(sizes[1]) {
        sizes[0]
    } else {
        sizes[1]
    };
    let d = policy.size_divisor.max(1);
    let mut plans = Vec::with_capacity(2);
    for v in 0..2 {
        let b = &boxes[v];
        let (iw, ih) = sizes[v];
        if !b.is_finite() || b.x0 < 0.0 || b.y0 < 0.0 {
            return Err(Error::Input(format!(
                "view {v}: invalid crop box {:?}",
                b.to_array()
            )));
        }
        let (x0, y0, x1, y1) = match mode {
            // `bbox.int()` truncation, end exclusive (the last row/column can never be inside)
            Mode::Official => (
                b.x0 as usize,
                b.y0 as usize,
                (b.x1 as usize).min(iw),
                (b.y1 as usize).min(ih),
            ),
            // the box ends are inclusive pixel indices
            Mode::Clean => (
                b.x0.floor() as usize,
                b.y0.floor() as usize,
                ((b.x1.ceil() as usize) + 1).min(iw),
                ((b.y1.ceil() as usize) + 1).min(ih),
            ),
        };
        if x1 <= x0 || y1 <= y0 {
            return Err(Error::Input(format!(
                "view {v}: empty crop from box {:?}",
                b.to_array()
            )));
        }
        let (w, h) = (x1 - x0, y1 - y0);
        let (nw, nh) = match (mode, patch_resize(ref_w, ref_h, w, h, policy.fit)) {
            // Clean: an isotropic fit never upscales. The official fit blows small co-visible
            // regions up to the full reference size (2-3x on slambook), where a detector sees
            // interpolated texture at other scales than in the full image; at native resolution
            // the crop's features are the full image's features inside the region.
            (Mode::Clean, (nw, _)) if policy.fit == Fit::Isotropic && nw >= w => (w, h),
            (_, s) => s,
        };
        let (ow, oh) = (nw.div_ceil(d) * d, nh.div_ceil(d) * d);
        let first = match mode {
            Mode::Official => (nw, nh),
            Mode::Clean => (ow, oh),
        };
        let ratio = (
            (ow as f64 / w.max(1) as f64) as f32,
            (oh as f64 / h.max(1) as f64) as f32,
        );
        let (origin, half_pixel) = match mode {
            Mode::Official => ((b.x0, b.y0), false),
            Mode::Clean => ((x0 as f32, y0 as f32), true),
        };
        plans.push(CropPlan {
            src: [x0, y0, x1, y1],
            first,
            out: (ow, oh),
            ratio,
            origin,
            half_pixel,
        });
    }
    Ok(plans.try_into().expect("two views"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patch_resize_isotropic_and_stretch() {
        // 300×100 crop in 640×480: 640/300 = 2.13 < 4.8 → width binds, h = floor(2.1333·100) = 213
        assert_eq!(patch_resize(640, 480, 300, 100, Fit::Isotropic), (640, 213));
        // 100×300 → 480/300 = 1.6 < 6.4 → height binds, w = 160
        assert_eq!(patch_resize(640, 480, 100, 300, Fit::Isotropic), (160, 480));
        assert_eq!(patch_resize(640, 480, 100, 300, Fit::Stretch), (640, 480));
    }

    #[test]
    fn official_crop_truncates_and_drops_last_column() {
        let boxes = [
            BoxF::new(10.7, 20.2, 639.0, 479.0),
            BoxF::new(0.0, 0.0, 320.5, 240.0),
        ];
        let p = plan_crops(
            &boxes,
            [(640, 480); 2],
            CropPolicy::default(),
            Mode::Official,
        )
        .unwrap();
        assert_eq!(p[0].src, [10, 20, 639, 479]);
        assert_eq!(p[1].src, [0, 0, 320, 240]);
        assert_eq!(p[1].out, (640, 480));
        assert_eq!(p[1].ratio, (2.0, 2.0));
        // back-mapping uses the float box origin, no half-pixel term
        assert_eq!(p[0].to_original([0.0, 0.0]), [10.7, 20.2]);
        let c = plan_crops(&boxes, [(640, 480); 2], CropPolicy::default(), Mode::Clean).unwrap();
        assert_eq!(c[0].src, [10, 20, 640, 480]);
        assert_eq!(c[1].src, [0, 0, 322, 241]);
        // clean maps pixel centres: crop pixel centre 0 ↔ original x0 + (0.5/ratio − 0.5)
        let r = c[1].ratio.0;
        let o = c[1].to_original([0.0, 0.0]);
        assert!((o[0] - (0.5 / r - 0.5)).abs() < 1e-6);
        let back = c[1].to_crop(o);
        assert!(back[0].abs() < 1e-5 && back[1].abs() < 1e-5);
    }

    #[test]
    fn divisor_double_resize_in_official_single_in_clean() {
        let boxes = [
            BoxF::new(0.0, 0.0, 300.0, 100.0),
            BoxF::new(0.0, 0.0, 300.0, 100.0),
        ];
        let pol = CropPolicy {
            fit: Fit::Isotropic,
            size_divisor: 8,
        };
        let p = plan_crops(&boxes, [(640, 480); 2], pol, Mode::Official).unwrap();
        assert_eq!(p[0].first, (640, 213));
        assert_eq!(p[0].out, (640, 216));
        assert!((p[0].ratio.1 - 2.16).abs() < 1e-6);
        let c = plan_crops(&boxes, [(640, 480); 2], pol, Mode::Clean).unwrap();
        assert_eq!(c[0].first, c[0].out);
        // the two resizes really differ on content
        let g = Grid::from_vec(
            640,
            480,
            (0usize..640 * 480)
                .map(|i| ((i * 7919) % 255) as f32)
                .collect(),
        )
        .unwrap();
        let a = p[0].apply(&g, CvInterp::Cubic).unwrap();
        let mut single = p[0];
        single.first = single.out;
        let b = single.apply(&g, CvInterp::Cubic).unwrap();
        assert_eq!((a.w, a.h), (b.w, b.h));
        assert!(a
            .data
            .iter()
            .zip(&b.data)
            .any(|(x, y)| (x - y).abs() > 1e-3));
    }

    #[test]
    fn clean_never_upscales_an_isotropic_fit() {
        let boxes = [
            BoxF::new(100.0, 100.0, 299.0, 199.0),
            BoxF::new(0.0, 0.0, 639.0, 479.0),
        ];
        let plan = |sizes, mode| plan_crops(&boxes, sizes, CropPolicy::default(), mode).unwrap();
        let p = plan([(640, 480); 2], Mode::Official);
        assert_eq!(p[0].out, (640, 318), "official blows the 199×99 crop up");
        let c = plan([(640, 480); 2], Mode::Clean);
        assert_eq!(
            (c[0].src, c[0].out, c[0].ratio),
            ([100, 100, 300, 200], (200, 100), (1.0, 1.0))
        );
        assert_eq!(c[0].to_original([3.0, 4.0]), [103.0, 104.0]);
        assert_eq!(c[1].out, (640, 480));
        // a crop larger than the reference still shrinks to fit
        let big = plan([(640, 480), (320, 240)], Mode::Clean);
        assert_eq!(big[1].out, (320, 240));
        assert_eq!(big[0].out, (200, 100));
    }

    #[test]
    fn reference_is_the_larger_original() {
        let boxes = [
            BoxF::new(0.0, 0.0, 100.0, 100.0),
            BoxF::new(0.0, 0.0, 100.0, 100.0),
        ];
        let p = plan_crops(
            &boxes,
            [(320, 240), (640, 480)],
            CropPolicy::default(),
            Mode::Official,
        )
        .unwrap();
        assert_eq!(p[0].out, (480, 480));
        assert_eq!(p[1].out, (480, 480));
    }

    #[test]
    fn bad_boxes_error() {
        let boxes = [
            BoxF::new(5.0, 5.0, 5.5, 50.0),
            BoxF::new(0.0, 0.0, 10.0, 10.0),
        ];
        assert!(plan_crops(&boxes, [(64, 64); 2], CropPolicy::default(), Mode::Official).is_err());
        let boxes = [
            BoxF::new(f32::NAN, 5.0, 9.0, 50.0),
            BoxF::new(0.0, 0.0, 10.0, 10.0),
        ];
        assert!(plan_crops(&boxes, [(64, 64); 2], CropPolicy::default(), Mode::Official).is_err());
    }
}
