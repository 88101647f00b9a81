//! The FLOP and byte count of the `shaders/gemm*.wgsl` dispatches, from their `Params` block
//! (`gemm::Params`: m, n, k, flags, batch strides; the batch is the grid's z). Kept beside
//! `gemm.rs`, one cost model shared by the five GEMM variants.

use super::gemm::{GemmFlags, Params};
use crate::gpu::roofline::{read_params, Work};

pub(crate) fn cost(_entry: &str, imm: &[u8], groups: [u32; 3]) -> Work {
    let Some(p) = read_params::<Params>(imm) else {
        return Work::default();
    };
    let (m, n, k, batch) = (p.m as f64, p.n as f64, p.k as f64, groups[2] as f64);
    let f = GemmFlags::from_bits_retain(p.flags);
    let bias = match (
        f.contains(GemmFlags::BIAS),
        f.contains(GemmFlags::BIAS_PER_GROUP),
        f.contains(GemmFlags::BIAS_PER_ROW),
    ) {
        (false, _, _) => 0.0,
        (true, _, true) => m,
        (true, false, false) => n,
        (true, true, false) => batch * n,
    };
    let res = if f.contains(GemmFlags::RESIDUAL) {
        batch * m * n
    } else {
        0.0
    };
    // A shared over the batch (a 1×1 convolution's weight) is read once; B likewise.
    let a_mats = if p.a_bs != 0 { batch } else { 1.0 };
    let b_mats = if p.b_bs != 0 { batch } else { 1.0 };
    // The LN prologue reads each row of A twice more, plus γ and β.
    let ln = if f.contains(GemmFlags::LN) {
        2.0 * a_mats * m * k + 2.0 * k
    } else {
        0.0
    };
    Work {
        flops: 2.0 * m * n * k * batch,
        bytes: Some(4.0 * (a_mats * m * k + b_mats * n * k + batch * m * n + bias + res + ln)),
    }
}
