//! Metrics of `scripts/eval_pose_estimation.py` (MATCHING.md b.4): per scene, then the mean over
//! scenes (`nanmean`, a macro average).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// SuperGlue / LoFTR exact pose AUC (`pose_auc`), as fractions (×100 for percent).
/// NaN errors sort last like `np.argsort` and never count as below a threshold.
pub fn pose_auc(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    if errors.is_empty() {
        return vec![f64::NAN; thresholds.len()];
    }
    let mut e: Vec<f64> = errors.to_vec();
    e.sort_by(|a, b| match (a.is_nan(), b.is_nan()) {
        (true, true) => std::cmp::Ordering::Equal,
        (true, false) => std::cmp::Ordering::Greater,
        (false, true) => std::cmp::Ordering::Less,
        _ => a.total_cmp(b),
    });
    let n = e.len() as f64;
    let mut errs = vec![0.0];
    errs.extend(e);
    let recall: Vec<f64> = (0..errs.len()).map(|i| i as f64 / n).collect();
    thresholds
        .iter()
        .map(|&t| {
            // searchsorted(side="left"): number of entries < t
            let last = errs.iter().take_while(|&&v| v < t).count();
            let mut r: Vec<f64> = recall[..last].to_vec();
            r.push(recall[last - 1]);
            let mut x: Vec<f64> = errs[..last].to_vec();
            x.push(t);
            let area: f64 = (1..x.len())
                .map(|i| (x[i] - x[i - 1]) * (r[i] + r[i - 1]) / 2.0)
                .sum();
            area / t
        })
        .collect()
}

/// 100 · mean(error < k), strict; NaN counts as a failure.
pub fn acc_at(errors: &[f64], k: f64) -> f64 {
    if errors.is_empty() {
        return f64::NAN;
    }
    100.0 * errors.iter().filter(|&&e| e < k).count() as f64 / errors.len() as f64
}

/// OETR's `pose_mAA` (IMC style, ×100): mean over 1°…10° of the cumulative histogram with bins
/// [0,1), …, [9,10]; ∞/NaN count in N but in no bin.
pub fn imc_maa10(errors: &[f64]) -> f64 {
    if errors.is_empty() {
        return f64::NAN;
    }
    let mut hist = [0usize; 10];
    for &e in errors {
        if (0.0..10.0).contains(&e) {
            hist[e.floor() as usize] += 1;
        } else if e == 10.0 {
            hist[9] += 1;
        }
    }
    let n = errors.len() as f64;
    let mut cum = 0.0;
    let mut s = 0.0;
    for h in hist {
        cum += h as f64 / n;
        s += cum;
    }
    100.0 * s / 10.0
}

/// `np.nanmean`; NaN if nothing is finite-or-infinite (all NaN or empty).
pub fn nanmean(v: &[f64]) -> f64 {
    let k: Vec<f64> = v.iter().copied().filter(|x| !x.is_nan()).collect();
    if k.is_empty() {
        f64::NAN
    } else {
        k.iter().sum::<f64>() / k.len() as f64
    }
}

/// What the evaluation keeps per pair.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PairEval {
    pub name0: String,
    pub name1: String,
    pub scene: String,
    pub n_matches: usize,
    pub n_kpts0: usize,
    #[serde(with = "float_repr")]
    pub err_t: f64,
    #[serde(with = "float_repr")]
    pub err_r: f64,
    /// max(err_t, err_R); +∞ on failure.
    #[serde(with = "float_repr")]
    pub pose_error: f64,
    /// Correct under the official threshold 1e-5 / the usual 5e-4.
    pub n_correct_1e5: usize,
    pub n_correct_5e4: usize,
    /// Fraction of matches correct (0 if there are none).
    #[serde(with = "float_repr")]
    pub precision_1e5: f64,
    #[serde(with = "float_repr")]
    pub precision_5e4: f64,
    /// The official "matching score": the first match's confidence (NaN without matches).
    #[serde(with = "float_repr")]
    pub first_conf: f64,
    /// #correct(5e-4) / #keypoints in view 0 (SuperGlue / OETR); 0 without keypoints.
    #[serde(with = "float_repr")]
    pub ms_standard: f64,
    pub n_inliers: usize,
    pub seconds: f64,
}

impl PairEval {
    /// Evaluate matches (original pixels) against the pair's ground truth.
    pub fn compute(
        pair: &super::dataset::PairGt,
        m: &crate::guide::pipeline::PairMatches,
        opts: &super::pose::PoseOpts,
        seconds: f64,
    ) -> PairEval {
        let d =
            super::pose::symmetric_epipolar(&m.mkpts0, &m.mkpts1, &pair.t_0to1, &pair.k0, &pair.k1);
        let c1 = d.iter().filter(|&&v| v < 1e-5).count();
        let c5 = d.iter().filter(|&&v| v < 5e-4).count();
        let frac = |c: usize| {
            if d.is_empty() {
                0.0
            } else {
                c as f64 / d.len() as f64
            }
        };
        let est = super::pose::estimate_pose(&m.mkpts0, &m.mkpts1, &pair.k0, &pair.k1, opts);
        let (err_t, err_r, n_in) = match &est {
            Some(p) => {
                let (a, b) = super::pose::pose_error(&pair.t_0to1, &p.r, &p.t);
                (a, b, p.n_inliers)
            }
            None => (f64::INFINITY, f64::INFINITY, 0),
        };
        PairEval {
            name0: pair.name0.clone(),
            name1: pair.name1.clone(),
            scene: pair.scene(),
            n_matches: m.len(),
            n_kpts0: m.n_kpts0,
            err_t,
            err_r,
            pose_error: err_t.max(err_r),
            n_correct_1e5: c1,
            n_correct_5e4: c5,
            precision_1e5: frac(c1),
            precision_5e4: frac(c5),
            first_conf: m.conf.first().map_or(f64::NAN, |&c| c as f64),
            ms_standard: if m.n_kpts0 > 0 {
                c5 as f64 / m.n_kpts0 as f64
            } else {
                0.0
            },
            n_inliers: n_in,
            seconds,
        }
    }
}

/// One row of the metric table (percentages).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Metrics {
    pub n_pairs: usize,
    #[serde(with = "float_repr")]
    pub auc5: f64,
    #[serde(with = "float_repr")]
    pub auc10: f64,
    #[serde(with = "float_repr")]
    pub auc20: f64,
    #[serde(with = "float_repr")]
    pub acc5: f64,
    #[serde(with = "float_repr")]
    pub acc10: f64,
    #[serde(with = "float_repr")]
    pub acc15: f64,
    #[serde(with = "float_repr")]
    pub acc20: f64,
    /// The code's "mAP@k": coarse 5°-step means of Acc.
    #[serde(with = "float_repr")]
    pub maa5: f64,
    #[serde(with = "float_repr")]
    pub maa10: f64,
    #[serde(with = "float_repr")]
    pub maa20: f64,
    /// IMC mAA@10 (1° steps).
    #[serde(with = "float_repr")]
    pub imc_maa10: f64,
    /// Precision (epipolar) at the official 1e-5 and at 5e-4.
    #[serde(with = "float_repr")]
    pub prec_1e5: f64,
    #[serde(with = "float_repr")]
    pub prec_5e4: f64,
    /// The official matching score (mean first confidence) and the standard one.
    #[serde(with = "float_repr")]
    pub ms_official: f64,
    #[serde(with = "float_repr")]
    pub ms_standard: f64,
    #[serde(with = "float_repr")]
    pub mean_matches: f64,
    pub failures: usize,
}

impl Metrics {
    /// Metrics of one scene's pairs.
    pub fn of_pairs(p: &[PairEval]) -> Metrics {
        let e: Vec<f64> = p.iter().map(|x| x.pose_error).collect();
        let auc = pose_auc(&e, &[5.0, 10.0, 20.0]);
        let (a5, a10, a15, a20) = (
            acc_at(&e, 5.0),
            acc_at(&e, 10.0),
            acc_at(&e, 15.0),
            acc_at(&e, 20.0),
        );
        let col = |f: &dyn Fn(&PairEval) -> f64| p.iter().map(f).collect::<Vec<f64>>();
        Metrics {
            n_pairs: p.len(),
            auc5: 100.0 * auc[0],
            auc10: 100.0 * auc[1],
            auc20: 100.0 * auc[2],
            acc5: a5,
            acc10: a10,
            acc15: a15,
            acc20: a20,
            maa5: a5,
            maa10: (a5 + a10) / 2.0,
            maa20: (a5 + a10 + a15 + a20) / 4.0,
            imc_maa10: imc_maa10(&e),
            prec_1e5: 100.0 * nanmean(&col(&|x| x.precision_1e5)),
            prec_5e4: 100.0 * nanmean(&col(&|x| x.precision_5e4)),
            ms_official: 100.0 * nanmean(&col(&|x| x.first_conf)),
            ms_standard: 100.0 * nanmean(&col(&|x| x.ms_standard)),
            mean_matches: nanmean(&col(&|x| x.n_matches as f64)),
            failures: p.iter().filter(|x| !x.pose_error.is_finite()).count(),
        }
    }

    /// `nanmean` of each column over scene rows (the final CSV row).
    pub fn mean_over(rows: &[Metrics]) -> Metrics {
        let c = |f: &dyn Fn(&Metrics) -> f64| nanmean(&rows.iter().map(f).collect::<Vec<f64>>());
        Metrics {
            n_pairs: rows.iter().map(|r| r.n_pairs).sum(),
            auc5: c(&|r| r.auc5),
            auc10: c(&|r| r.auc10),
            auc20: c(&|r| r.auc20),
            acc5: c(&|r| r.acc5),
            acc10: c(&|r| r.acc10),
            acc15: c(&|r| r.acc15),
            acc20: c(&|r| r.acc20),
            maa5: c(&|r| r.maa5),
            maa10: c(&|r| r.maa10),
            maa20: c(&|r| r.maa20),
            imc_maa10: c(&|r| r.imc_maa10),
            prec_1e5: c(&|r| r.prec_1e5),
            prec_5e4: c(&|r| r.prec_5e4),
            ms_official: c(&|r| r.ms_official),
            ms_standard: c(&|r| r.ms_standard),
            mean_matches: c(&|r| r.mean_matches),
            failures: rows.iter().map(|r| r.failures).sum(),
        }
    }
}

/// Per-scene rows (sorted by scene name like `sorted(os.listdir)`) and the overall mean row.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    pub scenes: BTreeMap<String, Metrics>,
    pub overall: Metrics,
}

/// JSON for the floats of the reports: finite numbers as numbers, and the non-finite values as
/// the strings `"inf"`, `"-inf"` (a failed pose: infinite error) and `"NaN"` (undefined, e.g. the
/// matching score of a pair without matches), so that they stay distinguishable (plain serde
/// writes all three as `null`). Reading also accepts numbers and `null` (as NaN).
pub mod float_repr {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else if v.is_nan() {
            s.serialize_str("NaN")
        } else if *v > 0.0 {
            s.serialize_str("inf")
        } else {
            s.serialize_str("-inf")
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Repr {
        Num(f64),
        Str(String),
        Null(()),
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        match Option::<Repr>::deserialize(d)? {
            Some(Repr::Num(v)) => Ok(v),
            Some(Repr::Str(t)) => match t.as_str() {
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                "NaN" => Ok(f64::NAN),
                other => Err(serde::de::Error::custom(format!(
                    "expected a number, \"inf\", \"-inf\" or \"NaN\", got {other:?}"
                ))),
            },
            Some(Repr::Null(())) | None => Ok(f64::NAN),
        }
    }
}

pub fn summarize(pairs: &[PairEval]) -> Summary {
    let mut by: BTreeMap<String, Vec<PairEval>> = BTreeMap::new();
    for p in pairs {
        by.entry(p.scene.clone()).or_default().push(p.clone());
    }
    let scenes: BTreeMap<String, Metrics> = by
        .iter()
        .map(|(k, v)| (k.clone(), Metrics::of_pairs(v)))
        .collect();
    let rows: Vec<Metrics> = scenes.values().cloned().collect();
    Summary {
        overall: Metrics::mean_over(&rows),
        scenes,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_pose_and_nan_are_distinguishable_in_json() {
        #[derive(serde::Serialize, serde::Deserialize)]
        struct T {
            #[serde(with = "float_repr")]
            a: f64,
        }
        let js = |a: f64| serde_json::to_string(&T { a }).unwrap();
        assert_eq!(js(f64::INFINITY), r#"{"a":"inf"}"#);
        assert_eq!(js(f64::NAN), r#"{"a":"NaN"}"#);
        assert_eq!(js(-f64::INFINITY), r#"{"a":"-inf"}"#);
        assert_eq!(js(1.5), r#"{"a":1.5}"#);
        for v in [f64::INFINITY, 2.0, -f64::INFINITY] {
            assert_eq!(serde_json::from_str::<T>(&js(v)).unwrap().a, v);
        }
        assert!(serde_json::from_str::<T>(&js(f64::NAN)).unwrap().a.is_nan());
        assert!(serde_json::from_str::<T>(r#"{"a":null}"#)
            .unwrap()
            .a
            .is_nan());
    }

    #[test]
    fn auc_analytic_values() {
        // one pair with error 0 → area under recall 1 from 0 to t → 1
        assert!((pose_auc(&[0.0], &[5.0])[0] - 1.0).abs() < 1e-12);
        // error e < t, N = 1: polyline (0,0),(e,1),(t,1) → (e/2 + t − e)/t
        let a = pose_auc(&[2.0], &[5.0, 10.0]);
        assert!((a[0] - (1.0 + 3.0) / 5.0).abs() < 1e-12);
        assert!((a[1] - (1.0 + 8.0) / 10.0).abs() < 1e-12);
        // errors 1, 3, ∞: t=5 → (0,0),(1,⅓),(3,⅔),(5,⅔) → [⅙ + 1 + 4/3] / 5
        let a = pose_auc(&[f64::INFINITY, 3.0, 1.0], &[5.0]);
        let want = (0.5 * 1.0 / 3.0 + 2.0 * (1.0 / 3.0 + 2.0 / 3.0) / 2.0 + 2.0 * 2.0 / 3.0) / 5.0;
        assert!((a[0] - want).abs() < 1e-12, "{} vs {want}", a[0]);
        // all failures → 0; an error equal to t is not below it
        assert_eq!(pose_auc(&[f64::INFINITY; 3], &[5.0])[0], 0.0);
        assert_eq!(pose_auc(&[5.0], &[5.0])[0], 0.0);
    }

    #[test]
    fn acc_and_maa() {
        let e = [0.5, 4.9, 5.0, 9.0, 12.0, 30.0, f64::INFINITY, 10.0];
        assert_eq!(acc_at(&e, 5.0), 25.0);
        assert_eq!(acc_at(&e, 10.0), 50.0);
        // hist bins [0,1):1 [4,5):1 [5,6):1 [9,10]:2 → cum/8 at 1..10: .125,.125,.125,.125,.25,.375,.375,.375,.375,.625
        let want = 100.0 * (0.125 * 4.0 + 0.25 + 0.375 * 4.0 + 0.625) / 10.0;
        assert!((imc_maa10(&e) - want).abs() < 1e-12);
        assert!(nanmean(&[f64::NAN, 1.0, 3.0]) == 2.0);
        assert!(nanmean(&[f64::NAN]).is_nan());
    }

    fn pe(scene: &str, err: f64, conf: f64) -> PairEval {
        PairEval {
            name0: "a".into(),
            name1: "b".into(),
            scene: scene.into(),
            n_matches: 10,
            n_kpts0: 20,
            err_t: err,
            err_r: err,
            pose_error: err,
            n_correct_1e5: 5,
            n_correct_5e4: 8,
            precision_1e5: 0.5,
            precision_5e4: 0.8,
            first_conf: conf,
            ms_standard: 0.4,
            n_inliers: 0,
            seconds: 0.0,
        }
    }

    #[test]
    fn macro_average_over_scenes() {
        // scene A: 3 pairs all at 0° (AUC 100), scene B: 1 pair failed (AUC 0) → mean 50 (pooled would be 75)
        let p = vec![
            pe("A", 0.0, 0.9),
            pe("A", 0.0, f64::NAN),
            pe("A", 0.0, 0.7),
            pe("B", f64::INFINITY, 0.5),
        ];
        let s = summarize(&p);
        assert!((s.scenes["A"].auc5 - 100.0).abs() < 1e-9);
        assert_eq!(s.scenes["B"].auc5, 0.0);
        assert!((s.overall.auc5 - 50.0).abs() < 1e-9);
        assert!(
            (s.scenes["A"].ms_official - 80.0).abs() < 1e-9,
            "NaN first-conf is skipped"
        );
        assert_eq!(s.overall.failures, 1);
        assert_eq!(s.overall.n_pairs, 4);
    }
}
