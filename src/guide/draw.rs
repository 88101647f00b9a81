//! `matches.png`: the two images side by side, the co-visible masks tinted, boxes in yellow and
//! match lines (green = correct under the GT epipolar test, red = wrong, cyan = no GT).

use super::image::{Grid, Image};
use super::region::BoxF;
use image::{Rgb, RgbImage};

fn to_rgb8(img: &Image) -> RgbImage {
    let (w, h) = (img.w() as u32, img.h() as u32);
    let mut out = RgbImage::new(w, h);
    for (x, y, p) in out.enumerate_pixels_mut() {
        let i = (y * w + x) as usize;
        let c = |k: usize| {
            (img.channels[k.min(img.channels.len() - 1)].data[i].clamp(0.0, 1.0) * 255.0).round()
                as u8
        };
        *p = Rgb([c(0), c(1), c(2)]);
    }
    out
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// Bresenham line.
pub fn line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), c: Rgb<u8>) {
    if !(a.0.is_finite() && a.1.is_finite() && b.0.is_finite() && b.1.is_finite()) {
        return;
    }
    let (mut x0, mut y0) = (a.0.round() as i64, a.1.round() as i64);
    let (x1, y1) = (b.0.round() as i64, b.1.round() as i64);
    let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
    let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
    let mut err = dx + dy;
    let limit = 4 * (dx - dy) + 8;
    for _ in 0..limit {
        put(img, x0, y0, c);
        if x0 == x1 && y0 == y1 {
            break;
        }
        let e2 = 2 * err;
        if e2 >= dy {
            err += dy;
            x0 += sx;
        }
        if e2 <= dx {
            err += dx;
            y0 += sy;
        }
    }
}

fn rect(img: &mut RgbImage, b: &BoxF, off: f32, c: Rgb<u8>) {
    let (x0, y0, x1, y1) = (b.x0 + off, b.y0, b.x1 + off, b.y1);
    line(img, (x0, y0), (x1, y0), c);
    line(img, (x1, y0), (x1, y1), c);
    line(img, (x1, y1), (x0, y1), c);
    line(img, (x0, y1), (x0, y0), c);
}

/// What to draw.
pub struct MatchPlot<'a> {
    pub img0: &'a Image,
    pub img1: &'a Image,
    pub mkpts0: &'a [[f32; 2]],
    pub mkpts1: &'a [[f32; 2]],
    /// Per match: `Some(true)` correct, `Some(false)` wrong, `None` unknown.
    pub correct: Vec<Option<bool>>,
    pub masks: Option<[&'a Grid; 2]>,
    pub boxes: Option<[BoxF; 2]>,
}

/// Render the side-by-side picture.
pub fn render(p: &MatchPlot) -> RgbImage {
    let (a, b) = (to_rgb8(p.img0), to_rgb8(p.img1));
    let w = a.width() + b.width();
    let h = a.height().max(b.height());
    let mut out = RgbImage::new(w, h);
    for (x, y, px) in a.enumerate_pixels() {
        out.put_pixel(x, y, *px);
    }
    for (x, y, px) in b.enumerate_pixels() {
        out.put_pixel(x + a.width(), y, *px);
    }
    if let Some(ms) = p.masks {
        for (v, m) in ms.iter().enumerate() {
            let off = if v == 0 { 0 } else { a.width() };
            for y in 0..m.h.min(h as usize) {
                for x in 0..m.w {
                    if m.get(x, y) <= 0.3 {
                        let q = out.get_pixel_mut(x as u32 + off, y as u32);
                        q.0 = q.0.map(|c| c / 2);
                    }
                }
            }
        }
    }
    if let Some(bx) = &p.boxes {
        rect(&mut out, &bx[0], 0.0, Rgb([255, 220, 0]));
        rect(&mut out, &bx[1], a.width() as f32, Rgb([255, 220, 0]));
    }
    let off = a.width() as f32;
    for (i, (k0, k1)) in p.mkpts0.iter().zip(p.mkpts1).enumerate() {
        let c = match p.correct.get(i).copied().flatten() {
            Some(true) => Rgb([0, 230, 0]),
            Some(false) => Rgb([235, 20, 20]),
            None => Rgb([0, 200, 230]),
        };
        line(&mut out, (k0[0], k0[1]), (k1[0] + off, k1[1]), c);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_lines_and_sizes() {
        let g = Grid::new(10, 8, 0.5);
        let im = Image::from_gray(g.clone());
        let p = MatchPlot {
            img0: &im,
            img1: &im,
            mkpts0: &[[0.0, 0.0]],
            mkpts1: &[[9.0, 7.0]],
            correct: vec![Some(false)],
            masks: None,
            boxes: None,
        };
        let r = render(&p);
        assert_eq!((r.width(), r.height()), (20, 8));
        assert_eq!(r.get_pixel(0, 0).0, [235, 20, 20]);
        assert_eq!(r.get_pixel(19, 7).0, [235, 20, 20]);
        assert_eq!(r.get_pixel(5, 7).0, [128, 128, 128]);
        // NaN points are skipped without panicking
        let p2 = MatchPlot {
            mkpts0: &[[f32::NAN, 0.0]],
            ..p
        };
        let _ = render(&p2);
    }
}
