// Shared by every GEMM variant (gemm, gemm_sg, gemm_simt, gemm_coop): the parameter block (one
// layout, `Params` in src/kernels/gemm.rs) and the fused activation of the epilogue.
// Needs the `nan` and `erf` includes.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,      // bit0 bias, bit1 residual, bit2 trans_b, bits 4..5 act (0 none, 1 gelu, 2 relu)
    a_bs: u32,       // batch strides in elements (0 = shared)
    b_bs: u32,
    c_bs: u32,
    alpha: f32,
}

var<immediate> p: Params;

fn epilogue(v: f32, act: u32) -> f32 {
    if (act == 1u) { return gelu(v); }
    if (act == 2u) { return relu_nan(v); }
    return v;
}
