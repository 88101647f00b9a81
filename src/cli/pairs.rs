//! `samatcher pairs`: pair selection for SfM. Every candidate pair (an exhaustive list of the
//! images, or a pairs file from retrieval) is scored by its co-visibility and the best are
//! written as an hloc pairs file (`name0 name1` lines) with a scores TSV.
//!
//! ## The score
//! `score = sqrt(a0 · a1) · sqrt(q0 · q1)`, where `a_v` is the co-visible area fraction of view
//! `v` (the mean of its soft mask P over the image) and `q_v` the model's predicted IoU of the
//! mask it chose for that view; a pair the model calls degenerate scores 0. The geometric means
//! need *both* views to share content (a pair where one view sees a sliver of the other is a
//! poor pair to match however large the other's share) while staying smooth under the large
//! scale changes where one fraction is small but the pair still matches; the predicted IoU
//! discounts masks the model itself is unsure of. With `--gt-covis` the fractions come from
//! depth and poses (the pair line's K0, K1, T_0to1) and `q = 1`: the same ranking on ground
//! truth, to test it.
//!
//! ## Selection
//! Pairs whose score is at least `--min-score`, and of those, for each image, the `--top-k` best
//! pairs it is part of (a pair is kept if it is among the best of either image; `--top-k 0`:
//! no limit). `pairs.txt` lists them best first; `scores.tsv` every candidate, best first.

use crate::backend::Backend;
use crate::error::{Error, Result};
use crate::eval::dataset::{read_pairs, PairFormat, PairGt};
use crate::fsutil::write::write_atomic;
use crate::pipeline::cache::EmbedCache;
use crate::pipeline::engine::{CovisOpts, Engine, Model};
use crate::pipeline::pair_batch::{pair_group, BatchSizer, PairBatch};

use crate::source::GtCovis;
use std::collections::HashMap;
use std::path::PathBuf;

/// `samatcher pairs`.
#[derive(clap::Args, Debug, Clone)]
pub struct PairsArgs {
    /// Root of the image names (and, with `--gt-covis`, of the depth maps).
    #[arg(long)]
    pub images: PathBuf,
    /// Every pair of the images under `--images` (or of `--list`).
    #[arg(long, conflicts_with = "pairs")]
    pub exhaustive: bool,
    /// The candidate pairs: a pairs file (its first two names per line; with `--gt-covis` a
    /// dloc pair file with K0, K1, T_0to1).
    #[arg(long, required_unless_present = "exhaustive")]
    pub pairs: Option<PathBuf>,
    /// With `--exhaustive`: the images, one name per line (default: every image file under
    /// `--images`).
    #[arg(long, requires = "exhaustive")]
    pub list: Option<PathBuf>,
    /// Score by the co-visibility model (a safetensors model file).
    #[arg(long, required_unless_present = "gt_covis")]
    pub model: Option<PathBuf>,
    /// Model config JSON (default: the file's metadata, else the official config).
    #[arg(long, requires = "model")]
    pub config: Option<PathBuf>,
    /// Score by ground-truth co-visibility from depth + poses (needs `--pairs` with poses).
    #[arg(long, conflicts_with = "model", requires = "pairs")]
    pub gt_covis: bool,
    /// Depth units per metre for `--gt-covis` (1000 = millimetres).
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f32,
    /// Keep for each image its K best pairs (0: no limit).
    #[arg(long, default_value_t = 20)]
    pub top_k: usize,
    /// Keep only pairs scoring at least this (0..1).
    #[arg(long, default_value_t = 0.0)]
    pub min_score: f64,
    /// Output folder: `pairs.txt` (hloc format) and `scores.tsv`.
    #[command(flatten)]
    pub out: super::OutDirArgs,
    /// An on-disk embedding cache to read and fill (as `covis --cache`).
    #[arg(long, requires = "model")]
    pub cache: Option<PathBuf>,
    /// The in-memory embedding cache in bytes (default: a quarter of the memory available).
    #[arg(long, value_parser = crate::pipeline::cache::parse_bytes)]
    pub cache_bytes: Option<u64>,
    /// Pairs per pair step, `auto` or 1–16 (as `covis --pair-batch`).
    #[arg(long, default_value = "auto", value_parser = PairBatch::parse, requires = "model")]
    pub pair_batch: PairBatch,
    #[command(flatten)]
    pub run: super::RunArgs,
}

/// One scored candidate.
#[derive(Clone, Debug, PartialEq)]
pub struct Scored {
    pub name0: String,
    pub name1: String,
    pub score: f64,
    /// Co-visible area fractions.
    pub area: [f64; 2],
    /// Predicted IoUs (1 for the ground truth).
    pub iou: [f64; 2],
    /// Why the pair could not be scored (it then scores 0 and is never selected).
    pub error: Option<String>,
}

/// The score of the module docs.
pub fn score(area: [f64; 2], iou: [f64; 2], degenerate: bool) -> f64 {
    if degenerate {
        return 0.0;
    }
    let g = |x: [f64; 2]| (x[0].clamp(0.0, 1.0) * x[1].clamp(0.0, 1.0)).sqrt();
    g(area) * g(iou)
}

/// The selection of the module docs: indices into `s`, best first.
pub fn select(s: &[Scored], top_k: usize, min_score: f64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..s.len())
        .filter(|&i| s[i].error.is_none() && s[i].score >= min_score)
        .collect();
    order.sort_by(|&a, &b| s[b].score.total_cmp(&s[a].score).then(a.cmp(&b)));
    if top_k == 0 {
        return order;
    }
    let mut count: HashMap<&str, usize> = HashMap::new();
    let mut keep = vec![false; s.len()];
    for &i in &order {
        for n in [s[i].name0.as_str(), s[i].name1.as_str()] {
            let c = count.entry(n).or_default();
            if *c < top_k {
                keep[i] = true;
            }
        }
        if keep[i] {
            for n in [s[i].name0.as_str(), s[i].name1.as_str()] {
                *count.entry(n).or_default() += 1;
            }
        }
    }
    order.into_iter().filter(|&i| keep[i]).collect()
}

/// `samatcher pairs` entry point.
pub fn run(a: &PairsArgs) -> Result<()> {
    let out = a.out.prepare()?.to_path_buf();
    if !(0.0..=1.0).contains(&a.min_score) {
        return Err(Error::Input(format!(
            "--min-score {}: scores lie in 0..1",
            a.min_score
        )));
    }
    let scored = if a.gt_covis {
        let pf = a.pairs.as_ref().expect("clap: --gt-covis requires --pairs");
        let mut gt = GtCovis::new(a.images.clone());
        gt.depth_scale = a.depth_scale;
        read_pairs(pf, PairFormat::Dloc)?
            .iter()
            .map(|p| score_gt(&gt, p))
            .collect()
    } else {
        let cands = candidates(a)?;
        let model = a.model.as_ref().expect("clap: --model or --gt-covis");
        let cfg = a
            .config
            .as_ref()
            .map(crate::model::Config::from_json_file)
            .transpose()?;
        let loaded = a.run.open(model, cfg)?;
        crate::with_loaded!(&loaded, |e, m| score_model(e, m, a, &cands))?
    };
    let keep = select(&scored, a.top_k, a.min_score);
    let mut txt = String::new();
    for &i in &keep {
        txt.push_str(&format!("{} {}\n", scored[i].name0, scored[i].name1));
    }
    write_atomic(&out.join("pairs.txt"), txt.as_bytes())?;
    let mut all: Vec<usize> = (0..scored.len()).collect();
    all.sort_by(|&x, &y| scored[y].score.total_cmp(&scored[x].score).then(x.cmp(&y)));
    let mut tsv = String::from("name0\tname1\tscore\tarea0\tarea1\tiou0\tiou1\tselected\terror\n");
    for i in all {
        let s = &scored[i];
        tsv.push_str(&format!(
            "{}\t{}\t{:.6}\t{:.6}\t{:.6}\t{:.6}\t{:.6}\t{}\t{}\n",
            s.name0,
            s.name1,
            s.score,
            s.area[0],
            s.area[1],
            s.iou[0],
            s.iou[1],
            u8::from(keep.contains(&i)),
            s.error.as_deref().unwrap_or("")
        ));
    }
    write_atomic(&out.join("scores.tsv"), tsv.as_bytes())?;
    let failed = scored.iter().filter(|s| s.error.is_some()).count();
    println!(
        "pairs: {} candidates scored ({}), {} selected (top {} per image, score ≥ {}), {failed} \
         failed → {}",
        scored.len(),
        if a.gt_covis {
            "ground-truth co-visibility"
        } else {
            "co-visibility model"
        },
        keep.len(),
        a.top_k,
        a.min_score,
        out.display()
    );
    if failed > 0 {
        return Err(Error::Other(format!(
            "{failed} pair(s) could not be scored (listed in scores.tsv)"
        )));
    }
    Ok(())
}

/// The candidate pairs: every pair of the images, or a pairs file's first two names per line.
fn candidates(a: &PairsArgs) -> Result<Vec<(String, String)>> {
    if let Some(pf) = &a.pairs {
        let b = crate::pipeline::batch::read_batch(pf)?;
        if let Some((_, m)) = b.bad.first() {
            return Err(Error::Input(format!("{}: {m}", pf.display())));
        }
        return Ok(b.pairs.into_iter().map(|p| (p.name0, p.name1)).collect());
    }
    let names = super::collection::image_names(&a.images, a.list.as_deref())?;
    let mut out = Vec::new();
    for i in 0..names.len() {
        for j in i + 1..names.len() {
            out.push((names[i].clone(), names[j].clone()));
        }
    }
    Ok(out)
}

fn score_gt(gt: &GtCovis, p: &PairGt) -> Scored {
    let (name0, name1) = (p.name0.clone(), p.name1.clone());
    match gt.masks(p) {
        Ok((_, frac)) => Scored {
            score: score(frac, [1.0, 1.0], false),
            area: frac,
            iou: [1.0, 1.0],
            name0,
            name1,
            error: None,
        },
        Err(e) => Scored {
            name0,
            name1,
            score: 0.0,
            area: [0.0; 2],
            iou: [0.0; 2],
            error: Some(e.to_string()),
        },
    }
}

fn score_model<B: Backend>(
    e: &Engine<B>,
    m: &Model<B>,
    a: &PairsArgs,
    cands: &[(String, String)],
) -> Result<Vec<Scored>> {
    let o = CovisOpts::default();
    let budget = a
        .cache_bytes
        .unwrap_or_else(crate::pipeline::cache::default_cache_bytes);
    if let Some(d) = &a.cache {
        crate::fsutil::prepare_out_dir(d)?;
    }
    let mut cache = EmbedCache::new(e, m, &o, budget, a.cache.clone());
    let pb = super::progress(cands.len(), "pairs");
    let mut out: Vec<Option<Scored>> = vec![None; cands.len()];
    let order = crate::pipeline::cache::cache_order_by_name(
        cands.iter().map(|(a, b)| (a.as_str(), b.as_str())),
    );
    let mut sizer = BatchSizer::new(a.pair_batch)?;
    let mut rest = &order[..];
    while !rest.is_empty() {
        let (group, tail) = rest.split_at(sizer.next().min(rest.len()));
        rest = tail;
        let prepared = group
            .iter()
            .map(|&k| {
                let (n0, n1) = &cands[k];
                let (e0, _, _) = cache.get(e, m, &o, &a.images.join(n0))?;
                let (e1, _, _) = cache.get(e, m, &o, &a.images.join(n1))?;
                Ok((e0, e1))
            })
            .collect();
        let results = pair_group(e, m, &o, &mut sizer, prepared, |(e0, e1)| (&**e0, &**e1));
        for (&k, r) in group.iter().zip(results) {
            let (n0, n1) = &cands[k];
            out[k] = Some(match r {
                Ok((_, c)) => {
                    let v = &c.post.views;
                    let frac = |i: usize| {
                        let g = &v[i].soft;
                        g.sum() / (g.w * g.h).max(1) as f64
                    };
                    let area = [frac(0), frac(1)];
                    let iou = [
                        v[0].scores.iou_selected as f64,
                        v[1].scores.iou_selected as f64,
                    ];
                    Scored {
                        name0: n0.clone(),
                        name1: n1.clone(),
                        score: score(area, iou, c.post.degenerate),
                        area,
                        iou,
                        error: None,
                    }
                }
                Err(err) => {
                    pb.suspend(|| eprintln!("FAILED {n0} {n1}: {err}"));
                    Scored {
                        name0: n0.clone(),
                        name1: n1.clone(),
                        score: 0.0,
                        area: [0.0; 2],
                        iou: [0.0; 2],
                        error: Some(err.to_string()),
                    }
                }
            });
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    Ok(out
        .into_iter()
        .map(|s| s.expect("every candidate"))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sc(a: &str, b: &str, score: f64) -> Scored {
        Scored {
            name0: a.into(),
            name1: b.into(),
            score,
            area: [score; 2],
            iou: [1.0; 2],
            error: None,
        }
    }

    #[test]
    fn the_score_needs_both_views() {
        assert_eq!(score([1.0, 1.0], [1.0, 1.0], false), 1.0);
        assert_eq!(score([0.0, 1.0], [1.0, 1.0], false), 0.0);
        assert_eq!(score([0.9, 0.9], [1.0, 1.0], true), 0.0);
        assert!((score([0.25, 1.0], [0.81, 1.0], false) - 0.5 * 0.9).abs() < 1e-12);
        assert!(score([0.5, 0.5], [0.9, 0.9], false) > score([0.5, 0.5], [0.5, 0.5], false));
    }

    #[test]
    fn selection_keeps_each_images_best() {
        let s = vec![
            sc("a", "b", 0.9),
            sc("a", "c", 0.8),
            sc("a", "d", 0.7),
            sc("c", "d", 0.1),
            sc("b", "d", 0.05),
        ];
        // top 1: a-b (best of a and b), c's best a-c, d's best a-d.
        assert_eq!(select(&s, 1, 0.0), [0, 1, 2]);
        assert_eq!(select(&s, 0, 0.5), [0, 1, 2]);
        assert_eq!(select(&s, 0, 0.0), [0, 1, 2, 3, 4]);
        let mut f = s.clone();
        f[0].error = Some("x".into());
        assert_eq!(select(&f, 0, 0.0), [1, 2, 3, 4]);
    }
}
