use super::*;

pub(super) fn cases(full: bool) -> Vec<Case> {
    let mut v = vec![
        // layout
        case(Op::MaxPool2x2, uniform(&[&[2, 17, 15, 48]])),
        case(
            Op::WindowPartition { ws: 6, shift: 0 },
            uniform(&[&[2, 16, 13, 24]]),
        )
        .note("padded"),
        case(
            Op::WindowPartition { ws: 8, shift: 4 },
            uniform(&[&[1, 16, 32, 64]]),
        ),
        case(
            Op::window_unpartition(2, (8, 8, 3), 0),
            uniform(&[&[18, 9, 24]]),
        )
        .note("cropped"),
        case(
            Op::window_unpartition(1, (16, 32, 8), 4),
            uniform(&[&[8, 64, 64]]),
        ),
        // The small config's real permutes: patch embedding → channels-last, a stage output →
        // NCHW (tiled transpose), the decoder's view-major mask reorder (rows).
        case(
            Op::Permute(vec![0, 2, 3, 1]),
            uniform(&[&[1, 24, 128, 128]]),
        )
        .note("patch embed → NHWC"),
        case(Op::Permute(vec![0, 3, 1, 2]), uniform(&[&[1, 32, 32, 96]]))
            .note("stage output → NCHW"),
        case(Op::Permute(vec![1, 0, 2, 3]), uniform(&[&[2, 1, 128, 128]]))
            .note("decoder masks, view-major"),
        case(Op::Permute(vec![0, 2, 3, 1]), uniform(&[&[2, 64, 9, 7]])),
        case(
            Op::Permute(vec![4, 2, 0, 3, 1]),
            uniform(&[&[3, 4, 5, 6, 7]]),
        ),
        case(Op::narrow(1, 2, 5), uniform(&[&[5, 9, 11]])),
        case(Op::narrow(0, 3, 6), uniform(&[&[9, 4]])),
        case(
            Op::Concat { axis: 3 },
            uniform(&[&[1, 4, 8, 1, 16], &[1, 4, 8, 1, 16]]),
        )
        .note("interleave"),
        case(Op::Repeat { times: 2 }, uniform(&[&[1, 9, 256]])).note("decoder tokens"),
        case(
            Op::Concat { axis: 0 },
            uniform(&[&[2, 5], &[1, 5], &[4, 5]]),
        ),
    ];
    if full {
        v.push(case(
            Op::WindowPartition { ws: 8, shift: 0 },
            uniform(&[&[1, 256, 256, 144]]),
        ));
    }
    v
}
