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
                     // output channel) instead of per column, bit7 the LN prologue is
                     // on (for the cost model; the kernels follow the LN define)
    a_bs: u32,       // batch strides in elements (0 = shared)
    b_bs: u32,
    c_bs: u32,
    alpha: f32,
    g0: u32,         // group of grid z = 0 (grouped linear split in chunks): B and bias rows
                     // are read at group g0 + z; A, C and R ranges are bound per chunk
    eps: f32,        // LayerNorm epsilon of the LN prologue (LN = 1)
}

// LN = 1 (`// @define LN`): the LayerNorm prologue. Each A row is normalised over its K elements (biased
// variance, two passes, as norm.wgsl) and scaled by `lng`/`lnb` (bindings 5, 6) as it is
// loaded: C = act(alpha · LN(A)·op(B) + bias) + R in one launch, no LN(A) tensor. The rows'
// statistics are computed by the workgroup that owns them: two more passes over its A rows,
// once per column block (gemm, gemm_simt, gemm_coop; the launcher fuses those only for narrow
// N) or once per strip of blocks (gemm_sg). Zero padding past K stays zero; rows past M are
// normalised too but never stored. (`const LN` is declared in each GEMM shader: defines apply to a shader's own lines.)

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
