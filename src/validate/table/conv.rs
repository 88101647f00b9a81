use super::*;

pub(super) fn cases(full: bool) -> Vec<Case> {
    let mut v = vec![
        // conv
        case(
            Op::conv(4, 3, true, false),
            uniform(&[&[1, 3, 67, 61], &[24, 3, 7, 7], &[24]]),
        )
        .note("patch embed"),
        case(
            Op::conv(1, 1, true, false),
            uniform(&[&[2, 32, 33, 31], &[64, 32, 3, 3], &[64]]),
        ),
        case(
            Op::conv(1, 0, false, false),
            uniform(&[&[1, 144, 40, 24], &[256, 144, 1, 1]]),
        ),
        case(
            Op::conv(1, 0, true, true),
            uniform(&[&[1, 12, 5, 7], &[9, 12, 1, 1], &[9], &[1, 9, 5, 7]]),
        )
        .note("H·W odd: implicit-GEMM conv"),
        case(
            Op::conv(1, 0, true, false),
            uniform(&[&[1, 256, 128, 128], &[32, 256, 1, 1], &[32]]),
        )
        .note("decoder conv_s0, as GEMM"),
        case(
            Op::conv(1, 1, true, false),
            uniform(&[&[1, 32, 64, 64], &[16, 32, 3, 3], &[16]]),
        )
        .note("maskfeature"),
        case(
            Op::conv(1, 1, true, true),
            uniform(&[&[1, 6, 10, 12], &[37, 6, 3, 3], &[37], &[1, 37, 10, 12]]),
        )
        .note("4 | ow, 8 ∤ ow: 4 sliding columns per lane"),
        case(
            Op::conv(2, 0, false, false),
            uniform(&[&[1, 5, 9, 11], &[33, 5, 3, 3]]),
        ),
        case(
            Op::convt(true, false),
            uniform(&[&[2, 256, 16, 16], &[256, 64, 2, 2], &[64]]),
        ),
        case(
            Op::convt(false, false),
            uniform(&[&[1, 5, 3, 7], &[5, 3, 2, 2]]),
        ),
        case(
            Op::conv(1, 0, true, true),
            uniform(&[&[2, 48, 16, 16], &[32, 48, 1, 1], &[32], &[2, 32, 16, 16]]),
        )
        .note("neck lateral: FPN top-down sum"),
        case(
            Op::conv(2, 1, false, true),
            uniform(&[&[1, 7, 9, 11], &[5, 7, 3, 3], &[1, 5, 5, 6]]),
        ),
        case(
            Op::convt(true, true),
            uniform(&[&[2, 256, 32, 32], &[256, 64, 2, 2], &[64], &[2, 64, 64, 64]]),
        )
        .note("decoder upscaling + feat_s1"),
    ];
    if full {
        v.push(
            case(
                Op::conv(4, 3, true, false),
                uniform(&[&[1, 3, 1024, 1024], &[144, 3, 7, 7], &[144]]),
            )
            .note("patch embed"),
        );
        v.push(
            case(
                Op::conv(1, 1, true, false),
                uniform(&[&[2, 32, 256, 256], &[64, 32, 3, 3], &[64]]),
            )
            .note("maskfeature"),
        );
    }
    v
}
