//! Camera geometry in glam's f64 types: intrinsics K as a [`DMat3`] (column-major, K[0][2] = cx
//! is `k.z_axis.x`), rigid transforms X' = R·X + t as a [`DAffine3`], `[t]×`, pinhole
//! projection / back-projection, and the one conversion pair to nalgebra for the
//! decompositions glam lacks (SVD, eigen). Every formula keeps the operation order (and so the
//! rounding) of the nalgebra code it replaced.

use crate::error::{Error, Result};
pub use glam::{DAffine3, DMat3, DQuat, DVec2, DVec3};

/// glam → nalgebra (for SVD / Schur).
pub fn to_na(m: &DMat3) -> nalgebra::Matrix3<f64> {
    nalgebra::Matrix3::from_column_slice(&m.to_cols_array())
}

/// nalgebra → glam.
pub fn from_na(m: &nalgebra::Matrix3<f64>) -> DMat3 {
    DMat3::from_cols_slice(m.as_slice())
}

/// A row-major 3×3 (as written in pair files) → K.
pub fn mat3_from_rows(v: &[f64; 9]) -> DMat3 {
    DMat3::from_cols_array(v).transpose()
}

/// A row-major 4×4 transform (pair files' T_0to1) → R, t; `None` unless the last row is
/// 0 0 0 1.
pub fn rigid_from_rows(v: &[f64; 16]) -> Option<DAffine3> {
    if v[12..16] != [0.0, 0.0, 0.0, 1.0] {
        return None;
    }
    let r = mat3_from_rows(&[v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]]);
    Some(DAffine3::from_mat3_translation(
        r,
        DVec3::new(v[3], v[7], v[11]),
    ))
}

/// (fx, fy) of K.
pub fn focal(k: &DMat3) -> DVec2 {
    DVec2::new(k.x_axis.x, k.y_axis.y)
}

/// (cx, cy) of K.
pub fn principal(k: &DMat3) -> DVec2 {
    k.z_axis.truncate()
}

/// Normalised image coordinates ((x − cx) / fx, (y − cy) / fy).
pub fn normalize_px(k: &DMat3, px: DVec2) -> DVec2 {
    (px - principal(k)) / focal(k)
}

/// The camera point at depth `d` (z = d) seen at pixel `px`.
pub fn backproject(k: &DMat3, px: DVec2, d: f64) -> DVec3 {
    (normalize_px(k, px) * d).extend(d)
}

/// Pixel of a camera point (z ≠ 0): (fx·X / Z + cx, fy·Y / Z + cy).
pub fn project(k: &DMat3, q: DVec3) -> DVec2 {
    focal(k) * q.truncate() / q.z + principal(k)
}

/// The cross-product matrix [t]×, [t]×·v = t × v.
pub fn skew(t: DVec3) -> DMat3 {
    mat3_from_rows(&[0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0])
}

/// The essential matrix E = [t]×·R of X1 = R·X0 + t (x1ᵀ·E·x0 = 0).
pub fn essential(t_0to1: &DAffine3) -> DMat3 {
    skew(t_0to1.translation) * t_0to1.matrix3
}

/// tr(M).
pub fn trace(m: &DMat3) -> f64 {
    m.x_axis.x + m.y_axis.y + m.z_axis.z
}

/// The inverse of a transform; an error unless it is finite with det R ≠ 0.
pub fn invert_rigid(t: &DAffine3) -> Result<DAffine3> {
    let inv = t.inverse();
    if !(t.is_finite() && t.matrix3.determinant() != 0.0 && inv.is_finite()) {
        return Err(Error::Input("T_0to1 is not invertible".into()));
    }
    Ok(inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_and_conventions() {
        let k = mat3_from_rows(&[500.0, 0.0, 320.0, 0.0, 510.0, 240.0, 0.0, 0.0, 1.0]);
        assert_eq!(focal(&k), DVec2::new(500.0, 510.0));
        assert_eq!(principal(&k), DVec2::new(320.0, 240.0));
        let n = to_na(&k);
        assert_eq!((n[(0, 2)], n[(1, 1)]), (320.0, 510.0));
        assert_eq!(from_na(&n), k);
        // projection inverts back-projection
        let px = DVec2::new(17.0, 300.0);
        let p = backproject(&k, px, 2.5);
        assert_eq!(p.z, 2.5);
        assert!((project(&k, p) - px).length() < 1e-12);
        // [t]×·v = t × v
        let (t, v) = (DVec3::new(0.3, -1.0, 2.0), DVec3::new(-0.7, 0.4, 0.9));
        assert!((skew(t) * v - t.cross(v)).length() < 1e-15);
        let mut rows = [0.0; 16];
        rows[..12].copy_from_slice(&[0., -1., 0., 1., 1., 0., 0., 2., 0., 0., 1., 3.]);
        rows[15] = 1.0;
        let a = rigid_from_rows(&rows).unwrap();
        assert_eq!(a.transform_point3(DVec3::X), DVec3::new(1.0, 3.0, 3.0));
        assert_eq!(essential(&a), skew(a.translation) * a.matrix3);
        rows[14] = 0.5;
        assert!(rigid_from_rows(&rows).is_none());
        assert!(invert_rigid(&DAffine3::ZERO).is_err());
        let i = invert_rigid(&a).unwrap();
        assert!((i * a).abs_diff_eq(DAffine3::IDENTITY, 1e-15));
    }
}
