//! Dynamic-stability mask selection (MODEL.md §8.5).

use super::CpuTensor;
use crate::backend::{MaskSelect, MaskSelection, SelectOpts};
use crate::error::Result;

pub(super) fn select_masks(
    masks: &CpuTensor,
    iou: &CpuTensor,
    opts: SelectOpts,
) -> Result<MaskSelection<CpuTensor>> {
    crate::shape::select_masks(&masks.shape, &iou.shape)?;
    let SelectOpts {
        delta,
        thresh,
        mode,
    } = opts;
    let (n, hw) = (masks.shape[0], masks.shape[2]);
    let (md, id) = (masks.data(), iou.data());
    let mut selected = vec![0f32; n * hw];
    let mut stability = vec![0f32; n];
    let mut index = vec![0f32; n];
    for s in 0..n {
        let m0 = &md[s * 4 * hw..s * 4 * hw + hw];
        let inter = m0.iter().filter(|&&v| v > delta).count();
        let union = m0.iter().filter(|&&v| v > -delta).count();
        let st = if union > 0 {
            inter as f32 / union as f32
        } else {
            1.0
        };
        stability[s] = st;
        let k = match mode {
            MaskSelect::Token0 => 0,
            MaskSelect::Official if st >= thresh => 0,
            MaskSelect::Official => {
                // 1 + argmax over tokens 1..3, first index on ties (NaN counts as the maximum).
                let sc = &id[s * 4 + 1..s * 4 + 4];
                let mut best = 0;
                for j in 1..3 {
                    if !sc[best].is_nan() && (sc[j] > sc[best] || sc[j].is_nan()) {
                        best = j;
                    }
                }
                1 + best
            }
        };
        index[s] = k as f32;
        selected[s * hw..(s + 1) * hw].copy_from_slice(&md[(s * 4 + k) * hw..(s * 4 + k + 1) * hw]);
    }
    Ok(MaskSelection {
        selected: CpuTensor::new(vec![n, hw], selected),
        stability: CpuTensor::new(vec![n], stability),
        index: CpuTensor::new(vec![n], index),
    })
}
