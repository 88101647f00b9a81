//! Non-finite values (NaN, ±inf) in model inputs, weights and outputs are **errors**, not
//! flagged results: a single NaN pixel or weight turns every mask value into NaN (the kernels
//! propagate NaN as PyTorch does), and a result built from it would look plausible (boxes and
//! scores stay finite). `forward` checks its inputs, the loaded weights and its outputs;
//! `covis` (through [`crate::pipeline::Engine`]) checks the weights at load and the model's
//! outputs of every pair (a batch records the pair as failed and goes on). `convert` only warns
//! about non-finite weights (it converts what it is given).

use crate::error::{Error, Result};
use crate::model::WeightFile;

/// Counts of non-finite values: `(nan, inf)`.
pub fn count_non_finite(data: &[f32]) -> (usize, usize) {
    data.iter().fold((0, 0), |(n, i), v| {
        (n + v.is_nan() as usize, i + v.is_infinite() as usize)
    })
}

/// An error naming `what` unless every value is finite.
pub fn check_values(what: &str, data: &[f32]) -> Result<()> {
    let (nan, inf) = count_non_finite(data);
    if nan + inf == 0 {
        return Ok(());
    }
    let first = data.iter().position(|v| !v.is_finite()).unwrap_or(0);
    Err(Error::Input(format!(
        "{what} holds non-finite values ({nan} NaN, {inf} ±inf of {}; first at flat index \
         {first}): refusing to compute with them",
        data.len()
    )))
}

/// The names of the float tensors of `file` that hold NaN or ±inf, with their counts.
pub fn non_finite_weights(file: &WeightFile) -> Result<Vec<(String, usize)>> {
    let mut bad = Vec::new();
    let names: Vec<String> = file.names().map(String::from).collect();
    for n in names {
        if let Some(t) = file.get(&n)? {
            let (a, b) = count_non_finite(&t.data);
            if a + b > 0 {
                bad.push((n, a + b));
            }
        }
    }
    Ok(bad)
}

/// An error unless every weight of `file` is finite (the first tensors are named).
pub fn check_weights(file: &WeightFile) -> Result<()> {
    let bad = non_finite_weights(file)?;
    if bad.is_empty() {
        return Ok(());
    }
    let list: Vec<String> = bad
        .iter()
        .take(5)
        .map(|(n, c)| format!("`{n}` ({c} values)"))
        .collect();
    Err(Error::Weights(format!(
        "`{}`: {} tensor(s) hold NaN or ±inf: {}{}",
        file.label(),
        bad.len(),
        list.join(", "),
        if bad.len() > 5 { ", ..." } else { "" }
    )))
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
