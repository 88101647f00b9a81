//! The decoder's mask ops: mask selection and mask upsampling.

use super::*;
use crate::backend::{MaskPost, MaskSelect};

#[test]
fn select_masks_both_branches() {
    let cpu = Cpu::new();
    let hw = 4;
    // sample 0: token 0 = [1, 1, 1, -1] → #>0.05 = 3, #>-0.05 = 3 → stable (1.0).
    // sample 1: token 0 = [1, 0, 0, -1] → 1 / 3 → unstable; iou[1..] = [0.2, 0.7, 0.7] → token 2.
    let mut m = vec![0f32; 2 * 4 * hw];
    m[0..4].copy_from_slice(&[1., 1., 1., -1.]);
    m[16..20].copy_from_slice(&[1., 0., 0., -1.]);
    for tok in 1..4 {
        for p in 0..hw {
            m[tok * hw + p] = (10 * tok + p) as f32;
            m[16 + tok * hw + p] = (100 * tok + p) as f32;
        }
    }
    let masks = t(&[2, 4, hw], m);
    let iou = t(&[2, 4], vec![0.1, 0.9, 0.9, 0.9, 0.0, 0.2, 0.7, 0.7]);
    let s = cpu
        .select_masks(
            &masks,
            &iou,
            SelectOpts::new(0.05, 0.98, MaskSelect::Official),
        )
        .unwrap();
    close(s.stability.data(), &[1.0, 1.0 / 3.0], 1e-7);
    close(s.index.data(), &[0.0, 2.0], 0.0);
    close(&s.selected.data()[..4], &[1., 1., 1., -1.], 0.0);
    close(&s.selected.data()[4..], &[200., 201., 202., 203.], 0.0);
    let s = cpu
        .select_masks(
            &masks,
            &iou,
            SelectOpts::new(0.05, 0.98, MaskSelect::Token0),
        )
        .unwrap();
    close(s.index.data(), &[0.0, 0.0], 0.0);
    close(&s.selected.data()[4..], &[1., 0., 0., -1.], 0.0);
    // Empty union → stability 1.
    let z = t(&[1, 4, 1], vec![-1.0, 5.0, 6.0, 7.0]);
    let s = cpu
        .select_masks(
            &z,
            &t(&[1, 4], vec![0.0; 4]),
            SelectOpts::new(0.05, 0.98, MaskSelect::Official),
        )
        .unwrap();
    close(s.stability.data(), &[1.0], 0.0);
    is_shape_err(cpu.select_masks(
        &masks,
        &t(&[2, 3], vec![0.0; 6]),
        SelectOpts::new(0.05, 0.98, MaskSelect::Official),
    ));
}

#[test]
fn upsample_mask_chain() {
    let cpu = Cpu::new();
    let x = t(&[1, 2, 2], vec![0.0, 1.0, 2.0, 3.0]);
    // 2×2 → 4×4 bilinear, crop 3×2, → 3×2 (identity), logits.
    let y = cpu
        .upsample_mask(&x, &MaskUpsample::new(4, (3, 2), (3, 2), MaskPost::None))
        .unwrap();
    let full = cpu.resize(
        &t(&[1, 1, 2, 2], vec![0.0, 1.0, 2.0, 3.0]),
        4,
        4,
        Interp::Bilinear {
            align_corners: false,
        },
    );
    let f = full.unwrap();
    let want: Vec<f32> = (0..3)
        .flat_map(|r| f.data()[r * 4..r * 4 + 2].to_vec())
        .collect();
    close(y.data(), &want, 1e-7);
    let y = cpu
        .upsample_mask(
            &x,
            &MaskUpsample::new(2, (2, 2), (2, 2), MaskPost::Threshold(0.8)),
        )
        .unwrap();
    // sigmoid([0,1,2,3]) = [0.5, 0.73, 0.88, 0.95] > 0.8 → [0, 0, 1, 1]
    close(y.data(), &[0.0, 0.0, 1.0, 1.0], 0.0);
    let y = cpu
        .upsample_mask(&x, &MaskUpsample::new(2, (2, 2), (2, 2), MaskPost::Sigmoid))
        .unwrap();
    close(y.data(), &[0.5, 0.7310586, 0.8807971, 0.95257413], 1e-6);
    is_shape_err(cpu.upsample_mask(&x, &MaskUpsample::new(4, (5, 2), (3, 2), MaskPost::None)));
}
