use super::*;
use crate::backend::*;

pub(super) fn cases(_full: bool) -> Vec<Case> {
    let mut v = Vec::new();
    // elementwise
    for u in [Act::Gelu, Act::Relu, Act::Sigmoid] {
        v.push(case(
            Op::Unary(u),
            vec![inp_d(&[1000003], Dist::Uniform(-8.0, 8.0))],
        ));
    }
    v.push(case(
        Op::Binary(BinOp::Add),
        uniform(&[&[7, 333], &[7, 333]]),
    ));
    v.push(
        case(
            Op::Binary(BinOp::Add),
            uniform(&[&[2, 64, 16, 16], &[1, 64, 16, 16]]),
        )
        .note("dense_lemb"),
    );
    v.push(case(Op::Binary(BinOp::Mul), uniform(&[&[6, 4], &[4]])).note("box"));
    v.push(case(Op::Binary(BinOp::Sub), uniform(&[&[5, 7], &[7]])));
    v.push(case(Op::Affine(1.7, -0.3), uniform(&[&[12345]])));
    v.push(case(
        Op::Softmax,
        vec![inp_d(&[37, 1031], Dist::Uniform(-10.0, 10.0))],
    ));
    v
}
