// Convolutions as implicit GEMMs (no im2col buffer): a workgroup computes a 32×32 block of
// C[row, col] = Σ_k A[row, k]·B[col, k] (+ bias) (+ residual), whose operands are gathered on the fly.
//
// conv2d (NCHW, weight (O, I, kh, kw), zero padding, any stride): rows = output channels,
// cols = output pixels of the batch (b, oy, ox), k = (c, ky, kx); A = the weight, packed
// k-major (conv_pack.wgsl: (o, k) at k·opad + o, opad = O rounded up to 4, pad rows zero) so
// that the 4 rows a thread needs at one k are one vec4 load; B = the input pixel under tap k
// (0 in the padding). With stride 1 and 4 | ow, a thread's 4 columns are neighbours in one
// output row: their taps along kx slide over one input row, so each kx step loads one new
// input value instead of four.
// conv_t2x2 (ConvTranspose2d kernel 2 stride 2, weight (I, O, 2, 2)): rows = (o, i, j), cols =
// input pixels (b, y, x), k = c; A[(o,i,j), c] = W[c, o, i, j], B = X[b, c, y, x]; the epilogue
// scatters C[(o,i,j), (b,y,x)] to Y[b, o, 2y+i, 2x+j].
//
// Two variants of the same product: `*_sg8` (conv_gemm_sg.wgsl: a shader that calls subgroup
// built-ins compiles only where the device has subgroups) for CPU-style adapters with 8-lane
// subgroups (llvmpipe): one subgroup per block, each lane loads 4 rows of A and 4 columns of B per k and
// the A values are shared by subgroupBroadcast (32×4 multiply-adds per lane per 8 loads), and
// `*_sg8w`, their forms with 8 columns per lane where the output (conv2d) or input (conv_t2x2)
// width is a multiple of 8; `*_tiled`: 64 invocations, each owning a 4×4 sub-block (GPUs).

// @include conv_common

@compute @workgroup_size(64)
fn conv2d_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let col0 = wid.x * 32u + (lid % 8u) * 4u;
    let r0 = wid.y * 32u + (lid / 8u) * 4u;
    var cols: array<Col2d, 4>;
    for (var j = 0u; j < 4u; j++) { cols[j] = col2d(col0 + j); }
    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i++) { acc[i] = vec4<f32>(0.0); }
    var k = 0u;
    for (var ch = 0u; ch < p.ci; ch++) {
        for (var ky = 0u; ky < p.kh; ky++) {
            let ro = rows4(cols, ch, ky);
            for (var kx = 0u; kx < p.kw; kx++) {
                let bv = taps4(cols, ro, kx);
                let av = a2d(r0, k);
                acc[0] = fma(vec4<f32>(av.x), bv, acc[0]);
                acc[1] = fma(vec4<f32>(av.y), bv, acc[1]);
                acc[2] = fma(vec4<f32>(av.z), bv, acc[2]);
                acc[3] = fma(vec4<f32>(av.w), bv, acc[3]);
                k++;
            }
        }
    }
    for (var i = 0u; i < 4u; i++) {
        if (r0 + i >= p.co) { break; }
        store_cols2d(&cols, r0 + i, acc[i]);
    }
}

@compute @workgroup_size(64)
fn conv_t2x2_tiled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let col0 = wid.x * 32u + (lid % 8u) * 4u;
    let r0 = wid.y * 32u + (lid / 8u) * 4u;
    let npix = p.h * p.w;
    var cols: array<ColT, 4>;
    for (var j = 0u; j < 4u; j++) { cols[j] = colt(col0 + j); }
    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i++) { acc[i] = vec4<f32>(0.0); }
    for (var ch = 0u; ch < p.ci; ch++) {
        var bv: vec4<f32>;
        for (var j = 0u; j < 4u; j++) {
            bv[j] = select(0.0, x[cols[j].xb + ch * npix], cols[j].ok);
        }
        let av = at2x2(r0, ch);
        acc[0] = fma(vec4<f32>(av.x), bv, acc[0]);
        acc[1] = fma(vec4<f32>(av.y), bv, acc[1]);
        acc[2] = fma(vec4<f32>(av.z), bv, acc[2]);
        acc[3] = fma(vec4<f32>(av.w), bv, acc[3]);
    }
    for (var i = 0u; i < 4u; i++) {
        if (r0 + i >= 4u * p.co) { break; }
        store_cols_t(&cols, r0 + i, acc[i]);
    }
}
