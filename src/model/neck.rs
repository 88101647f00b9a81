//! FPN neck (`image_encoder.neck`) and the decoder's high-resolution projections (MODEL.md §4).

use super::weights::Taker;
use super::{Conv, Rec, Views};
use crate::backend::{Backend, Interp, TensorLike};
use crate::error::{Error, Result};

pub(crate) struct Neck<B: Backend> {
    /// `convs.k` is the lateral 1×1 conv of backbone level `3 − k`.
    lat: Vec<Conv<B>>,
    conv_s0: Conv<B>,
    conv_s1: Conv<B>,
}

/// The neck outputs, in the batch order of the trunk levels: an image's pair-independent
/// features (re-exported as [`crate::model::Features`]).
pub struct NeckOut<T> {
    /// `conv_s0(L0)`, `(B, d/8, S/4, S/4)`.
    pub feat_s0: T,
    /// `conv_s1(L1)`, `(B, d/4, S/8, S/8)`.
    pub feat_s1: T,
    /// `L2`, `(B, d, S/16, S/16)`: the fuser input.
    pub level2: T,
}

impl<B: Backend> Neck<B> {
    pub fn load(be: &B, tk: &Taker<'_>) -> Result<Self> {
        let lat = (0..4)
            .map(|k| Conv::load(be, tk, &format!("image_encoder.neck.convs.{k}.conv")))
            .collect::<Result<_>>()?;
        Ok(Neck {
            lat,
            conv_s0: Conv::load(be, tk, "sam_mask_decoder.conv_s0")?,
            conv_s1: Conv::load(be, tk, "sam_mask_decoder.conv_s1")?,
        })
    }

    fn conv(be: &B, c: &Conv<B>, x: &B::Tensor) -> Result<B::Tensor> {
        be.conv2d(x, &c.spec(1, 0), None)
    }

    /// `stages` = the trunk's four NCHW stage outputs of the views `views` (stacked along the
    /// batch).
    pub fn forward(
        &self,
        be: &B,
        stages: &[B::Tensor],
        views: Views,
        rec: &mut Rec<'_, '_, B::Tensor>,
    ) -> Result<NeckOut<B::Tensor>> {
        if stages.len() != 4 {
            return Err(Error::shape(
                "neck",
                format!("expected 4 trunk levels, got {}", stages.len()),
            ));
        }
        // Top-down only into level 2 (fpn_top_down_levels = [2, 3]); level 3 is dropped (scalp).
        let p3 = Self::conv(be, &self.lat[0], &stages[3])?;
        let td = be.resize(&p3, 2 * p3.shape()[2], 2 * p3.shape()[3], Interp::Nearest)?;
        // p2 = lateral(level 2) + top-down, the sum in the lateral conv's epilogue (its shape
        // rule checks that the top-down grid matches).
        let p2 = be.conv2d(&stages[2], &self.lat[1].spec(1, 0), Some(&td))?;
        let p1 = Self::conv(be, &self.lat[2], &stages[1])?;
        let p0 = Self::conv(be, &self.lat[3], &stages[0])?;
        views.put(be, rec, |v| format!("inter.neck{v}.level0"), &p0)?;
        views.put(be, rec, |v| format!("inter.neck{v}.level1"), &p1)?;
        views.put(be, rec, |v| format!("inter.neck{v}.level2"), &p2)?;
        let feat_s0 = Self::conv(be, &self.conv_s0, &p0)?;
        let feat_s1 = Self::conv(be, &self.conv_s1, &p1)?;
        views.put(be, rec, |v| format!("inter.fpn{v}.level0"), &feat_s0)?;
        views.put(be, rec, |v| format!("inter.fpn{v}.level1"), &feat_s1)?;
        views.put(be, rec, |v| format!("inter.fpn{v}.level2"), &p2)?;
        Ok(NeckOut {
            feat_s0,
            feat_s1,
            level2: p2,
        })
    }
}
