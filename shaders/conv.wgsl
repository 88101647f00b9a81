// Direct Conv2d (NCHW, weight (O, I, kh, kw), zero padding, any stride) and ConvTranspose2d
// kernel 2 stride 2 (weight (I, O, 2, 2)). One thread per output element; consecutive threads
// walk x so a workgroup shares its weights.

struct Params {
    n: u32, ci: u32, h: u32, w: u32,
    co: u32, oh: u32, ow: u32, kh: u32,
    kw: u32, stride: u32, pad: u32, has_bias: u32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> wt: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(256)
fn conv2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let idx = (wid.y * nwg.x + wid.x) * 256u + lid;
    let total = p.n * p.co * p.oh * p.ow;
    if (idx >= total) { return; }
    let ox = idx % p.ow;
    let oy = (idx / p.ow) % p.oh;
    let o = (idx / (p.ow * p.oh)) % p.co;
    let b = idx / (p.ow * p.oh * p.co);
    var acc = 0.0;
    let iy0 = i32(oy * p.stride) - i32(p.pad);
    let ix0 = i32(ox * p.stride) - i32(p.pad);
    for (var c = 0u; c < p.ci; c++) {
        let xb = (b * p.ci + c) * p.h * p.w;
        let wb = (o * p.ci + c) * p.kh * p.kw;
        for (var ky = 0u; ky < p.kh; ky++) {
            let iy = iy0 + i32(ky);
            if (iy < 0 || iy >= i32(p.h)) { continue; }
            for (var kx = 0u; kx < p.kw; kx++) {
                let ix = ix0 + i32(kx);
                if (ix < 0 || ix >= i32(p.w)) { continue; }
                acc = fma(x[xb + u32(iy) * p.w + u32(ix)], wt[wb + ky * p.kw + kx], acc);
            }
        }
    }
    if (p.has_bias != 0u) { acc += bias[o]; }
    y[idx] = acc;
}

// out[o, 2y+i, 2x+j] = b[o] + Σ_c in[c,y,x]·W[c,o,i,j]; here h, w are the input size.
@compute @workgroup_size(256)
fn conv_transpose2x2(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_index) lid: u32) {
    let idx = (wid.y * nwg.x + wid.x) * 256u + lid;
    let ow = 2u * p.w;
    let oh = 2u * p.h;
    let total = p.n * p.co * oh * ow;
    if (idx >= total) { return; }
    let ox = idx % ow;
    let oy = (idx / ow) % oh;
    let o = (idx / (ow * oh)) % p.co;
    let b = idx / (ow * oh * p.co);
    let ix = ox / 2u;
    let iy = oy / 2u;
    let kk = (oy % 2u) * 2u + (ox % 2u);
    var acc = 0.0;
    for (var c = 0u; c < p.ci; c++) {
        acc = fma(x[((b * p.ci + c) * p.h + iy) * p.w + ix], wt[(c * p.co + o) * 4u + kk], acc);
    }
    if (p.has_bias != 0u) { acc += bias[o]; }
    y[idx] = acc;
}
