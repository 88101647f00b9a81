// Elementwise kernels: unary activations, broadcasting binary ops, affine, row softmax.
// Dispatch: 1-D over elements, folded into (x, y) workgroups; 256 threads per workgroup.

struct Params {
    n: u32,      // elements in this dispatch
    bn: u32,     // elements of the cyclic second operand (binary)
    op: u32,     // unary: the activation code (ACT_*, erf.wgsl); binary: 0 add, 1 sub, 2 mul
    b_off: u32,  // element offset of this chunk inside the cyclic operand (binary)
    scale: f32,
    bias: f32,
    cols: u32,   // softmax row length
    rows: u32,   // softmax rows
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;

// @include erf


fn flat_id(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.y * nwg.x + wid.x) * 256u + lid;
}

@compute @workgroup_size(256)
fn unary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = flat_id(wid, nwg, lid);
    if (i >= p.n) { return; }
    y[i] = activation(x[i], p.op);
}

@compute @workgroup_size(256)
fn affine(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = flat_id(wid, nwg, lid);
    if (i >= p.n) { return; }
    y[i] = fma(x[i], p.scale, p.bias);
}

@compute @workgroup_size(256)
fn softmax(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let row = wid.y * nwg.x + wid.x;
    if (row >= p.rows) { return; }
    let base = row * p.cols;
    var m = -0x1.fffffep+127f;
    for (var c = lid; c < p.cols; c += 256u) { m = max(m, x[base + c]); }
    red[lid] = m;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] = max(red[lid], red[lid + s]); }
        workgroupBarrier();
    }
    m = red[0];
    workgroupBarrier();
    var acc = 0.0;
    for (var c = lid; c < p.cols; c += 256u) { acc += exp(x[base + c] - m); }
    red[lid] = acc;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] = red[lid] + red[lid + s]; }
        workgroupBarrier();
    }
    let inv = 1.0 / red[0];
    for (var c = lid; c < p.cols; c += 256u) { y[base + c] = exp(x[base + c] - m) * inv; }
}

var<workgroup> red: array<f32, 256>;
