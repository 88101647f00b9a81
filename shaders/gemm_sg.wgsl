// GEMM variant for CPU-style adapters with 8-lane subgroups (llvmpipe): one subgroup per
// workgroup computes a 32×32 block of C = act(A·Bᵀ + bias) + R (with the LN prologue, a strip
// of such blocks along N). A rows are loaded once, spread
// over the lanes (4 rows each, vec4 over k), and shared by subgroupBroadcast; each lane owns 4
// output columns and reads its B rows as vec4. Loads per FMA are what limits such drivers, and
// this layout does 64 FMAs per vec4 load. Requires K % 4 == 0, and N % 4 == 0 when B is (K, N)
// (not trans_b: a 1×1 convolution's input, the mask product's upscaled embedding), whose four
// k rows at a lane's columns are already the k-major vec4s the FMAs take.

// @include gemm_common

// vec4 bindings over k (gemm_common.wgsl); B (K×N) as vec4s over n.
alias AV = vec4<f32>;
alias BV = vec4<WT>;
const VW: u32 = 4u;

@compute @workgroup_size(8)
fn gemm_sg8(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(subgroup_invocation_id) lane: u32) {
    let m0 = wid.y * 32u;
    let k4 = p.k / 4u;
    let o = operands(wid.z);
    let n4 = p.n / 4u;
    // The 32-column blocks this workgroup computes: block wid.x; with the LN prologue a strip
    // of ⌈blocks / nwg.x⌉ consecutive blocks, so each row's statistics are computed once per
    // strip, not once per block (the launcher sizes strips under llvmpipe's loop limit).
    var blk0 = wid.x;
    var blk1 = wid.x + 1u;
    if (LN == 1u) {
        let per = ((p.n + 31u) / 32u + nwg.x - 1u) / nwg.x;
        blk0 = wid.x * per;
        blk1 = min(blk0 + per, (p.n + 31u) / 32u);
    }
    // LN prologue: mean and 1/σ of this lane's 4 rows.
    var mu = vec4<f32>(0.0);
    var rs = vec4<f32>(0.0);
    if (LN == 1u) {
        for (var i = 0u; i < 4u; i++) {
            let base = o.a + min(m0 + lane * 4u + i, p.m - 1u) * k4;
            var s = vec4<f32>(0.0);
            for (var kk = 0u; kk < k4; kk++) { s += a_in[base + kk]; }
            let mean = (s.x + s.y + s.z + s.w) / f32(p.k);
            var v = vec4<f32>(0.0);
            for (var kk = 0u; kk < k4; kk++) { let d = a_in[base + kk] - vec4<f32>(mean); v += d * d; }
            mu[i] = mean;
            rs[i] = ln_rstd(v.x + v.y + v.z + v.w);
        }
    }
    for (var blk = blk0; blk < blk1; blk++) {
        let n0 = blk * 32u;
        let col = n0 + lane * 4u;
        var acc: array<vec4<f32>, 32>;
        for (var i = 0u; i < 32u; i++) { acc[i] = vec4<f32>(0.0); }
        for (var kk = 0u; kk < k4; kk++) {
            // This lane's 4 rows of A (rows m0 + 4·lane + i) at k-chunk kk.
            var ar: array<vec4<f32>, 4>;
            for (var i = 0u; i < 4u; i++) {
                let row = m0 + lane * 4u + i;
                ar[i] = select(vec4<f32>(0.0), a_in[o.a + min(row, p.m - 1u) * k4 + kk], row < p.m);
            }
            if (LN == 1u) {
                // Rows past M are never stored: normalising their zeros is harmless.
                let g = lng[kk];
                let bt = lnb[kk];
                for (var i = 0u; i < 4u; i++) { ar[i] = ln_affine(ar[i], mu[i], rs[i], g, bt); }
            }
            // b0..b3: k-major vec4s over this lane's 4 columns at k = 4·kk + 0..3.
            var b0: vec4<f32>;
            var b1: vec4<f32>;
            var b2: vec4<f32>;
            var b3: vec4<f32>;
            if (o.trans_b) {
                // B rows of the 4 columns, transposed.
                var bn: array<vec4<f32>, 4>;
                for (var j = 0u; j < 4u; j++) {
                    let c = col + j;
                    bn[j] = select(vec4<f32>(0.0), vec4<f32>(b_in[o.b + min(c, p.n - 1u) * k4 + kk]), c < p.n);
                }
                b0 = vec4<f32>(bn[0].x, bn[1].x, bn[2].x, bn[3].x);
                b1 = vec4<f32>(bn[0].y, bn[1].y, bn[2].y, bn[3].y);
                b2 = vec4<f32>(bn[0].z, bn[1].z, bn[2].z, bn[3].z);
                b3 = vec4<f32>(bn[0].w, bn[1].w, bn[2].w, bn[3].w);
            } else {
                // Four k rows of B at the 4 columns (N % 4 == 0: the quad is all in or all out).
                let q = min(col / 4u, n4 - 1u);
                let ok = col < p.n;
                let r0 = o.b + 4u * kk * n4 + q;
                b0 = select(vec4<f32>(0.0), vec4<f32>(b_in[r0]), ok);
                b1 = select(vec4<f32>(0.0), vec4<f32>(b_in[r0 + n4]), ok);
                b2 = select(vec4<f32>(0.0), vec4<f32>(b_in[r0 + 2u * n4]), ok);
                b3 = select(vec4<f32>(0.0), vec4<f32>(b_in[r0 + 3u * n4]), ok);
            }
            { let a = subgroupBroadcast(ar[0], 0u); acc[0] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[0])))); }
            { let a = subgroupBroadcast(ar[1], 0u); acc[1] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[1])))); }
            { let a = subgroupBroadcast(ar[2], 0u); acc[2] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[2])))); }
            { let a = subgroupBroadcast(ar[3], 0u); acc[3] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[3])))); }
            { let a = subgroupBroadcast(ar[0], 1u); acc[4] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[4])))); }
            { let a = subgroupBroadcast(ar[1], 1u); acc[5] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[5])))); }
            { let a = subgroupBroadcast(ar[2], 1u); acc[6] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[6])))); }
            { let a = subgroupBroadcast(ar[3], 1u); acc[7] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[7])))); }
            { let a = subgroupBroadcast(ar[0], 2u); acc[8] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[8])))); }
            { let a = subgroupBroadcast(ar[1], 2u); acc[9] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[9])))); }
            { let a = subgroupBroadcast(ar[2], 2u); acc[10] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[10])))); }
            { let a = subgroupBroadcast(ar[3], 2u); acc[11] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[11])))); }
            { let a = subgroupBroadcast(ar[0], 3u); acc[12] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[12])))); }
            { let a = subgroupBroadcast(ar[1], 3u); acc[13] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[13])))); }
            { let a = subgroupBroadcast(ar[2], 3u); acc[14] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[14])))); }
            { let a = subgroupBroadcast(ar[3], 3u); acc[15] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[15])))); }
            { let a = subgroupBroadcast(ar[0], 4u); acc[16] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[16])))); }
            { let a = subgroupBroadcast(ar[1], 4u); acc[17] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[17])))); }
            { let a = subgroupBroadcast(ar[2], 4u); acc[18] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[18])))); }
            { let a = subgroupBroadcast(ar[3], 4u); acc[19] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[19])))); }
            { let a = subgroupBroadcast(ar[0], 5u); acc[20] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[20])))); }
            { let a = subgroupBroadcast(ar[1], 5u); acc[21] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[21])))); }
            { let a = subgroupBroadcast(ar[2], 5u); acc[22] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[22])))); }
            { let a = subgroupBroadcast(ar[3], 5u); acc[23] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[23])))); }
            { let a = subgroupBroadcast(ar[0], 6u); acc[24] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[24])))); }
            { let a = subgroupBroadcast(ar[1], 6u); acc[25] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[25])))); }
            { let a = subgroupBroadcast(ar[2], 6u); acc[26] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[26])))); }
            { let a = subgroupBroadcast(ar[3], 6u); acc[27] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[27])))); }
            { let a = subgroupBroadcast(ar[0], 7u); acc[28] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[28])))); }
            { let a = subgroupBroadcast(ar[1], 7u); acc[29] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[29])))); }
            { let a = subgroupBroadcast(ar[2], 7u); acc[30] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[30])))); }
            { let a = subgroupBroadcast(ar[3], 7u); acc[31] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[31])))); }
        }
        let e = epilogue_of(wid.z);
        for (var r = 0u; r < 32u; r++) {
            let gm = m0 + r;
            if (gm >= p.m) { break; }
            for (var j = 0u; j < 4u; j++) {
                let gn = col + j;
                if (gn >= p.n) { break; }
                epilogue_store(e, gm, gn, acc[r][j]);
            }
        }
    }
}
