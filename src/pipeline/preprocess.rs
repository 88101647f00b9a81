//! Model input preprocessing exactly as dloc's `read_overlap_image` (MODEL.md §2, MATCHING.md a.1
//! step 1): long side to `image_size` (Python rounding, half to even), the sides rounded up to the
//! stride, `cv2.resize` INTER_LINEAR on float (half-pixel centres, clamped taps, no antialias),
//! zero padding bottom/right to the square canvas, `/255`, RGB (or BGR on request), NCHW.
//!
//! Runs on the CPU: it touches each needed source row once (only the ≤ 2 rows per output row that
//! the bilinear taps read), so a 100 MP photo costs a few tens of milliseconds.

use crate::error::{Error, Result};
use crate::guide::image::{cv_axis, CvInterp};
use crate::guide::region::InputMeta;
use image::RgbImage;
use rayon::prelude::*;

/// Preprocessing options.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PreOpts {
    /// Model input side S (the config's `image_size`).
    pub image_size: usize,
    /// Stride alignment of the content sides: 1, 8 (dloc LoFTR) or 16 (dloc DISK).
    pub stride: usize,
    /// Feed BGR instead of RGB (what the official DISK / LoFTR pipelines do).
    pub bgr: bool,
}

impl PreOpts {
    pub fn validate(&self) -> Result<()> {
        if ![1, 8, 16].contains(&self.stride) {
            return Err(Error::Config(format!(
                "stride must be 1, 8 or 16, got {}",
                self.stride
            )));
        }
        if self.image_size == 0 || !self.image_size.is_multiple_of(self.stride) {
            return Err(Error::Config(format!(
                "image_size {} must be a positive multiple of the stride {}",
                self.image_size, self.stride
            )));
        }
        Ok(())
    }
}

/// One preprocessed view: `(3, S, S)` in [0, 1] plus its geometry.
#[derive(Clone, Debug)]
pub struct Prepared {
    pub data: Vec<f32>,
    pub meta: InputMeta,
}

/// `cv2.resize(src, (dw, dh), INTER_LINEAR)` of an RGB8 image on float values (0..255), written
/// as planar f32 into `out` (3 planes of `stride_w × ·`, rows `0..dh`, columns `0..dw`) after
/// `post(v)` is applied. Same coefficient tables and summation order as
/// [`crate::guide::image::resize_cv`], so the result is bit-identical to it.
fn resize_linear_into(
    img: &RgbImage,
    dw: usize,
    dh: usize,
    out: &mut [f32],
    plane_w: usize,
    plane_len: usize,
    order: [usize; 3],
) {
    let (sw, sh) = (img.width() as usize, img.height() as usize);
    let raw = img.as_raw();
    let copy = sw == dw && sh == dh;
    let xt = cv_axis(sw, dw, CvInterp::Linear);
    let yt = cv_axis(sh, dh, CvInterp::Linear);
    // Horizontal pass for the source rows the vertical taps need.
    let mut need: Vec<usize> = yt.iter().flat_map(|(i, _)| [i[0], i[1]]).collect();
    need.sort_unstable();
    need.dedup();
    let mut slot = vec![usize::MAX; sh];
    for (k, &r) in need.iter().enumerate() {
        slot[r] = k;
    }
    let row_len = 3 * dw;
    let mut tmp = vec![0f32; need.len() * row_len];
    tmp.par_chunks_mut(row_len)
        .zip(need.par_iter())
        .for_each(|(dst, &y)| {
            let src = &raw[y * sw * 3..(y + 1) * sw * 3];
            for (x, (idx, wt)) in xt.iter().enumerate() {
                for c in 0..3 {
                    dst[c * dw + x] = if copy {
                        src[x * 3 + c] as f32
                    } else {
                        let mut v = 0f32;
                        for k in 0..2 {
                            v += src[idx[k] * 3 + c] as f32 * wt[k];
                        }
                        v
                    };
                }
            }
        });
    // Vertical pass, /255, channel order, into the padded planes.
    for (c, &oc) in order.iter().enumerate() {
        let plane = &mut out[oc * plane_len..(oc + 1) * plane_len];
        plane
            .par_chunks_mut(plane_w)
            .take(dh)
            .enumerate()
            .for_each(|(y, orow)| {
                let (idx, wt) = &yt[y];
                let orow = &mut orow[..dw];
                if copy {
                    let r = &tmp[slot[y] * row_len + c * dw..][..dw];
                    for (o, &v) in orow.iter_mut().zip(r) {
                        *o = v / 255.0;
                    }
                    return;
                }
                let r0 = &tmp[slot[idx[0]] * row_len + c * dw..][..dw];
                let r1 = &tmp[slot[idx[1]] * row_len + c * dw..][..dw];
                let (w0, w1) = (wt[0], wt[1]);
                for x in 0..dw {
                    let mut v = 0f32;
                    v += r0[x] * w0;
                    v += r1[x] * w1;
                    orow[x] = v / 255.0;
                }
            });
    }
}

/// Preprocess one decoded RGB8 image into the model's `(3, S, S)` input.
pub fn preprocess(img: &RgbImage, o: &PreOpts) -> Result<Prepared> {
    o.validate()?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        return Err(Error::Input(format!("image has zero size ({w}×{h})")));
    }
    let meta = InputMeta::new(w, h, o.image_size, o.stride)?;
    let s = o.image_size;
    if meta.canvas != s {
        return Err(Error::Input(format!(
            "content {}×{} does not fit the {s}² model input",
            meta.content_w, meta.content_h
        )));
    }
    let mut data = vec![0f32; 3 * s * s];
    let order = if o.bgr { [2, 1, 0] } else { [0, 1, 2] };
    resize_linear_into(
        img,
        meta.content_w,
        meta.content_h,
        &mut data,
        s,
        s * s,
        order,
    );
    Ok(Prepared { data, meta })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::guide::image::{resize_cv, Grid};
    use image::Rgb;

    fn opts(s: usize, stride: usize) -> PreOpts {
        PreOpts {
            image_size: s,
            stride,
            bgr: false,
        }
    }

    fn ramp(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            Rgb([
                ((x * 37 + y * 11) % 256) as u8,
                ((x * 5 + y * 91) % 256) as u8,
                ((x ^ y) % 256) as u8,
            ])
        })
    }

    /// The generic float `resize_cv` reference on planes of 0..255 values, then /255 and padding.
    fn reference(img: &RgbImage, o: &PreOpts) -> Vec<f32> {
        let m = InputMeta::new(
            img.width() as usize,
            img.height() as usize,
            o.image_size,
            o.stride,
        )
        .unwrap();
        let s = o.image_size;
        let mut out = vec![0f32; 3 * s * s];
        for c in 0..3 {
            let g = Grid::from_vec(
                img.width() as usize,
                img.height() as usize,
                img.pixels().map(|p| p.0[c] as f32).collect(),
            )
            .unwrap();
            let r = resize_cv(&g, m.content_w, m.content_h, CvInterp::Linear).unwrap();
            let oc = if o.bgr { 2 - c } else { c };
            for y in 0..m.content_h {
                for x in 0..m.content_w {
                    out[oc * s * s + y * s + x] = r.get(x, y) / 255.0;
                }
            }
        }
        out
    }

    #[test]
    fn hand_computed_opencv_values() {
        // 4×1 → long side 2: fx = (d + 0.5)·2 − 0.5 = 0.5, 2.5 → means of neighbours
        let img = RgbImage::from_fn(4, 1, |x, _| Rgb([(x * 10) as u8, 0, 0]));
        let p = preprocess(&img, &opts(2, 1)).unwrap();
        assert_eq!((p.meta.content_w, p.meta.content_h), (2, 1));
        assert_eq!(&p.data[0..2], &[5.0 / 255.0, 25.0 / 255.0]);
        // row 1 of the 2×2 canvas is padding
        assert_eq!(&p.data[2..4], &[0.0, 0.0]);
        // 2×1 → 8×2 (S = 8): fx = (d + 0.5)/4 − 0.5 → −0.375 (clamped to 0), −0.125 (clamped),
        // 0.125, 0.375, 0.625, 0.875, 1.125 (≥ last: clamped), 1.375 (clamped)
        let img = RgbImage::from_fn(2, 1, |x, _| Rgb([0, (x * 80) as u8, 0]));
        let p = preprocess(&img, &opts(8, 1)).unwrap();
        assert_eq!((p.meta.content_w, p.meta.content_h), (8, 4));
        let g = &p.data[64..72];
        let want = [0.0, 0.0, 10.0, 30.0, 50.0, 70.0, 80.0, 80.0].map(|v: f32| v / 255.0);
        for (a, b) in g.iter().zip(want) {
            assert!((a - b).abs() < 1e-7, "{g:?}");
        }
        // the single source row is replicated to all 4 content rows
        assert_eq!(&p.data[64 + 3 * 8..64 + 4 * 8], g);
        assert!(p.data[64 + 4 * 8..128].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn equals_the_float_resize_reference() {
        for (w, h, s, stride, bgr) in [
            (640, 480, 256, 1, false),
            (640, 480, 256, 16, true),
            (333, 1000, 256, 8, false),
            (97, 31, 256, 1, false),
            (256, 256, 256, 1, false),
            (1, 1, 64, 1, false),
            (1, 5000, 64, 16, true),
        ] {
            let img = ramp(w, h);
            let o = PreOpts {
                image_size: s,
                stride,
                bgr,
            };
            let p = preprocess(&img, &o).unwrap();
            assert_eq!(p.data.len(), 3 * s * s);
            assert_eq!(p.data, reference(&img, &o), "{w}×{h} → {s} stride {stride}");
        }
    }

    #[test]
    fn geometry_rounding_and_degenerate_sizes() {
        // 1×5000: long side 64, short side max(1, round(0.0128)) = 1, stride 16 → 16
        let p = preprocess(&ramp(1, 5000), &opts(64, 16)).unwrap();
        assert_eq!(
            (p.meta.content_w, p.meta.content_h, p.meta.canvas),
            (16, 64, 64)
        );
        // 1×1 → the whole 64² canvas is the one pixel
        let img = RgbImage::from_pixel(1, 1, Rgb([51, 102, 255]));
        let p = preprocess(&img, &opts(64, 1)).unwrap();
        assert!(p.data[..64 * 64].iter().all(|&v| v == 0.2));
        assert!(p.data[2 * 64 * 64..].iter().all(|&v| v == 1.0));
        // half to even: 10×3 → S = 20: 3·2 = 6 exactly; 10×5 → S = 4: 5·0.4 = 2.0;
        // 8×3 → S = 12: 3·1.5 = 4.5 → 4 (Python round), not 5
        let p = preprocess(&ramp(8, 3), &opts(12, 1)).unwrap();
        assert_eq!((p.meta.content_w, p.meta.content_h), (12, 4));
        // BGR swaps the planes
        let rgb = preprocess(&img, &opts(64, 1)).unwrap();
        let bgr = preprocess(
            &img,
            &PreOpts {
                bgr: true,
                ..opts(64, 1)
            },
        )
        .unwrap();
        assert_eq!(&rgb.data[..4096], &bgr.data[2 * 4096..]);
        // bad options
        assert!(preprocess(&img, &opts(64, 3)).is_err());
        assert!(preprocess(&img, &opts(100, 16)).is_err());
        assert!(preprocess(&RgbImage::new(0, 4), &opts(64, 1)).is_err());
    }
}
