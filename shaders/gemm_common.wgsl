// Shared by every GEMM variant (gemm, gemm_sg, gemm_simt, gemm_coop): the parameter block (one
// layout, `Params` in src/kernels/gemm.rs) and the fused activation of the epilogue.
// Needs the `nan` and `erf` includes (`erf` also holds `sigmoid`).

struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,      // bit0 bias, bit1 residual, bit2 trans_b, bit3 bias per group (row g of a
                     // (G, N) bias), bits 4..5 act (0 none, 1 gelu, 2 relu,
                     // 3 sigmoid), bit6 bias per row (bias[m]: a 1×1 convolution's
                     // output channel) instead of per column
    a_bs: u32,       // batch strides in elements (0 = shared)
    b_bs: u32,
    c_bs: u32,
    alpha: f32,
    g0: u32,         // group of grid z = 0 (grouped linear split in chunks): B and bias rows
                     // are read at group g0 + z; A, C and R ranges are bound per chunk
}

var<immediate> p: Params;

// Offset of group `z`'s bias row (0 unless flags bit 3).
fn bias_base(z: u32) -> u32 {
    return select(0u, (p.g0 + z) * p.n, (p.flags & 8u) != 0u);
}

// Index of the bias of output (gm, gn), `bb` = bias_base(z).
fn bias_index(bb: u32, gm: u32, gn: u32) -> u32 {
    return select(bb + gn, gm, (p.flags & 64u) != 0u);
}

fn epilogue(v: f32, act: u32) -> f32 {
    return activation(v, act);
}
