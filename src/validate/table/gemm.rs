use super::*;
use crate::backend::*;

pub(super) fn cases(full: bool) -> Vec<Case> {
    let mut v = vec![
        // LayerNorm in the GEMM prologue (Hiera and fuser pre-norms), at the model's widths and
        // odd sizes (K = 53: the tiled kernel).
        ln_linear(&[2, 16, 16], 144, 432, 1e-6, Act::None, true, false).note("Hiera-L stage 0 qkv"),
        ln_linear(&[1000], 256, 1024, 1e-5, Act::Gelu, true, false).note("fuser fc1"),
        ln_linear(&[300], 96, 120, 1e-6, Act::Gelu, true, false)
            .note("N within two SIMT / tiled blocks: fused there"),
        ln_linear(&[45], 64, 60, 1e-6, Act::None, true, true)
            .note("N ≤ 64: fused on every variant, coop too"),
        ln_linear(&[37], 1152, 4608, 1e-6, Act::Gelu, true, false)
            .note("Hiera-L stage 3 fc1: many subgroup strips"),
        case(
            Op::linear(Act::Gelu, true, false),
            uniform(&[&[1000, 256], &[1024, 256], &[1024]]),
        )
        .note("ln+fc1 unfused"),
        ln_linear(&[37], 53, 19, 1e-6, Act::Relu, false, true),
        // GEMM / linear
        case(
            Op::linear(Act::None, true, false),
            uniform(&[&[37, 29], &[13, 29], &[13]]),
        ),
        case(
            Op::linear(Act::Gelu, true, true),
            uniform(&[&[3, 5, 67], &[130, 67], &[130], &[3, 5, 130]]),
        ),
        case(
            Op::linear(Act::Relu, true, false),
            uniform(&[&[5, 2, 256], &[5, 256, 256], &[5, 256]]),
        )
        .note("decoder MLPs"),
        // Weights at a trained head's scale (≈ 1/√K): pre-activations O(1), the sigmoid's
        // working range (see `f16_weight` for what f16 weights do to it).
        case(
            Op::linear(Act::Sigmoid, true, false),
            vec![
                inp_d(&[2, 256], Dist::Uniform(-4.0, 4.0)),
                inp_d(&[4, 256], Dist::Uniform(-0.0625, 0.0625)),
                inp(&[4]),
            ],
        )
        .note("decoder IoU / box head"),
        case(
            Op::linear(Act::Gelu, true, true),
            uniform(&[&[3, 7, 5, 33], &[3, 19, 33], &[3, 19], &[3, 7, 5, 19]]),
        ),
        case(
            Op::linear(Act::Relu, true, false),
            uniform(&[&[100, 256], &[2048, 256], &[2048]]),
        ),
        case(
            Op::linear(Act::None, true, false),
            uniform(&[&[4096, 576], &[1728, 576], &[1728]]),
        )
        .note("Hiera qkv"),
        case(
            Op::linear(Act::None, true, true),
            uniform(&[&[1024, 4608], &[1152, 4608], &[1152], &[1024, 1152]]),
        )
        .tol(1e-4)
        .note("Hiera fc2"),
        case(
            Op::matmul(false, 1.0),
            uniform(&[&[3, 17, 33], &[3, 33, 21]]),
        ),
        case(
            Op::matmul(true, 0.5),
            uniform(&[&[2, 5, 32], &[1, 4096, 32]]),
        )
        .note("shared B"),
        case(
            Op::matmul(false, 1.0),
            uniform(&[&[2, 5, 32], &[2, 32, 65536]]),
        )
        .note("hypernetwork")
        .automatic_only(),
    ];
    if full {
        v.push(
            case(
                Op::linear(Act::Gelu, true, false),
                uniform(&[&[65536, 144], &[576, 144], &[576]]),
            )
            .note("Hiera stage 1 fc1: 151 MB out, split")
            .automatic_only(),
        );
        v.push(
            case(
                Op::linear(Act::Gelu, true, false),
                uniform(&[&[8192, 256], &[1024, 256], &[1024]]),
            )
            .note("fuser fc1"),
        );
    }
    v
}
