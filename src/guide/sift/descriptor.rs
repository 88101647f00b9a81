//! Descriptors: gradients cached in tiles (shared with the orientation histograms) and the
//! 4×4×8 `calcSIFTDescriptor`.

use super::*;

/// Side of the square tiles in which [`GradCache`] computes gradients.
pub(super) const GRAD_TILE: usize = 8;

pub(super) const GRAD_TILE_LEN: usize = GRAD_TILE * GRAD_TILE;
pub(super) const NO_TILE: u32 = u32::MAX;

/// Gradient magnitude and orientation (degrees in [0, 360)) of one pyramid image, with OpenCV's
/// differences dx = I(x+1) − I(x−1), dy = I(y−1) − I(y+1), computed on demand in
/// [`GRAD_TILE`]² tiles stored one after the other as they are first needed: only the pixels
/// that orientation histograms and descriptors read pay for the `atan2`. Only interior pixels
/// (1 ≤ x < w − 1, 1 ≤ y < h − 1) may be asked for.
pub(super) struct GradCache {
    pub(super) w: usize,
    pub(super) h: usize,
    pub(super) tiles_x: usize,
    /// Per tile: its slot in `mag` / `ori` (units of [`GRAD_TILE_LEN`]), or [`NO_TILE`].
    pub(super) slot: Vec<u32>,
    pub(super) mag: Vec<f32>,
    pub(super) ori: Vec<f32>,
}

impl GradCache {
    pub(super) fn new(w: usize, h: usize) -> Self {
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
    pub(super) fn at(&mut self, img: &Grid, x: usize, y: usize) -> usize {
        let t = (y / GRAD_TILE) * self.tiles_x + x / GRAD_TILE;
        let mut s = self.slot[t];
        if s == NO_TILE {
            s = self.fill(img, t);
        }
        s as usize * GRAD_TILE_LEN + (y % GRAD_TILE) * GRAD_TILE + x % GRAD_TILE
    }

    #[cold]
    pub(super) fn fill(&mut self, img: &Grid, t: usize) -> u32 {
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
    pub(super) fn grad_tile(img: &Grid, x0: usize, y0: usize, wh: (usize, usize), mag: &mut [f32], ori: &mut [f32]) {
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

/// The columns j ∈ [−radius, radius] of descriptor row i whose rotated coordinates
/// (j·cos − i·sin, j·sin + i·cos) can lie within ±`half` (the histogram window), widened by one
/// column each side: the exact per-pixel test still decides, this only skips columns that
/// cannot pass it.
pub(super) fn window_span(i: i64, radius: i64, cos_t: f32, sin_t: f32, half: f64) -> (i64, i64) {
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
pub(super) fn describe(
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
            let n2 = n + 2;
            let base = (((r0 + 1) as usize * hd) + (c0 + 1) as usize) * n2 + o0 as usize;
            // Trilinear weights in OpenCV's operation order: each axis splits a weight v into
            // (v − v·f, v·f) for the lower and the upper bin.
            let split = |v: f32, f: f32| {
                let hi = v * f;
                [v - hi, hi]
            };
            for (dr, vr) in split(mag, rf).into_iter().enumerate() {
                for (dc, vc) in split(vr, cf).into_iter().enumerate() {
                    let [lo, hi] = split(vc, of);
                    let at = base + (dr * hd + dc) * n2;
                    hist[at] += lo;
                    hist[at + 1] += hi;
                }
            }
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
