//! The validation table, one file per kernel family. Each row is one line: the op with its
//! parameters and the input shapes ([`super::case`]; the family and the label follow from
//! them), then its tolerance, a note or `automatic_only` where they differ from the default.

mod attention;
mod conv;
mod elementwise;
mod gemm;
mod layout;
mod norm;
mod resize;
mod select;

pub use attention::{attn_case, long_stream_cases, WinCase};

use super::*;

/// Every family's rows (`full`: with the official model's largest real shapes).
pub(super) fn base_cases(full: bool) -> Vec<Case> {
    [
        gemm::cases,
        norm::cases,
        elementwise::cases,
        conv::cases,
        resize::cases,
        layout::cases,
        attention::cases,
        select::cases,
    ]
    .iter()
    .flat_map(|f| f(full))
    .collect()
}
