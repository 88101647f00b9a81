//! The co-visible region of a pair at original resolution: soft masks, boxes, the refinement of the
//! model box with its mask, and the degenerate-region test (MATCHING.md a.1 steps 3–7).

use super::image::{resize_bilinear_torch, Grid};
use crate::error::{Error, Result};
use glam::{DVec2, Vec2};
use serde::{Deserialize, Serialize};

/// A box `(x0, y0, x1, y1)` in original-image pixels (f32, as the official torch tensors).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoxF {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
}

impl BoxF {
    pub fn new(x0: f32, y0: f32, x1: f32, y1: f32) -> Self {
        BoxF { x0, y0, x1, y1 }
    }
    /// The box the official code uses for "whole image": `[0, 0, W, H]`.
    pub fn full(w: usize, h: usize) -> Self {
        BoxF::new(0.0, 0.0, w as f32, h as f32)
    }
    pub fn width(&self) -> f32 {
        self.x1 - self.x0
    }
    pub fn height(&self) -> f32 {
        self.y1 - self.y0
    }
    pub fn is_finite(&self) -> bool {
        [self.x0, self.y0, self.x1, self.y1]
            .iter()
            .all(|v| v.is_finite())
    }
    pub fn to_array(&self) -> [f32; 4] {
        [self.x0, self.y0, self.x1, self.y1]
    }
    /// IoU of two boxes as continuous rectangles; 0 when the union is empty.
    pub fn iou(&self, o: &BoxF) -> f64 {
        let iw = (self.x1.min(o.x1) - self.x0.max(o.x0)).max(0.0) as f64;
        let ih = (self.y1.min(o.y1) - self.y0.max(o.y0)).max(0.0) as f64;
        let inter = iw * ih;
        let a = (self.width().max(0.0) * self.height().max(0.0)) as f64;
        let b = (o.width().max(0.0) * o.height().max(0.0)) as f64;
        let uni = a + b - inter;
        if uni > 0.0 {
            inter / uni
        } else {
            0.0
        }
    }
}

/// Geometry of one co-visibility model input (MODEL.md §2): the original size, the content size
/// after the long-side resize and the stride round-up, and the square canvas side.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputMeta {
    pub orig_w: usize,
    pub orig_h: usize,
    pub content_w: usize,
    pub content_h: usize,
    pub canvas: usize,
}

impl InputMeta {
    /// `read_overlap_image` geometry: scale = long/max(W, H), w_r = max(1, round(W·scale))
    /// (half to even), rounded up to `stride`, canvas = max(content) (1024 for these strides).
    pub fn new(orig_w: usize, orig_h: usize, long_side: usize, stride: usize) -> Result<Self> {
        if orig_w == 0 || orig_h == 0 || long_side == 0 || stride == 0 {
            return Err(Error::Input(format!(
                "input meta: sizes must be positive (image {orig_w}×{orig_h}, long side {long_side}, stride {stride})"
            )));
        }
        let scale = long_side as f64 / orig_w.max(orig_h) as f64;
        let wr = ((orig_w as f64 * scale).round_ties_even() as usize).max(1);
        let hr = ((orig_h as f64 * scale).round_ties_even() as usize).max(1);
        let cw = wr.div_ceil(stride) * stride;
        let ch = hr.div_ceil(stride) * stride;
        Ok(InputMeta {
            orig_w,
            orig_h,
            content_w: cw,
            content_h: ch,
            canvas: cw.max(ch),
        })
    }
    /// `overlap_scales = (W / w_new, H / h_new)`.
    pub fn scales(&self) -> DVec2 {
        DVec2::new(self.orig_w as f64, self.orig_h as f64)
            / DVec2::new(self.content_w as f64, self.content_h as f64)
    }
}

impl InputMeta {
    /// evaluation.py's content crop `(round(W/sx), round(H/sy))` (= `(w_new, h_new)`).
    pub fn content_crop(&self) -> (usize, usize) {
        let s = self.scales();
        let cw = ((self.orig_w as f64 / s.x).round_ties_even() as usize).max(1);
        let ch = ((self.orig_h as f64 / s.y).round_ties_even() as usize).max(1);
        (cw, ch)
    }
}

/// Step 4: a model box `(x0, y0, x1, y1)` in model-input pixels → original pixels: clamp x to
/// `[0, w_new−1]`, y to `[0, h_new−1]`, scale by `(sx, sy)`, clamp to `[0, W−1] × [0, H−1]`.
pub fn model_box_to_original(b: [f32; 4], m: &InputMeta) -> Result<BoxF> {
    if b.iter().any(|x| !x.is_finite()) {
        return Err(Error::Input(format!("non-finite model box {b:?}")));
    }
    let (cw, ch) = m.content_crop();
    let s = m.scales().as_vec2();
    let last = |w: usize, h: usize| Vec2::new((w.max(1) - 1) as f32, (h.max(1) - 1) as f32);
    let (content, orig) = (last(cw, ch), last(m.orig_w, m.orig_h));
    let corner = |p: Vec2| (p.clamp(Vec2::ZERO, content) * s).clamp(Vec2::ZERO, orig);
    let (p0, p1) = (corner(Vec2::new(b[0], b[1])), corner(Vec2::new(b[2], b[3])));
    Ok(BoxF::new(p0.x, p0.y, p1.x, p1.y))
}

/// What the co-visibility model returns for a pair: mask logits at any resolution covering the
/// square canvas (256² for a 1024 input) and boxes in canvas pixels.
#[derive(Clone, Debug)]
pub struct RawCovis {
    pub logits: [Grid; 2],
    pub boxes: [[f32; 4]; 2],
}

/// The region at original resolution, before refinement: soft masks P ∈ [0, 1] (H×W) and the
/// model boxes in original pixels.
#[derive(Clone, Debug)]
pub struct PairRegion {
    pub soft: [Grid; 2],
    pub boxes: [BoxF; 2],
}

fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// Steps 3–5: logits → canvas (bilinear) → content crop → original size (bilinear) → sigmoid;
/// boxes clamped to the content, scaled by (sx, sy), clamped to the image.
pub fn raw_to_region(raw: &RawCovis, meta: &[InputMeta; 2]) -> Result<PairRegion> {
    let mut soft = Vec::with_capacity(2);
    let mut boxes = Vec::with_capacity(2);
    for v in 0..2 {
        let m = &meta[v];
        let logits = &raw.logits[v];
        if logits.is_empty() {
            return Err(Error::Input(format!("view {v}: empty mask logits")));
        }
        if m.content_w > m.canvas || m.content_h > m.canvas {
            return Err(Error::Input(format!(
                "view {v}: content larger than the canvas"
            )));
        }
        let canvas = resize_bilinear_torch(logits, m.canvas, m.canvas)?;
        let (cw, ch) = m.content_crop();
        let content = canvas.crop(0, 0, cw, ch)?;
        let up = resize_bilinear_torch(&content, m.orig_w, m.orig_h)?;
        soft.push(up.map(sigmoid));
        boxes.push(model_box_to_original(raw.boxes[v], m).map_err(|e| match e {
            Error::Input(s) => Error::Input(format!("view {v}: {s}")),
            e => e,
        })?);
    }
    let soft: [Grid; 2] = soft.try_into().expect("two views");
    let boxes: [BoxF; 2] = boxes.try_into().expect("two views");
    Ok(PairRegion { soft, boxes })
}

/// How the model box and the mask box are combined (the official pipeline hard-codes Intersect).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum BoxCombine {
    Intersect,
    Union,
}

/// Constants of steps 5–7.
#[derive(Clone, Debug)]
pub struct RegionOpts {
    /// `t_thres`: mask binarisation and box-from-mask threshold (P > 0.3).
    pub bin_thr: f32,
    pub combine: BoxCombine,
    /// Degenerate if a box side is below this (px).
    pub min_side: f32,
    /// Degenerate if the soft mask sums to less than this.
    pub min_mask_sum: f64,
    /// Degenerate if the soft mask maximum is ≤ this.
    pub min_mask_max: f32,
    /// IMC `pragueparks-val` gate: crop only if the box-scale ratio exceeds this.
    pub pragueparks_gate: f32,
}

impl Default for RegionOpts {
    fn default() -> Self {
        RegionOpts {
            bin_thr: 0.3,
            combine: BoxCombine::Intersect,
            min_side: 8.0,
            min_mask_sum: 1e-3,
            min_mask_max: 1e-4,
            pragueparks_gate: 2.0,
        }
    }
}

/// Tight box of {P > thr}: integer min/max indices, both inclusive; if max ≤ min, max = min + 1.
/// `None` if no pixel passes.
pub fn box_from_mask(soft: &Grid, thr: f32) -> Option<[i64; 4]> {
    let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    for y in 0..soft.h {
        let row = soft.row(y);
        for (x, &v) in row.iter().enumerate() {
            if v > thr {
                x0 = x0.min(x as i64);
                x1 = x1.max(x as i64);
                y0 = y0.min(y as i64);
                y1 = y1.max(y as i64);
            }
        }
    }
    if x1 < x0 {
        return None;
    }
    if x1 <= x0 {
        x1 = x0 + 1;
    }
    if y1 <= y0 {
        y1 = y0 + 1;
    }
    Some([x0, y0, x1, y1])
}

/// Step 6: combine the model box with the mask box. Intersect keeps the model box when the
/// intersection is empty; no mask box keeps the model box.
pub fn combine_boxes(model: BoxF, mask_box: Option<[i64; 4]>, mode: BoxCombine) -> BoxF {
    let Some(m) = mask_box else { return model };
    let [mx0, my0, mx1, my1] = m.map(|v| v as f32);
    match mode {
        BoxCombine::Union => BoxF::new(
            model.x0.min(mx0),
            model.y0.min(my0),
            model.x1.max(mx1),
            model.y1.max(my1),
        ),
        BoxCombine::Intersect => {
            let b = BoxF::new(
                model.x0.max(mx0),
                model.y0.max(my0),
                model.x1.min(mx1),
                model.y1.min(my1),
            );
            if b.x1 <= b.x0 || b.y1 <= b.y0 {
                model
            } else {
                b
            }
        }
    }
}

/// What the pipeline does with a refined region.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RegionDecision {
    /// Crop both views to their boxes.
    Crop,
    /// Fallback A: degenerate box or mask → full images, masks replaced by all-ones.
    Degenerate,
    /// IMC `pragueparks-val` with a box-scale ratio ≤ the gate: full images, soft masks kept.
    FullKeepMasks,
}

/// The refined region the guided pipeline consumes.
#[derive(Clone, Debug)]
pub struct RefinedRegion {
    /// Soft masks P at original resolution (unchanged by refinement).
    pub soft: [Grid; 2],
    /// Boxes after the mask combination (the crop boxes when `decision == Crop`).
    pub boxes: [BoxF; 2],
    pub decision: RegionDecision,
    /// Why the region is degenerate, if it is.
    pub reason: Option<String>,
}

fn degenerate_reason(b: &BoxF, soft: &Grid, o: &RegionOpts) -> Option<String> {
    if !b.is_finite() {
        return Some(format!("non-finite box {:?}", b.to_array()));
    }
    let (bw, bh) = (b.width(), b.height());
    if bw < o.min_side || bh < o.min_side {
        return Some(format!(
            "box {bw:.1}×{bh:.1} px has a side < {}",
            o.min_side
        ));
    }
    let s = soft.sum();
    let mx = soft.max();
    if !(s >= o.min_mask_sum) || !(mx > o.min_mask_max) {
        return Some(format!("mask sum {s:.3e} / max {mx:.3e} too small"));
    }
    None
}

/// Steps 6–7: refine each model box with its mask box, then decide crop vs full images.
/// `dataset` is the first path component of name1 (dloc's `dataset_name`).
pub fn refine_region(
    region: &PairRegion,
    opts: &RegionOpts,
    dataset: &str,
) -> Result<RefinedRegion> {
    let mut boxes = region.boxes;
    for v in 0..2 {
        let s = &region.soft[v];
        if s.is_empty() {
            return Err(Error::Input(format!("view {v}: empty soft mask")));
        }
        let mb = box_from_mask(s, opts.bin_thr);
        boxes[v] = combine_boxes(region.boxes[v], mb, opts.combine);
    }
    let mut reason = None;
    for v in 0..2 {
        if let Some(r) = degenerate_reason(&boxes[v], &region.soft[v], opts) {
            reason = Some(format!("view {v}: {r}"));
            break;
        }
    }
    // int(x1 − x0) etc.; dominated by the min-side test but kept for parity.
    let ints: Vec<i64> = boxes
        .iter()
        .flat_map(|b| [b.width() as i64, b.height() as i64])
        .collect();
    if reason.is_none() && ints.iter().copied().min().unwrap_or(0) <= 1 {
        reason = Some("integer box side ≤ 1".into());
    }
    let decision = if reason.is_some() {
        RegionDecision::Degenerate
    } else if dataset == "pragueparks-val" {
        let (bw0, bh0, bw1, bh1) = (
            ints[0] as f64,
            ints[1] as f64,
            ints[2] as f64,
            ints[3] as f64,
        );
        let e = 1e-6;
        let ratio = (bw0 / bw1.max(e))
            .max(bh0 / bh1.max(e))
            .max(bw1 / bw0.max(e))
            .max(bh1 / bh0.max(e));
        if ratio > opts.pragueparks_gate as f64 {
            RegionDecision::Crop
        } else {
            RegionDecision::FullKeepMasks
        }
    } else {
        RegionDecision::Crop
    };
    Ok(RefinedRegion {
        soft: region.soft.clone(),
        boxes,
        decision,
        reason,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask_with_rect(w: usize, h: usize, r: [usize; 4], v: f32) -> Grid {
        let mut g = Grid::new(w, h, 0.0);
        for y in r[1]..=r[3] {
            for x in r[0]..=r[2] {
                g.set(x, y, v);
            }
        }
        g
    }

    #[test]
    fn input_meta_matches_read_overlap_image() {
        let m = InputMeta::new(640, 480, 1024, 1).unwrap();
        assert_eq!((m.content_w, m.content_h, m.canvas), (1024, 768, 1024));
        let m = InputMeta::new(1000, 333, 1024, 16).unwrap();
        // h_r = round(333·1.024) = round(340.992) = 341 → 352
        assert_eq!((m.content_w, m.content_h), (1024, 352));
        assert!(InputMeta::new(0, 3, 1024, 1).is_err());
    }

    #[test]
    fn box_from_mask_inclusive_and_min_one() {
        let g = mask_with_rect(20, 10, [3, 2, 3, 2], 0.9);
        assert_eq!(box_from_mask(&g, 0.3), Some([3, 2, 4, 3]));
        let g = mask_with_rect(20, 10, [3, 2, 7, 5], 0.9);
        assert_eq!(box_from_mask(&g, 0.3), Some([3, 2, 7, 5]));
        // threshold is strict
        let g = mask_with_rect(20, 10, [3, 2, 7, 5], 0.3);
        assert_eq!(box_from_mask(&g, 0.3), None);
    }

    #[test]
    fn intersect_keeps_model_box_when_empty() {
        let model = BoxF::new(0.0, 0.0, 10.0, 10.0);
        assert_eq!(
            combine_boxes(model, Some([5, 5, 20, 20]), BoxCombine::Intersect),
            BoxF::new(5.0, 5.0, 10.0, 10.0)
        );
        assert_eq!(
            combine_boxes(model, Some([12, 0, 20, 20]), BoxCombine::Intersect),
            model
        );
        assert_eq!(combine_boxes(model, None, BoxCombine::Intersect), model);
        assert_eq!(
            combine_boxes(model, Some([5, 5, 20, 20]), BoxCombine::Union),
            BoxF::new(0.0, 0.0, 20.0, 20.0)
        );
    }

    #[test]
    fn degenerate_rules() {
        let o = RegionOpts::default();
        let good = mask_with_rect(100, 80, [10, 10, 60, 50], 0.9);
        let region = PairRegion {
            soft: [good.clone(), good.clone()],
            boxes: [BoxF::new(0.0, 0.0, 99.0, 79.0); 2],
        };
        let r = refine_region(&region, &o, "x").unwrap();
        assert_eq!(r.decision, RegionDecision::Crop);
        assert_eq!(r.boxes[0], BoxF::new(10.0, 10.0, 60.0, 50.0));
        // tiny box (7 px wide) → degenerate
        let small = mask_with_rect(100, 80, [10, 10, 17, 50], 0.9);
        let region2 = PairRegion {
            soft: [good.clone(), small],
            boxes: region.boxes,
        };
        let r = refine_region(&region2, &o, "x").unwrap();
        assert_eq!(r.decision, RegionDecision::Degenerate);
        // empty mask → model box kept, but mask max ≤ 1e-4 → degenerate
        let empty = Grid::new(100, 80, 0.0);
        let region3 = PairRegion {
            soft: [good.clone(), empty],
            boxes: region.boxes,
        };
        let r = refine_region(&region3, &o, "x").unwrap();
        assert_eq!(r.decision, RegionDecision::Degenerate);
        assert_eq!(r.boxes[1], region.boxes[1]);
        // pragueparks gate: equal boxes → ratio 1 ≤ 2 → full images, masks kept
        let r = refine_region(&region, &o, "pragueparks-val").unwrap();
        assert_eq!(r.decision, RegionDecision::FullKeepMasks);
    }

    #[test]
    fn raw_to_region_maps_boxes_and_masks() {
        // 640×480 → content 1024×768 on a 1024 canvas; logits 4×4 (+10 in the top-left quarter)
        let meta = InputMeta::new(640, 480, 1024, 1).unwrap();
        let mut lg = Grid::new(4, 4, -10.0);
        lg.set(0, 0, 10.0);
        let raw = RawCovis {
            logits: [lg.clone(), lg],
            boxes: [[-5.0, -0.5, 2000.0, 2000.0], [512.0, 384.0, 1023.0, 767.0]],
        };
        let r = raw_to_region(&raw, &[meta, meta]).unwrap();
        assert_eq!((r.soft[0].w, r.soft[0].h), (640, 480));
        assert!(r.soft[0].get(0, 0) > 0.99 && r.soft[0].get(639, 479) < 0.01);
        // negatives clamp to 0; 2000 clamps to content 1023 / 767, × 0.625 → 639.375 / 479.375,
        // clamped to W−1 / H−1
        assert_eq!(r.boxes[0], BoxF::new(0.0, 0.0, 639.0, 479.0));
        assert_eq!(r.boxes[1], BoxF::new(320.0, 240.0, 639.0, 479.0));
        let bad = RawCovis {
            logits: [Grid::new(4, 4, 0.0), Grid::new(4, 4, 0.0)],
            boxes: [[f32::NAN; 4]; 2],
        };
        assert!(raw_to_region(&bad, &[meta, meta]).is_err());
    }

    #[test]
    fn box_iou() {
        let a = BoxF::new(0.0, 0.0, 10.0, 10.0);
        let b = BoxF::new(5.0, 0.0, 15.0, 10.0);
        assert!((a.iou(&b) - 50.0 / 150.0).abs() < 1e-9);
        assert_eq!(a.iou(&BoxF::new(20.0, 20.0, 30.0, 30.0)), 0.0);
    }
}
