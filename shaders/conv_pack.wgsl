// Packs a dense conv2d weight (O, K = I·kh·kw, row-major) into the k-major layout the
// implicit-GEMM conv kernels read (conv_gemm.wgsl): element (o, k) at k·opad + o, opad = O
// rounded up to 4, the pad rows zero. One invocation writes one vec4 (4 output channels at one
// k). The model's weights are packed on the host at load; this runs only when conv2d is handed
// a dense weight (a caller's own upload).

struct Params {
    co: u32,
    k: u32,
    n: u32,      // K · opad / 4 invocations
    _pad: u32,
}

var<immediate> p: Params;

// @include wt

@group(0) @binding(0) var<storage, read> src: array<WT>;
@group(0) @binding(1) var<storage, read_write> dst: array<vec4<WT>>;

@compute @workgroup_size(64)
fn conv_pack(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let idx = (wid.y * nwg.x + wid.x) * 64u + lid;
    if (idx >= p.n) { return; }
    let o4 = (p.co + 3u) / 4u;
    let k = idx / o4;
    let o = (idx % o4) * 4u;
    var v: vec4<WT>;
    for (var i = 0u; i < 4u; i++) {
        let r = o + i;
        v[i] = select(WT(0.0), src[min(r, p.co - 1u) * p.k + k], r < p.co);
    }
    dst[idx] = v;
}
