//! `overlay.png`: both images side by side, the soft masks tinted (red, opacity ∝ P), the model
//! box in yellow and the refined box in green.

use super::postprocess::ViewResult;
use crate::guide::draw::line;
use crate::guide::region::BoxF;
use image::{Rgb, RgbImage};

fn rect(img: &mut RgbImage, b: &BoxF, off: f32, c: Rgb<u8>, grow: f32) {
    let (x0, y0, x1, y1) = (
        b.x0 + off - grow,
        b.y0 - grow,
        b.x1 + off + grow,
        b.y1 + grow,
    );
    line(img, (x0, y0), (x1, y0), c);
    line(img, (x1, y0), (x1, y1), c);
    line(img, (x1, y1), (x0, y1), c);
    line(img, (x0, y1), (x0, y0), c);
}

/// Render the overlay of a pair (`imgs` at original resolution, matching `views`' masks).
pub fn render(imgs: [&RgbImage; 2], views: &[ViewResult; 2]) -> RgbImage {
    let w = imgs[0].width() + imgs[1].width();
    let h = imgs[0].height().max(imgs[1].height());
    let mut out = RgbImage::new(w, h);
    let mut off = 0u32;
    for (img, v) in imgs.iter().zip(views) {
        for (x, y, p) in img.enumerate_pixels() {
            let m = if (x as usize) < v.soft.w && (y as usize) < v.soft.h {
                v.soft.get(x as usize, y as usize).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let a = 0.55 * m;
            let tint = [255.0, 40.0, 40.0];
            let q = [0, 1, 2].map(|c| ((1.0 - a) * p.0[c] as f32 + a * tint[c]).round() as u8);
            out.put_pixel(x + off, y, Rgb(q));
        }
        let o = off as f32;
        rect(&mut out, &v.model_box, o, Rgb([255, 220, 0]), 0.0);
        rect(&mut out, &v.model_box, o, Rgb([255, 220, 0]), 1.0);
        rect(&mut out, &v.refined_box, o, Rgb([0, 230, 0]), 0.0);
        off += img.width();
    }
    out
}
