// Batched GEMM with fused epilogue:
//   C[b] = act(alpha · A[b]·op(B[b]) + bias) + R[b]
// A (M×K) row-major, B either (N×K) ("trans_b", a Linear weight) or (K×N), f32 accumulation.
// 64×64 output tile per 256-thread workgroup, 4×4 register tile per thread, K tiles of 16 staged
// in workgroup memory. Any M/N/K (edges zero-filled). B may be f16 (`WT`), A and C are f32.

// The weight element type: f32, or f16 for f16 weights (launcher `// @define`, which then
// also adds `enable f16;`); read into f32 registers, accumulation stays f32.
alias WT = f32; // @define WT
// The LayerNorm prologue (gemm_common.wgsl): 1 = on.
const LN: u32 = 0u; // @define LN

@group(0) @binding(0) var<storage, read> A: array<f32>;
@group(0) @binding(1) var<storage, read> B: array<WT>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read> R: array<f32>;
@group(0) @binding(4) var<storage, read_write> C: array<f32>;
@group(0) @binding(5) var<storage, read> lng: array<f32>;
@group(0) @binding(6) var<storage, read> lnb: array<f32>;

const TM: u32 = 64u;
const TN: u32 = 64u;
const TK: u32 = 16u;

var<workgroup> As: array<vec4<f32>, 256>;  // [k][m/4]: 16 × 16 vec4
var<workgroup> Bs: array<vec4<f32>, 256>;  // [k][n/4]
var<workgroup> ln_mu: array<f32, 64>;      // LN prologue: mean and 1/σ of the tile's rows
var<workgroup> ln_rs: array<f32, 64>;
var<workgroup> ln_part: array<f32, 256>;   // the four partial sums of each row

// @include nan
// @include erf
// @include gemm_common

@compute @workgroup_size(256)
fn gemm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let tx = lid % 16u;
    let ty = lid / 16u;
    let n0 = wid.x * TN;
    let m0 = wid.y * TM;
    let bat = wid.z;
    let a_base = bat * p.a_bs;
    let b_base = (p.g0 + bat) * p.b_bs;
    let c_base = bat * p.c_bs;
    let trans_b = (p.flags & 4u) != 0u;

    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i++) { acc[i] = vec4<f32>(0.0); }

    // LN prologue: 4 invocations per row (k interleaved by 4), two passes, the four partial
    // sums added in workgroup memory in one fixed order.
    if (LN == 1u) {
        let r = lid / 4u;
        let part = lid % 4u;
        let q = lid & ~3u;
        let base = a_base + min(m0 + r, p.m - 1u) * p.k;
        var s = 0.0;
        for (var i = part; i < p.k; i += 4u) { s += A[base + i]; }
        ln_part[lid] = s;
        workgroupBarrier();
        let mean = (ln_part[q] + ln_part[q + 1u] + ln_part[q + 2u] + ln_part[q + 3u]) / f32(p.k);
        workgroupBarrier();
        var v = 0.0;
        for (var i = part; i < p.k; i += 4u) { let d = A[base + i] - mean; v += d * d; }
        ln_part[lid] = v;
        workgroupBarrier();
        let var_ = (ln_part[q] + ln_part[q + 1u] + ln_part[q + 2u] + ln_part[q + 3u]) / f32(p.k);
        if (part == 0u) {
            ln_mu[r] = mean;
            ln_rs[r] = 1.0 / sqrt(var_ + p.eps);
        }
        workgroupBarrier();
    }

    let ktiles = (p.k + TK - 1u) / TK;
    for (var kt = 0u; kt < ktiles; kt++) {
        let k0 = kt * TK;
        // A tile: 64 rows × 16 k. Thread loads 4 consecutive rows at one k.
        {
            let kk = lid % 16u;
            let r4 = lid / 16u;              // 0..15: rows r4*4 .. r4*4+3
            let gk = k0 + kk;
            var v = vec4<f32>(0.0);
            for (var j = 0u; j < 4u; j++) {
                let gm = m0 + r4 * 4u + j;
                if (gm < p.m && gk < p.k) {
                    v[j] = A[a_base + gm * p.k + gk];
                    if (LN == 1u) {
                        let r = r4 * 4u + j;
                        v[j] = (v[j] - ln_mu[r]) * ln_rs[r] * lng[gk] + lnb[gk];
                    }
                }
            }
            As[kk * 16u + r4] = v;
        }
        // B tile: 16 k × 64 n.
        if (trans_b) {
            let kk = lid % 16u;
            let c4 = lid / 16u;
            let gk = k0 + kk;
            var v = vec4<f32>(0.0);
            for (var j = 0u; j < 4u; j++) {
                let gn = n0 + c4 * 4u + j;
                if (gn < p.n && gk < p.k) { v[j] = f32(B[b_base + gn * p.k + gk]); }
            }
            Bs[kk * 16u + c4] = v;
        } else {
            let c4 = lid % 16u;
            let kk = lid / 16u;
            let gk = k0 + kk;
            var v = vec4<f32>(0.0);
            for (var j = 0u; j < 4u; j++) {
                let gn = n0 + c4 * 4u + j;
                if (gn < p.n && gk < p.k) { v[j] = f32(B[b_base + gk * p.n + gn]); }
            }
            Bs[kk * 16u + c4] = v;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            let a = As[kk * 16u + ty];
            let b = Bs[kk * 16u + tx];
            acc[0] = fma(vec4<f32>(a.x), b, acc[0]);
            acc[1] = fma(vec4<f32>(a.y), b, acc[1]);
            acc[2] = fma(vec4<f32>(a.z), b, acc[2]);
            acc[3] = fma(vec4<f32>(a.w), b, acc[3]);
        }
        workgroupBarrier();
    }

    let act = (p.flags >> 4u) & 3u;
    let has_bias = (p.flags & 1u) != 0u;
    let bb = bias_base(bat);
    let has_res = (p.flags & 2u) != 0u;
    for (var i = 0u; i < 4u; i++) {
        let gm = m0 + ty * 4u + i;
        if (gm >= p.m) { continue; }
        for (var j = 0u; j < 4u; j++) {
            let gn = n0 + tx * 4u + j;
            if (gn >= p.n) { continue; }
            var v = acc[i][j] * p.alpha;
            if (has_bias) { v += bias[bias_index(bb, gm, gn)]; }
            v = epilogue(v, act);
            let ci = c_base + gm * p.n + gn;
            if (has_res) { v += R[ci]; }
            C[ci] = v;
        }
    }
}
