// The convolutions' `*_sg8` / `*_sg8w` variants for adapters with 8-lane subgroups (see
// conv_gemm.wgsl for the product): one subgroup per 32×32 block, the A values shared by
// subgroupBroadcast.

// @include conv_common

// acc[4·s + i] += A[row 4·s + i] · bv for the rows lane s holds in `av`.
fn mac_sg8(acc: ptr<function, array<vec4<f32>, 32>>, av: vec4<f32>, bv: vec4<f32>) {
    { let a = subgroupBroadcast(av, 0u); (*acc)[0] = fma(vec4<f32>(a.x), bv, (*acc)[0]); (*acc)[1] = fma(vec4<f32>(a.y), bv, (*acc)[1]); (*acc)[2] = fma(vec4<f32>(a.z), bv, (*acc)[2]); (*acc)[3] = fma(vec4<f32>(a.w), bv, (*acc)[3]); }
    { let a = subgroupBroadcast(av, 1u); (*acc)[4] = fma(vec4<f32>(a.x), bv, (*acc)[4]); (*acc)[5] = fma(vec4<f32>(a.y), bv, (*acc)[5]); (*acc)[6] = fma(vec4<f32>(a.z), bv, (*acc)[6]); (*acc)[7] = fma(vec4<f32>(a.w), bv, (*acc)[7]); }
    { let a = subgroupBroadcast(av, 2u); (*acc)[8] = fma(vec4<f32>(a.x), bv, (*acc)[8]); (*acc)[9] = fma(vec4<f32>(a.y), bv, (*acc)[9]); (*acc)[10] = fma(vec4<f32>(a.z), bv, (*acc)[10]); (*acc)[11] = fma(vec4<f32>(a.w), bv, (*acc)[11]); }
    { let a = subgroupBroadcast(av, 3u); (*acc)[12] = fma(vec4<f32>(a.x), bv, (*acc)[12]); (*acc)[13] = fma(vec4<f32>(a.y), bv, (*acc)[13]); (*acc)[14] = fma(vec4<f32>(a.z), bv, (*acc)[14]); (*acc)[15] = fma(vec4<f32>(a.w), bv, (*acc)[15]); }
    { let a = subgroupBroadcast(av, 4u); (*acc)[16] = fma(vec4<f32>(a.x), bv, (*acc)[16]); (*acc)[17] = fma(vec4<f32>(a.y), bv, (*acc)[17]); (*acc)[18] = fma(vec4<f32>(a.z), bv, (*acc)[18]); (*acc)[19] = fma(vec4<f32>(a.w), bv, (*acc)[19]); }
    { let a = subgroupBroadcast(av, 5u); (*acc)[20] = fma(vec4<f32>(a.x), bv, (*acc)[20]); (*acc)[21] = fma(vec4<f32>(a.y), bv, (*acc)[21]); (*acc)[22] = fma(vec4<f32>(a.z), bv, (*acc)[22]); (*acc)[23] = fma(vec4<f32>(a.w), bv, (*acc)[23]); }
    { let a = subgroupBroadcast(av, 6u); (*acc)[24] = fma(vec4<f32>(a.x), bv, (*acc)[24]); (*acc)[25] = fma(vec4<f32>(a.y), bv, (*acc)[25]); (*acc)[26] = fma(vec4<f32>(a.z), bv, (*acc)[26]); (*acc)[27] = fma(vec4<f32>(a.w), bv, (*acc)[27]); }
    { let a = subgroupBroadcast(av, 7u); (*acc)[28] = fma(vec4<f32>(a.x), bv, (*acc)[28]); (*acc)[29] = fma(vec4<f32>(a.y), bv, (*acc)[29]); (*acc)[30] = fma(vec4<f32>(a.z), bv, (*acc)[30]); (*acc)[31] = fma(vec4<f32>(a.w), bv, (*acc)[31]); }
}

@compute @workgroup_size(8)
fn conv2d_sg8(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let col0 = wid.x * 32u + lane * 4u;
    let r0 = wid.y * 32u;
    var cols: array<Col2d, 4>;
    for (var j = 0u; j < 4u; j++) { cols[j] = col2d(col0 + j); }
    var acc: array<vec4<f32>, 32>;
    for (var i = 0u; i < 32u; i++) { acc[i] = vec4<f32>(0.0); }
    let ra = r0 + lane * 4u;
    var k = 0u;
    if (p.stride == 1u && p.ow % 4u == 0u) {
        // Sliding taps: columns col0..col0+3 sit at ix0..ix0+3 of one input row.
        for (var ch = 0u; ch < p.ci; ch++) {
            for (var ky = 0u; ky < p.kh; ky++) {
                let ro = row2d(cols[0], ch, ky);
                var bv = vec4<f32>(tap2d(cols[0], ro, 0u), tap2d(cols[0], ro, 1u),
                                   tap2d(cols[0], ro, 2u), tap2d(cols[0], ro, 3u));
                for (var kx = 0u; kx < p.kw; kx++) {
                    mac_sg8(&acc, a2d(ra, k), bv);
                    k++;
                    bv = vec4<f32>(bv.yzw, tap2d(cols[0], ro, kx + 4u));
                }
            }
        }
    } else {
        for (var ch = 0u; ch < p.ci; ch++) {
            for (var ky = 0u; ky < p.kh; ky++) {
                let ro = rows4(cols, ch, ky);
                for (var kx = 0u; kx < p.kw; kx++) {
                    mac_sg8(&acc, a2d(ra, k), taps4(cols, ro, kx));
                    k++;
                }
            }
        }
    }
    for (var r = 0u; r < 32u; r++) {
        if (r0 + r >= p.co) { break; }
        store_cols2d(&cols, r0 + r, acc[r]);
    }
}

// conv2d on CPU adapters where 8 | ow: each lane owns 8 neighbouring output pixels of one row
// (a 32×64 block per subgroup, two accumulator blocks), so each weight vec4 — 4 gathered
// components per k, the loads that dominate — feeds twice the multiply-adds of `conv2d_sg8`
// (timings: the README's performance section). The 8 columns share one input row:
// with stride 1 their taps slide along it (one new input value per kx step), otherwise each
// kx step gathers the 8 taps kx + stride·j. With 8 | ow a lane's columns are all in or all
// out of the batch.
@compute @workgroup_size(8)
fn conv2d_sg8w(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let c0 = col2d(wid.x * 64u + lane * 8u);
    let r0 = wid.y * 32u;
    var acc0: array<vec4<f32>, 32>;
    var acc1: array<vec4<f32>, 32>;
    for (var i = 0u; i < 32u; i++) { acc0[i] = vec4<f32>(0.0); acc1[i] = vec4<f32>(0.0); }
    let ra = r0 + lane * 4u;
    let s = p.stride;
    var k = 0u;
    if (s == 1u) {
        for (var ch = 0u; ch < p.ci; ch++) {
            for (var ky = 0u; ky < p.kh; ky++) {
                // Taps kx..kx+7, sliding along the input row.
                let ro = row2d(c0, ch, ky);
                var b0 = vec4<f32>(tap2d(c0, ro, 0u), tap2d(c0, ro, 1u), tap2d(c0, ro, 2u), tap2d(c0, ro, 3u));
                var b1 = vec4<f32>(tap2d(c0, ro, 4u), tap2d(c0, ro, 5u), tap2d(c0, ro, 6u), tap2d(c0, ro, 7u));
                for (var kx = 0u; kx < p.kw; kx++) {
                    let av = a2d(ra, k);
                    mac_sg8(&acc0, av, b0);
                    mac_sg8(&acc1, av, b1);
                    k++;
                    b0 = vec4<f32>(b0.yzw, b1.x);
                    b1 = vec4<f32>(b1.yzw, tap2d(c0, ro, kx + 8u));
                }
            }
        }
    } else {
        for (var ch = 0u; ch < p.ci; ch++) {
            for (var ky = 0u; ky < p.kh; ky++) {
                let ro = row2d(c0, ch, ky);
                for (var kx = 0u; kx < p.kw; kx++) {
                    let b0 = vec4<f32>(tap2d(c0, ro, kx), tap2d(c0, ro, kx + s), tap2d(c0, ro, kx + 2u * s),
                                       tap2d(c0, ro, kx + 3u * s));
                    let b1 = vec4<f32>(tap2d(c0, ro, kx + 4u * s), tap2d(c0, ro, kx + 5u * s),
                                       tap2d(c0, ro, kx + 6u * s), tap2d(c0, ro, kx + 7u * s));
                    let av = a2d(ra, k);
                    mac_sg8(&acc0, av, b0);
                    mac_sg8(&acc1, av, b1);
                    k++;
                }
            }
        }
    }
    if (!c0.ok) { return; }
    let npix = p.oh * p.ow;
    for (var r = 0u; r < 32u; r++) {
        let o = r0 + r;
        if (o >= p.co) { break; }
        let bo = bias_of(o);
        let ob = c0.ob + o * npix;
        for (var j = 0u; j < 4u; j++) {
            put(ob + j, acc0[r][j] + bo);
            put(ob + 4u + j, acc1[r][j] + bo);
        }
    }
}

// conv_t2x2 on CPU adapters where 8 | w: each lane owns 8 neighbouring input pixels of one row
// (a 32×64 block per subgroup), so each weight vec4 feeds twice the multiply-adds of
// `conv_t2x2_sg8`.
@compute @workgroup_size(8)
fn conv_t2x2_sg8w(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let c0 = colt(wid.x * 64u + lane * 8u);
    let r0 = wid.y * 32u;
    let npix = p.h * p.w;
    var acc0: array<vec4<f32>, 32>;
    var acc1: array<vec4<f32>, 32>;
    for (var i = 0u; i < 32u; i++) { acc0[i] = vec4<f32>(0.0); acc1[i] = vec4<f32>(0.0); }
    let xb = select(0u, c0.xb, c0.ok);
    for (var ch = 0u; ch < p.ci; ch++) {
        let i = xb + ch * npix;
        let b0 = select(vec4<f32>(0.0), vec4<f32>(x[i], x[i + 1u], x[i + 2u], x[i + 3u]), c0.ok);
        let b1 = select(vec4<f32>(0.0), vec4<f32>(x[i + 4u], x[i + 5u], x[i + 6u], x[i + 7u]), c0.ok);
        let av = at2x2(r0 + lane * 4u, ch);
        mac_sg8(&acc0, av, b0);
        mac_sg8(&acc1, av, b1);
    }
    if (!c0.ok) { return; }
    for (var r = 0u; r < 32u; r++) {
        let rr = r0 + r;
        if (rr >= 4u * p.co) { break; }
        let bo = bias_of(rr / 4u);
        var c = c0;
        for (var j = 0u; j < 4u; j++) {
            c.ix = c0.ix + j;
            store_t(c, rr, acc0[r][j] + bo);
            c.ix = c0.ix + 4u + j;
            store_t(c, rr, acc1[r][j] + bo);
        }
    }
}

@compute @workgroup_size(8)
fn conv_t2x2_sg8(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let col0 = wid.x * 32u + lane * 4u;
    let r0 = wid.y * 32u;
    let npix = p.h * p.w;
    var cols: array<ColT, 4>;
    for (var j = 0u; j < 4u; j++) { cols[j] = colt(col0 + j); }
    var acc: array<vec4<f32>, 32>;
    for (var i = 0u; i < 32u; i++) { acc[i] = vec4<f32>(0.0); }
    for (var ch = 0u; ch < p.ci; ch++) {
        var bv: vec4<f32>;
        for (var j = 0u; j < 4u; j++) {
            bv[j] = select(0.0, x[cols[j].xb + ch * npix], cols[j].ok);
        }
        mac_sg8(&acc, at2x2(r0 + lane * 4u, ch), bv);
    }
    for (var r = 0u; r < 32u; r++) {
        if (r0 + r >= 4u * p.co) { break; }
        store_cols_t(&cols, r0 + r, acc[r]);
    }
}
