//! The built-in SIFT against OpenCV's `SIFT_create()` (cv2 5.1.0 from pip) on two real slambook frames. The OpenCV
//! keypoints and descriptors are committed under `tests/data/sift_opencv/` (made by
//! `scripts/gen_sift_opencv.py`); the frames are `tests/data/slambook_rgbd/color/{1,2}.png`.

mod support;

use samatcher::guide::image::{load_rgb, GrayWeights, Grid};
use samatcher::guide::matcher::{nn_match, Features, NnParams};
use samatcher::guide::sift::{Sift, SiftKeypoint, SiftParams, DESCR_DIM};
use std::path::{Path, PathBuf};

struct CvKp {
    x: f32,
    y: f32,
    size: f32,
    angle: f32,
}

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/sift_opencv")
}

fn read_cv(frame: &str) -> (Vec<CvKp>, Vec<u8>) {
    let d = data_dir();
    let txt = std::fs::read_to_string(d.join(format!("{frame}.kpts.txt"))).unwrap();
    let kps: Vec<CvKp> = txt
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let v: Vec<f32> = l.split_whitespace().map(|t| t.parse().unwrap()).collect();
            CvKp {
                x: v[0],
                y: v[1],
                size: v[2],
                angle: v[3],
            }
        })
        .collect();
    let desc = std::fs::read(d.join(format!("{frame}.desc.u8"))).unwrap();
    assert_eq!(desc.len(), kps.len() * DESCR_DIM);
    (kps, desc)
}

/// `cvtColor(imread(F), COLOR_BGR2GRAY)`: BT.601 rounded to u8 levels, in [0, 1].
fn gray(frame: &str) -> Grid {
    let p = support::test_data(&format!("slambook_rgbd/color/{frame}.png"));
    let g = load_rgb(&p).unwrap().to_gray(GrayWeights::BT601);
    g.map(|v| (v * 255.0).round() / 255.0)
}

/// Our keypoints in OpenCV's convention (no centre fix) with raw u8-range descriptors.
fn ours(g: &Grid) -> (Vec<SiftKeypoint>, Vec<f32>) {
    let p = SiftParams {
        centre_fix: false,
        ..Default::default()
    };
    Sift::new(p).detect_and_compute(g).unwrap()
}

fn nearest(x: f32, y: f32, pts: impl Iterator<Item = (f32, f32)>) -> (usize, f32) {
    pts.enumerate()
        .map(|(i, (a, b))| (i, (a - x).hypot(b - y)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, f32::INFINITY))
}

fn angle_diff(a: f32, b: f32) -> f32 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

fn l2(a: &[f32], b: &[u8]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, &y)| (x - y as f32).powi(2))
        .sum::<f32>()
        .sqrt()
}

fn to_features(kps: &[[f32; 2]], desc: impl Iterator<Item = f32>) -> Features {
    let mut d: Vec<f32> = desc.collect();
    for c in d.chunks_mut(DESCR_DIM) {
        let n = c.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        c.iter_mut().for_each(|v| *v /= n);
    }
    Features {
        kpts: kps.to_vec(),
        scores: vec![1.0; kps.len()],
        desc: d,
        dim: DESCR_DIM,
    }
}

#[test]
fn keypoints_and_descriptors_match_opencv() {
    for frame in ["1", "2"] {
        let g = gray(frame);
        let (cv, cvd) = read_cv(frame);
        let (kp, desc) = ours(&g);
        // repeatability both ways: positions within 1 px
        let within =
            |x: f32, y: f32, set: &mut dyn Iterator<Item = (f32, f32)>| nearest(x, y, set).1 <= 1.0;
        let ours_rep = kp
            .iter()
            .filter(|k| within(k.x, k.y, &mut cv.iter().map(|c| (c.x, c.y))))
            .count() as f64
            / kp.len() as f64;
        let cv_rep = cv
            .iter()
            .filter(|c| within(c.x, c.y, &mut kp.iter().map(|k| (k.x, k.y))))
            .count() as f64
            / cv.len() as f64;
        // descriptor distance of the same keypoint (same position, size and angle) in both
        let mut dists = Vec::new();
        let mut same = 0;
        for (i, k) in kp.iter().enumerate() {
            let best = cv
                .iter()
                .enumerate()
                .filter(|(_, c)| {
                    (c.x - k.x).hypot(c.y - k.y) < 0.1
                        && (c.size - k.size).abs() < 0.01 * k.size
                        && angle_diff(c.angle, k.angle) < 1.0
                })
                .map(|(j, _)| j)
                .next();
            if let Some(j) = best {
                same += 1;
                dists.push(l2(
                    &desc[i * DESCR_DIM..(i + 1) * DESCR_DIM],
                    &cvd[j * DESCR_DIM..(j + 1) * DESCR_DIM],
                ));
            }
        }
        dists.sort_by(f32::total_cmp);
        let q = |f: f64| dists[((dists.len() - 1) as f64 * f) as usize];
        eprintln!(
            "frame {frame}: ours {} / OpenCV {} keypoints; within 1 px: {:.1} % of ours, {:.1} % of OpenCV's; \
             {same} identical keypoints, descriptor L2 (u8 units, norm 512) median {:.1}, p90 {:.1}, max {:.1}",
            kp.len(),
            cv.len(),
            100.0 * ours_rep,
            100.0 * cv_rep,
            q(0.5),
            q(0.9),
            q(1.0)
        );
        assert!(
            (kp.len() as f64 - cv.len() as f64).abs() <= 0.02 * cv.len() as f64,
            "keypoint count {} vs OpenCV {}",
            kp.len(),
            cv.len()
        );
        assert!(
            ours_rep >= 0.95 && cv_rep >= 0.95,
            "repeatability {ours_rep} / {cv_rep}"
        );
        assert!(
            same as f64 >= 0.95 * kp.len() as f64,
            "{same} identical keypoints"
        );
        // unrelated SIFT descriptors are ~400-500 apart; the same keypoint must be (nearly) equal
        assert!(
            q(0.5) <= 1.0 && q(0.9) <= 4.0,
            "descriptor distances {:?}",
            &dists[dists.len() / 2..][..3]
        );
    }
}

#[test]
fn matching_results_match_opencv() {
    let (g0, g1) = (gray("1"), gray("2"));
    let want: Vec<usize> = std::fs::read_to_string(data_dir().join("pair.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .flat_map(|l| {
            l.split_whitespace()
                .map(|t| t.parse().unwrap())
                .collect::<Vec<_>>()
        })
        .collect();
    let (k0, d0) = ours(&g0);
    let (k1, d1) = ours(&g1);
    let f0 = to_features(
        &k0.iter().map(|k| [k.x, k.y]).collect::<Vec<_>>(),
        d0.into_iter(),
    );
    let f1 = to_features(
        &k1.iter().map(|k| [k.x, k.y]).collect::<Vec<_>>(),
        d1.into_iter(),
    );
    let count = |p: NnParams| {
        nn_match(&f0, &f1, &p)
            .unwrap()
            .0
            .iter()
            .filter(|&&m| m >= 0)
            .count()
    };
    let ratio = count(NnParams {
        distance_threshold: None,
        ratio_threshold: Some(0.8),
        mutual: false,
    });
    let mutual = count(NnParams {
        distance_threshold: None,
        ratio_threshold: None,
        mutual: true,
    });
    // the same matchers on OpenCV's own features, through our matcher code
    let (c0, cd0) = read_cv("1");
    let (c1, cd1) = read_cv("2");
    let cf0 = to_features(
        &c0.iter().map(|k| [k.x, k.y]).collect::<Vec<_>>(),
        cd0.iter().map(|&v| v as f32),
    );
    let cf1 = to_features(
        &c1.iter().map(|k| [k.x, k.y]).collect::<Vec<_>>(),
        cd1.iter().map(|&v| v as f32),
    );
    let cv_ratio = nn_match(
        &cf0,
        &cf1,
        &NnParams {
            distance_threshold: None,
            ratio_threshold: Some(0.8),
            mutual: false,
        },
    )
    .unwrap()
    .0
    .iter()
    .filter(|&&m| m >= 0)
    .count();
    eprintln!(
        "1-2: ratio-0.8 ours {ratio} / OpenCV BFMatcher {} / our matcher on OpenCV features {cv_ratio}; mutual NN ours {mutual} / OpenCV {}",
        want[0], want[1]
    );
    assert_eq!(
        cv_ratio, want[0],
        "our ratio test on OpenCV's descriptors = BFMatcher's"
    );
    let near = |a: usize, b: usize| (a as f64 - b as f64).abs() <= 0.03 * b as f64;
    assert!(
        near(ratio, want[0]) && near(mutual, want[1]),
        "ratio {ratio} mutual {mutual} vs {want:?}"
    );
}
