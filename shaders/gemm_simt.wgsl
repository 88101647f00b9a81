// GPU-class SIMT GEMM (f32 accumulation; B f32 or f16, `WT`) with the fused epilogue of gemm.wgsl:
//   C[b] = act(alpha · A[b]·op(B[b]) + bias) + R[b]
// A (M×K) row-major, B either (N×K) ("trans_b", a Linear weight) or (K×N).
// 256 invocations per workgroup compute a 128×TN block (TN = 128 or 64, `// @define`), each
// 8 rows × RN columns (RN = TN/16: 8×8 or 8×4 outputs per invocation), as two 4-row halves
// 64 rows apart and RN/4 vec4 column groups 64 columns apart, so a warp's workgroup reads are
// broadcasts (A) or 16 consecutive vec4s (B). K advances in tiles of TK = 8: global loads are
// vec4 (requires K % 4 == 0, and N % 4 == 0 when B is (K×N); the launcher falls back to the
// tiled kernel otherwise), staged k-major in double-buffered workgroup memory with one vec4 of
// padding per k row (the transposing scalar stores of two invocations that share a row but
// not a k quad land in different banks). The next tile's loads are issued before the current
// tile's FMAs; one barrier per tile. M and N edges are zero-filled and bounds-checked.

// @include gemm_common

// vec4 bindings (gemm_common.wgsl): A and (N×K) B over k, (K×N) B over n.
alias AV = vec4<f32>;
alias BV = vec4<WT>;
const VW: u32 = 4u;

const TM: u32 = 128u;
const TN: u32 = 128u; // @define TN (128 or 64)
const CG: u32 = TN / 64u;   // vec4 column groups per invocation (RN = 4·CG)
const TK: u32 = 8u;
const LDA: u32 = TM / 4u + 1u;  // vec4s per k row of As (padded)
const LDB: u32 = TN / 4u + 1u;
const ASZ: u32 = TK * LDA;      // one buffer
const BSZ: u32 = TK * LDB;

var<workgroup> As: array<vec4<f32>, 2u * ASZ>;  // [buf][k][m/4]
var<workgroup> Bs: array<vec4<f32>, 2u * BSZ>;  // [buf][k][n/4]
var<workgroup> ln_part: array<f32, 256>;        // LN prologue: the two halves of each row's sums

// The A vec4 at row gm, k quad kq (K = 4·k4), LN-normalised; 0 outside A.
fn load_a(a: u32, gm: u32, kq: u32, k4: u32, mean: f32, rs: f32) -> vec4<f32> {
    var ra = vec4<f32>(0.0);
    if (gm < p.m && kq < k4) {
        ra = a_in[a + gm * k4 + kq];
        if (LN == 1u) { ra = ln_affine(ra, mean, rs, lng[kq], lnb[kq]); }
    }
    return ra;
}

// The B vec4 of (N×K) B at row gn, k quad kq, or of (K×N) B at k row gk, n quad gq (N = 4·n4);
// 0 outside B.
fn load_b(o: Operands, gn: u32, kq: u32, gk: u32, gq: u32, k4: u32, n4: u32) -> vec4<f32> {
    var rb = vec4<f32>(0.0);
    if (o.trans_b) {
        if (gn < p.n && kq < k4) { rb = vec4<f32>(b_in[o.b + gn * k4 + kq]); }
    } else {
        if (gk < p.k && gq < n4) { rb = vec4<f32>(b_in[o.b + gk * n4 + gq]); }
    }
    return rb;
}

@compute @workgroup_size(256)
fn gemm_simt(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let tx = lid % 16u;
    let ty = lid / 16u;
    let n0 = wid.x * TN;
    let m0 = wid.y * TM;
    let k4 = p.k / 4u;
    let o = operands(wid.z);
    let n4 = p.n / 4u;

    // Staging roles. A: row lid/2, k quad lid%2 (128 rows × 2 quads = 256 vec4s).
    let a_row = lid / 2u;
    let a_q = lid % 2u;
    // B (N×K): like A over TN rows (first TN·2 invocations).
    // B (K×N): k row lid / (TN/4), n quad lid % (TN/4) (first TN·2 invocations).
    let b_active = lid < TN * 2u;
    let bt_row = lid / 2u;
    let bt_q = lid % 2u;
    let bn_k = lid / (TN / 4u);
    let bn_q = lid % (TN / 4u);

    var acc: array<vec4<f32>, 16>;
    for (var i = 0u; i < 16u; i++) { acc[i] = vec4<f32>(0.0); }

    // LN prologue: the two invocations that stage row a_row (quads a_q, a_q + 2, …) sum half
    // of it each; both add the two halves in the same order, so both hold the row's mean and
    // 1/σ, and normalise the quads they load.
    var ln_mean = 0.0;
    var ln_rs = 0.0;
    if (LN == 1u) {
        let base = o.a + min(m0 + a_row, p.m - 1u) * k4;
        var s = vec4<f32>(0.0);
        for (var q = a_q; q < k4; q += 2u) { s += a_in[base + q]; }
        ln_part[lid] = s.x + s.y + s.z + s.w;
        workgroupBarrier();
        ln_mean = (ln_part[lid & ~1u] + ln_part[lid | 1u]) / f32(p.k);
        workgroupBarrier();
        var v = vec4<f32>(0.0);
        for (var q = a_q; q < k4; q += 2u) { let d = a_in[base + q] - vec4<f32>(ln_mean); v += d * d; }
        ln_part[lid] = v.x + v.y + v.z + v.w;
        workgroupBarrier();
        ln_rs = ln_rstd(ln_part[lid & ~1u] + ln_part[lid | 1u]);
    }

    let ktiles = (p.k + TK - 1u) / TK;
    // Tile 0 into registers.
    var ra = load_a(o.a, m0 + a_row, a_q, k4, ln_mean, ln_rs);
    var rb = vec4<f32>(0.0);
    if (b_active) { rb = load_b(o, n0 + bt_row, bt_q, bn_k, n0 / 4u + bn_q, k4, n4); }
    for (var kt = 0u; kt < ktiles; kt++) {
        let cur = kt % 2u;
        // Registers → workgroup buffer `cur` (k-major; A and B (N×K) transposed on the way).
        {
            let ab = cur * ASZ;
            for (var j = 0u; j < 4u; j++) {
                As[ab + (a_q * 4u + j) * LDA + a_row / 4u][a_row % 4u] = ra[j];
            }
            if (b_active) {
                let bb = cur * BSZ;
                if (o.trans_b) {
                    for (var j = 0u; j < 4u; j++) {
                        Bs[bb + (bt_q * 4u + j) * LDB + bt_row / 4u][bt_row % 4u] = rb[j];
                    }
                } else {
                    Bs[bb + bn_k * LDB + bn_q] = rb;
                }
            }
        }
        workgroupBarrier();
        // Next tile's global loads, in flight during this tile's FMAs.
        if (kt + 1u < ktiles) {
            let kq0 = (kt + 1u) * (TK / 4u);
            ra = load_a(o.a, m0 + a_row, kq0 + a_q, k4, ln_mean, ln_rs);
            rb = vec4<f32>(0.0);
            if (b_active) {
                rb = load_b(o, n0 + bt_row, kq0 + bt_q, (kt + 1u) * TK + bn_k, n0 / 4u + bn_q, k4, n4);
            }
        }
        let ab = cur * ASZ;
        let bb = cur * BSZ;
        for (var kk = 0u; kk < TK; kk++) {
            let a0 = As[ab + kk * LDA + ty];
            let a1 = As[ab + kk * LDA + 16u + ty];
            for (var g = 0u; g < CG; g++) {
                let b = Bs[bb + kk * LDB + g * 16u + tx];
                acc[g * 8u + 0u] = fma(vec4<f32>(a0.x), b, acc[g * 8u + 0u]);
                acc[g * 8u + 1u] = fma(vec4<f32>(a0.y), b, acc[g * 8u + 1u]);
                acc[g * 8u + 2u] = fma(vec4<f32>(a0.z), b, acc[g * 8u + 2u]);
                acc[g * 8u + 3u] = fma(vec4<f32>(a0.w), b, acc[g * 8u + 3u]);
                acc[g * 8u + 4u] = fma(vec4<f32>(a1.x), b, acc[g * 8u + 4u]);
                acc[g * 8u + 5u] = fma(vec4<f32>(a1.y), b, acc[g * 8u + 5u]);
                acc[g * 8u + 6u] = fma(vec4<f32>(a1.z), b, acc[g * 8u + 6u]);
                acc[g * 8u + 7u] = fma(vec4<f32>(a1.w), b, acc[g * 8u + 7u]);
            }
        }
        // Buffer `cur` is written again two tiles later, after the next barrier: one
        // barrier per tile suffices.
    }

    let e = epilogue_of(wid.z);
    for (var g = 0u; g < CG; g++) {
        for (var i = 0u; i < 8u; i++) {
            let gm = m0 + (i / 4u) * 64u + ty * 4u + i % 4u;
            if (gm >= p.m) { continue; }
            for (var j = 0u; j < 4u; j++) {
                let gn = n0 + g * 64u + tx * 4u + j;
                if (gn < p.n) { epilogue_store(e, gm, gn, acc[g * 8u + i][j]); }
            }
        }
    }
}
