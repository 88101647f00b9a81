//! Model outputs → the co-visible region at original resolution (MODEL.md §10, MATCHING.md a.1
//! steps 3–7). The mask upsampling runs on the backend (`Backend::upsample_mask`: bilinear to
//! the padded input, crop the content, bilinear to the original size, sigmoid); box mapping,
//! refinement and the degenerate test are the guided pipeline's own functions in
//! [`crate::guide::region`].

use crate::backend::{Backend, MaskPost, MaskUpsample, TensorLike};
use crate::error::{Error, Result};
use crate::guide::image::Grid;
use crate::guide::region::{
    box_from_mask, model_box_to_original, refine_region, BoxF, InputMeta, PairRegion,
    RegionDecision, RegionOpts,
};
use crate::model::Output;
use serde::Serialize;

/// Scores of one view.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Scores {
    /// Predicted IoU (sigmoid) of the four SAM mask tokens.
    pub iou_pred: [f32; 4],
    /// SAM token the mask selection used (0..3).
    pub mask_token: u32,
    /// `iou_pred[mask_token]`.
    pub iou_selected: f32,
    /// Stability score of SAM token 0 (`#{m₀ > 0.05} / #{m₀ > −0.05}`).
    pub stability: f32,
    /// Object-score logit (`None` without the head in the weight file).
    pub object_score: Option<f32>,
}

/// One view of a processed pair.
#[derive(Clone, Debug)]
pub struct ViewResult {
    pub meta: InputMeta,
    /// Soft mask P = sigmoid(upsampled logits), original resolution.
    pub soft: Grid,
    /// Mask logits at model resolution (S/4 × S/4, covering the padded canvas).
    pub logits: Grid,
    /// Model box in model-input pixels, as the network returns it.
    pub box_input: [f32; 4],
    /// Model box in original pixels (clamped, scaled, clamped: a.1 step 4).
    pub model_box: BoxF,
    /// Tight box of {P > 0.3} (inclusive integer indices), if any pixel passes.
    pub mask_box: Option<[i64; 4]>,
    /// `model_box ∩ mask_box` (the model box when that is empty or there is no mask box).
    pub refined_box: BoxF,
    pub scores: Scores,
}

/// Both views plus the pair-level decision of a.1 step 7.
#[derive(Clone, Debug)]
pub struct PairPost {
    pub views: [ViewResult; 2],
    /// The degenerate-region test fired (the guided pipeline would fall back to full images).
    pub degenerate: bool,
    pub degenerate_reason: Option<String>,
}

fn scalar<B: Backend>(be: &B, t: &B::Tensor) -> Result<Vec<f32>> {
    be.download(t)
}

/// Post-process the outputs of one pair (batch size 1), on the backend the model ran on (a mask
/// larger than one GPU binding is upsampled there in bands).
pub fn postprocess<B: Backend>(
    be: &B,
    out: &Output<B>,
    metas: &[InputMeta; 2],
    opts: &RegionOpts,
) -> Result<PairPost> {
    let ms = out.masks.shape().to_vec();
    if ms.len() != 4 || ms[0] != 1 || ms[1] != 2 {
        return Err(Error::Input(format!(
            "post-processing expects masks (1, 2, h, w), got {ms:?}"
        )));
    }
    let (h, w) = (ms[2], ms[3]);
    let logits_all = be.download(&out.masks)?;
    let boxes = [scalar(be, &out.boxes0)?, scalar(be, &out.boxes1)?];
    let iou = scalar(be, &out.iou)?;
    let stab = scalar(be, &out.stability)?;
    let idx = scalar(be, &out.mask_index)?;
    let obj = match &out.obj_score {
        Some(t) => Some(scalar(be, t)?),
        None => None,
    };
    let mut soft = Vec::with_capacity(2);
    for (v, m) in metas.iter().enumerate() {
        let (cw, ch) = m.content_crop();
        let up_spec =
            MaskUpsample::new(m.canvas, (ch, cw), (m.orig_h, m.orig_w), MaskPost::Sigmoid);
        let plane = be.reshape(&be.narrow(&out.masks, 1, v, 1)?, &[1, h, w])?;
        let g = be.download(&be.upsample_mask(&plane, &up_spec)?)?;
        soft.push(Grid::from_vec(m.orig_w, m.orig_h, g)?);
    }
    let soft: [Grid; 2] = soft
        .try_into()
        .map_err(|_| Error::Other("two views".into()))?;
    let mut model_boxes = [BoxF::new(0.0, 0.0, 0.0, 0.0); 2];
    let mut box_input = [[0f32; 4]; 2];
    for v in 0..2 {
        let b: [f32; 4] = boxes[v]
            .as_slice()
            .try_into()
            .map_err(|_| Error::Input(format!("view {v}: box has {} values", boxes[v].len())))?;
        box_input[v] = b;
        model_boxes[v] = model_box_to_original(b, &metas[v])
            .map_err(|e| Error::Input(format!("view {v}: {e}")))?;
    }
    let region = PairRegion {
        soft,
        boxes: model_boxes,
    };
    let refined = refine_region(&region, opts, "")?;
    let PairRegion { soft, .. } = region;
    let [s0, s1] = soft;
    let mut views = Vec::with_capacity(2);
    for (v, sv) in [s0, s1].into_iter().enumerate() {
        let i4: [f32; 4] = iou
            .get(v * 4..v * 4 + 4)
            .and_then(|s| s.try_into().ok())
            .ok_or_else(|| Error::Input(format!("iou scores have {} values", iou.len())))?;
        let tok = idx.get(v).copied().unwrap_or(0.0).round().clamp(0.0, 3.0) as u32;
        views.push(ViewResult {
            meta: metas[v],
            mask_box: box_from_mask(&sv, opts.bin_thr),
            soft: sv,
            logits: Grid::from_vec(w, h, logits_all[v * h * w..(v + 1) * h * w].to_vec())?,
            box_input: box_input[v],
            model_box: model_boxes[v],
            refined_box: refined.boxes[v],
            scores: Scores {
                iou_pred: i4,
                mask_token: tok,
                iou_selected: i4[tok as usize],
                stability: stab.get(v).copied().unwrap_or(f32::NAN),
                object_score: obj.as_ref().and_then(|o| o.get(v).copied()),
            },
        });
    }
    let views: [ViewResult; 2] = views
        .try_into()
        .map_err(|_| Error::Other("two views".into()))?;
    Ok(PairPost {
        views,
        degenerate: refined.decision == RegionDecision::Degenerate,
        degenerate_reason: refined.reason,
    })
}
