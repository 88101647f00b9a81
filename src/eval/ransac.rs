//! `cv::findEssentialMat(…, RANSAC)` with OpenCV's `RANSACPointSetRegistrator::run`: the same
//! random generator (`cv::RNG`, seeded with `(uint64)-1` on every call), subset draw, Sampson
//! inlier test in f32, strict "better than max(best, 4)" rule and adaptive iteration count. The
//! minimal solver is [`super::fivepoint::essential_5pt`], whose solution order may differ from
//! OpenCV's polynomial roots, so results match OpenCV statistically, not bit for bit.

use super::fivepoint::essential_5pt;
use super::geom::{DMat3, DVec3};

/// `cv::RNG`: multiply-with-carry, `state = (u32)state · 4164903690 + (state >> 32)`.
#[derive(Clone, Debug)]
pub struct CvRng {
    state: u64,
}

impl CvRng {
    pub const OPENCV_SEED: u64 = u64::MAX;

    pub fn new(seed: u64) -> Self {
        CvRng {
            state: if seed == 0 { 0xffff_ffff } else { seed },
        }
    }
    pub fn next_u32(&mut self) -> u32 {
        self.state = (self.state as u32 as u64)
            .wrapping_mul(4_164_903_690)
            .wrapping_add(self.state >> 32);
        self.state as u32
    }
    /// `RNG::uniform(int a, int b)`: `a + next() % (b − a)`.
    pub fn uniform(&mut self, a: i32, b: i32) -> i32 {
        if a == b {
            a
        } else {
            (self.next_u32() % (b - a) as u32) as i32 + a
        }
    }
}

/// `RANSACUpdateNumIters`.
pub fn update_num_iters(p: f64, ep: f64, model_points: i32, max_iters: usize) -> usize {
    let p = p.clamp(0.0, 1.0);
    let ep = ep.clamp(0.0, 1.0);
    let num = (1.0 - p).max(f64::MIN_POSITIVE);
    let denom = 1.0 - (1.0 - ep).powi(model_points);
    if denom < f64::MIN_POSITIVE {
        return 0;
    }
    let num = num.ln();
    let denom = denom.ln();
    if denom >= 0.0 || -num >= max_iters as f64 * (-denom) {
        max_iters
    } else {
        (num / denom).round() as usize
    }
}

/// Sampson distance² of `EMEstimatorCallback::computeError`, in f32 like OpenCV.
pub fn sampson_err(e: &DMat3, a: &[f64; 2], b: &[f64; 2]) -> f32 {
    let x1 = DVec3::new(a[0], a[1], 1.0);
    let x2 = DVec3::new(b[0], b[1], 1.0);
    let ex1 = *e * x1;
    let etx2 = e.transpose() * x2;
    let x2tex1 = x2.dot(ex1);
    let d = ex1.x * ex1.x + ex1.y * ex1.y + etx2.x * etx2.x + etx2.y * etx2.y;
    (x2tex1 * x2tex1 / d) as f32
}

/// RANSAC parameters of `findEssentialMat`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EssentialRansac {
    /// Threshold in normalised units (px / focal).
    pub threshold: f64,
    pub confidence: f64,
    pub max_iters: usize,
    pub seed: u64,
}

/// Result: the candidate essential matrices (one for > 5 points; all solutions for exactly 5)
/// and the inlier mask.
#[derive(Clone, Debug)]
pub struct EssentialResult {
    pub candidates: Vec<DMat3>,
    pub mask: Vec<bool>,
    pub iterations: usize,
}

fn find_inliers(
    e: &DMat3,
    x1: &[[f64; 2]],
    x2: &[[f64; 2]],
    thr2: f32,
    mask: &mut [bool],
) -> usize {
    let mut n = 0;
    for i in 0..x1.len() {
        let err = sampson_err(e, &x1[i], &x2[i]);
        let ok = err <= thr2;
        mask[i] = ok;
        n += ok as usize;
    }
    n
}

/// `findEssentialMat` on normalised points (camera matrix = I). `None` where OpenCV returns no
/// matrix (fewer than 5 points, no model with ≥ 5 inliers, solver failure, bad parameters).
pub fn find_essential(
    x1: &[[f64; 2]],
    x2: &[[f64; 2]],
    p: &EssentialRansac,
) -> Option<EssentialResult> {
    let count = x1.len();
    const MP: usize = 5;
    if count != x2.len()
        || count < MP
        || !(p.confidence > 0.0 && p.confidence < 1.0)
        || !(p.threshold >= 0.0)
    {
        return None;
    }
    if x1
        .iter()
        .chain(x2)
        .any(|q| !q[0].is_finite() || !q[1].is_finite())
    {
        return None;
    }
    let mut rng = CvRng::new(p.seed);
    if count == MP {
        let a: [[f64; 2]; 5] = x1.try_into().ok()?;
        let b: [[f64; 2]; 5] = x2.try_into().ok()?;
        let sols = essential_5pt(&a, &b);
        if sols.is_empty() {
            return None;
        }
        return Some(EssentialResult {
            candidates: sols,
            mask: vec![true; count],
            iterations: 1,
        });
    }
    let thr2 = (p.threshold * p.threshold) as f32;
    let mut niters = p.max_iters.max(1);
    let mut best: Option<DMat3> = None;
    let mut best_mask = vec![false; count];
    let mut mask = vec![false; count];
    let mut max_good = 0usize;
    let mut iter = 0;
    while iter < niters {
        // getSubset: 5 distinct indices (checkSubset is a no-op for this callback)
        let mut idx = [0usize; MP];
        for i in 0..MP {
            loop {
                let v = rng.uniform(0, count as i32) as usize;
                if !idx[..i].contains(&v) {
                    idx[i] = v;
                    break;
                }
            }
        }
        let a: [[f64; 2]; 5] = idx.map(|i| x1[i]);
        let b: [[f64; 2]; 5] = idx.map(|i| x2[i]);
        for e in essential_5pt(&a, &b) {
            let good = find_inliers(&e, x1, x2, thr2, &mut mask);
            if good > max_good.max(MP - 1) {
                std::mem::swap(&mut mask, &mut best_mask);
                best = Some(e);
                max_good = good;
                niters = update_num_iters(
                    p.confidence,
                    (count - good) as f64 / count as f64,
                    MP as i32,
                    niters,
                );
            }
        }
        iter += 1;
    }
    let e = best?;
    Some(EssentialResult {
        candidates: vec![e],
        mask: best_mask,
        iterations: iter,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_matches_opencv_sequence_definition() {
        // state₁ = 0xffffffff·4164903690 + 0xffffffff (from the (uint64)-1 seed)
        let mut r = CvRng::new(u64::MAX);
        let s1 = 0xffff_ffffu64 * 4_164_903_690 + 0xffff_ffff;
        assert_eq!(r.next_u32(), s1 as u32);
        let s2 = (s1 as u32 as u64) * 4_164_903_690 + (s1 >> 32);
        assert_eq!(r.next_u32(), s2 as u32);
        let mut r = CvRng::new(u64::MAX);
        for _ in 0..1000 {
            let v = r.uniform(0, 7);
            assert!((0..7).contains(&v));
        }
        assert_eq!(CvRng::new(0).state, 0xffff_ffff);
    }

    #[test]
    fn update_iters_formula() {
        // 50 % outliers, 5 points, p = 0.99999: log(1e-5)/log(1 − 0.5⁵) = 362.6 → 363
        assert_eq!(update_num_iters(0.99999, 0.5, 5, 1000), 363);
        assert_eq!(update_num_iters(0.99999, 0.0, 5, 1000), 0);
        assert_eq!(update_num_iters(0.99999, 0.95, 5, 1000), 1000);
    }
}
