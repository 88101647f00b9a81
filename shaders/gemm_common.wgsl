// Shared by every GEMM variant (gemm, gemm_sg, gemm_simt, gemm_coop): the `WT` (wt.wgsl) and
// `LN` defines, the parameter block (one layout, `Params` in src/kernels/gemm.rs), the
// bindings, the batch offsets, the LN prologue's arithmetic and the fused epilogue. The
// including shader declares the element types of its bindings: `AV` for A, γ and β (f32 or
// vec4<f32>), `BV` for B (WT or vec4<WT>), and `VW`, the f32 / WT elements in one (1 or 4).

// @include erf
// @include flags
// @include wt

// LN = 1 (`// @define LN`): the LayerNorm prologue. Each A row is normalised over its K elements (biased
// variance, two passes, as norm.wgsl) and scaled by `lng`/`lnb` (bindings 5, 6) as it is
// loaded: C = act(alpha · LN(A)·op(B) + bias) + R in one launch, no LN(A) tensor. The rows'
// statistics are computed by the workgroup that owns them: two more passes over its A rows,
// once per column block (gemm, gemm_simt, gemm_coop; the launcher fuses those only for narrow
// N) or once per strip of blocks (gemm_sg). Zero padding past K stays zero; rows past M are
// normalised too but never stored.
const LN: u32 = 0u; // @define LN

struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,      // FLAG_* (flags.wgsl)
    a_bs: u32,       // batch strides in elements (0 = shared)
    b_bs: u32,
    c_bs: u32,
    alpha: f32,
    g0: u32,         // group of grid z = 0 (grouped linear split in chunks): B and bias rows
                     // are read at group g0 + z; A, C and R ranges are bound per chunk
    eps: f32,        // LayerNorm epsilon of the LN prologue (LN = 1)
}

var<immediate> p: Params;

// C = act(alpha · A·op(B) + bias) + R, A (M×K) row-major, B (N×K) (FLAG_TRANS_B, a Linear
// weight) or (K×N). (Not named A, B, C: those are the matrix roles of cooperative matrices.)
@group(0) @binding(0) var<storage, read> a_in: array<AV>;
@group(0) @binding(1) var<storage, read> b_in: array<BV>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read> R: array<f32>;
@group(0) @binding(4) var<storage, read_write> c_out: array<f32>;
@group(0) @binding(5) var<storage, read> lng: array<AV>;
@group(0) @binding(6) var<storage, read> lnb: array<AV>;

// Where batch z's A and B (group g0 + z) start, in AVs and BVs, and B's layout.
struct Operands {
    a: u32,
    b: u32,
    trans_b: bool,
}

fn operands(z: u32) -> Operands {
    return Operands(z * p.a_bs / VW, (p.g0 + z) * p.b_bs / VW, (p.flags & FLAG_TRANS_B) != 0u);
}

// B element (gn, gk) of the scalar kernels (VW = 1), 0 past N or K: at b + gn·sn + gk·sk
// (trans_b: sn = K, sk = 1; else sn = 1, sk = N).
fn b_elem(b: u32, gn: u32, gk: u32, sn: u32, sk: u32) -> BV {
    var v = BV(0.0);
    if (gn < p.n && gk < p.k) { v = b_in[b + gn * sn + gk * sk]; }
    return v;
}

// The LN prologue's 1/σ of a row whose squared deviations from its mean sum to `ss` (biased
// variance ss / K).
fn ln_rstd(ss: f32) -> f32 {
    return 1.0 / sqrt(ss / f32(p.k) + p.eps);
}

// The LN prologue's normalisation of A value(s) `v` of a row of mean `mu` and 1/σ `rs`, with
// γ `g` and β `b` at their k.
fn ln_affine(v: AV, mu: f32, rs: f32, g: AV, b: AV) -> AV {
    return (v - AV(mu)) * AV(rs) * g + b;
}

// The epilogue of batch z, decoded once per invocation.
struct Epilogue {
    act: u32,       // ACT_* (erf.wgsl)
    bias: bool,
    bias_row: bool, // bias[gm] (FLAG_BIAS_PER_ROW), else bias[bb + gn]
    bb: u32,        // the bias row: group g0 + z's with FLAG_BIAS_PER_GROUP, else 0
    res: bool,
    c: u32,         // where batch z's C (and R) start
}

fn epilogue_of(z: u32) -> Epilogue {
    return Epilogue(
        (p.flags & FLAG_ACT) >> FLAG_ACT_SHIFT,
        (p.flags & FLAG_BIAS) != 0u,
        (p.flags & FLAG_BIAS_PER_ROW) != 0u,
        select(0u, (p.g0 + z) * p.n, (p.flags & FLAG_BIAS_PER_GROUP) != 0u),
        (p.flags & FLAG_RESIDUAL) != 0u,
        z * p.c_bs,
    );
}

// Stores output (gm, gn) (inside M×N) of the accumulated product `acc`.
fn epilogue_store(e: Epilogue, gm: u32, gn: u32, acc: f32) {
    var v = acc * p.alpha;
    if (e.bias) { v += bias[select(e.bb + gn, gm, e.bias_row)]; }
    v = activation(v, e.act);
    let ci = e.c + gm * p.n + gn;
    if (e.res) { v += R[ci]; }
    c_out[ci] = v;
}
