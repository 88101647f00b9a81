//! SuperGlue's `estimate_pose` (MATCHING.md b.2) on top of the OpenCV-equivalent
//! `findEssentialMat` and `recoverPose`, and the pose error of b.3.

use super::geom::{
    essential, focal, from_na, normalize_px, to_na, trace, DAffine3, DMat3, DVec2, DVec3,
};
use super::ransac::{find_essential, CvRng, EssentialRansac};
use crate::guide::Mode;
use nalgebra::{Matrix3x4, Matrix4};

/// Options of [`estimate_pose`]; `Default` = the official evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoseOpts {
    /// RANSAC threshold in pixels (1.0), divided by the mean focal.
    pub px_threshold: f64,
    pub confidence: f64,
    pub max_iters: usize,
    pub seed: u64,
    /// Official: f_mean = (fx0 + fy1)/2, later `recoverPose` candidates see the mask left by
    /// earlier ones, distance threshold 50. Clean: mean of all four focals, independent
    /// candidates, distance threshold 1e9.
    pub mode: Mode,
}

impl Default for PoseOpts {
    fn default() -> Self {
        PoseOpts {
            px_threshold: 1.0,
            confidence: 0.99999,
            max_iters: 1000,
            seed: CvRng::OPENCV_SEED,
            mode: Mode::Official,
        }
    }
}

/// An estimated relative pose (t has unit norm).
#[derive(Clone, Debug)]
pub struct RelPose {
    pub r: DMat3,
    pub t: DVec3,
    /// The mask after `recoverPose` (RANSAC inliers that pass the cheirality test).
    pub inliers: Vec<bool>,
    pub n_inliers: usize,
    /// Essential-matrix candidates RANSAC returned.
    pub n_candidates: usize,
}

/// `decomposeEssentialMat`: R1 = U·W·Vᵀ, R2 = U·Wᵀ·Vᵀ, t = u₃ (signs fixed so det U, det V > 0).
pub fn decompose_essential(e: &DMat3) -> Option<(DMat3, DMat3, DVec3)> {
    let svd = to_na(e).svd(true, true);
    let mut u = svd.u?;
    let mut vt = svd.v_t?;
    if u.determinant() < 0.0 {
        u = -u;
    }
    if vt.determinant() < 0.0 {
        vt = -vt;
    }
    let w = nalgebra::Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let r1 = u * w * vt;
    let r2 = u * w.transpose() * vt;
    Some((from_na(&r1), from_na(&r2), from_na(&u).z_axis))
}

/// P = [R | t] for the DLT (nalgebra: it is solved by SVD).
fn projection(r: &DMat3, t: &DVec3) -> Matrix3x4<f64> {
    let mut p = Matrix3x4::<f64>::zeros();
    p.fixed_view_mut::<3, 3>(0, 0).copy_from(&to_na(r));
    for (i, v) in t.to_array().into_iter().enumerate() {
        p[(i, 3)] = v;
    }
    p
}

/// `triangulatePoints` (DLT, smallest singular vector) of one normalised correspondence with
/// P0 = [I | 0] and `p1`; returns the homogeneous point.
fn triangulate(p1: &Matrix3x4<f64>, a: &[f64; 2], b: &[f64; 2]) -> Option<nalgebra::Vector4<f64>> {
    let p0 = Matrix3x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0);
    let mut m = Matrix4::<f64>::zeros();
    for (j, (p, x)) in [(&p0, a), (p1, b)].into_iter().enumerate() {
        for k in 0..4 {
            m[(2 * j, k)] = x[0] * p[(2, k)] - p[(0, k)];
            m[(2 * j + 1, k)] = x[1] * p[(2, k)] - p[(1, k)];
        }
    }
    let svd = m.svd(false, true);
    let vt = svd.v_t?;
    // singular values are sorted descending by `svd`
    Some(vt.row(3).transpose())
}

/// `recoverPose(E, x1, x2, I, R, t, distanceThresh, mask)`: returns the best hypothesis' count,
/// R, t and its mask (the input mask AND-ed with the cheirality test). Ties prefer R1,t then R2,t,
/// R1,−t, R2,−t like OpenCV.
pub fn recover_pose(
    e: &DMat3,
    x1: &[[f64; 2]],
    x2: &[[f64; 2]],
    dist: f64,
    mask: Option<&[bool]>,
) -> Option<(usize, DMat3, DVec3, Vec<bool>)> {
    let (r1, r2, t) = decompose_essential(e)?;
    let hyps = [(r1, t), (r2, t), (r1, -t), (r2, -t)];
    let mut best: Option<(usize, usize, Vec<bool>)> = None;
    for (h, (r, tt)) in hyps.iter().enumerate() {
        let p = projection(r, tt);
        let mut mk = vec![false; x1.len()];
        for i in 0..x1.len() {
            if let Some(m) = mask {
                if !m[i] {
                    continue;
                }
            }
            let Some(q) = triangulate(&p, &x1[i], &x2[i]) else {
                continue;
            };
            let mut ok = q[2] * q[3] > 0.0;
            let qn = q / q[3];
            ok &= qn[2] < dist;
            let z1 = (p * qn)[2];
            ok &= z1 > 0.0 && z1 < dist;
            mk[i] = ok;
        }
        let good = mk.iter().filter(|&&b| b).count();
        // strict ">" keeps the earlier hypothesis on ties (OpenCV's ≥ chain)
        if best.as_ref().is_none_or(|b| good > b.0) {
            best = Some((good, h, mk));
        }
    }
    let (good, h, mk) = best?;
    let (r, tt) = hyps[h];
    Some((good, r, tt, mk))
}

/// Normalise pixels: ((x − cx) / fx, (y − cy) / fy).
pub fn normalize(pts: &[[f32; 2]], k: &DMat3) -> Vec<[f64; 2]> {
    pts.iter()
        .map(|p| normalize_px(k, DVec2::new(p[0] as f64, p[1] as f64)).to_array())
        .collect()
}

/// The focal the pixel threshold is divided by: Official `mean(fx0, fy1, fx0, fy1)` (quirk),
/// Clean the mean of all four focals.
pub fn mean_focal(k0: &DMat3, k1: &DMat3, mode: Mode) -> f64 {
    let (f0, f1) = (focal(k0), focal(k1));
    match mode {
        Mode::Official => (f0.x + f1.y) / 2.0,
        Mode::Clean => (f0.x + f0.y + f1.x + f1.y) / 4.0,
    }
}

/// `recoverPose` distance threshold: the call `recoverPose(E, p0, p1, I, 1e9, mask=mask)` binds
/// to the overload without `distanceThresh` (the one that returns 4 values, as the code unpacks;
/// `1e9` lands in the `R` output slot), so OpenCV's default 50 applies (Official). Clean uses
/// the intended 1e9.
pub fn cheirality_distance(mode: Mode) -> f64 {
    match mode {
        Mode::Official => 50.0,
        Mode::Clean => 1e9,
    }
}

/// `estimate_pose(kpts0, kpts1, K0, K1, thresh=1.0, conf=0.99999)`; `None` = failure (+∞ error).
pub fn estimate_pose(
    mk0: &[[f32; 2]],
    mk1: &[[f32; 2]],
    k0: &DMat3,
    k1: &DMat3,
    o: &PoseOpts,
) -> Option<RelPose> {
    if mk0.len() < 5 || mk0.len() != mk1.len() {
        return None;
    }
    let f_mean = mean_focal(k0, k1, o.mode);
    if !(f_mean.is_finite() && f_mean != 0.0) {
        return None;
    }
    let x1 = normalize(mk0, k0);
    let x2 = normalize(mk1, k1);
    let ransac = EssentialRansac {
        threshold: o.px_threshold / f_mean,
        confidence: o.confidence,
        max_iters: o.max_iters,
        seed: o.seed,
    };
    let res = find_essential(&x1, &x2, &ransac)?;
    let dist = cheirality_distance(o.mode);
    let mut mask = res.mask.clone();
    let mut best = 0usize;
    let mut ret: Option<RelPose> = None;
    for e in &res.candidates {
        let input = match o.mode {
            Mode::Official => mask.clone(),
            Mode::Clean => res.mask.clone(),
        };
        let Some((n, r, t, m)) = recover_pose(e, &x1, &x2, dist, Some(&input)) else {
            continue;
        };
        if o.mode == Mode::Official {
            mask = m.clone(); // written back in place
        }
        if n > best {
            best = n;
            ret = Some(RelPose {
                r,
                t,
                inliers: m,
                n_inliers: n,
                n_candidates: res.candidates.len(),
            });
        }
    }
    ret
}

/// Angle between two vectors in degrees (cosine clipped); NaN if either is zero.
pub fn angle_between(a: &DVec3, b: &DVec3) -> f64 {
    let n = a.length() * b.length();
    (a.dot(*b) / n).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Rotation angle of Rᵀ·R_gt in degrees.
pub fn rotation_error(r: &DMat3, r_gt: &DMat3) -> f64 {
    let c = ((trace(&(r.transpose() * *r_gt)) - 1.0) / 2.0).clamp(-1.0, 1.0);
    c.acos().to_degrees().abs()
}

/// `compute_pose_error`: (err_t, err_R) in degrees, err_t folded to min(e, 180 − e).
///
/// Documented handling: a zero ground-truth translation (no direction to compare) gives
/// err_t = 0, so the pose error is the rotation error; a non-finite estimate gives +∞.
pub fn pose_error(t_0to1: &DAffine3, r: &DMat3, t: &DVec3) -> (f64, f64) {
    let (r_gt, t_gt) = (t_0to1.matrix3, t_0to1.translation);
    if !(r.is_finite() && t.is_finite()) {
        return (f64::INFINITY, f64::INFINITY);
    }
    let et = if t_gt.length() < 1e-12 {
        0.0
    } else {
        let e = angle_between(t, &t_gt);
        if e.is_nan() {
            f64::INFINITY
        } else {
            e.min(180.0 - e)
        }
    };
    (et, rotation_error(r, &r_gt))
}

/// Symmetric epipolar error in normalised coordinates under the GT E = [t]×R
/// (`compute_epipolar_error`): the sum of the two squared point-to-line distances.
pub fn symmetric_epipolar(
    mk0: &[[f32; 2]],
    mk1: &[[f32; 2]],
    t_0to1: &DAffine3,
    k0: &DMat3,
    k1: &DMat3,
) -> Vec<f64> {
    let e = essential(t_0to1);
    let a = normalize(mk0, k0);
    let b = normalize(mk1, k1);
    a.iter()
        .zip(&b)
        .map(|(p, q)| {
            let p = DVec3::new(p[0], p[1], 1.0);
            let q = DVec3::new(q[0], q[1], 1.0);
            let ep0 = e * p;
            let etp1 = e.transpose() * q;
            let d = q.dot(ep0);
            d * d
                * (1.0 / (ep0[0] * ep0[0] + ep0[1] * ep0[1])
                    + 1.0 / (etp1[0] * etp1[0] + etp1[1] * etp1[1]))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::geom::{mat3_from_rows, skew};
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rot(ax: DVec3, ang: f64) -> DMat3 {
        DMat3::from_axis_angle(ax.normalize(), ang)
    }

    #[test]
    fn decomposition_contains_truth_and_cheirality_picks_it() {
        let r = rot(DVec3::new(0.2, 1.0, 0.1), 0.3);
        let t = DVec3::new(0.8, 0.1, -0.3).normalize();
        let e = skew(t) * r;
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let (mut x1, mut x2) = (Vec::new(), Vec::new());
        for _ in 0..40 {
            let p = DVec3::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(4.0..9.0),
            );
            let q = r * p + t;
            x1.push([p.x / p.z, p.y / p.z]);
            x2.push([q.x / q.z, q.y / q.z]);
        }
        let (n, rr, tt, m) = recover_pose(&e, &x1, &x2, 50.0, None).unwrap();
        assert_eq!(n, 40);
        assert!(m.iter().all(|&b| b));
        assert!(rotation_error(&rr, &r) < 1e-6);
        assert!(angle_between(&tt, &t) < 1e-6);
        // −E decomposes to the same pose
        let (n2, rr2, tt2, _) = recover_pose(&(-e), &x1, &x2, 50.0, None).unwrap();
        assert_eq!(n2, 40);
        assert!(rotation_error(&rr2, &r) < 1e-6 && angle_between(&tt2, &t) < 1e-6);
        // the distance threshold drops far points: baseline 1, depth > 50
        let far = [[0.01, 0.02]];
        let pf = DVec3::new(0.6, 1.2, 60.0);
        let qf = r * pf + t;
        let far2 = [[qf.x / qf.z, qf.y / qf.z]];
        let _ = far;
        let (nf, ..) = recover_pose(&e, &[[pf.x / pf.z, pf.y / pf.z]], &far2, 50.0, None).unwrap();
        assert_eq!(nf, 0);
        let (nf, ..) = recover_pose(&e, &[[pf.x / pf.z, pf.y / pf.z]], &far2, 1e9, None).unwrap();
        assert_eq!(nf, 1);
    }

    #[test]
    fn pose_error_definitions() {
        let r_gt = rot(DVec3::new(0.0, 1.0, 0.0), 0.2);
        let t_gt = DAffine3::from_mat3_translation(r_gt, DVec3::X);
        // 10° rotation error about z, translation 30° off and sign-flipped
        let r = r_gt * rot(DVec3::new(0.0, 0.0, 1.0), 10f64.to_radians());
        let t = -DVec3::new(30f64.to_radians().cos(), 30f64.to_radians().sin(), 0.0);
        let (et, er) = pose_error(&t_gt, &r, &t);
        assert!((et - 30.0).abs() < 1e-9, "{et}");
        assert!((er - 10.0).abs() < 1e-9, "{er}");
        let (et, _) = pose_error(&DAffine3::IDENTITY, &r, &t);
        assert_eq!(et, 0.0);
        let (et, er) = pose_error(&t_gt, &r, &DVec3::new(f64::NAN, 0.0, 0.0));
        assert!(et.is_infinite() && er.is_infinite());
    }

    #[test]
    fn epipolar_error_is_squared_line_distance() {
        // pure x translation: epipolar lines are horizontal; a 0.01 vertical offset in view 1 gives
        // distance 0.01 in view 1 and 0.01 in view 0 → d = 2e-4
        let t = DAffine3::from_translation(DVec3::X);
        let k = DMat3::IDENTITY;
        let d = symmetric_epipolar(&[[0.1, 0.2]], &[[0.3, 0.21]], &t, &k, &k);
        assert!((d[0] - 2e-4).abs() < 1e-9, "{}", d[0]);
    }

    #[test]
    fn too_few_or_degenerate_matches() {
        let k = mat3_from_rows(&[500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]);
        let p = [[1.0f32, 2.0]; 4];
        assert!(estimate_pose(&p, &p, &k, &k, &PoseOpts::default()).is_none());
        // identical points: any outcome, but no panic and a finite pose if one is returned
        let p = [[100.0f32, 100.0]; 20];
        if let Some(r) = estimate_pose(&p, &p, &k, &k, &PoseOpts::default()) {
            assert!(r.r.is_finite() && r.t.is_finite());
        }
        let n = [[f32::NAN, 1.0]; 20];
        assert!(estimate_pose(&n, &n, &k, &k, &PoseOpts::default()).is_none());
    }

    #[test]
    fn focal_mean_quirk_and_fix() {
        let k0 = mat3_from_rows(&[100.0, 0.0, 0.0, 0.0, 300.0, 0.0, 0.0, 0.0, 1.0]);
        let k1 = mat3_from_rows(&[500.0, 0.0, 0.0, 0.0, 700.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(mean_focal(&k0, &k1, Mode::Official), 400.0); // (fx0 + fy1) / 2
        assert_eq!(mean_focal(&k0, &k1, Mode::Clean), 400.0); // equal here by construction
        let k1 = mat3_from_rows(&[900.0, 0.0, 0.0, 0.0, 700.0, 0.0, 0.0, 0.0, 1.0]);
        assert_eq!(mean_focal(&k0, &k1, Mode::Official), 400.0);
        assert_eq!(mean_focal(&k0, &k1, Mode::Clean), 500.0);
    }

    #[test]
    fn distance_threshold_official_50_clean_1e9() {
        // a distant scene: depth ≈ 200 baselines → every point fails the depth < 50 test in
        // Official mode (no pose), Clean keeps them
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let k = mat3_from_rows(&[500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0]);
        let r = rot(DVec3::new(0.0, 1.0, 0.0), 0.05);
        let t = DVec3::new(1.0, 0.0, 0.0);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for _ in 0..50 {
            let p = DVec3::new(
                rng.gen_range(-60.0..60.0),
                rng.gen_range(-40.0..40.0),
                rng.gen_range(150.0..250.0),
            );
            let q = r * p + t;
            let (u, v) = (k * (p / p.z), k * (q / q.z));
            a.push([u.x as f32, u.y as f32]);
            b.push([v.x as f32, v.y as f32]);
        }
        let e = skew(t) * r;
        let x1 = normalize(&a, &k);
        let x2 = normalize(&b, &k);
        let (n_off, ..) =
            recover_pose(&e, &x1, &x2, cheirality_distance(Mode::Official), None).unwrap();
        let (n_cln, ..) =
            recover_pose(&e, &x1, &x2, cheirality_distance(Mode::Clean), None).unwrap();
        assert_eq!((n_off, n_cln), (0, 50));
    }
}
