//! `samatcher eval`: baseline and/or guided matching over a pair file, metric tables.

use super::matcher_args::MatcherArgs;
use crate::error::{Error, Result};
use crate::eval::covis::{mask_box, mask_iou};
use crate::eval::dataset::{read_pairs, PairFormat, PairGt};
use crate::eval::metrics::{summarize, PairEval, Summary};
use crate::eval::pose::PoseOpts;
use crate::fsutil::write::write_atomic;
use crate::guide::filter::PostFilter;
use crate::guide::image::{load_rgb, Image};
use crate::guide::matcher::Matcher;
use crate::guide::pipeline::{
    baseline_match, guided_match, BaselineOpts, Branch, GuidedOpts, PairMatches,
};
use crate::guide::region::BoxF;
use crate::guide::Mode;
use crate::source::{GtCovis, MasksDir, RegionSource};
use rayon::prelude::*;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use web_time::Instant;

#[derive(clap::Args, Debug, Clone)]
pub struct EvalArgs {
    /// Pair file (`name0 name1 K0(9) K1(9) T_0to1(16)`).
    #[arg(long)]
    pub pairs: PathBuf,
    /// Root the pair names are relative to.
    #[arg(long)]
    pub images: PathBuf,
    #[command(flatten)]
    pub region: super::RegionArgs,
    #[command(flatten)]
    pub adapter: super::AdapterArgs,
    /// Only run the baseline.
    #[arg(long)]
    pub no_guide: bool,
    /// Skip the baseline.
    #[arg(long)]
    pub no_baseline: bool,
    /// Output folder: metrics.md, metrics.json, <method>/pairs.jsonl, eval-failures.txt.
    #[command(flatten)]
    pub out: super::OutDirArgs,
    /// Official (quirks included) or Clean.
    #[arg(long, value_enum, default_value_t = Mode::Official)]
    pub mode: Mode,
    #[command(flatten)]
    pub matcher: MatcherArgs,
    /// Baseline long side (the official script's `--resize 1024`); -1 = original resolution.
    #[arg(long, default_value_t = 1024, allow_hyphen_values = true)]
    pub resize: i64,
    /// Disable the mask post-filter (`--mask_filter`).
    #[arg(long)]
    pub no_post_filter: bool,
    /// Pair file with SuperGlue's rot0/rot1 tokens.
    #[arg(long)]
    pub superglue_format: bool,
    /// Evaluate only the first N pairs.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Also write every pair's matches (`<method>/<key>.json`).
    #[arg(long)]
    pub save_matches: bool,
}

/// Extra per-pair facts of the guided run.
#[derive(Clone, Debug, Serialize)]
pub struct GuidedExtra {
    pub branch: Branch,
    pub boxes: [BoxF; 2],
    pub n_before_post: usize,
    pub crop_matches: Option<usize>,
    pub reason: Option<String>,
    /// IoU of {P > 0.3} with the per-pixel GT mask, per view (when depth is available).
    pub mask_iou: Option<[f64; 2]>,
    /// IoU of the refined box with the GT mask's box.
    pub box_iou: Option<[f64; 2]>,
}

#[derive(Clone, Debug, Serialize)]
pub struct PairRecord {
    #[serde(flatten)]
    pub eval: PairEval,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub guided: Option<GuidedExtra>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Kept only with `--save-matches`.
    #[serde(skip)]
    pub matches: Option<PairMatches>,
}

/// One evaluated method.
#[derive(Clone, Debug, Serialize)]
pub struct MethodReport {
    pub name: String,
    pub summary: Summary,
    pub seconds_total: f64,
    pub seconds_per_pair: f64,
    pub branches: BTreeMap<String, usize>,
    pub mean_mask_iou: Option<f64>,
    pub mean_box_iou: Option<f64>,
    #[serde(skip)]
    pub pairs: Vec<PairRecord>,
}

#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    pub pairs_file: String,
    pub mode: Mode,
    pub matcher: String,
    pub methods: Vec<MethodReport>,
}

impl EvalArgs {
    /// The region source the flags ask for (`None` = baseline only).
    pub fn region_source(&self) -> Result<Option<Box<dyn RegionSource>>> {
        self.region.source(&self.images, &self.adapter, |d| {
            Box::new(MasksDir {
                root: d.to_path_buf(),
            })
        })
    }
}

fn load_pair(root: &Path, p: &PairGt) -> Result<(Image, Image)> {
    Ok((
        load_rgb(&root.join(&p.name0))?,
        load_rgb(&root.join(&p.name1))?,
    ))
}

fn failed(p: &PairGt, e: &Error) -> PairRecord {
    let empty = PairMatches::default();
    let ev = PairEval::compute(p, &empty, &PoseOpts::default(), 0.0);
    PairRecord {
        eval: ev,
        guided: None,
        error: Some(e.to_string()),
        matches: None,
    }
}

/// One progress line per evaluated pair: runtime, matches, pose error (or the failure).
fn pair_line(what: &str, r: &PairRecord) -> String {
    let e = &r.eval;
    match &r.error {
        Some(err) => format!("{what} {} {}: failed: {err}", e.name0, e.name1),
        None => format!(
            "{what} {} {}: {:.2} s, {} matches, pose error {:.2}°",
            e.name0, e.name1, e.seconds, e.n_matches, e.pose_error
        ),
    }
}

fn finish(name: &str, recs: Vec<PairRecord>, secs: f64) -> MethodReport {
    let evals: Vec<PairEval> = recs.iter().map(|r| r.eval.clone()).collect();
    let mut branches = BTreeMap::new();
    let (mut mi, mut bi) = (Vec::new(), Vec::new());
    for r in &recs {
        if let Some(g) = &r.guided {
            *branches.entry(format!("{:?}", g.branch)).or_insert(0) += 1;
            if let Some(m) = g.mask_iou {
                mi.extend(m);
            }
            if let Some(b) = g.box_iou {
                bi.extend(b);
            }
        }
        if r.error.is_some() {
            *branches.entry("Error".into()).or_insert(0) += 1;
        }
    }
    let mean = |v: &[f64]| {
        let f: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        (!f.is_empty()).then(|| f.iter().sum::<f64>() / f.len() as f64)
    };
    MethodReport {
        name: name.into(),
        summary: summarize(&evals),
        seconds_total: secs,
        seconds_per_pair: secs / recs.len().max(1) as f64,
        branches,
        mean_mask_iou: mean(&mi),
        mean_box_iou: mean(&bi),
        pairs: recs,
    }
}

/// Evaluate with an explicit region source and matcher (the lead wires `--model` through here).
pub fn run_with(
    args: &EvalArgs,
    source: Option<&dyn RegionSource>,
    matcher: &dyn Matcher,
) -> Result<EvalReport> {
    let fmt = if args.superglue_format {
        PairFormat::SuperGlue
    } else {
        PairFormat::Dloc
    };
    let mut pairs = read_pairs(&args.pairs, fmt)?;
    if let Some(n) = args.limit {
        pairs.truncate(n);
    }
    let pose = PoseOpts {
        mode: args.mode,
        ..Default::default()
    };
    let mut methods = Vec::new();
    let mname = matcher.name();
    if !args.no_baseline {
        let bo = BaselineOpts {
            mode: args.mode,
            resize: if args.resize > 0 {
                Some(args.resize as usize)
            } else {
                None
            },
            pad_square: true,
        };
        let pb = super::progress(pairs.len(), "baseline");
        let t = Instant::now();
        let recs: Vec<PairRecord> = pairs
            .par_iter()
            .map(|p| {
                let t0 = Instant::now();
                let r = load_pair(&args.images, p).and_then(|(a, b)| {
                    let pm = matcher.for_pair(&p.file_keys())?;
                    baseline_match(&a, &b, pm.as_deref().unwrap_or(matcher), &bo)
                });
                pb.inc(1);
                let rec = match r {
                    Ok(m) => PairRecord {
                        eval: PairEval::compute(p, &m, &pose, t0.elapsed().as_secs_f64()),
                        guided: None,
                        error: None,
                        matches: args.save_matches.then_some(m),
                    },
                    Err(e) => failed(p, &e),
                };
                let line = pair_line("baseline", &rec);
                pb.suspend(|| eprintln!("{line}"));
                rec
            })
            .collect();
        pb.finish_and_clear();
        let res = if args.resize > 0 {
            format!("@{}", args.resize)
        } else {
            "@orig".into()
        };
        methods.push(finish(
            &format!("{mname}{res}"),
            recs,
            t.elapsed().as_secs_f64(),
        ));
    }
    if let (Some(src), false) = (source, args.no_guide) {
        let go = GuidedOpts {
            mode: args.mode,
            post: (!args.no_post_filter).then(PostFilter::default),
            ..Default::default()
        };
        // GT masks for IoU when the source is not the GT itself
        let gt = (src.name() != "gt-covis").then(|| {
            let mut g = GtCovis::new(args.images.clone());
            g.depth_scale = args.region.depth_scale;
            g
        });
        let pb = super::progress(pairs.len(), "guided");
        let t = Instant::now();
        let recs: Vec<PairRecord> = pairs
            .par_iter()
            .map(|p| {
                let t0 = Instant::now();
                let r = load_pair(&args.images, p).and_then(|(a, b)| {
                    let region = src.region(p, &a, &b)?;
                    let pm = matcher.for_pair(&p.file_keys())?;
                    let m = pm.as_deref().unwrap_or(matcher);
                    guided_match(&a, &b, &region, &p.dataset(), m, &go)
                });
                pb.inc(1);
                let rec = match r {
                    Ok(g) => {
                        let ev =
                            PairEval::compute(p, &g.matches, &pose, t0.elapsed().as_secs_f64());
                        let (mut miou, mut biou) = (None, None);
                        if let Some(Ok((m, _))) = gt.as_ref().map(|s| s.masks(p)) {
                            let mi = [0, 1].map(|v| {
                                mask_iou(&g.refined.soft[v], go.region.bin_thr, &m[v], 0.5)
                                    .unwrap_or(f64::NAN)
                            });
                            let bi = [0, 1].map(|v| {
                                mask_box(&m[v]).map_or(f64::NAN, |b| g.refined.boxes[v].iou(&b))
                            });
                            miou = Some(mi);
                            biou = Some(bi);
                        }
                        let extra = GuidedExtra {
                            branch: g.branch,
                            boxes: g.boxes,
                            n_before_post: g.n_before_post,
                            crop_matches: g.crop_matches,
                            reason: g.reason.clone(),
                            mask_iou: miou,
                            box_iou: biou,
                        };
                        PairRecord {
                            eval: ev,
                            guided: Some(extra),
                            error: None,
                            matches: args.save_matches.then_some(g.matches),
                        }
                    }
                    Err(e) => failed(p, &e),
                };
                let line = pair_line("guided", &rec);
                pb.suspend(|| eprintln!("{line}"));
                rec
            })
            .collect();
        pb.finish_and_clear();
        methods.push(finish(
            &format!("{mname}+{}", src.name()),
            recs,
            t.elapsed().as_secs_f64(),
        ));
    }
    Ok(EvalReport {
        pairs_file: args.pairs.display().to_string(),
        mode: args.mode,
        matcher: mname,
        methods,
    })
}

fn f2(v: f64) -> String {
    if v.is_nan() {
        "nan".into()
    } else {
        format!("{v:.2}")
    }
}

/// The markdown table: the overall (mean over scenes) row per method, then per-scene rows when
/// there is more than one scene.
pub fn markdown(r: &EvalReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "Pairs: `{}` · mode: {:?} · matcher: {}\n\n",
        r.pairs_file, r.mode, r.matcher
    ));
    s.push_str("| method | scene | pairs | AUC@5 | AUC@10 | AUC@20 | Acc@5 | Acc@10 | Acc@15 | Acc@20 | mAA@10 (code) | mAA@20 (code) | IMC mAA@10 | Prec@1e-5 | Prec@5e-4 | MS (official) | MS (std) | #matches | fails | s/pair |\n");
    s.push_str(
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for m in &r.methods {
        let mut rows: Vec<(String, &crate::eval::metrics::Metrics)> =
            vec![("all (mean over scenes)".into(), &m.summary.overall)];
        if m.summary.scenes.len() > 1 {
            rows.extend(m.summary.scenes.iter().map(|(k, v)| (k.clone(), v)));
        }
        for (scene, x) in rows {
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.2} |\n",
                m.name,
                scene,
                x.n_pairs,
                f2(x.auc5),
                f2(x.auc10),
                f2(x.auc20),
                f2(x.acc5),
                f2(x.acc10),
                f2(x.acc15),
                f2(x.acc20),
                f2(x.maa10),
                f2(x.maa20),
                f2(x.imc_maa10),
                f2(x.prec_1e5),
                f2(x.prec_5e4),
                f2(x.ms_official),
                f2(x.ms_standard),
                f2(x.mean_matches),
                x.failures,
                m.seconds_per_pair
            ));
        }
    }
    for m in &r.methods {
        if !m.branches.is_empty() || m.mean_mask_iou.is_some() {
            s.push_str(&format!("\n`{}`: branches {:?}", m.name, m.branches));
            if let Some(v) = m.mean_mask_iou {
                s.push_str(&format!(", mean mask IoU vs GT {v:.3}"));
            }
            if let Some(v) = m.mean_box_iou {
                s.push_str(&format!(", mean box IoU vs GT {v:.3}"));
            }
            s.push('\n');
        }
    }
    s
}

/// Write metrics.md, metrics.json and per-method pairs.jsonl under `out`.
/// Every file is written atomically ([`write_atomic`]); match files are named by the unique pair
/// key ([`crate::fsutil::pair_key`]).
pub fn write_report(out: &Path, r: &EvalReport, args: &EvalArgs) -> Result<()> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let md = markdown(r);
    write_atomic(&out.join("metrics.md"), md.as_bytes())?;
    let js = serde_json::to_string_pretty(r).map_err(|e| Error::Other(e.to_string()))?;
    write_atomic(&out.join("metrics.json"), js.as_bytes())?;
    for m in &r.methods {
        let dir = out.join(m.name.replace(['/', '@', '+'], "_"));
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        let mut lines = String::new();
        for rec in &m.pairs {
            lines.push_str(&serde_json::to_string(rec).map_err(|e| Error::Other(e.to_string()))?);
            lines.push('\n');
        }
        write_atomic(&dir.join("pairs.jsonl"), lines.as_bytes())?;
        if args.save_matches {
            for rec in &m.pairs {
                let Some(mm) = &rec.matches else { continue };
                let key = crate::fsutil::pair_key(&rec.eval.name0, &rec.eval.name1);
                let js = serde_json::to_string(mm).map_err(|e| Error::Other(e.to_string()))?;
                write_atomic(&dir.join(format!("{key}.json")), js.as_bytes())?;
            }
        }
    }
    Ok(())
}

/// `samatcher eval` entry point.
pub fn run(args: &EvalArgs) -> Result<()> {
    let out = args.out.prepare()?;
    let matcher = args.matcher.build()?;
    let src = args.region_source()?;
    if src.is_none() && !args.no_guide {
        log::warn!("no region source (--masks / --gt-covis / --model): running the baseline only");
    }
    if args.no_baseline && (src.is_none() || args.no_guide) {
        return Err(Error::Config(
            "nothing to run: --no-baseline without a guided run".into(),
        ));
    }
    let r = run_with(args, src.as_deref(), matcher.as_ref())?;
    write_report(out, &r, args)?;
    println!("{}", markdown(&r));
    report_failures(out, &r)
}

/// Failed pairs (any method) go to `OUT/eval-failures.txt`, one line each, and make the run an
/// error (non-zero exit); a run without failures removes a stale list.
pub fn report_failures(out: &Path, r: &EvalReport) -> Result<()> {
    let mut seen = std::collections::BTreeSet::new();
    let mut lines = Vec::new();
    for m in &r.methods {
        for rec in &m.pairs {
            if let Some(e) = &rec.error {
                if seen.insert((rec.eval.name0.clone(), rec.eval.name1.clone(), e.clone())) {
                    lines.push(format!(
                        "{} {} [{}]: {e}",
                        rec.eval.name0, rec.eval.name1, m.name
                    ));
                }
            }
        }
    }
    let log = out.join("eval-failures.txt");
    if lines.is_empty() {
        let _ = std::fs::remove_file(&log);
        return Ok(());
    }
    write_atomic(&log, (lines.join("\n") + "\n").as_bytes())?;
    Err(Error::Other(format!(
        "{} pair evaluation(s) failed (listed in {}); the metrics count them as failed poses",
        lines.len(),
        log.display()
    )))
}
