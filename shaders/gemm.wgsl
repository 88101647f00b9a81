// Batched GEMM with fused epilogue:
//   C[b] = act(alpha · A[b]·op(B[b]) + bias) + R[b]
// A (M×K) row-major, B either (N×K) ("trans_b", a Linear weight) or (K×N), f32 accumulation.
// 64×64 output tile per 256-thread workgroup, 4×4 register tile per thread, K tiles of 16 staged
// in workgroup memory. Any M/N/K (edges zero-filled). B may be f16 (`WT`), A and C are f32.

// @include gemm_common

// Scalar bindings (gemm_common.wgsl).
alias AV = f32;
alias BV = WT;
const VW: u32 = 1u;

const TM: u32 = 64u;
const TN: u32 = 64u;
const TK: u32 = 16u;

var<workgroup> As: array<vec4<f32>, 256>;  // [k][m/4]: 16 × 16 vec4
var<workgroup> Bs: array<vec4<f32>, 256>;  // [k][n/4]
var<workgroup> ln_mu: array<f32, 64>;      // LN prologue: mean and 1/σ of the tile's rows
var<workgroup> ln_rs: array<f32, 64>;
var<workgroup> ln_part: array<f32, 256>;   // the four partial sums of each row

// B elements (gn0 + j, gk), j = 0..3, as f32 (b_elem's strides sn, sk).
fn b_quad(b: u32, gn0: u32, gk: u32, sn: u32, sk: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) { v[j] = f32(b_elem(b, gn0 + j, gk, sn, sk)); }
    return v;
}

@compute @workgroup_size(256)
fn gemm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let tx = lid % 16u;
    let ty = lid / 16u;
    let n0 = wid.x * TN;
    let m0 = wid.y * TM;
    let o = operands(wid.z);

    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i++) { acc[i] = vec4<f32>(0.0); }

    // LN prologue: 4 invocations per row (k interleaved by 4), two passes, the four partial
    // sums added in workgroup memory in one fixed order.
    if (LN == 1u) {
        let r = lid / 4u;
        let part = lid % 4u;
        let q = lid & ~3u;
        let base = o.a + min(m0 + r, p.m - 1u) * p.k;
        var s = 0.0;
        for (var i = part; i < p.k; i += 4u) { s += a_in[base + i]; }
        ln_part[lid] = s;
        workgroupBarrier();
        let mean = (ln_part[q] + ln_part[q + 1u] + ln_part[q + 2u] + ln_part[q + 3u]) / f32(p.k);
        workgroupBarrier();
        var v = 0.0;
        for (var i = part; i < p.k; i += 4u) { let d = a_in[base + i] - mean; v += d * d; }
        ln_part[lid] = v;
        workgroupBarrier();
        let ss = ln_part[q] + ln_part[q + 1u] + ln_part[q + 2u] + ln_part[q + 3u];
        if (part == 0u) {
            ln_mu[r] = mean;
            ln_rs[r] = ln_rstd(ss);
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
                    v[j] = a_in[o.a + gm * p.k + gk];
                    if (LN == 1u) {
                        let r = r4 * 4u + j;
                        v[j] = ln_affine(v[j], ln_mu[r], ln_rs[r], lng[gk], lnb[gk]);
                    }
                }
            }
            As[kk * 16u + r4] = v;
        }
        // B tile: 16 k × 64 n (read along k when B is (N×K), along n otherwise).
        if (o.trans_b) {
            let kk = lid % 16u;
            let c4 = lid / 16u;
            Bs[kk * 16u + c4] = b_quad(o.b, n0 + c4 * 4u, k0 + kk, p.k, 1u);
        } else {
            let c4 = lid % 16u;
            let kk = lid / 16u;
            Bs[kk * 16u + c4] = b_quad(o.b, n0 + c4 * 4u, k0 + kk, 1u, p.n);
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

    let e = epilogue_of(wid.z);
    for (var i = 0u; i < 4u; i++) {
        let gm = m0 + ty * 4u + i;
        if (gm >= p.m) { continue; }
        for (var j = 0u; j < 4u; j++) {
            let gn = n0 + tx * 4u + j;
            if (gn < p.n) { epilogue_store(e, gm, gn, acc[i][j]); }
        }
    }
}
