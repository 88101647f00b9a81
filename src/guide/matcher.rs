//! The plug-in points for matchers: [`Matcher`] (anything that matches two images) and
//! [`Detector`] (keypoints + descriptors, matched by [`FeatureMatcher`] with dloc's mutual
//! nearest neighbour `NN`).

use super::crop::CropPolicy;
use super::image::Image;
use crate::error::{Error, Result};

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
        if self.conf.len() != self.pairs.len() {
            return Err(Error::Input(format!(
                "matcher returned {} matches but {} confidences",
                self.pairs.len(),
                self.conf.len()
            )));
        }
        for p in &self.pairs {
            if p[0] >= self.kpts0.len() || p[1] >= self.kpts1.len() {
                return Err(Error::Input(format!(
                    "matcher returned an out-of-range match {p:?}"
                )));
            }
        }
        Ok(())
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

/// dloc's `NN` matcher constants.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NnParams {
    /// Accept if 2·(1 − cos) ≤ distance_threshold² (0.7 → 0.49).
    pub distance_threshold: Option<f32>,
    /// Lowe ratio on the squared distances (dloc's `ratio_threshold`, unused by the pipeline).
    pub ratio_threshold: Option<f32>,
    pub mutual: bool,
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
fn similarity(f0: &Features, f1: &Features) -> Vec<f32> {
    let (n0, n1, k) = (f0.len(), f1.len(), f0.dim);
    let mut s = vec![0f32; n0 * n1];
    if n0 == 0 || n1 == 0 || k == 0 {
        return s;
    }
    // SAFETY: the pointers and strides describe the row-major buffers `f0.desc` (n0×k),
    // `f1.desc` (n1×k, read transposed as k×n1) and `s` (n0×n1), all of which are live and sized.
    unsafe {
        gemm::gemm(
            n0,
            n1,
            k,
            s.as_mut_ptr(),
            1,
            n1 as isize,
            false,
            f0.desc.as_ptr(),
            1,
            k as isize,
            f1.desc.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
    s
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
    let sim = similarity(f0, f1);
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
        format!("{}-nn", self.detector.name())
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
    fn select_keeps_rows_together() {
        let a = feats(&[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]);
        let s = a.select(&[true, false, true]);
        assert_eq!(s.kpts, vec![[0.0, 0.0], [2.0, 0.0]]);
        assert_eq!(s.desc.len(), 4);
        assert_eq!(&s.desc[2..], &a.desc[4..6]);
    }
}
