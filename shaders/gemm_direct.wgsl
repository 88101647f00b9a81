// GEMM variant for CPU-style adapters without 8-lane subgroups (SwiftShader natively, any
// software adapter in a browser): C = act(alpha · A·op(B) + bias) + R with no workgroup memory
// and no barrier. Each invocation computes a 4×4 block of C from its own vec4 loads (4 A rows
// and 4 B columns per k quad: 16 FMAs of vec4 per 8 loads); 64 invocations cover a 32×32 block.
// On such drivers workgroup memory is ordinary memory and a barrier switches every invocation
// of the workgroup, and where the API zero-initialises workgroup memory (WebGPU) SwiftShader
// has every 4-lane group store each whole variable, each followed by a barrier: the staged
// kernels (gemm, gemm_simt) pay that per workgroup, this one does not.
// Requires K % 4 == 0, and N % 4 == 0 when B is (K×N) (the launcher falls back to the tiled
// kernel otherwise). Rows and columns past M and N are loaded clamped and never stored.

// @include gemm_common

// vec4 bindings over k (gemm_common.wgsl); B (K×N) as vec4s over n.
alias AV = vec4<f32>;
alias BV = vec4<WT>;
const VW: u32 = 4u;

// C += a (4 k values of one row) · the k-major quads b0..b3 (4 columns each).
fn dot4(acc: vec4<f32>, a: vec4<f32>, b0: vec4<f32>, b1: vec4<f32>, b2: vec4<f32>, b3: vec4<f32>) -> vec4<f32> {
    return fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc))));
}

@compute @workgroup_size(64)
fn gemm_direct(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let row = wid.y * 32u + (lid / 8u) * 4u;
    let col = wid.x * 32u + (lid % 8u) * 4u;
    let k4 = p.k / 4u;
    let n4 = p.n / 4u;
    let o = operands(wid.z);
    let last = p.m - 1u;
    let a0 = o.a + min(row, last) * k4;
    let a1 = o.a + min(row + 1u, last) * k4;
    let a2 = o.a + min(row + 2u, last) * k4;
    let a3 = o.a + min(row + 3u, last) * k4;
    // LN prologue: mean and 1/σ of the 4 rows (two passes, as norm.wgsl).
    var mu = vec4<f32>(0.0);
    var rs = vec4<f32>(0.0);
    if (LN == 1u) {
        var s0 = vec4<f32>(0.0);
        var s1 = vec4<f32>(0.0);
        var s2 = vec4<f32>(0.0);
        var s3 = vec4<f32>(0.0);
        for (var kk = 0u; kk < k4; kk++) {
            s0 += a_in[a0 + kk];
            s1 += a_in[a1 + kk];
            s2 += a_in[a2 + kk];
            s3 += a_in[a3 + kk];
        }
        let one = vec4<f32>(1.0);
        mu = vec4<f32>(dot(s0, one), dot(s1, one), dot(s2, one), dot(s3, one)) / f32(p.k);
        var v0 = vec4<f32>(0.0);
        var v1 = vec4<f32>(0.0);
        var v2 = vec4<f32>(0.0);
        var v3 = vec4<f32>(0.0);
        for (var kk = 0u; kk < k4; kk++) {
            let d0 = a_in[a0 + kk] - vec4<f32>(mu.x);
            let d1 = a_in[a1 + kk] - vec4<f32>(mu.y);
            let d2 = a_in[a2 + kk] - vec4<f32>(mu.z);
            let d3 = a_in[a3 + kk] - vec4<f32>(mu.w);
            v0 += d0 * d0;
            v1 += d1 * d1;
            v2 += d2 * d2;
            v3 += d3 * d3;
        }
        rs = vec4<f32>(ln_rstd(dot(v0, one)), ln_rstd(dot(v1, one)), ln_rstd(dot(v2, one)), ln_rstd(dot(v3, one)));
    }
    // B: the 4 columns' rows (N×K), clamped; or the column quad of (K×N) B.
    let lastn = p.n - 1u;
    let b0r = o.b + min(col, lastn) * k4;
    let b1r = o.b + min(col + 1u, lastn) * k4;
    let b2r = o.b + min(col + 2u, lastn) * k4;
    let b3r = o.b + min(col + 3u, lastn) * k4;
    let bq = o.b + min(col / 4u, max(n4, 1u) - 1u);
    var c0 = vec4<f32>(0.0);
    var c1 = vec4<f32>(0.0);
    var c2 = vec4<f32>(0.0);
    var c3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < k4; kk++) {
        var x0 = a_in[a0 + kk];
        var x1 = a_in[a1 + kk];
        var x2 = a_in[a2 + kk];
        var x3 = a_in[a3 + kk];
        if (LN == 1u) {
            let g = lng[kk];
            let bt = lnb[kk];
            x0 = ln_affine(x0, mu.x, rs.x, g, bt);
            x1 = ln_affine(x1, mu.y, rs.y, g, bt);
            x2 = ln_affine(x2, mu.z, rs.z, g, bt);
            x3 = ln_affine(x3, mu.w, rs.w, g, bt);
        }
        // q0..q3: k-major quads over the 4 columns at k = 4·kk + 0..3.
        var q0: vec4<f32>;
        var q1: vec4<f32>;
        var q2: vec4<f32>;
        var q3: vec4<f32>;
        if (o.trans_b) {
            let r0 = vec4<f32>(b_in[b0r + kk]);
            let r1 = vec4<f32>(b_in[b1r + kk]);
            let r2 = vec4<f32>(b_in[b2r + kk]);
            let r3 = vec4<f32>(b_in[b3r + kk]);
            q0 = vec4<f32>(r0.x, r1.x, r2.x, r3.x);
            q1 = vec4<f32>(r0.y, r1.y, r2.y, r3.y);
            q2 = vec4<f32>(r0.z, r1.z, r2.z, r3.z);
            q3 = vec4<f32>(r0.w, r1.w, r2.w, r3.w);
        } else {
            let r = bq + 4u * kk * n4;
            q0 = vec4<f32>(b_in[r]);
            q1 = vec4<f32>(b_in[r + n4]);
            q2 = vec4<f32>(b_in[r + 2u * n4]);
            q3 = vec4<f32>(b_in[r + 3u * n4]);
        }
        c0 = dot4(c0, x0, q0, q1, q2, q3);
        c1 = dot4(c1, x1, q0, q1, q2, q3);
        c2 = dot4(c2, x2, q0, q1, q2, q3);
        c3 = dot4(c3, x3, q0, q1, q2, q3);
    }
    let e = epilogue_of(wid.z);
    for (var i = 0u; i < 4u; i++) {
        let gm = row + i;
        if (gm >= p.m) { break; }
        var c = c0;
        if (i == 1u) { c = c1; }
        if (i == 2u) { c = c2; }
        if (i == 3u) { c = c3; }
        for (var j = 0u; j < 4u; j++) {
            let gn = col + j;
            if (gn >= p.n) { break; }
            epilogue_store(e, gm, gn, c[j]);
        }
    }
}
