//! The guided pipeline (MATCHING.md a.1 steps 6–12) and the baseline path (a.3).

use super::crop::{plan_crops, CropPlan};
use super::filter::{filter_matches, prefilter_keypoints, GridMask, PostFilter, Prefilter};
use super::image::{resize_cv, CvInterp, Grid, Image};
use super::matcher::{ColorInput, MatchContext, MatchSet, Matcher};
use super::region::{refine_region, BoxF, PairRegion, RefinedRegion, RegionDecision, RegionOpts};
use super::Mode;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// Matches of a pair in original-image pixels.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PairMatches {
    pub mkpts0: Vec<[f32; 2]>,
    pub mkpts1: Vec<[f32; 2]>,
    pub conf: Vec<f32>,
    /// Keypoints the matcher used in each view (after the prefilter).
    pub n_kpts0: usize,
    pub n_kpts1: usize,
}

impl PairMatches {
    pub fn len(&self) -> usize {
        self.mkpts0.len()
    }
    pub fn is_empty(&self) -> bool {
        self.mkpts0.is_empty()
    }
    fn from_set(
        m: &MatchSet,
        map0: impl Fn([f32; 2]) -> [f32; 2],
        map1: impl Fn([f32; 2]) -> [f32; 2],
    ) -> Self {
        let (a, b) = m.mkpts();
        PairMatches {
            mkpts0: a.into_iter().map(map0).collect(),
            mkpts1: b.into_iter().map(map1).collect(),
            conf: m.conf.clone(),
            n_kpts0: m.kpts0.len(),
            n_kpts1: m.kpts1.len(),
        }
    }
    fn select(&self, keep: &[bool]) -> PairMatches {
        let pick = |v: &[[f32; 2]]| {
            v.iter()
                .zip(keep)
                .filter(|(_, &k)| k)
                .map(|(p, _)| *p)
                .collect()
        };
        PairMatches {
            mkpts0: pick(&self.mkpts0),
            mkpts1: pick(&self.mkpts1),
            conf: self
                .conf
                .iter()
                .zip(keep)
                .filter(|(_, &k)| k)
                .map(|(c, _)| *c)
                .collect(),
            n_kpts0: self.n_kpts0,
            n_kpts1: self.n_kpts1,
        }
    }
}

/// Which branch produced the matches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Branch {
    /// Crops + prefilter, soft masks in the post-filter.
    Crop,
    /// Fallback A: degenerate region → full images, all-ones masks.
    FallbackDegenerate,
    /// Fallback B: the crop path gave < `min_matches` → full images, all-ones masks.
    FallbackFewMatches,
    /// IMC `pragueparks-val` gate: full images, soft masks kept.
    FullKeepMasks,
}

/// Options of [`guided_match`]; `Default` is the official MegaDepth command.
#[derive(Clone, Debug)]
pub struct GuidedOpts {
    pub mode: Mode,
    pub region: RegionOpts,
    /// Fallback B threshold (30), counted before the post-filter.
    pub min_matches: usize,
    /// Per view: official (0.3, r 3) and (0.10, r 1).
    pub prefilter: [Prefilter; 2],
    /// The min-3 rule.
    pub prefilter_min_keep: usize,
    /// `--mask_filter` (on in the official script).
    pub post: Option<PostFilter>,
}

impl Default for GuidedOpts {
    fn default() -> Self {
        GuidedOpts {
            mode: Mode::Official,
            region: RegionOpts::default(),
            min_matches: 30,
            prefilter: [Prefilter::VIEW0, Prefilter::VIEW1],
            prefilter_min_keep: 3,
            post: Some(PostFilter::default()),
        }
    }
}

/// Result of [`guided_match`].
#[derive(Clone, Debug)]
pub struct GuidedResult {
    pub matches: PairMatches,
    pub branch: Branch,
    /// The refined boxes (crop boxes when `branch == Crop`).
    pub boxes: [BoxF; 2],
    pub plans: Option<[CropPlan; 2]>,
    /// Matches before the post-filter.
    pub n_before_post: usize,
    /// Matches the crop path gave when fallback B replaced it.
    pub crop_matches: Option<usize>,
    /// Why the region was degenerate.
    pub reason: Option<String>,
    pub refined: RefinedRegion,
    /// Whether the post-filter used the soft masks (false: all-ones, a no-op except outside points).
    pub masks_active: bool,
}

/// Convert an RGB image into what the matcher wants (the grey weights follow `mode`).
pub fn prepare_input(img: &Image, kind: ColorInput, mode: Mode) -> Result<Image> {
    match (kind, img.channels.len()) {
        (ColorInput::Gray, 1) => Ok(img.clone()),
        (ColorInput::Gray, 3) => Ok(Image::from_gray(img.to_gray(mode.gray_weights()))),
        (ColorInput::Rgb, 3) => Ok(img.clone()),
        (k, n) => Err(Error::Input(format!(
            "matcher wants {k:?} but the image has {n} channels"
        ))),
    }
}

/// The prefilter's crop masks: B = (P > thr) cropped and resized like the images, bicubic in
/// Official mode (overshoots and rings on {0, 1}), bilinear in Clean mode.
pub fn crop_masks(
    soft: &[Grid; 2],
    plans: &[CropPlan; 2],
    thr: f32,
    mode: Mode,
) -> Result<[Grid; 2]> {
    let interp = match mode {
        Mode::Official => CvInterp::Cubic,
        Mode::Clean => CvInterp::Linear,
    };
    let bin = |g: &Grid| g.map(|v| if v > thr { 1.0 } else { 0.0 });
    Ok([
        plans[0].apply(&bin(&soft[0]), interp)?,
        plans[1].apply(&bin(&soft[1]), interp)?,
    ])
}

fn full_image_match(in0: &Image, in1: &Image, m: &dyn Matcher) -> Result<PairMatches> {
    let ctx = MatchContext::full([(in0.w(), in0.h()), (in1.w(), in1.h())]);
    let set = m.match_pair(in0, in1, &ctx, None)?;
    set.validate()?;
    Ok(PairMatches::from_set(&set, |p| p, |p| p))
}

/// Run the guided pipeline on one pair. `dataset` is the first path component of name1 (only
/// `pragueparks-val` changes anything).
pub fn guided_match(
    img0: &Image,
    img1: &Image,
    region: &PairRegion,
    dataset: &str,
    matcher: &dyn Matcher,
    opts: &GuidedOpts,
) -> Result<GuidedResult> {
    let sizes = [(img0.w(), img0.h()), (img1.w(), img1.h())];
    for v in 0..2 {
        let s = &region.soft[v];
        if (s.w, s.h) != sizes[v] {
            return Err(Error::Input(format!(
                "view {v}: mask is {}×{} but the image is {}×{}",
                s.w, s.h, sizes[v].0, sizes[v].1
            )));
        }
    }
    let refined = refine_region(region, &opts.region, dataset)?;
    let mode = opts.mode;
    let in0 = prepare_input(img0, matcher.input(), mode)?;
    let in1 = prepare_input(img1, matcher.input(), mode)?;

    let mut plans = None;
    let mut masks_active = true;
    let (mut matches, mut branch) = match refined.decision {
        RegionDecision::Crop => {
            let p = plan_crops(&refined.boxes, sizes, matcher.crop_policy(), mode)?;
            let c0 = p[0].apply_image(&in0, CvInterp::Cubic)?;
            let c1 = p[1].apply_image(&in1, CvInterp::Cubic)?;
            let cms = crop_masks(&refined.soft, &p, opts.region.bin_thr, mode)?;
            let pre = opts.prefilter;
            let min_keep = opts.prefilter_min_keep;
            let filter = move |v: usize, k: &[[f32; 2]]| {
                prefilter_keypoints(k, &cms[v.min(1)], pre[v.min(1)], min_keep)
            };
            let ctx = MatchContext {
                norm_size: match mode {
                    Mode::Official => sizes,
                    Mode::Clean => [p[0].out, p[1].out],
                },
                crops: Some(p),
                scale: [(1.0, 1.0); 2],
            };
            let set = matcher.match_pair(&c0, &c1, &ctx, Some(&filter))?;
            set.validate()?;
            let (p0, p1) = (p[0], p[1]);
            let m = PairMatches::from_set(&set, |q| p0.to_original(q), |q| p1.to_original(q));
            plans = Some(p);
            (m, Branch::Crop)
        }
        RegionDecision::Degenerate => {
            masks_active = false;
            (
                full_image_match(&in0, &in1, matcher)?,
                Branch::FallbackDegenerate,
            )
        }
        RegionDecision::FullKeepMasks => (
            full_image_match(&in0, &in1, matcher)?,
            Branch::FullKeepMasks,
        ),
    };
    let mut crop_matches = None;
    if matches.len() < opts.min_matches && branch != Branch::FallbackDegenerate {
        crop_matches = Some(matches.len());
        if branch == Branch::Crop {
            matches = full_image_match(&in0, &in1, matcher)?;
        }
        // (FullKeepMasks already matched the full images: same inputs, same result.)
        branch = Branch::FallbackFewMatches;
        masks_active = false;
    }
    let n_before_post = matches.len();
    if let Some(pf) = &opts.post {
        let (g0, g1) = if masks_active {
            (
                GridMask::new(&refined.soft[0], pf.thr, pf.cell),
                GridMask::new(&refined.soft[1], pf.thr, pf.cell),
            )
        } else {
            (
                GridMask::ones(sizes[0].0, sizes[0].1, pf.cell),
                GridMask::ones(sizes[1].0, sizes[1].1, pf.cell),
            )
        };
        let keep = filter_matches(&matches.mkpts0, &matches.mkpts1, &g0, &g1, pf);
        matches = matches.select(&keep);
    }
    let boxes = if branch == Branch::Crop {
        refined.boxes
    } else {
        [
            BoxF::full(sizes[0].0, sizes[0].1),
            BoxF::full(sizes[1].0, sizes[1].1),
        ]
    };
    Ok(GuidedResult {
        matches,
        branch,
        boxes,
        plans,
        n_before_post,
        crop_matches,
        reason: refined.reason.clone(),
        refined,
        masks_active,
    })
}

/// The baseline path (no overlap model): `read_image(resize, pad_square=True)`.
#[derive(Clone, Debug)]
pub struct BaselineOpts {
    pub mode: Mode,
    /// Long side to resize to (the official script uses 1024); `None` = original resolution.
    pub resize: Option<usize>,
    /// Zero-pad bottom/right to a square (official with a resize).
    pub pad_square: bool,
}

impl Default for BaselineOpts {
    fn default() -> Self {
        BaselineOpts {
            mode: Mode::Official,
            resize: Some(1024),
            pad_square: true,
        }
    }
}

/// Resize (cv INTER_LINEAR) to the long side aligned to `stride`, then pad; returns the image
/// and the scales (W / w_new, H / h_new).
pub fn baseline_input(
    img: &Image,
    long: Option<usize>,
    stride: usize,
    pad: bool,
) -> Result<(Image, (f32, f32))> {
    let (w, h) = (img.w(), img.h());
    let Some(long) = long else {
        return Ok((img.clone(), (1.0, 1.0)));
    };
    let meta = super::region::InputMeta::new(w, h, long, stride.max(1))?;
    let (nw, nh) = (meta.content_w, meta.content_h);
    let side = nw.max(nh);
    let out = img.map_channels(|g| {
        let r = resize_cv(g, nw, nh, CvInterp::Linear)?;
        if !pad || (nw == side && nh == side) {
            return Ok(r);
        }
        let mut p = Grid::new(side, side, 0.0);
        for y in 0..nh {
            p.data[y * side..y * side + nw].copy_from_slice(r.row(y));
        }
        Ok(p)
    })?;
    Ok((
        out,
        ((w as f64 / nw as f64) as f32, (h as f64 / nh as f64) as f32),
    ))
}

/// Match a pair without guidance; keypoints are scaled back to original pixels.
pub fn baseline_match(
    img0: &Image,
    img1: &Image,
    matcher: &dyn Matcher,
    opts: &BaselineOpts,
) -> Result<PairMatches> {
    let stride = matcher.crop_policy().size_divisor.max(1);
    let in0 = prepare_input(img0, matcher.input(), opts.mode)?;
    let in1 = prepare_input(img1, matcher.input(), opts.mode)?;
    let (r0, s0) = baseline_input(&in0, opts.resize, stride, opts.pad_square)?;
    let (r1, s1) = baseline_input(&in1, opts.resize, stride, opts.pad_square)?;
    let ctx = MatchContext {
        norm_size: [(r0.w(), r0.h()), (r1.w(), r1.h())],
        crops: None,
        scale: [s0, s1],
    };
    let set = matcher.match_pair(&r0, &r1, &ctx, None)?;
    set.validate()?;
    Ok(PairMatches::from_set(
        &set,
        |p| [p[0] * s0.0, p[1] * s0.1],
        |p| [p[0] * s1.0, p[1] * s1.1],
    ))
}

#[cfg(test)]
mod tests {
    use super::super::matcher::KeypointFilter;
    use super::*;
    use std::sync::Mutex;

    /// A fake matcher over a fixed set of "world" points: each view detects the points that fall
    /// in its input, matches by identity. It records what it was given.
    struct Oracle {
        /// (x0, y0, x1, y1) in original pixels of view 0 / 1
        pts: Vec<[f32; 4]>,
        /// crop plans to map original → input coordinates (None = full image)
        plans: Mutex<Option<[CropPlan; 2]>>,
        calls: Mutex<Vec<((usize, usize), (usize, usize), bool)>>,
        ctxs: Mutex<Vec<MatchContext>>,
    }

    impl Matcher for Oracle {
        fn name(&self) -> String {
            "oracle".into()
        }
        fn match_pair(
            &self,
            a: &Image,
            b: &Image,
            c: &MatchContext,
            f: Option<KeypointFilter>,
        ) -> Result<MatchSet> {
            self.ctxs.lock().unwrap().push(*c);
            self.calls
                .lock()
                .unwrap()
                .push(((a.w(), a.h()), (b.w(), b.h()), f.is_some()));
            let plans = if f.is_some() {
                *self.plans.lock().unwrap()
            } else {
                None
            };
            let mut k0 = Vec::new();
            let mut k1 = Vec::new();
            for p in &self.pts {
                let (q0, q1) = match &plans {
                    Some(pl) => (pl[0].to_crop([p[0], p[1]]), pl[1].to_crop([p[2], p[3]])),
                    None => ([p[0], p[1]], [p[2], p[3]]),
                };
                let inside = |q: [f32; 2], im: &Image| {
                    q[0] >= 0.0 && q[1] >= 0.0 && q[0] < im.w() as f32 && q[1] < im.h() as f32
                };
                if inside(q0, a) && inside(q1, b) {
                    k0.push(q0);
                    k1.push(q1);
                }
            }
            let (keep0, keep1) = match f {
                Some(f) => (f(0, &k0), f(1, &k1)),
                None => (vec![true; k0.len()], vec![true; k1.len()]),
            };
            let mut out = MatchSet::default();
            for i in 0..k0.len() {
                if keep0[i] && keep1[i] {
                    out.pairs.push([out.kpts0.len(), out.kpts1.len()]);
                    out.kpts0.push(k0[i]);
                    out.kpts1.push(k1[i]);
                    out.conf.push(0.9);
                }
            }
            Ok(out)
        }
    }

    fn rgb(w: usize, h: usize) -> Image {
        let g = Grid::from_vec(w, h, (0..w * h).map(|i| (i % 7) as f32 / 7.0).collect()).unwrap();
        Image {
            channels: vec![g.clone(), g.clone(), g],
        }
    }

    fn rect_mask(w: usize, h: usize, r: [usize; 4]) -> Grid {
        let mut g = Grid::new(w, h, 0.0);
        for y in r[1]..r[3] {
            for x in r[0]..r[2] {
                g.set(x, y, 0.9);
            }
        }
        g
    }

    fn setup(n_in: usize, n_out: usize) -> (Oracle, PairRegion) {
        // co-visible: [100, 300) × [100, 300) in both views; points inside and outside
        let mut pts = Vec::new();
        for i in 0..n_in {
            let t = 110.0 + (i as f32 * 37.0) % 180.0;
            let s = 110.0 + (i as f32 * 53.0) % 180.0;
            pts.push([t, s, t + 1.0, s - 1.0]);
        }
        for i in 0..n_out {
            let t = 10.0 + (i as f32 * 29.0) % 60.0;
            pts.push([t, 350.0, t, 350.0]);
        }
        let m = rect_mask(400, 400, [100, 100, 300, 300]);
        let region = PairRegion {
            soft: [m.clone(), m],
            boxes: [BoxF::new(90.0, 90.0, 310.0, 310.0); 2],
        };
        (
            Oracle {
                pts,
                plans: Mutex::new(None),
                calls: Mutex::new(Vec::new()),
                ctxs: Mutex::new(Vec::new()),
            },
            region,
        )
    }

    #[test]
    fn crop_branch_maps_back_and_post_filters() {
        let (orc, region) = setup(60, 10);
        let refined = refine_region(&region, &RegionOpts::default(), "x").unwrap();
        let plans = plan_crops(
            &refined.boxes,
            [(400, 400); 2],
            Default::default(),
            Mode::Clean,
        )
        .unwrap();
        *orc.plans.lock().unwrap() = Some(plans);
        let img = rgb(400, 400);
        let opts = GuidedOpts {
            mode: Mode::Clean,
            ..Default::default()
        };
        let r = guided_match(&img, &img, &region, "x", &orc, &opts).unwrap();
        assert_eq!(r.branch, Branch::Crop);
        assert_eq!(r.boxes[0], BoxF::new(100.0, 100.0, 299.0, 299.0));
        assert_eq!(r.matches.len(), 60, "outside points are never in the crop");
        for (a, b) in r.matches.mkpts0.iter().zip(&orc.pts) {
            assert!(
                (a[0] - b[0]).abs() < 1e-3 && (a[1] - b[1]).abs() < 1e-3,
                "{a:?} vs {b:?}"
            );
        }
        let calls = orc.calls.lock().unwrap();
        assert_eq!(calls.len(), 1);
        assert_eq!(
            calls[0].0,
            (200, 200),
            "Clean keeps the 200×200 crop at native resolution"
        );
        assert!(calls[0].2, "prefilter passed to the matcher");
    }

    #[test]
    fn fallback_b_replaces_crop_with_full_images_and_disables_masks() {
        let (orc, region) = setup(10, 40);
        let refined = refine_region(&region, &RegionOpts::default(), "x").unwrap();
        let plans = plan_crops(
            &refined.boxes,
            [(400, 400); 2],
            Default::default(),
            Mode::Official,
        )
        .unwrap();
        *orc.plans.lock().unwrap() = Some(plans);
        let img = rgb(400, 400);
        let r = guided_match(&img, &img, &region, "x", &orc, &GuidedOpts::default()).unwrap();
        assert_eq!(r.branch, Branch::FallbackFewMatches);
        assert_eq!(r.crop_matches, Some(10));
        // full images: all 50 points, and the all-ones post-filter keeps the outside ones
        assert_eq!(r.matches.len(), 50);
        assert!(!r.masks_active);
        let calls = orc.calls.lock().unwrap();
        assert_eq!(calls.len(), 2);
        assert!(!calls[1].2, "no prefilter on the fallback");
    }

    #[test]
    fn fallback_a_on_degenerate_region() {
        let (orc, mut region) = setup(60, 10);
        region.soft[1] = Grid::new(400, 400, 0.0);
        let img = rgb(400, 400);
        let r = guided_match(&img, &img, &region, "x", &orc, &GuidedOpts::default()).unwrap();
        assert_eq!(r.branch, Branch::FallbackDegenerate);
        assert_eq!(r.matches.len(), 70);
        assert!(r.reason.is_some());
        assert_eq!(orc.calls.lock().unwrap().len(), 1);
    }

    #[test]
    fn post_filter_drops_matches_outside_the_grid() {
        // pragueparks gate keeps soft masks with full images: the outside points get filtered
        let (orc, region) = setup(60, 10);
        let img = rgb(400, 400);
        let r = guided_match(
            &img,
            &img,
            &region,
            "pragueparks-val",
            &orc,
            &GuidedOpts::default(),
        )
        .unwrap();
        assert_eq!(r.branch, Branch::FullKeepMasks);
        assert_eq!(r.n_before_post, 70);
        assert_eq!(r.matches.len(), 60);
        let no_post = GuidedOpts {
            post: None,
            ..Default::default()
        };
        let r = guided_match(&img, &img, &region, "pragueparks-val", &orc, &no_post).unwrap();
        assert_eq!(r.matches.len(), 70);
    }

    #[test]
    fn mask_size_mismatch_is_an_error() {
        let (orc, region) = setup(5, 0);
        let img = rgb(300, 400);
        assert!(guided_match(&img, &img, &region, "x", &orc, &GuidedOpts::default()).is_err());
    }

    #[test]
    fn baseline_resizes_pads_and_scales_back() {
        let img = rgb(640, 480);
        let (r, s) = baseline_input(&img, Some(1024), 1, true).unwrap();
        assert_eq!((r.w(), r.h()), (1024, 1024));
        assert_eq!(s, (0.625, 0.625));
        assert_eq!(r.channels[0].get(10, 1000), 0.0, "zero padding");
        let (r, _) = baseline_input(&img, None, 1, true).unwrap();
        assert_eq!((r.w(), r.h()), (640, 480));
    }

    #[test]
    fn official_gray_uses_swapped_weights() {
        let r = Grid::new(2, 2, 1.0);
        let z = Grid::new(2, 2, 0.0);
        let img = Image {
            channels: vec![r, z.clone(), z],
        };
        let off = prepare_input(&img, ColorInput::Gray, Mode::Official).unwrap();
        let cln = prepare_input(&img, ColorInput::Gray, Mode::Clean).unwrap();
        assert!((off.channels[0].data[0] - 0.114).abs() < 1e-6);
        assert!((cln.channels[0].data[0] - 0.299).abs() < 1e-6);
    }

    #[test]
    fn match_context_norm_size_official_full_clean_crop() {
        // a 200×100 co-visible strip: the crop is rescaled to 400×200, the original is 400×400
        let m = rect_mask(400, 400, [100, 100, 300, 200]);
        let region = PairRegion {
            soft: [m.clone(), m],
            boxes: [BoxF::new(0.0, 0.0, 399.0, 399.0); 2],
        };
        let img = rgb(400, 400);
        // Official crops [100, 299) × [100, 199) (end exclusive) → 199×99 → 400×198; Clean
        // crops 200×100 and keeps it at native resolution (no upscaling)
        for (mode, want, input) in [
            (Mode::Official, (400, 400), (400, 198)),
            (Mode::Clean, (200, 100), (200, 100)),
        ] {
            let (orc, _) = setup(0, 0);
            let opts = GuidedOpts {
                mode,
                ..Default::default()
            };
            guided_match(&img, &img, &region, "x", &orc, &opts).unwrap();
            let c = orc.ctxs.lock().unwrap()[0];
            assert_eq!(c.norm_size, [want, want], "{mode:?}");
            assert_eq!(
                orc.calls.lock().unwrap()[0].0,
                input,
                "{mode:?}: crop input size"
            );
        }
    }

    #[test]
    fn crop_masks_ring_in_official_not_in_clean() {
        let m = rect_mask(64, 64, [20, 20, 30, 30]);
        let soft = [m.clone(), m];
        let boxes = [BoxF::new(10.0, 10.0, 40.0, 40.0); 2];
        for mode in [Mode::Official, Mode::Clean] {
            let p = plan_crops(&boxes, [(64, 64); 2], Default::default(), mode).unwrap();
            let cm = crop_masks(&soft, &p, 0.3, mode).unwrap();
            let (lo, hi) = cm[0]
                .data
                .iter()
                .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
            match mode {
                Mode::Official => assert!(
                    hi > 1.0 && lo < 0.0,
                    "bicubic overshoot expected: [{lo}, {hi}]"
                ),
                Mode::Clean => assert!(
                    hi <= 1.0 && lo >= 0.0,
                    "bilinear stays in [0, 1]: [{lo}, {hi}]"
                ),
            }
        }
    }
}
