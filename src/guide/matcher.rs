//! The plug-in points for matchers: [`Matcher`] (anything that matches two images),
//! [`Detector`] (keypoints + descriptors, matched by [`FeatureMatcher`] with mutual nearest
//! neighbour or Lowe's ratio test) and [`PrecomputedMatches`] (keypoints + matches made elsewhere,
//! e.g. SuperPoint + LightGlue, given by the caller or read from a file by [`MatchesDir`]).
//! `cli::matcher_args::MatcherArgs` is the command-line face of all of them (`eval` and `match`).
//!
//! # Match-file format (`--matcher file --matches DIR`)
//!
//! One JSON file per pair, `DIR/<stem0>-<stem1>.json` (the stems of the pair line's two names):
//!
//! ```json
//! { "kpts0": [[x, y], ...], "kpts1": [[x, y], ...], "matches": [[i0, i1], ...], "conf": [c, ...] }
//! ```
//!
//! Keypoints are in original-image pixels (x right, y down, integer = pixel centre); `matches`
//! index `kpts0` / `kpts1`; `conf` is optional (default 1). In the guided pipeline the keypoints
//! are mapped into each crop, those outside it or rejected by the keypoint prefilter are dropped
//! with their matches, and the rest goes through the same back-mapping and post-filter as the
//! built-in matcher's.

use super::crop::{CropPlan, CropPolicy};
use super::image::Image;
use crate::cpu::gemm::{gemm, Mat, Product};
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The image layout a matcher wants.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColorInput {
    /// One grey channel (the pipeline does the conversion; see `Mode`).
    Gray,
    /// R, G, B planes.
    Rgb,
}

/// Extra facts a matcher may need about its inputs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchContext {
    /// The size `(W, H)` the official pipeline normalises SuperGlue keypoints by: the full original
    /// images in Official mode (quirk), the actual inputs in Clean mode.
    pub norm_size: [(usize, usize); 2],
    /// When the inputs are crops: how each was cut from its original image (`None`: the inputs
    /// are the original images, possibly resized by the baseline's `scale`).
    pub crops: Option<[CropPlan; 2]>,
    /// Original pixels per input pixel `(sx, sy)` per view for uncropped inputs (the baseline's
    /// resize; 1 at original resolution).
    pub scale: [(f32, f32); 2],
}

impl MatchContext {
    /// Full original images as inputs.
    pub fn full(sizes: [(usize, usize); 2]) -> Self {
        MatchContext {
            norm_size: sizes,
            crops: None,
            scale: [(1.0, 1.0); 2],
        }
    }
    /// Original pixel → input pixel of view `v`.
    pub fn to_input(&self, v: usize, p: [f32; 2]) -> [f32; 2] {
        match &self.crops {
            Some(c) => c[v].to_crop(p),
            None => [p[0] / self.scale[v].0, p[1] / self.scale[v].1],
        }
    }
}

/// Matches index `n0` / `n1` keypoints; `n_conf` (if given) confidences, one per match.
fn check_matches(n0: usize, n1: usize, pairs: &[[usize; 2]], n_conf: Option<usize>) -> Result<()> {
    if let Some(n) = n_conf.filter(|&n| n != pairs.len()) {
        return Err(Error::Input(format!(
            "{} matches but {n} confidences",
            pairs.len()
        )));
    }
    if let Some(m) = pairs.iter().find(|m| m[0] >= n0 || m[1] >= n1) {
        return Err(Error::Input(format!(
            "match {m:?} indexing past the keypoints ({n0} / {n1})"
        )));
    }
    Ok(())
}

/// Per-view keypoint filter called between detection and matching: `(view, keypoints)` →
/// keep-mask. Detector-free matchers ignore it.
pub type KeypointFilter<'a> = &'a (dyn Fn(usize, &[[f32; 2]]) -> Vec<bool> + Sync);

/// Matches of one image pair, in the input images' pixel coordinates.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MatchSet {
    /// All keypoints used for matching (after any keypoint filter).
    pub kpts0: Vec<[f32; 2]>,
    pub kpts1: Vec<[f32; 2]>,
    /// `(index into kpts0, index into kpts1)`, in increasing index-0 order.
    pub pairs: Vec<[usize; 2]>,
    /// Confidence per match.
    pub conf: Vec<f32>,
}

impl MatchSet {
    pub fn len(&self) -> usize {
        self.pairs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.pairs.is_empty()
    }
    pub fn mkpts(&self) -> (Vec<[f32; 2]>, Vec<[f32; 2]>) {
        (
            self.pairs.iter().map(|p| self.kpts0[p[0]]).collect(),
            self.pairs.iter().map(|p| self.kpts1[p[1]]).collect(),
        )
    }
    /// Check indices and lengths (a user matcher may return anything).
    pub fn validate(&self) -> Result<()> {
        check_matches(
            self.kpts0.len(),
            self.kpts1.len(),
            &self.pairs,
            Some(self.conf.len()),
        )
        .map_err(|e| Error::Input(format!("matcher returned {e}")))
    }
}

/// Anything that matches two images. The guided pipeline calls it on crops and on full images.
pub trait Matcher: Send + Sync {
    /// Short name for tables and file names.
    fn name(&self) -> String;
    /// The layout of the images passed to [`Matcher::match_pair`].
    fn input(&self) -> ColorInput {
        ColorInput::Gray
    }
    /// Crop geometry the matcher needs (LoFTR: divisor 8, DISK: stretch + 16).
    fn crop_policy(&self) -> CropPolicy {
        CropPolicy::default()
    }
    /// Match two images (values nominally in [0, 1]; bicubic crops may overshoot slightly).
    /// Detector-based matchers must apply `filter` to each view's keypoints before matching.
    fn match_pair(
        &self,
        img0: &Image,
        img1: &Image,
        ctx: &MatchContext,
        filter: Option<KeypointFilter>,
    ) -> Result<MatchSet>;
    /// A matcher specialised to one pair, e.g. one holding that pair's precomputed matches;
    /// `keys` are the names its files may have, in order (`PairGt::file_keys`: the unique pair
    /// key, then `"<stem0>-<stem1>"` where no other pair shares it); `None` = use `self` for
    /// every pair.
    fn for_pair(&self, _keys: &[String]) -> Result<Option<Box<dyn Matcher>>> {
        Ok(None)
    }
}

/// Keypoints with scores and L2-normalised descriptors (`dim` floats per keypoint).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Features {
    pub kpts: Vec<[f32; 2]>,
    pub scores: Vec<f32>,
    pub desc: Vec<f32>,
    pub dim: usize,
}

impl Features {
    pub fn len(&self) -> usize {
        self.kpts.len()
    }
    pub fn is_empty(&self) -> bool {
        self.kpts.is_empty()
    }
    /// Keep the features whose flag is true (keypoints, scores and descriptors together).
    pub fn select(&self, keep: &[bool]) -> Features {
        let mut out = Features {
            dim: self.dim,
            ..Default::default()
        };
        for (i, &k) in keep.iter().enumerate().take(self.len()) {
            if k {
                out.kpts.push(self.kpts[i]);
                out.scores.push(self.scores[i]);
                out.desc
                    .extend_from_slice(&self.desc[i * self.dim..(i + 1) * self.dim]);
            }
        }
        out
    }
}

/// A keypoint detector + descriptor.
pub trait Detector: Send + Sync {
    fn name(&self) -> String;
    fn input(&self) -> ColorInput {
        ColorInput::Gray
    }
    fn detect(&self, img: &Image) -> Result<Features>;
}

/// Nearest-neighbour matcher constants (`Default`: dloc's `NN`, mutual with distance 0.7).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NnParams {
    /// Accept if the L2 distance of the unit descriptors ≤ this, i.e. 2·(1 − cos) ≤ t² (0.7 → 0.49).
    pub distance_threshold: Option<f32>,
    /// Lowe ratio: accept if best distance ≤ ratio · second-best distance (OpenCV's
    /// `knnMatch(k=2)` test; dloc's `ratio_threshold`).
    pub ratio_threshold: Option<f32>,
    pub mutual: bool,
}

impl NnParams {
    /// Lowe's ratio test, one-directional like OpenCV's `BFMatcher.knnMatch` + ratio.
    pub fn ratio(r: f32) -> Self {
        NnParams {
            distance_threshold: None,
            ratio_threshold: Some(r),
            mutual: false,
        }
    }
    /// Short description for tables (`mnn`, `mnn-d0.7`, `ratio0.8`, …).
    pub fn describe(&self) -> String {
        let mut s = match self.ratio_threshold {
            Some(r) => format!("ratio{r}"),
            None => "nn".into(),
        };
        if self.mutual {
            s = format!("m{s}");
        }
        if let Some(d) = self.distance_threshold {
            s.push_str(&format!("-d{d}"));
        }
        s
    }
}

impl Default for NnParams {
    fn default() -> Self {
        NnParams {
            distance_threshold: Some(0.7),
            ratio_threshold: None,
            mutual: true,
        }
    }
}

/// Cosine similarity matrix `d0 · d1ᵀ` (n0 × n1, row major).
fn similarity(f0: &Features, f1: &Features) -> Result<Vec<f32>> {
    let (n0, n1, k) = (f0.len(), f1.len(), f0.dim);
    let mut s = vec![0f32; n0 * n1];
    let p = Product::new((n0, n1, k), Mat::rm(&f0.desc, k), Mat::rm_t(&f1.desc, k));
    gemm(p, &mut s, n1, gemm::Parallelism::None)?;
    Ok(s)
}

/// `find_nn` for one direction: best (and second best) index per row, masked by the thresholds.
fn find_nn(
    sim: &[f32],
    rows: usize,
    cols: usize,
    transpose: bool,
    p: &NnParams,
) -> (Vec<i64>, Vec<f32>) {
    let at = |r: usize, c: usize| {
        if transpose {
            sim[c * rows + r]
        } else {
            sim[r * cols + c]
        }
    };
    let mut m = vec![-1i64; rows];
    let mut sc = vec![0f32; rows];
    if cols == 0 {
        return (m, sc);
    }
    for r in 0..rows {
        let (mut b, mut bi, mut s2) = (f32::NEG_INFINITY, 0usize, f32::NEG_INFINITY);
        for c in 0..cols {
            let v = at(r, c);
            if v > b {
                s2 = b;
                b = v;
                bi = c;
            } else if v > s2 {
                s2 = v;
            }
        }
        let d0 = 2.0 * (1.0 - b);
        let mut ok = b.is_finite();
        if let Some(rt) = p.ratio_threshold {
            let d1 = 2.0 * (1.0 - s2);
            ok &= cols >= 2 && d0 <= rt * rt * d1;
        }
        if let Some(dt) = p.distance_threshold {
            ok &= d0 <= dt * dt;
        }
        if ok {
            m[r] = bi as i64;
            sc[r] = (b + 1.0) / 2.0;
        }
    }
    (m, sc)
}

/// dloc `NearestNeighbor`: returns `(matches0, scores0)` like the model (−1 = unmatched).
pub fn nn_match(f0: &Features, f1: &Features, p: &NnParams) -> Result<(Vec<i64>, Vec<f32>)> {
    if !f0.is_empty() && !f1.is_empty() && f0.dim != f1.dim {
        return Err(Error::Input(format!(
            "descriptor sizes differ: {} vs {}",
            f0.dim, f1.dim
        )));
    }
    let (n0, n1) = (f0.len(), f1.len());
    let sim = similarity(f0, f1)?;
    let (mut m0, s0) = find_nn(&sim, n0, n1, false, p);
    if p.mutual {
        let (m1, _) = find_nn(&sim, n1, n0, true, p);
        for i in 0..n0 {
            if m0[i] > -1 && m1[m0[i] as usize] != i as i64 {
                m0[i] = -1;
            }
        }
    }
    Ok((m0, s0))
}

/// A [`Detector`] + dloc's `NN` as a [`Matcher`].
pub struct FeatureMatcher<D: Detector> {
    pub detector: D,
    pub nn: NnParams,
}

impl<D: Detector> Matcher for FeatureMatcher<D> {
    fn name(&self) -> String {
        format!("{}-{}", self.detector.name(), self.nn.describe())
    }
    fn input(&self) -> ColorInput {
        self.detector.input()
    }
    fn match_pair(
        &self,
        img0: &Image,
        img1: &Image,
        _ctx: &MatchContext,
        filter: Option<KeypointFilter>,
    ) -> Result<MatchSet> {
        let (f0, f1) = rayon::join(|| self.detector.detect(img0), || self.detector.detect(img1));
        let (mut f0, mut f1) = (f0?, f1?);
        if let Some(flt) = filter {
            let k0 = flt(0, &f0.kpts);
            let k1 = flt(1, &f1.kpts);
            f0 = f0.select(&k0);
            f1 = f1.select(&k1);
        }
        let (m0, s0) = nn_match(&f0, &f1, &self.nn)?;
        let mut out = MatchSet {
            kpts0: f0.kpts,
            kpts1: f1.kpts,
            ..Default::default()
        };
        for (i, &j) in m0.iter().enumerate() {
            if j > -1 {
                out.pairs.push([i, j as usize]);
                out.conf.push(s0[i]);
            }
        }
        Ok(out)
    }
}

/// Keypoints and matches made elsewhere (original-image pixels), as a [`Matcher`] for one pair:
/// the caller's way in for learned matchers. On crops the keypoints are mapped into each crop
/// ([`MatchContext::to_input`]); keypoints outside the input, or rejected by the pipeline's
/// keypoint filter, are dropped with their matches. The images themselves are not looked at.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PrecomputedMatches {
    pub kpts0: Vec<[f32; 2]>,
    pub kpts1: Vec<[f32; 2]>,
    pub matches: Vec<[usize; 2]>,
    #[serde(default)]
    pub conf: Vec<f32>,
    /// Name reported in tables.
    #[serde(default = "file_name")]
    pub name: String,
}

fn file_name() -> String {
    "file".into()
}

impl PrecomputedMatches {
    /// Check indices, confidences and coordinates.
    pub fn validate(&self) -> Result<()> {
        let n_conf = (!self.conf.is_empty()).then_some(self.conf.len());
        check_matches(self.kpts0.len(), self.kpts1.len(), &self.matches, n_conf)?;
        if let Some(p) = self
            .kpts0
            .iter()
            .chain(&self.kpts1)
            .find(|p| !(p[0].is_finite() && p[1].is_finite()))
        {
            return Err(Error::Input(format!("non-finite keypoint {p:?}")));
        }
        Ok(())
    }

    /// Read and validate one match file (format: module docs).
    pub fn read(path: &Path) -> Result<Self> {
        let txt = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let m: PrecomputedMatches = serde_json::from_str(&txt)
            .map_err(|e| Error::Input(format!("{}: not a match file: {e}", path.display())))?;
        m.validate()
            .map_err(|e| Error::Input(format!("{}: {e}", path.display())))?;
        Ok(m)
    }
}

impl Matcher for PrecomputedMatches {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn match_pair(
        &self,
        img0: &Image,
        img1: &Image,
        ctx: &MatchContext,
        filter: Option<KeypointFilter>,
    ) -> Result<MatchSet> {
        self.validate()?;
        let view = |v: usize, kp: &[[f32; 2]], img: &Image| {
            let (w, h) = (img.w() as f32, img.h() as f32);
            // inputs cover [-0.5, w - 0.5) in pixel-centre coordinates
            let pts: Vec<[f32; 2]> = kp.iter().map(|&p| ctx.to_input(v, p)).collect();
            let inside: Vec<bool> = pts
                .iter()
                .map(|p| p[0] >= -0.5 && p[1] >= -0.5 && p[0] < w - 0.5 && p[1] < h - 0.5)
                .collect();
            (pts, inside)
        };
        let (p0, mut in0) = view(0, &self.kpts0, img0);
        let (p1, mut in1) = view(1, &self.kpts1, img1);
        if let Some(f) = filter {
            for (v, pts, inside) in [(0, &p0, &mut in0), (1, &p1, &mut in1)] {
                let idx: Vec<usize> = (0..pts.len()).filter(|&i| inside[i]).collect();
                let sub: Vec<[f32; 2]> = idx.iter().map(|&i| pts[i]).collect();
                let keep = f(v, &sub);
                for (k, &i) in idx.iter().enumerate() {
                    inside[i] = keep.get(k).copied().unwrap_or(false);
                }
            }
        }
        // renumber the surviving keypoints
        let renumber = |pts: &[[f32; 2]], inside: &[bool]| {
            let mut map = vec![usize::MAX; pts.len()];
            let mut out = Vec::new();
            for i in 0..pts.len() {
                if inside[i] {
                    map[i] = out.len();
                    out.push(pts[i]);
                }
            }
            (out, map)
        };
        let (k0, m0) = renumber(&p0, &in0);
        let (k1, m1) = renumber(&p1, &in1);
        let mut set = MatchSet {
            kpts0: k0,
            kpts1: k1,
            ..Default::default()
        };
        let mut order: Vec<usize> = (0..self.matches.len()).collect();
        order.sort_by_key(|&i| self.matches[i][0]);
        for i in order {
            let [a, b] = self.matches[i];
            if m0[a] != usize::MAX && m1[b] != usize::MAX {
                set.pairs.push([m0[a], m1[b]]);
                set.conf.push(self.conf.get(i).copied().unwrap_or(1.0));
            }
        }
        Ok(set)
    }
}

/// Precomputed matches read per pair from `DIR/<key>.json`, the key being the unique pair key
/// (`<stem0>-<stem1>-<hash>`, as `eval --save-matches` writes them) or `<stem0>-<stem1>` where
/// no other pair of the run has the same stems (format: module docs).
pub struct MatchesDir {
    pub dir: PathBuf,
}

impl MatchesDir {
    /// The match file of the pair with file key `key`.
    pub fn path(&self, key: &str) -> PathBuf {
        self.dir.join(format!("{key}.json"))
    }
}

impl Matcher for MatchesDir {
    fn name(&self) -> String {
        format!("file:{}", self.dir.display())
    }
    fn match_pair(
        &self,
        _: &Image,
        _: &Image,
        _: &MatchContext,
        _: Option<KeypointFilter>,
    ) -> Result<MatchSet> {
        Err(Error::Config(
            "a match-file matcher needs the pair's names (Matcher::for_pair)".into(),
        ))
    }
    fn for_pair(&self, keys: &[String]) -> Result<Option<Box<dyn Matcher>>> {
        let path = keys
            .iter()
            .map(|k| self.path(k))
            .find(|p| p.exists())
            .unwrap_or_else(|| self.path(keys.first().map_or("", String::as_str)));
        let mut m = PrecomputedMatches::read(&path)?;
        m.name = self.name();
        Ok(Some(Box::new(m)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn feats(v: &[[f32; 2]]) -> Features {
        let mut f = Features {
            dim: 2,
            ..Default::default()
        };
        for (i, d) in v.iter().enumerate() {
            let n = (d[0] * d[0] + d[1] * d[1]).sqrt();
            f.kpts.push([i as f32, 0.0]);
            f.scores.push(1.0);
            f.desc.extend_from_slice(&[d[0] / n, d[1] / n]);
        }
        f
    }

    #[test]
    fn mutual_nn_with_distance_threshold() {
        let a = feats(&[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]);
        let b = feats(&[[0.0, 1.0], [1.0, 0.05], [-1.0, 0.0]]);
        let (m, s) = nn_match(&a, &b, &NnParams::default()).unwrap();
        // a0↔b1, a1↔b0 mutual; a2's best is b1 (cos .74 → d 0.52 > 0.49) → rejected
        assert_eq!(m, vec![1, 0, -1]);
        assert!((s[1] - 1.0).abs() < 1e-6);
        // without threshold a2 → b1 but b1's best is a0 → mutual check removes it
        let p = NnParams {
            distance_threshold: None,
            ..Default::default()
        };
        let (m, s) = nn_match(&a, &b, &p).unwrap();
        assert_eq!(m, vec![1, 0, -1]);
        assert!(s[2] > 0.8, "score is kept for non-mutual rows, like dloc");
        let p = NnParams {
            distance_threshold: None,
            mutual: false,
            ..Default::default()
        };
        assert_eq!(nn_match(&a, &b, &p).unwrap().0, vec![1, 0, 1]);
    }

    #[test]
    fn empty_and_mismatched() {
        let a = feats(&[[1.0, 0.0]]);
        let e = Features {
            dim: 2,
            ..Default::default()
        };
        assert_eq!(nn_match(&a, &e, &NnParams::default()).unwrap().0, vec![-1]);
        assert!(nn_match(&e, &a, &NnParams::default()).unwrap().0.is_empty());
        let c = Features {
            kpts: vec![[0.0, 0.0]],
            scores: vec![1.0],
            desc: vec![1.0, 0.0, 0.0],
            dim: 3,
        };
        assert!(nn_match(&a, &c, &NnParams::default()).is_err());
    }

    #[test]
    fn ratio_test_is_lowe_on_distances() {
        // a0: best b0 (d 0), second b1 → accepted; a1 = (1, 1): b1 and b2 nearly tie → rejected
        let a = feats(&[[1.0, 0.0], [1.0, 1.0]]);
        let b = feats(&[[1.0, 0.0], [1.0, 0.9], [0.9, 1.0]]);
        let (m, _) = nn_match(&a, &b, &NnParams::ratio(0.8)).unwrap();
        assert_eq!(m, vec![0, -1]);
        // ratio 1 accepts any strict best; one candidate only → no second neighbour → rejected
        let (m, _) = nn_match(&a, &b, &NnParams::ratio(1.0)).unwrap();
        assert_eq!(m[0], 0);
        assert!(m[1] >= 1);
        let one = feats(&[[1.0, 0.0]]);
        assert_eq!(
            nn_match(&a, &one, &NnParams::ratio(0.8)).unwrap().0,
            vec![-1, -1]
        );
        // a distance threshold on top: a1's best (cos .9986) is close enough only without it
        let p = NnParams {
            distance_threshold: Some(0.01),
            ..NnParams::ratio(1.0)
        };
        assert_eq!(nn_match(&a, &b, &p).unwrap().0, vec![0, -1]);
        // not mutual by default: two rows may pick the same column
        let c = feats(&[[1.0, 0.0], [1.0, 0.1]]);
        let d = feats(&[[1.0, 0.0], [0.0, 1.0]]);
        assert_eq!(
            nn_match(&c, &d, &NnParams::ratio(0.8)).unwrap().0,
            vec![0, 0]
        );
        let mutual = NnParams {
            mutual: true,
            ..NnParams::ratio(0.8)
        };
        assert_eq!(nn_match(&c, &d, &mutual).unwrap().0, vec![0, -1]);
        assert_eq!(mutual.describe(), "mratio0.8");
        assert_eq!(NnParams::default().describe(), "mnn-d0.7");
    }

    fn plan(x0: usize, y0: usize, w: usize, h: usize, scale: f32) -> CropPlan {
        let out = ((w as f32 * scale) as usize, (h as f32 * scale) as usize);
        CropPlan {
            src: [x0, y0, x0 + w, y0 + h],
            first: out,
            out,
            ratio: (scale, scale),
            origin: (x0 as f32, y0 as f32),
            half_pixel: true,
        }
    }

    #[test]
    fn precomputed_matches_follow_crops_and_filters() {
        let pm = PrecomputedMatches {
            kpts0: vec![[10.0, 10.0], [50.0, 50.0], [60.0, 55.0], [90.0, 90.0]],
            kpts1: vec![[12.0, 11.0], [52.0, 49.0], [61.0, 57.0], [91.0, 92.0]],
            matches: vec![[3, 3], [0, 0], [1, 1], [2, 2]],
            conf: vec![0.4, 0.1, 0.2, 0.3],
            name: "ext".into(),
        };
        let img = |w, h| Image::from_gray(super::super::image::Grid::new(w, h, 0.0));
        // full images: everything, sorted by index 0
        let full = pm
            .match_pair(
                &img(100, 100),
                &img(100, 100),
                &MatchContext::full([(100, 100); 2]),
                None,
            )
            .unwrap();
        full.validate().unwrap();
        assert_eq!(full.pairs, vec![[0, 0], [1, 1], [2, 2], [3, 3]]);
        assert_eq!(full.conf, vec![0.1, 0.2, 0.3, 0.4]);
        // crops [40, 80)² at 2x: kpts 1 and 2 inside, in crop pixels
        let crops = [plan(40, 40, 40, 40, 2.0), plan(40, 40, 40, 40, 2.0)];
        let ctx = MatchContext {
            norm_size: [(100, 100); 2],
            crops: Some(crops),
            scale: [(1.0, 1.0); 2],
        };
        let c = pm
            .match_pair(&img(80, 80), &img(80, 80), &ctx, None)
            .unwrap();
        assert_eq!(c.pairs.len(), 2);
        assert_eq!(c.conf, vec![0.2, 0.3]);
        let back = crops[0].to_original(c.kpts0[c.pairs[0][0]]);
        assert!((back[0] - 50.0).abs() < 1e-4 && (back[1] - 50.0).abs() < 1e-4);
        // the keypoint filter sees input coordinates and drops matches with its keypoints
        let seen = std::sync::Mutex::new(Vec::new());
        let f = |v: usize, k: &[[f32; 2]]| {
            seen.lock().unwrap().push((v, k.len()));
            k.iter().map(|p| v == 1 || p[0] < 40.0).collect()
        };
        let c = pm
            .match_pair(&img(80, 80), &img(80, 80), &ctx, Some(&f))
            .unwrap();
        assert_eq!(c.pairs.len(), 1);
        assert_eq!(c.conf, vec![0.2]);
        assert_eq!(*seen.lock().unwrap(), vec![(0, 2), (1, 2)]);
        // a resized baseline input (scale 2: 50×50 input for a 100×100 original)
        let half = MatchContext {
            scale: [(2.0, 2.0); 2],
            ..MatchContext::full([(50, 50); 2])
        };
        let h = pm
            .match_pair(&img(50, 50), &img(50, 50), &half, None)
            .unwrap();
        assert_eq!(h.kpts0[0], [5.0, 5.0]);
        // bad files are clear errors
        let bad = PrecomputedMatches {
            matches: vec![[0, 9]],
            conf: vec![],
            ..pm.clone()
        };
        assert!(bad
            .validate()
            .unwrap_err()
            .to_string()
            .contains("indexing past"));
        let bad = PrecomputedMatches {
            conf: vec![1.0],
            ..pm.clone()
        };
        assert!(bad.validate().is_err());
        let bad = PrecomputedMatches {
            kpts0: vec![[f32::NAN, 0.0]; 4],
            ..pm.clone()
        };
        assert!(bad.validate().is_err());
        let dir = std::env::temp_dir().join(format!("samatcher-pm-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("a-b.json"), serde_json::to_string(&pm).unwrap()).unwrap();
        std::fs::write(dir.join("a-c.json"), "{\"kpts0\": 3}").unwrap();
        let md = MatchesDir { dir: dir.clone() };
        let keys = |k: &[&str]| k.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        let m = md.for_pair(&keys(&["a-b-0123", "a-b"])).unwrap().unwrap();
        assert!(m.name().starts_with("file:"));
        let e = md.for_pair(&keys(&["a-c"])).err().unwrap();
        assert!(e.to_string().contains("not a match file"), "{e}");
        assert!(md.for_pair(&keys(&["a-zz"])).is_err());
        // Only the keys given are tried: a shared stem key is not.
        assert!(md.for_pair(&keys(&["a-b-0123"])).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn root_sift_descriptors_are_unit_and_differ() {
        use super::super::sift::{Sift, SiftParams};
        let mut g = super::super::image::Grid::new(64, 64, 0.0);
        for y in 0..64 {
            for x in 0..64 {
                let (fx, fy) = (x as f32 - 32.0, y as f32 - 32.0);
                g.set(
                    x,
                    y,
                    0.5 + 0.4 * (-(fx * fx + fy * fy) / 60.0).exp() * (fx * 0.4).sin(),
                );
            }
        }
        let img = Image::from_gray(g);
        let s = Sift::new(SiftParams::default()).detect(&img).unwrap();
        let r = Sift::new(SiftParams {
            root_sift: true,
            ..Default::default()
        })
        .detect(&img)
        .unwrap();
        assert!(!s.is_empty());
        assert_eq!(s.kpts, r.kpts);
        for (a, b) in s.desc.chunks(s.dim).zip(r.desc.chunks(r.dim)) {
            let n: f32 = b.iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-4, "unit L2 norm");
            // RootSIFT = sqrt of the L1-normalised SIFT
            let l1: f32 = a.iter().sum();
            for (x, y) in a.iter().zip(b) {
                assert!(((x / l1).sqrt() - y).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn select_keeps_rows_together() {
        let a = feats(&[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]);
        let s = a.select(&[true, false, true]);
        assert_eq!(s.kpts, vec![[0.0, 0.0], [2.0, 0.0]]);
        assert_eq!(s.desc.len(), 4);
        assert_eq!(&s.desc[2..], &a.desc[4..6]);
    }
}
