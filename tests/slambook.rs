//! Real RGB-D pairs (`tests/data/slambook_rgbd`): pair-file conventions, ground-truth
//! co-visibility against the data README, and the baseline / GT-oracle-guided pipeline end to end.
//! Missing data is a failure.
//!
//! Files read: `tests/data/slambook_rgbd/` (through `tests/support`) and the committed OpenCV
//! matches `tests/data/opencv_matches/`.

use rayon::prelude::*;
use samatcher::cli::matcher_args::Descriptor;
use samatcher::cli::matcher_args::{MatcherArgs, MatcherKind};
use samatcher::eval::dataset::{read_pairs, PairFormat};
use samatcher::eval::geom::{mat3_from_rows, DAffine3, DQuat, DVec3};
use samatcher::eval::metrics::summarize;
use samatcher::eval::metrics::PairEval;
use samatcher::eval::pose::PoseOpts;
use samatcher::guide::image::load_rgb;
use samatcher::guide::matcher::Matcher;
use samatcher::guide::pipeline::{baseline_match, guided_match, BaselineOpts, Branch, GuidedOpts};
use samatcher::guide::Mode;
use samatcher::source::{GtCovis, RegionSource};
use std::path::{Path, PathBuf};

mod support;

fn data() -> PathBuf {
    support::test_data("slambook_rgbd")
}

/// dloc's `NN` on plain SIFT.
fn sift_mnn() -> Box<dyn Matcher> {
    MatcherArgs {
        matcher: MatcherKind::SiftMnn,
        descriptor: Descriptor::Sift,
        ..Default::default()
    }
    .build()
    .unwrap()
}

/// `tx ty tz qx qy qz qw` (TUM order) → camera-to-world.
fn twc(line: &str) -> DAffine3 {
    let v: Vec<f64> = line
        .split_whitespace()
        .map(|t| t.parse().unwrap())
        .collect();
    let q = DQuat::from_xyzw(v[3], v[4], v[5], v[6]).normalize();
    DAffine3::from_rotation_translation(q, DVec3::new(v[0], v[1], v[2]))
}

#[test]
fn pair_file_matches_the_camera_poses() {
    let d = data();
    let pairs = read_pairs(&d.join("pairs.txt"), PairFormat::Dloc).unwrap();
    assert_eq!(pairs.len(), 10);
    let poses: Vec<DAffine3> = std::fs::read_to_string(d.join("pose_Twc_txyz_qxyzw.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(twc)
        .collect();
    for p in &pairs {
        let i: usize = samatcher::fsutil::stem(&p.name0).parse().unwrap();
        let j: usize = samatcher::fsutil::stem(&p.name1).parse().unwrap();
        // T_0to1 = Tcw_j · Twc_i
        let t = poses[j - 1].inverse() * poses[i - 1];
        assert!(t.abs_diff_eq(p.t_0to1, 1e-4), "{} {}", p.name0, p.name1);
        assert_eq!(p.scene(), "color");
        assert_eq!(
            p.k0,
            mat3_from_rows(&[518.0, 0.0, 325.5, 0.0, 519.0, 253.5, 0.0, 0.0, 1.0])
        );
    }
}

#[test]
fn gt_covisibility_matches_the_data_readme() {
    let d = data();
    // README: co-visible fraction of valid-depth pixels, i→j, depth-consistent within ±5 %
    let want = [0.26, 0.21, 0.13, 0.10, 0.48, 0.26, 0.21, 0.46, 0.37, 0.75];
    let pairs = read_pairs(&d.join("pairs.txt"), PairFormat::Dloc).unwrap();
    let src = GtCovis::new(d.clone());
    for (p, w) in pairs.iter().zip(want) {
        let (m, fr) = src.masks(p).unwrap();
        assert!(
            (fr[0] - w).abs() < 0.02,
            "{}→{}: {:.3} vs README {w}",
            p.name0,
            p.name1,
            fr[0]
        );
        assert!(fr[1] > 0.0 && m[1].sum() > 0.0);
    }
}

#[test]
fn baseline_and_gt_oracle_guided_on_easy_pairs() {
    let d = data();
    let pairs = read_pairs(&d.join("pairs.txt"), PairFormat::Dloc).unwrap();
    let matcher = sift_mnn();
    let src = GtCovis::new(d.clone());
    // 2→3 and 3→4 overlap ~47 %: both pipelines must recover the pose
    for p in pairs.iter().filter(|p| p.index == 4 || p.index == 7) {
        let a = load_rgb(&d.join(&p.name0)).unwrap();
        let b = load_rgb(&d.join(&p.name1)).unwrap();
        let base = baseline_match(
            &a,
            &b,
            matcher.as_ref(),
            &BaselineOpts {
                resize: None,
                ..Default::default()
            },
        )
        .unwrap();
        let eb = PairEval::compute(p, &base, &PoseOpts::default(), 0.0);
        assert!(
            eb.pose_error < 10.0,
            "baseline {}→{}: {:.2}°",
            p.name0,
            p.name1,
            eb.pose_error
        );
        assert!(eb.n_matches > 100 && eb.precision_5e4 > 0.3, "{eb:?}");
        let region = src.region(p, &a, &b).unwrap();
        let g = guided_match(
            &a,
            &b,
            &region,
            &p.dataset(),
            matcher.as_ref(),
            &GuidedOpts::default(),
        )
        .unwrap();
        assert_eq!(g.branch, Branch::Crop);
        let eg = PairEval::compute(p, &g.matches, &PoseOpts::default(), 0.0);
        assert!(
            eg.pose_error < 5.0,
            "guided {}→{}: {:.2}°",
            p.name0,
            p.name1,
            eg.pose_error
        );
        // the crop + prefilter + post-filter keep matches inside the co-visible region: higher precision
        assert!(
            eg.precision_5e4 > eb.precision_5e4,
            "guided precision {} ≤ baseline {}",
            eg.precision_5e4,
            eb.precision_5e4
        );
        let clean = GuidedOpts {
            mode: Mode::Clean,
            ..Default::default()
        };
        let gc = guided_match(&a, &b, &region, &p.dataset(), matcher.as_ref(), &clean).unwrap();
        assert!(gc.matches.len() >= 30);
    }
}

#[test]
fn match_cli_writes_its_outputs() {
    let d = data();
    let out = std::env::temp_dir().join(format!("samatcher-match-cli-{}", std::process::id()));
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_samatcher"))
        .args(["match", "--gt-covis", "--pairs"])
        .arg(d.join("pairs.txt"))
        .arg(d.join("color/3.png"))
        .arg(d.join("color/4.png"))
        .arg("-o")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("matches.json")).unwrap()).unwrap();
    let n = js["matches"].as_array().unwrap().len();
    assert!(n >= 30, "{n} matches");
    assert_eq!(js["branch"], "Crop");
    assert!(js["err_r"].as_f64().unwrap() < 5.0);
    let txt = std::fs::read_to_string(out.join("matches.txt")).unwrap();
    assert_eq!(txt.lines().filter(|l| !l.starts_with('#')).count(), n);
    let png = image::open(out.join("matches.png")).unwrap();
    assert_eq!((png.width(), png.height()), (1280, 480));
    assert!(out.join("region/mask0.png").exists() && out.join("region/result.json").exists());
    // the saved region reads back through --masks
    let out2 = out.join("again");
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_samatcher"))
        .arg("match")
        .arg("--masks")
        .arg(out.join("region"))
        .arg(d.join("color/3.png"))
        .arg(d.join("color/4.png"))
        .arg("-o")
        .arg(&out2)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let js2: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out2.join("matches.json")).unwrap()).unwrap();
    assert_eq!(
        js2["matches"].as_array().unwrap().len(),
        n,
        "same region, same matches"
    );
    // bad input: a missing image is a clear error, not a panic
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_samatcher"))
        .args(["match", "/nonexistent.png", "/nonexistent2.png", "-o"])
        .arg(&out2)
        .output()
        .unwrap();
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("error"));
    std::fs::remove_dir_all(&out).ok();
}

/// AUC@5/10/20 over all pairs: unguided at original resolution, or guided by the GT oracle.
fn aucs(d: &Path, matcher: &dyn Matcher, guided: bool, mode: Mode) -> [f64; 3] {
    let pairs = read_pairs(&d.join("pairs.txt"), PairFormat::Dloc).unwrap();
    let src = GtCovis::new(d.to_path_buf());
    let pose = PoseOpts {
        mode,
        ..Default::default()
    };
    let evals: Vec<PairEval> = pairs
        .par_iter()
        .map(|p| {
            let a = load_rgb(&d.join(&p.name0)).unwrap();
            let b = load_rgb(&d.join(&p.name1)).unwrap();
            let pm = matcher.for_pair(&p.file_keys()).unwrap();
            let m = pm.as_deref().unwrap_or(matcher);
            let matches = if guided {
                let region = src.region(p, &a, &b).unwrap();
                let opts = GuidedOpts {
                    mode,
                    ..Default::default()
                };
                guided_match(&a, &b, &region, &p.dataset(), m, &opts)
                    .unwrap()
                    .matches
            } else {
                let opts = BaselineOpts {
                    mode,
                    resize: None,
                    pad_square: false,
                };
                baseline_match(&a, &b, m, &opts).unwrap()
            };
            PairEval::compute(p, &matches, &pose, 0.0)
        })
        .collect();
    let o = summarize(&evals).overall;
    [o.auc5, o.auc10, o.auc20]
}

fn at_least(guided: [f64; 3], base: [f64; 3]) -> bool {
    guided.iter().zip(&base).all(|(g, b)| g >= b)
}

/// The matching targets on the 10 pairs, Clean mode: the default built-in matcher beats OpenCV SIFT
/// + ratio 0.8 (the committed matches, same RANSAC) and GT-oracle guidance is at least as good as
/// the best unguided built-in matcher at every threshold.
#[test]
fn guidance_helps_and_builtin_beats_opencv() {
    let d = data();
    let mode = Mode::Clean;
    let default = MatcherArgs::default().build().unwrap();
    let mnn = sift_mnn();
    let opencv = MatcherArgs {
        matcher: MatcherKind::File,
        matches: Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/opencv_matches")),
        ..Default::default()
    }
    .build()
    .unwrap();
    let base = aucs(&d, default.as_ref(), false, mode);
    let base_mnn = aucs(&d, mnn.as_ref(), false, mode);
    let guided = aucs(&d, default.as_ref(), true, mode);
    let cv = aucs(&d, opencv.as_ref(), false, mode);
    let cv_guided = aucs(&d, opencv.as_ref(), true, mode);
    eprintln!(
        "AUC@5/10/20 (Clean): {} unguided {base:.2?}, guided {guided:.2?}; sift-mnn unguided \
         {base_mnn:.2?}; OpenCV ratio 0.8 unguided {cv:.2?}, guided {cv_guided:.2?}",
        default.name()
    );
    assert!(at_least(base, cv), "built-in {base:?} < OpenCV {cv:?}");
    let best: [f64; 3] = [0, 1, 2].map(|i| base[i].max(base_mnn[i]));
    assert!(
        at_least(guided, best),
        "guided {guided:?} < best unguided {best:?}"
    );
    // the plug-in path: guidance improves matches made elsewhere too
    assert!(
        at_least(cv_guided, cv),
        "OpenCV guided {cv_guided:?} < unguided {cv:?}"
    );
}
