use super::*;
use crate::backend::*;

pub(super) fn cases(_full: bool) -> Vec<Case> {
    let v = vec![
        case(
            Op::Select(MaskSelect::Official),
            vec![inp_d(&[4, 4, 4096], Dist::Logits), inp(&[4, 4])],
        )
        .tol(1e-7),
        case(
            Op::Select(MaskSelect::Token0),
            vec![inp_d(&[3, 4, 999], Dist::Logits), inp(&[3, 4])],
        )
        .tol(1e-7),
    ];
    v
}
