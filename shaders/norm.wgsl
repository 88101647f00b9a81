// LayerNorm over channels-last rows (one workgroup per row) and LayerNorm2d over the channel
// axis of NCHW (one thread per pixel). Biased variance, two passes, f32.

struct Params {
    rows: u32,   // rows (layer_norm) or N·H·W pixels (layer_norm2d)
    c: u32,      // channels
    hw: u32,     // H·W (layer_norm2d)
    act: u32,    // activation after the affine (layer_norm2d; `activation` codes)
    eps: f32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> g: array<f32>;
@group(0) @binding(2) var<storage, read> bt: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

// @include erf

var<workgroup> red: array<f32, 128>;

fn reduce_sum(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = 64u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] = red[lid] + red[lid + s]; }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(128)
fn layer_norm(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let row = wid.y * nwg.x + wid.x;
    if (row >= p.rows) { return; }
    let base = row * p.c;
    var s = 0.0;
    for (var i = lid; i < p.c; i += 128u) { s += x[base + i]; }
    let mean = reduce_sum(s, lid) / f32(p.c);
    var v = 0.0;
    for (var i = lid; i < p.c; i += 128u) { let d = x[base + i] - mean; v += d * d; }
    let var_ = reduce_sum(v, lid) / f32(p.c);
    let inv = 1.0 / sqrt(var_ + p.eps);
    for (var i = lid; i < p.c; i += 128u) {
        y[base + i] = (x[base + i] - mean) * inv * g[i] + bt[i];
    }
}

@compute @workgroup_size(128)
fn layer_norm2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let px = (wid.y * nwg.x + wid.x) * 128u + lid;
    if (px >= p.rows) { return; }
    let n = px / p.hw;
    let s = px % p.hw;
    let base = n * p.c * p.hw + s;
    var sum = 0.0;
    for (var c = 0u; c < p.c; c++) { sum += x[base + c * p.hw]; }
    let mean = sum / f32(p.c);
    var v = 0.0;
    for (var c = 0u; c < p.c; c++) { let d = x[base + c * p.hw] - mean; v += d * d; }
    let inv = 1.0 / sqrt(v / f32(p.c) + p.eps);
    for (var c = 0u; c < p.c; c++) {
        let i = base + c * p.hw;
        y[i] = activation((x[i] - mean) * inv * g[c] + bt[c], p.act);
    }
}

// Short rows (C ≤ 256): one thread per row, no barriers (cheaper on CPU drivers and for the
// narrow fuser/decoder rows).
@compute @workgroup_size(64)
fn layer_norm_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let row = (wid.y * nwg.x + wid.x) * 64u + lid;
    if (row >= p.rows) { return; }
    let base = row * p.c;
    var s = 0.0;
    for (var i = 0u; i < p.c; i++) { s += x[base + i]; }
    let mean = s / f32(p.c);
    var v = 0.0;
    for (var i = 0u; i < p.c; i++) { let d = x[base + i] - mean; v += d * d; }
    let inv = 1.0 / sqrt(v / f32(p.c) + p.eps);
    for (var i = 0u; i < p.c; i++) {
        y[base + i] = (x[base + i] - mean) * inv * g[i] + bt[i];
    }
}
