use super::*;
use crate::backend::*;

pub(super) fn cases(full: bool) -> Vec<Case> {
    let mut v = vec![
        // The unfused pair of ln+fc1, for `bench --kernels` (fused vs layer_norm + linear).
        case(
            Op::LayerNorm(1e-5),
            vec![
                inp_d(&[1000, 256], Dist::Uniform(-1.0, 3.0)),
                inp(&[256]),
                inp(&[256]),
            ],
        )
        .note("ln+fc1 unfused"),
        // norms
        case(Op::LayerNorm(1e-6), uniform(&[&[333, 144], &[144], &[144]])),
        case(
            Op::LayerNorm(1e-5),
            vec![
                inp_d(&[65, 1152], Dist::Uniform(2.0, 5.0)),
                inp(&[1152]),
                inp(&[1152]),
            ],
        )
        .note("off-centre rows"),
        case(
            Op::LayerNorm(1e-5),
            uniform(&[&[9, 2305], &[2305], &[2305]]),
        )
        .note("wide rows"),
        case(Op::LayerNorm(1e-5), uniform(&[&[7, 3], &[3], &[3]])),
        case(
            Op::LayerNorm2d(1e-6, Act::None),
            uniform(&[&[2, 64, 33, 17], &[64], &[64]]),
        ),
        case(
            Op::LayerNorm2d(1e-6, Act::Gelu),
            uniform(&[&[2, 64, 128, 128], &[64], &[64]]),
        )
        .note("decoder upscaling"),
    ];
    if full {
        v.push(case(
            Op::LayerNorm(1e-6),
            uniform(&[&[65536, 144], &[144], &[144]]),
        ));
    }
    v
}
