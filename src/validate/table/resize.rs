use super::*;
use crate::backend::*;

pub(super) fn cases(full: bool) -> Vec<Case> {
    let mut v = vec![
        // resampling
        case(
            Op::resize(64, 64, Interp::Bicubic),
            uniform(&[&[1, 24, 7, 7]]),
        )
        .note("pos-embed"),
        case(
            Op::resize(5, 31, Interp::Bicubic),
            uniform(&[&[2, 3, 13, 9]]),
        ),
        case(
            Op::resize(
                64,
                41,
                Interp::Bilinear {
                    align_corners: false,
                },
            ),
            uniform(&[&[3, 17, 23]]),
        ),
        case(
            Op::resize(
                13,
                7,
                Interp::Bilinear {
                    align_corners: false,
                },
            ),
            uniform(&[&[2, 50, 40]]),
        ),
        case(
            Op::resize(
                20,
                5,
                Interp::Bilinear {
                    align_corners: true,
                },
            ),
            uniform(&[&[2, 9, 11]]),
        ),
        case(
            Op::resize(16, 16, Interp::Nearest),
            uniform(&[&[1, 64, 8, 8]]),
        ),
        case(
            Op::resize(11, 13, Interp::Nearest),
            uniform(&[&[1, 3, 7, 5]]),
        ),
        case(
            Op::upsample_mask(256, (256, 171), (480, 321), MaskPost::None),
            vec![inp_d(&[2, 64, 64], Dist::Uniform(-6.0, 6.0))],
        ),
        case(
            Op::upsample_mask(256, (97, 256), (37, 100), MaskPost::Sigmoid),
            vec![inp_d(&[1, 64, 64], Dist::Uniform(-6.0, 6.0))],
        ),
    ];
    if full {
        v.push(
            case(
                Op::resize(256, 256, Interp::Bicubic),
                uniform(&[&[1, 144, 7, 7]]),
            )
            .note("pos-embed"),
        );
        v.push(case(
            Op::upsample_mask(1024, (683, 1024), (960, 1280), MaskPost::Sigmoid),
            vec![inp_d(&[2, 256, 256], Dist::Uniform(-6.0, 6.0))],
        ));
    }
    v
}
