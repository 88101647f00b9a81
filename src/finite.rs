//! Non-finite values (NaN, ±inf) in model inputs, weights and outputs are **errors**, not
//! flagged results: a single NaN pixel or weight turns every mask value into NaN (the kernels
//! propagate NaN as PyTorch does), and a result built from it would look plausible (boxes and
//! scores stay finite). The model loader refuses a non-finite weight (every tensor the model
//! takes passes through `model::weights::Taker::get`, whatever the entry point); `forward` checks
//! its inputs and outputs; `covis` (through [`crate::pipeline::engine::Engine`]) checks the
//! model's outputs of every pair (a batch records the pair as failed and goes on). `convert` only
//! warns about non-finite weights (it converts what it is given).

use crate::error::{Error, Result};

/// Counts of non-finite values: `(nan, inf)`.
pub fn count_non_finite(data: &[f32]) -> (usize, usize) {
    data.iter().fold((0, 0), |(n, i), v| {
        (n + v.is_nan() as usize, i + v.is_infinite() as usize)
    })
}

/// What is wrong with `data` (named `what`) if it holds NaN or ±inf, else `None`.
pub fn non_finite(what: &str, data: &[f32]) -> Option<String> {
    let (nan, inf) = count_non_finite(data);
    if nan + inf == 0 {
        return None;
    }
    let first = data.iter().position(|v| !v.is_finite()).unwrap_or(0);
    Some(format!(
        "{what} holds non-finite values ({nan} NaN, {inf} ±inf of {}; first at flat index \
         {first}): refusing to compute with them",
        data.len()
    ))
}

/// An input error naming `what` unless every value is finite.
pub fn check_values(what: &str, data: &[f32]) -> Result<()> {
    non_finite(what, data).map_or(Ok(()), |m| Err(Error::Input(m)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_values_are_named() {
        assert!(check_values("x", &[0.0, 1.0, -3.0]).is_ok());
        let e = check_values("input.img0", &[0.0, f32::NAN, f32::INFINITY])
            .unwrap_err()
            .to_string();
        assert!(e.contains("1 NaN, 1 ±inf") && e.contains("index 1"), "{e}");
        assert_eq!(
            count_non_finite(&[f32::NEG_INFINITY, f32::NAN, f32::NAN]),
            (2, 1)
        );
    }
}
