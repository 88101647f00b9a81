//! The minimal 5-point essential-matrix solver (Nistér 2004 / Stewénius 2006 formulation).
//!
//! E lies in the 4-D null space of the 5 epipolar constraints, E = x·X + y·Y + z·Z + W. The
//! cubic constraints det(E) = 0 and 2·E·Eᵀ·E − tr(E·Eᵀ)·E = 0 give 10 equations in the 20
//! monomials of degree ≤ 3. Eliminating the 10 cubic monomials leaves the quotient-ring basis
//! {x², xy, xz, y², yz, z², x, y, z, 1}; the action matrix of multiplication by x has the
//! solutions as eigenvectors (up to 10 real ones). Like OpenCV's `EMEstimatorCallback`, each E
//! is returned with unit Frobenius norm, for x2ᵀ·E·x1 = 0 with x1 from the first view.

use super::geom::{from_na, DMat3};
use nalgebra::{Matrix3, SMatrix, SVector};

/// Dense polynomial in x, y, z of total degree ≤ 3: coefficient of xⁱyʲzᵏ at `i*16 + j*4 + k`.
#[derive(Clone, Copy)]
struct Poly([f64; 64]);

impl Poly {
    fn zero() -> Self {
        Poly([0.0; 64])
    }
    fn lin(cx: f64, cy: f64, cz: f64, c1: f64) -> Self {
        let mut p = Poly::zero();
        p.0[16] = cx;
        p.0[4] = cy;
        p.0[1] = cz;
        p.0[0] = c1;
        p
    }
    fn mul(&self, o: &Poly) -> Poly {
        let mut r = Poly::zero();
        for a in 0..64 {
            let ca = self.0[a];
            if ca == 0.0 {
                continue;
            }
            let (i, j, k) = (a / 16, (a / 4) % 4, a % 4);
            for b in 0..64 {
                let cb = o.0[b];
                if cb == 0.0 {
                    continue;
                }
                let (l, m, n) = (b / 16, (b / 4) % 4, b % 4);
                let (ii, jj, kk) = (i + l, j + m, k + n);
                debug_assert!(ii + jj + kk <= 3, "degree overflow");
                if ii + jj + kk <= 3 {
                    r.0[ii * 16 + jj * 4 + kk] += ca * cb;
                }
            }
        }
        r
    }
    fn add(&self, o: &Poly) -> Poly {
        let mut r = *self;
        r.0.iter_mut().zip(o.0.iter()).for_each(|(a, b)| *a += b);
        r
    }
    fn sub(&self, o: &Poly) -> Poly {
        let mut r = *self;
        r.0.iter_mut().zip(o.0.iter()).for_each(|(a, b)| *a -= b);
        r
    }
    fn scale(&self, s: f64) -> Poly {
        let mut r = *self;
        r.0.iter_mut().for_each(|a| *a *= s);
        r
    }
}

const fn m(i: usize, j: usize, k: usize) -> usize {
    i * 16 + j * 4 + k
}

/// Cubic monomials, ordered so the first six are x·(x², xy, xz, y², yz, z²).
const CUBIC: [usize; 10] = [
    m(3, 0, 0),
    m(2, 1, 0),
    m(2, 0, 1),
    m(1, 2, 0),
    m(1, 1, 1),
    m(1, 0, 2),
    m(0, 3, 0),
    m(0, 2, 1),
    m(0, 1, 2),
    m(0, 0, 3),
];
/// Quotient basis.
const BASIS: [usize; 10] = [
    m(2, 0, 0),
    m(1, 1, 0),
    m(1, 0, 1),
    m(0, 2, 0),
    m(0, 1, 1),
    m(0, 0, 2),
    m(1, 0, 0),
    m(0, 1, 0),
    m(0, 0, 1),
    m(0, 0, 0),
];

/// The 4-D null space (as 4 row-major 3×3 matrices X, Y, Z, W) of the 5 constraints.
fn null_space(x1: &[[f64; 2]; 5], x2: &[[f64; 2]; 5]) -> Option<[[f64; 9]; 4]> {
    let mut q = SMatrix::<f64, 9, 9>::zeros();
    for i in 0..5 {
        let ([a, b], [c, d]) = (x1[i], x2[i]);
        let row = [c * a, c * b, c, d * a, d * b, d, a, b, 1.0];
        for (j, v) in row.iter().enumerate() {
            q[(i, j)] = *v;
        }
    }
    if q.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let svd = q.svd(false, true);
    let vt = svd.v_t?;
    let mut out = [[0.0; 9]; 4];
    for (k, o) in out.iter_mut().enumerate() {
        for j in 0..9 {
            o[j] = vt[(5 + k, j)];
        }
    }
    Some(out)
}

/// All real essential matrices through 5 correspondences (normalised coordinates).
pub fn essential_5pt(x1: &[[f64; 2]; 5], x2: &[[f64; 2]; 5]) -> Vec<DMat3> {
    let Some(ns) = null_space(x1, x2) else {
        return Vec::new();
    };
    // E entries as linear polynomials
    let e: Vec<Poly> = (0..9)
        .map(|i| Poly::lin(ns[0][i], ns[1][i], ns[2][i], ns[3][i]))
        .collect();
    let at = |r: usize, c: usize| &e[r * 3 + c];
    let mut eqs: Vec<Poly> = Vec::with_capacity(10);
    // det(E)
    let det = at(0, 0)
        .mul(&at(1, 1).mul(at(2, 2)).sub(&at(1, 2).mul(at(2, 1))))
        .sub(&at(0, 1).mul(&at(1, 0).mul(at(2, 2)).sub(&at(1, 2).mul(at(2, 0)))))
        .add(&at(0, 2).mul(&at(1, 0).mul(at(2, 1)).sub(&at(1, 1).mul(at(2, 0)))));
    eqs.push(det);
    // E·Eᵀ and its trace
    let mut eet = vec![Poly::zero(); 9];
    for i in 0..3 {
        for j in 0..3 {
            let mut s = Poly::zero();
            for k in 0..3 {
                s = s.add(&at(i, k).mul(at(j, k)));
            }
            eet[i * 3 + j] = s;
        }
    }
    let tr = eet[0].add(&eet[4]).add(&eet[8]);
    for i in 0..3 {
        for j in 0..3 {
            let mut s = Poly::zero();
            for k in 0..3 {
                s = s.add(&eet[i * 3 + k].mul(at(k, j)));
            }
            eqs.push(s.scale(2.0).sub(&tr.mul(at(i, j))));
        }
    }
    let mut c3 = SMatrix::<f64, 10, 10>::zeros();
    let mut c2 = SMatrix::<f64, 10, 10>::zeros();
    for (r, p) in eqs.iter().enumerate() {
        for c in 0..10 {
            c3[(r, c)] = p.0[CUBIC[c]];
            c2[(r, c)] = p.0[BASIS[c]];
        }
    }
    // cubic monomials = G · basis
    let Some(g) = c3.lu().solve(&c2) else {
        return Vec::new();
    };
    let g = -g;
    if g.iter().any(|v| !v.is_finite()) {
        return Vec::new();
    }
    let mut a = SMatrix::<f64, 10, 10>::zeros();
    for r in 0..6 {
        for c in 0..10 {
            a[(r, c)] = g[(r, c)];
        }
    }
    a[(6, 0)] = 1.0;
    a[(7, 1)] = 1.0;
    a[(8, 2)] = 1.0;
    a[(9, 6)] = 1.0;
    let Some(schur) = nalgebra::Schur::try_new(a, 1e-14, 1000) else {
        return Vec::new();
    };
    let eig = schur.complex_eigenvalues();
    let mut out: Vec<Matrix3<f64>> = Vec::new();
    for ev in eig.iter() {
        if ev.im.abs() > 1e-8 * ev.re.abs().max(1.0) {
            continue;
        }
        let lam = ev.re;
        let mut shifted = a;
        for i in 0..10 {
            shifted[(i, i)] -= lam;
        }
        let svd = shifted.svd(false, true);
        let Some(vt) = svd.v_t else { continue };
        let b: SVector<f64, 10> = vt.row(9).transpose();
        if b[9].abs() < 1e-10 * b.norm() {
            continue;
        }
        let (x, y, z) = (lam, b[7] / b[9], b[8] / b[9]);
        let mut ev9 = [0.0; 9];
        for i in 0..9 {
            ev9[i] = x * ns[0][i] + y * ns[1][i] + z * ns[2][i] + ns[3][i];
        }
        let mut em = Matrix3::from_row_slice(&ev9);
        let n = em.norm();
        if !(n > 0.0) || !n.is_finite() {
            continue;
        }
        em /= n;
        // Repeated real eigenvalues yield the same E twice; keep one.
        if out
            .iter()
            .any(|o| (o - em).norm() < 1e-9 || (o + em).norm() < 1e-9)
        {
            continue;
        }
        out.push(em);
    }
    out.iter().map(from_na).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::geom::{skew, to_na, DVec3};
    use rand::{Rng, SeedableRng};

    /// ‖M‖_F.
    fn frobenius(m: &DMat3) -> f64 {
        to_na(m).norm()
    }

    fn rot(ax: DVec3, ang: f64) -> DMat3 {
        DMat3::from_axis_angle(ax.normalize(), ang)
    }

    #[test]
    fn recovers_the_true_essential_matrix() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for trial in 0..50 {
            let r = rot(
                DVec3::new(rng.gen(), rng.gen(), rng.gen()),
                rng.gen_range(0.05..0.6),
            );
            let t = DVec3::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            )
            .normalize();
            let e_true = skew(t) * r;
            let e_true = e_true * (1.0 / frobenius(&e_true));
            let mut x1 = [[0.0; 2]; 5];
            let mut x2 = [[0.0; 2]; 5];
            for i in 0..5 {
                let p = DVec3::new(
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(-1.0..1.0),
                    rng.gen_range(3.0..8.0),
                );
                let q = r * p + t;
                x1[i] = [p.x / p.z, p.y / p.z];
                x2[i] = [q.x / q.z, q.y / q.z];
            }
            let sols = essential_5pt(&x1, &x2);
            assert!(
                !sols.is_empty() && sols.len() <= 10,
                "trial {trial}: {} solutions",
                sols.len()
            );
            let best = sols
                .iter()
                .map(|e| frobenius(&(*e - e_true)).min(frobenius(&(*e + e_true))))
                .fold(f64::INFINITY, f64::min);
            assert!(best < 1e-6, "trial {trial}: closest solution off by {best}");
            for e in &sols {
                // every solution satisfies the constraints it was built from
                for i in 0..5 {
                    let a = DVec3::new(x1[i][0], x1[i][1], 1.0);
                    let b = DVec3::new(x2[i][0], x2[i][1], 1.0);
                    assert!(b.dot(*e * a).abs() < 1e-8);
                }
                assert!(e.determinant().abs() < 1e-8);
                let s = to_na(e).svd(false, false).singular_values;
                let mut s: Vec<f64> = s.iter().copied().collect();
                s.sort_by(|a, b| b.total_cmp(a));
                assert!(
                    (s[0] - s[1]).abs() < 1e-6 && s[2].abs() < 1e-8,
                    "singular values {s:?}"
                );
            }
        }
    }

    #[test]
    fn degenerate_input_gives_no_crash() {
        let z = [[0.0; 2]; 5];
        let _ = essential_5pt(&z, &z);
        let n = [[f64::NAN; 2]; 5];
        assert!(essential_5pt(&n, &n).is_empty());
    }
}
