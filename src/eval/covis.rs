//! Ground-truth co-visibility from depth + poses (MATCHING.md b.5), the 32-px patch grid the
//! training loader uses, and mask / box IoU against it.

use super::geom::{backproject, invert_rigid, project, DAffine3, DMat3, DVec2};
use crate::error::{Error, Result};
use crate::guide::image::Grid;
use crate::guide::region::{box_from_mask, BoxF, PairRegion};

/// Pixels of view `src` whose back-projected depth lands inside `dst` with a depth-consistent
/// hit: |z_dst − D_dst(round(u'), round(v'))| ≤ rel_tol · D_dst. Pixel centres are at integer
/// coordinates (the K convention of the pair files). Returns a 0/1 mask and the number of
/// valid-depth source pixels.
pub fn warp_covisible(
    src_depth: &Grid,
    ks: &DMat3,
    dst_depth: &Grid,
    kd: &DMat3,
    t_src_to_dst: &DAffine3,
    rel_tol: f32,
) -> (Grid, usize) {
    let mut out = Grid::new(src_depth.w, src_depth.h, 0.0);
    let mut valid = 0;
    let (w1, h1) = (dst_depth.w as i64, dst_depth.h as i64);
    for v in 0..src_depth.h {
        for u in 0..src_depth.w {
            let d = src_depth.get(u, v) as f64;
            if !(d > 0.0 && d.is_finite()) {
                continue;
            }
            valid += 1;
            let p = backproject(ks, DVec2::new(u as f64, v as f64), d);
            let q = t_src_to_dst.transform_point3(p);
            if !(q.z > 0.0) {
                continue;
            }
            let DVec2 { x: u1, y: v1 } = project(kd, q).round();
            if !(u1 >= 0.0 && v1 >= 0.0 && (u1 as i64) < w1 && (v1 as i64) < h1) {
                continue;
            }
            let d1 = dst_depth.get(u1 as usize, v1 as usize) as f64;
            if d1 > 0.0 && (q.z - d1).abs() <= rel_tol as f64 * d1 {
                out.set(u, v, 1.0);
            }
        }
    }
    (out, valid)
}

/// Both directions: mask of view 0 pixels seen by view 1 and vice versa, with the co-visible
/// fractions of valid-depth pixels.
pub fn covis_from_depth(
    d0: &Grid,
    k0: &DMat3,
    d1: &Grid,
    k1: &DMat3,
    t_0to1: &DAffine3,
    rel_tol: f32,
) -> Result<([Grid; 2], [f64; 2])> {
    let inv = invert_rigid(t_0to1)?;
    if d0.is_empty() || d1.is_empty() {
        return Err(Error::Input("empty depth map".into()));
    }
    let (m0, n0) = warp_covisible(d0, k0, d1, k1, t_0to1, rel_tol);
    let (m1, n1) = warp_covisible(d1, k1, d0, k0, &inv, rel_tol);
    let f = |m: &Grid, n: usize| if n == 0 { 0.0 } else { m.sum() / n as f64 };
    let fr = [f(&m0, n0), f(&m1, n1)];
    Ok(([m0, m1], fr))
}

/// The training loader's patch grid: a `cell×cell` patch is valid if more than `min_frac` of its
/// pixels are; returned at pixel resolution (0/1).
pub fn grid_gt(mask: &Grid, cell: usize, min_frac: f32) -> Grid {
    if cell <= 1 {
        return mask.map(|v| if v > 0.5 { 1.0 } else { 0.0 });
    }
    let (cols, rows) = (mask.w.div_ceil(cell), mask.h.div_ceil(cell));
    let mut cnt = vec![0usize; cols * rows];
    let mut tot = vec![0usize; cols * rows];
    for y in 0..mask.h {
        for x in 0..mask.w {
            let i = (y / cell) * cols + x / cell;
            tot[i] += 1;
            cnt[i] += (mask.get(x, y) > 0.5) as usize;
        }
    }
    let mut out = Grid::new(mask.w, mask.h, 0.0);
    for y in 0..mask.h {
        for x in 0..mask.w {
            let i = (y / cell) * cols + x / cell;
            if cnt[i] as f32 > min_frac * tot[i] as f32 {
                out.set(x, y, 1.0);
            }
        }
    }
    out
}

/// IoU of {a > ta} and {b > tb}; NaN if both are empty.
pub fn mask_iou(a: &Grid, ta: f32, b: &Grid, tb: f32) -> Result<f64> {
    if (a.w, a.h) != (b.w, b.h) {
        return Err(Error::Input(format!(
            "mask IoU of {}×{} and {}×{}",
            a.w, a.h, b.w, b.h
        )));
    }
    let (mut i, mut u) = (0usize, 0usize);
    for (x, y) in a.data.iter().zip(&b.data) {
        let (p, q) = (*x > ta, *y > tb);
        i += (p && q) as usize;
        u += (p || q) as usize;
    }
    Ok(if u == 0 {
        f64::NAN
    } else {
        i as f64 / u as f64
    })
}

/// Tight box (inclusive ends) of a 0/1 mask, or `None` if it is empty.
pub fn mask_box(m: &Grid) -> Option<BoxF> {
    box_from_mask(m, 0.5).map(|b| BoxF::new(b[0] as f32, b[1] as f32, b[2] as f32, b[3] as f32))
}

/// An oracle region from GT masks: the (gridded) masks as P and their tight boxes as the
/// "model" boxes (the whole image where a mask is empty, which then trips fallback A).
pub fn gt_region(masks: &[Grid; 2]) -> PairRegion {
    let b =
        |m: &Grid| mask_box(m).unwrap_or(BoxF::new(0.0, 0.0, (m.w - 1) as f32, (m.h - 1) as f32));
    PairRegion {
        soft: masks.clone(),
        boxes: [b(&masks[0]), b(&masks[1])],
    }
}

#[cfg(test)]
mod tests {
    use super::super::geom::{mat3_from_rows, DVec3};
    use super::*;

    #[test]
    fn plane_reprojection_is_consistent() {
        // a fronto-parallel plane at 2 m seen by two cameras 0.2 m apart along x
        let k = mat3_from_rows(&[100.0, 0.0, 31.5, 0.0, 100.0, 23.5, 0.0, 0.0, 1.0]);
        let d = Grid::new(64, 48, 2.0);
        let t = DAffine3::from_translation(DVec3::new(-0.2, 0.0, 0.0)); // X1 = X0 − 0.2: view 1 sees view 0's right part
        let ([m0, m1], fr) = covis_from_depth(&d, &k, &d, &k, &t, 0.05).unwrap();
        // shift = f·b/z = 10 px: columns 0..9 of view 0 leave view 1 (u1 = u − 10 < 0)
        assert_eq!(m0.get(9, 10), 0.0);
        assert_eq!(m0.get(10, 10), 1.0);
        assert_eq!(m1.get(53, 10), 1.0);
        assert_eq!(m1.get(54, 10), 0.0);
        assert!((fr[0] - 54.0 / 64.0).abs() < 1e-9);
        // inconsistent depth in view 1 (an occluder at 1 m) kills the hits
        let mut d1 = d.clone();
        for y in 0..48 {
            for x in 0..32 {
                d1.set(x, y, 1.0);
            }
        }
        let ([m0b, _], _) = covis_from_depth(&d, &k, &d1, &k, &t, 0.05).unwrap();
        assert_eq!(m0b.get(20, 10), 0.0);
        assert_eq!(m0b.get(50, 10), 1.0);
        assert!(covis_from_depth(&d, &k, &d, &k, &DAffine3::ZERO, 0.05).is_err());
    }

    #[test]
    fn grid_and_iou() {
        let mut m = Grid::new(64, 32, 0.0);
        m.set(40, 5, 1.0); // 1 of 1024 px in patch (1, 0): 0.1 % < 1 %
        for y in 0..4 {
            for x in 0..4 {
                m.set(x, y, 1.0); // 16 / 1024 = 1.6 % in patch (0, 0)
            }
        }
        let g = grid_gt(&m, 32, 0.01);
        assert_eq!(g.get(31, 31), 1.0);
        assert_eq!(g.get(40, 5), 0.0);
        let iou = mask_iou(&g, 0.5, &m, 0.5).unwrap();
        assert!((iou - 16.0 / 1025.0).abs() < 1e-12);
        assert!(
            mask_iou(&Grid::new(2, 2, 0.0), 0.5, &Grid::new(2, 2, 0.0), 0.5)
                .unwrap()
                .is_nan()
        );
        assert_eq!(mask_box(&m), Some(BoxF::new(0.0, 0.0, 40.0, 5.0)));
    }
}
