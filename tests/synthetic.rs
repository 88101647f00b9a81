//! Synthetic scenes with known cameras: random 3-D points projected with pixel noise and
//! outliers check the essential-matrix RANSAC, pose recovery, the error definitions and metrics.

use rand::{Rng, SeedableRng};
use samatcher::eval::dataset::PairGt;
use samatcher::eval::geom::{mat3_from_rows, DAffine3, DMat3, DVec3};
use samatcher::eval::metrics::{summarize, PairEval};
use samatcher::eval::pose::{estimate_pose, pose_error, symmetric_epipolar, PoseOpts};
use samatcher::eval::ransac::{find_essential, EssentialRansac};
use samatcher::guide::pipeline::PairMatches;
use samatcher::guide::Mode;

fn rot(ax: DVec3, ang: f64) -> DMat3 {
    DMat3::from_axis_angle(ax.normalize(), ang)
}

struct Scene {
    k0: DMat3,
    k1: DMat3,
    t: DAffine3,
    mk0: Vec<[f32; 2]>,
    mk1: Vec<[f32; 2]>,
    inlier: Vec<bool>,
}

/// `n` points in front of both cameras, Gaussian pixel noise `sigma`, a fraction `outl` of
/// matches replaced by random pixels.
fn scene(seed: u64, n: usize, sigma: f64, outl: f64) -> Scene {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let k0 = mat3_from_rows(&[520.0, 0.0, 320.0, 0.0, 515.0, 240.0, 0.0, 0.0, 1.0]);
    let k1 = mat3_from_rows(&[610.0, 0.0, 300.0, 0.0, 600.0, 250.0, 0.0, 0.0, 1.0]);
    let r = rot(
        DVec3::new(
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
            rng.gen_range(-1.0..1.0),
        ),
        rng.gen_range(0.05..0.35),
    );
    let c = DVec3::new(
        rng.gen_range(-1.0..1.0),
        rng.gen_range(-0.3..0.3),
        rng.gen_range(-0.3..0.3),
    )
    .normalize()
        * 0.8;
    let t = -r * c; // camera-1 centre at c in camera-0 coordinates
    let tm = DAffine3::from_mat3_translation(r, t);
    let noise = |rng: &mut rand::rngs::StdRng| {
        // Box–Muller
        let (u1, u2): (f64, f64) = (rng.gen_range(1e-12..1.0), rng.gen());
        sigma * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    };
    let (mut mk0, mut mk1, mut inl) = (Vec::new(), Vec::new(), Vec::new());
    while mk0.len() < n {
        let p = DVec3::new(
            rng.gen_range(-3.0..3.0),
            rng.gen_range(-2.0..2.0),
            rng.gen_range(4.0..10.0),
        );
        let q = r * p + t;
        if q.z < 0.5 {
            continue;
        }
        let u0 = k0 * (p / p.z);
        let u1 = k1 * (q / q.z);
        if u1.x < 0.0
            || u1.x > 640.0
            || u1.y < 0.0
            || u1.y > 480.0
            || u0.x < 0.0
            || u0.x > 640.0
            || u0.y < 0.0
            || u0.y > 480.0
        {
            continue;
        }
        if rng.gen::<f64>() < outl {
            mk0.push([rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)]);
            mk1.push([rng.gen_range(0.0..640.0), rng.gen_range(0.0..480.0)]);
            inl.push(false);
        } else {
            mk0.push([
                (u0.x + noise(&mut rng)) as f32,
                (u0.y + noise(&mut rng)) as f32,
            ]);
            mk1.push([
                (u1.x + noise(&mut rng)) as f32,
                (u1.y + noise(&mut rng)) as f32,
            ]);
            inl.push(true);
        }
    }
    Scene {
        k0,
        k1,
        t: tm,
        mk0,
        mk1,
        inlier: inl,
    }
}

#[test]
fn noiseless_pose_is_exact() {
    for seed in 0..5 {
        let s = scene(seed, 60, 0.0, 0.0);
        let p = estimate_pose(&s.mk0, &s.mk1, &s.k0, &s.k1, &PoseOpts::default()).expect("pose");
        let (et, er) = pose_error(&s.t, &p.r, &p.t);
        assert!(et < 0.05 && er < 0.05, "seed {seed}: {et} {er}");
        assert!((p.t.length() - 1.0).abs() < 1e-9);
        assert_eq!(p.n_inliers, 60);
    }
}

#[test]
fn noisy_pose_with_outliers_is_accurate() {
    let mut errs = Vec::new();
    for seed in 0..12 {
        let s = scene(100 + seed, 300, 0.5, 0.4);
        for mode in [Mode::Official, Mode::Clean] {
            let o = PoseOpts {
                mode,
                ..Default::default()
            };
            let p = estimate_pose(&s.mk0, &s.mk1, &s.k0, &s.k1, &o).expect("pose");
            let (et, er) = pose_error(&s.t, &p.r, &p.t);
            errs.push(et.max(er));
            // the recovered inliers are (almost) the true ones
            let tp = p
                .inliers
                .iter()
                .zip(&s.inlier)
                .filter(|(a, b)| **a && **b)
                .count();
            let fp = p
                .inliers
                .iter()
                .zip(&s.inlier)
                .filter(|(a, b)| **a && !**b)
                .count();
            let n_in = s.inlier.iter().filter(|&&b| b).count();
            assert!(
                tp as f64 > 0.8 * n_in as f64,
                "seed {seed}: {tp}/{n_in} inliers found"
            );
            assert!(fp <= 3, "seed {seed}: {fp} outliers accepted");
        }
    }
    errs.sort_by(f64::total_cmp);
    let median = errs[errs.len() / 2];
    assert!(median < 3.0, "median pose error {median}° ({errs:?})");
    assert!(
        errs[errs.len() - 1] < 10.0,
        "worst pose error {}°",
        errs[errs.len() - 1]
    );
}

#[test]
fn ransac_is_deterministic_and_the_seed_matters() {
    let s = scene(7, 200, 1.0, 0.5);
    let n0: Vec<[f64; 2]> = s
        .mk0
        .iter()
        .map(|p| [(p[0] as f64 - 320.0) / 520.0, (p[1] as f64 - 240.0) / 515.0])
        .collect();
    let n1: Vec<[f64; 2]> = s
        .mk1
        .iter()
        .map(|p| [(p[0] as f64 - 300.0) / 610.0, (p[1] as f64 - 250.0) / 600.0])
        .collect();
    let o = EssentialRansac {
        threshold: 1.0 / 560.0,
        confidence: 0.99999,
        max_iters: 1000,
        seed: u64::MAX,
    };
    let a = find_essential(&n0, &n1, &o).unwrap();
    let b = find_essential(&n0, &n1, &o).unwrap();
    assert_eq!(a.mask, b.mask);
    assert_eq!(a.candidates[0], b.candidates[0]);
    let c = find_essential(&n0, &n1, &EssentialRansac { seed: 12345, ..o }).unwrap();
    assert!(a.iterations > 1 && a.iterations <= 1000);
    // a different seed draws different subsets (the final consensus may coincide)
    assert!(a.iterations != c.iterations || a.mask != c.mask || a.candidates[0] != c.candidates[0]);
    // five points: every solution is returned, mask all ones
    let f = find_essential(&n0[..5], &n1[..5], &o).unwrap();
    assert!(!f.candidates.is_empty() && f.mask.iter().all(|&m| m));
    assert!(find_essential(&n0[..4], &n1[..4], &o).is_none());
}

#[test]
fn five_matches_recover_pose_mask_quirk_and_fix() {
    // With exactly 5 matches OpenCV returns every solution stacked. Official: each
    // `recoverPose` writes its cheirality mask back in place, so later candidates (possibly the
    // true one) are scored on fewer points. Clean: each candidate sees the RANSAC mask.
    let mut official_short = 0;
    for seed in 0..20 {
        let s = scene(300 + seed, 5, 0.0, 0.0);
        let c = estimate_pose(
            &s.mk0,
            &s.mk1,
            &s.k0,
            &s.k1,
            &PoseOpts {
                mode: Mode::Clean,
                ..Default::default()
            },
        )
        .expect("pose");
        assert_eq!(c.n_inliers, 5, "seed {seed}");
        let o = estimate_pose(&s.mk0, &s.mk1, &s.k0, &s.k1, &PoseOpts::default());
        match o {
            Some(o) if o.n_inliers == 5 => {}
            _ => official_short += 1,
        }
    }
    assert!(
        official_short > 0,
        "the in-place mask quirk never showed in 20 five-point pairs"
    );
}

#[test]
fn epipolar_precision_and_metrics_against_analytic_values() {
    let s = scene(11, 200, 0.0, 0.25);
    let d = symmetric_epipolar(&s.mk0, &s.mk1, &s.t, &s.k0, &s.k1);
    for (e, &inl) in d.iter().zip(&s.inlier) {
        if inl {
            assert!(*e < 1e-10, "exact match has epipolar error {e}");
        }
    }
    let pair = PairGt {
        name0: "s/a/images/0.png".into(),
        name1: "s/a/images/1.png".into(),
        k0: s.k0,
        k1: s.k1,
        t_0to1: s.t,
        index: 0,
        shared_stem_key: false,
    };
    let m = PairMatches {
        mkpts0: s.mk0.clone(),
        mkpts1: s.mk1.clone(),
        conf: vec![0.25; s.mk0.len()],
        n_kpts0: 400,
        n_kpts1: 400,
    };
    let ev = PairEval::compute(&pair, &m, &PoseOpts::default(), 0.0);
    let n_in = s.inlier.iter().filter(|&&b| b).count();
    // every true match is correct; random outliers are correct only by luck
    assert!(ev.n_correct_1e5 >= n_in && ev.n_correct_1e5 <= n_in + 5);
    assert!((ev.precision_1e5 - ev.n_correct_1e5 as f64 / 200.0).abs() < 1e-12);
    assert!((ev.ms_standard - ev.n_correct_5e4 as f64 / 400.0).abs() < 1e-12);
    assert_eq!(ev.first_conf, 0.25);
    assert!(ev.pose_error < 0.1, "{}", ev.pose_error);
    // a failed pair (no matches) → +∞, precision 0, first conf NaN
    let none = PairEval::compute(&pair, &PairMatches::default(), &PoseOpts::default(), 0.0);
    assert!(none.pose_error.is_infinite() && none.precision_1e5 == 0.0 && none.first_conf.is_nan());
    let sum = summarize(&[ev.clone(), none]);
    let o = &sum.overall;
    // errors {e≈0, ∞}: AUC@t = (1 − e/(2t))/2 ≈ 50, Acc 50
    assert!((o.auc5 - 100.0 * (1.0 - ev.pose_error / 10.0) / 2.0).abs() < 1e-9);
    assert_eq!(o.acc5, 50.0);
    assert_eq!(o.maa20, 50.0);
    assert_eq!(o.failures, 1);
    assert!((o.ms_official - 25.0).abs() < 1e-6);
}
