//! Keypoint detection: the scale-space extremum scan, sub-pixel refinement and dominant
//! orientations.

use super::*;

pub(super) fn solve3(h: [[f32; 3]; 3], b: [f32; 3]) -> [f32; 3] {
    let m = nalgebra::Matrix3::new(
        h[0][0], h[0][1], h[0][2], h[1][0], h[1][1], h[1][2], h[2][0], h[2][1], h[2][2],
    );
    let v = nalgebra::Vector3::new(b[0], b[1], b[2]);
    match m.lu().solve(&v) {
        Some(x) if x.iter().all(|c| c.is_finite()) => [x[0], x[1], x[2]],
        _ => [0.0; 3],
    }
}

simd_dispatch! {
/// `calcOrientationHist` + peak interpolation: pushes one keypoint per dominant orientation.
/// `weights` is scratch space for the Gaussian weights, which depend on i² + j² only: each is
/// computed once per (|i|, |j|) pair instead of once per pixel (the same `exp` of the same
/// argument).
pub(super) fn orientations(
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
    pub(super) fn row_candidates(row: &[f32], threshold: f32, cand: &mut Vec<bool>) {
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
pub(super) fn is_extremum(
    prev: &Grid,
    cur: &Grid,
    next: &Grid,
    c: usize,
    r: usize,
    val: f32,
) -> bool {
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
