//! `samatcher match`: guided matching on one pair; writes `matches.json`, `matches.txt` and
//! `matches.png`.

use crate::error::{Error, Result};
use crate::eval::dataset::{read_pairs, PairFormat, PairGt};
use crate::eval::pose::{estimate_pose, pose_error, symmetric_epipolar, PoseOpts};
use crate::fsutil::write::write_atomic;
use crate::guide::draw::{render, MatchPlot};
use crate::guide::filter::PostFilter;
use crate::guide::image::load_rgb;
use crate::guide::pipeline::{baseline_match, guided_match, BaselineOpts, GuidedOpts, PairMatches};
use crate::guide::region::BoxF;
use crate::guide::Mode;
use crate::source::{save_region, MasksDir, RegionSource};
use serde::Serialize;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug, Clone)]
pub struct MatchArgs {
    pub img0: PathBuf,
    pub img1: PathBuf,
    /// Output folder: matches.json, matches.txt, matches.png (and region/ with --gt-covis).
    #[command(flatten)]
    pub out: super::OutDirArgs,
    #[command(flatten)]
    pub region: super::RegionArgs,
    #[command(flatten)]
    pub adapter: super::AdapterArgs,
    /// Pair file to take K0, K1 and T_0to1 from (the line whose names resolve to img0/img1).
    #[arg(long)]
    pub pairs: Option<PathBuf>,
    /// Root of the pair file's names (default: the pair file's folder).
    #[arg(long)]
    pub images: Option<PathBuf>,
    #[command(flatten)]
    pub matcher: super::matcher_args::MatcherArgs,
    #[arg(long, value_enum, default_value_t = Mode::Official)]
    pub mode: Mode,
    #[arg(long)]
    pub no_post_filter: bool,
}

#[derive(Serialize)]
struct MatchJson {
    img0: String,
    img1: String,
    matcher: String,
    mode: Mode,
    branch: Option<crate::guide::pipeline::Branch>,
    boxes: Option<[BoxF; 2]>,
    n_kpts0: usize,
    n_kpts1: usize,
    /// `[x0, y0, x1, y1, conf]` in original pixels.
    matches: Vec<[f32; 5]>,
    /// With GT: symmetric epipolar error per match, pose errors.
    #[serde(skip_serializing_if = "Option::is_none")]
    epipolar: Option<Vec<f64>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    err_t: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    err_r: Option<f64>,
}

/// The pair line of a pair file whose names resolve to `img0`, `img1`. Several lines naming the
/// pair are accepted only when they agree (same K0, K1, T_0to1); otherwise it is an error naming
/// the lines, never a silent pick.
pub fn find_pair(pairs: &Path, root: &Path, img0: &Path, img1: &Path) -> Result<PairGt> {
    use crate::fsutil::write::same_file;
    let found: Vec<PairGt> = read_pairs(pairs, PairFormat::Dloc)?
        .into_iter()
        .filter(|p| same_file(&root.join(&p.name0), img0) && same_file(&root.join(&p.name1), img1))
        .collect();
    if let Some(first) = found.first() {
        let same_gt = |p: &PairGt| p.k0 == first.k0 && p.k1 == first.k1 && p.t_0to1 == first.t_0to1;
        if let Some(other) = found.iter().find(|p| !same_gt(p)) {
            return Err(Error::Input(format!(
                "{}: pairs {} and {} both name {} and {} with different intrinsics or poses: \
                 keep one of them",
                pairs.display(),
                first.index + 1,
                other.index + 1,
                img0.display(),
                img1.display()
            )));
        }
        let mut p = first.clone();
        p.shared_stem_key = false;
        return Ok(p);
    }
    Err(Error::Input(format!(
        "no line in {} names {} and {} (relative to {})",
        pairs.display(),
        img0.display(),
        img1.display(),
        root.display()
    )))
}

/// `samatcher match` entry point.
pub fn run(a: &MatchArgs) -> Result<()> {
    let out = a.out.prepare()?;
    let matcher = a.matcher.build()?;
    let root = a
        .images
        .clone()
        .or_else(|| {
            a.pairs
                .as_ref()
                .and_then(|p| p.parent().map(Path::to_path_buf))
        })
        .unwrap_or_else(|| PathBuf::from("."));
    let gt = match &a.pairs {
        Some(p) => Some(find_pair(p, &root, &a.img0, &a.img1)?),
        None => None,
    };
    let img0 = load_rgb(&a.img0)?;
    let img1 = load_rgb(&a.img1)?;
    // a stand-in pair (identity geometry) for region sources when there is no GT line
    let pair = match &gt {
        Some(g) => g.clone(),
        None => {
            let line = format!(
                "{} {} 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
                a.img0.display(),
                a.img1.display()
            );
            crate::eval::dataset::parse_pair_line(&line, PairFormat::Dloc, 0)?
        }
    };
    let pm = matcher.for_pair(&pair.file_keys())?;
    let matcher: &dyn crate::guide::matcher::Matcher = pm.as_deref().unwrap_or(matcher.as_ref());
    if a.region.gt_covis && gt.is_none() {
        return Err(Error::Config(
            "--gt-covis needs --pairs (K and the pose come from the pair line)".into(),
        ));
    }
    let source = a.region.source(&root, &a.adapter, |m| {
        if m.join("mask0.png").exists() {
            Box::new(SinglePairDir {
                dir: m.to_path_buf(),
            })
        } else {
            Box::new(MasksDir {
                root: m.to_path_buf(),
            })
        }
    })?;
    let (m, branch, boxes, soft): (PairMatches, _, _, _) = match &source {
        Some(src) => {
            let region = src.region(&pair, &img0, &img1)?;
            let opts = GuidedOpts {
                mode: a.mode,
                post: (!a.no_post_filter).then(PostFilter::default),
                ..Default::default()
            };
            let r = guided_match(&img0, &img1, &region, &pair.dataset(), matcher, &opts)?;
            if a.region.gt_covis {
                save_region(&out.join("region"), &region)?;
            }
            log::info!(
                "branch {:?}, {} matches ({} before the post-filter)",
                r.branch,
                r.matches.len(),
                r.n_before_post
            );
            (r.matches, Some(r.branch), Some(r.boxes), Some(region.soft))
        }
        None => {
            let opts = BaselineOpts {
                mode: a.mode,
                resize: None,
                pad_square: false,
            };
            (
                baseline_match(&img0, &img1, matcher, &opts)?,
                None,
                None,
                None,
            )
        }
    };
    let (mut epi, mut et, mut er) = (None, None, None);
    let mut correct = vec![None; m.len()];
    if let Some(g) = &gt {
        let d = symmetric_epipolar(&m.mkpts0, &m.mkpts1, &g.t_0to1, &g.k0, &g.k1);
        correct = d.iter().map(|&v| Some(v < 5e-4)).collect();
        epi = Some(d);
        let po = PoseOpts {
            mode: a.mode,
            ..Default::default()
        };
        let (t, r) = match estimate_pose(&m.mkpts0, &m.mkpts1, &g.k0, &g.k1, &po) {
            Some(p) => pose_error(&g.t_0to1, &p.r, &p.t),
            None => (f64::INFINITY, f64::INFINITY),
        };
        et = Some(t);
        er = Some(r);
        println!("pose error: t {t:.2}°, R {r:.2}° ({} matches)", m.len());
    }
    let rows: Vec<[f32; 5]> = (0..m.len())
        .map(|i| {
            [
                m.mkpts0[i][0],
                m.mkpts0[i][1],
                m.mkpts1[i][0],
                m.mkpts1[i][1],
                m.conf[i],
            ]
        })
        .collect();
    let js = MatchJson {
        img0: a.img0.display().to_string(),
        img1: a.img1.display().to_string(),
        matcher: matcher.name(),
        mode: a.mode,
        branch,
        boxes,
        n_kpts0: m.n_kpts0,
        n_kpts1: m.n_kpts1,
        matches: rows.clone(),
        epipolar: epi,
        err_t: et.map(|v| if v.is_finite() { v } else { -1.0 }),
        err_r: er.map(|v| if v.is_finite() { v } else { -1.0 }),
    };
    let js = serde_json::to_string_pretty(&js).map_err(|e| Error::Other(e.to_string()))?;
    write_atomic(&out.join("matches.json"), js.as_bytes())?;
    let mut txt = String::from("# x0 y0 x1 y1 conf (original pixels)\n");
    for r in &rows {
        txt.push_str(&format!(
            "{:.3} {:.3} {:.3} {:.3} {:.5}\n",
            r[0], r[1], r[2], r[3], r[4]
        ));
    }
    write_atomic(&out.join("matches.txt"), txt.as_bytes())?;
    let plot = MatchPlot {
        img0: &img0,
        img1: &img1,
        mkpts0: &m.mkpts0,
        mkpts1: &m.mkpts1,
        correct,
        masks: soft.as_ref().map(|s| [&s[0], &s[1]]),
        boxes,
    };
    let p = out.join("matches.png");
    let mut png = std::io::Cursor::new(Vec::new());
    render(&plot)
        .write_to(&mut png, image::ImageFormat::Png)
        .map_err(|e| Error::Image {
            path: p.display().to_string(),
            msg: e.to_string(),
        })?;
    write_atomic(&p, png.get_ref())?;
    println!("{} matches → {}", m.len(), out.display());
    Ok(())
}

/// A masks folder given directly (`--masks DIR/<pair>`), whatever its name.
struct SinglePairDir {
    dir: PathBuf,
}

impl RegionSource for SinglePairDir {
    fn name(&self) -> String {
        "masks".into()
    }
    fn region(
        &self,
        _pair: &PairGt,
        img0: &crate::guide::image::Image,
        img1: &crate::guide::image::Image,
    ) -> Result<crate::guide::region::PairRegion> {
        crate::source::read_region_dir(&self.dir, img0, img1)
    }
}
