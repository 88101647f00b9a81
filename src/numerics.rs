//! The one relative-error measure of the validation table, the kernel tests and the golden
//! comparisons, with one rule for non-finite values.
//!
//! `rel_err(got, want, norm)` is `‖got − want‖ / ‖want‖` in the chosen norm: [`Norm::L2`]
//! (normwise, the validation table's and the CPU kernel tests' bound) or [`Norm::Max`]
//! (`max|got − want| / max|want|`, the golden files' metric). When `‖want‖ = 0` it is the
//! absolute `‖got − want‖`.
//!
//! Non-finite values never read as a small error: a non-finite `got` where `want` is finite,
//! or slices of different lengths, give `f64::INFINITY` (which fails every `err <= tol`
//! check). Entries where `want` itself is not finite carry no reference value and are left out
//! (of both norms).

/// Which norm [`rel_err`] measures in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Norm {
    /// `‖got − want‖₂ / ‖want‖₂`.
    L2,
    /// `max|got − want| / max|want|`.
    Max,
}

/// `‖got − want‖ / ‖want‖` in `norm` (absolute when `‖want‖ = 0`); `f64::INFINITY` when `got`
/// has a non-finite value where `want` is finite, or the lengths differ. See the module docs.
pub fn rel_err<G, W>(got: &[G], want: &[W], norm: Norm) -> f64
where
    G: Copy + Into<f64>,
    W: Copy + Into<f64>,
{
    if got.len() != want.len() {
        return f64::INFINITY;
    }
    let (mut d, mut r) = (0f64, 0f64);
    for (&g, &w) in got.iter().zip(want) {
        let (g, w): (f64, f64) = (g.into(), w.into());
        if !w.is_finite() {
            continue;
        }
        if !g.is_finite() {
            return f64::INFINITY;
        }
        let diff = (g - w).abs();
        match norm {
            Norm::L2 => {
                d += diff * diff;
                r += w * w;
            }
            Norm::Max => {
                d = d.max(diff);
                r = r.max(w.abs());
            }
        }
    }
    if norm == Norm::L2 {
        (d, r) = (d.sqrt(), r.sqrt());
    }
    if r > 0.0 {
        d / r
    } else {
        d
    }
}

/// [`rel_err`] in [`Norm::Max`]: `max|got − want| / max|want|`, the golden files' metric.
pub fn max_rel_err<G, W>(got: &[G], want: &[W]) -> f64
where
    G: Copy + Into<f64>,
    W: Copy + Into<f64>,
{
    rel_err(got, want, Norm::Max)
}

/// A randomized test's seed: `SAMATCHER_SEED` where it is set (to replay a printed seed), else
/// fresh from the clock (nanoseconds). The tests print it.
pub fn fresh_seed() -> u64 {
    std::env::var("SAMATCHER_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(1)
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    const NORMS: [Norm; 2] = [Norm::L2, Norm::Max];

    #[test]
    fn matches_the_definitions() {
        let want = [3.0f32, -4.0, 0.0];
        let got = [3.0f32, -4.0, 1.0];
        assert!((rel_err(&got, &want, Norm::L2) - 1.0 / 5.0).abs() < 1e-12);
        assert!((rel_err(&got, &want, Norm::Max) - 1.0 / 4.0).abs() < 1e-12);
        for n in NORMS {
            assert_eq!(rel_err(&want, &want, n), 0.0);
            // All-zero reference: the absolute error.
            assert_eq!(rel_err(&[0.5f32], &[0.0f32], n), 0.5);
        }
        // f64 references work as well.
        assert_eq!(max_rel_err(&[1.0f32, 2.0], &[1.0f64, 2.0]), 0.0);
    }

    /// A NaN or ±inf output where the reference is finite fails any tolerance, in both norms
    /// (a `f64::max` fold would drop the NaN and read it as no error at all).
    #[test]
    fn nan_and_inf_outputs_fail() {
        let want = [1.0f32, 2.0, 3.0];
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for i in 0..want.len() {
                let mut got = want;
                got[i] = bad;
                for n in NORMS {
                    let e = rel_err(&got, &want, n);
                    assert!(e > 1.0, "{bad} at {i} ({n:?}): {e}");
                    assert_eq!(e, f64::INFINITY);
                }
            }
        }
    }

    #[test]
    fn length_mismatch_fails_and_non_finite_reference_entries_are_skipped() {
        for n in NORMS {
            assert_eq!(rel_err(&[1.0f32], &[1.0f32, 2.0], n), f64::INFINITY);
            assert_eq!(rel_err(&[f32::NAN, 2.0], &[f32::NAN, 2.0f32], n), 0.0);
            assert_eq!(rel_err(&[7.0f32, 2.0], &[f32::INFINITY, 2.0f32], n), 0.0);
        }
    }
}
