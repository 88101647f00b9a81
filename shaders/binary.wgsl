// out[i] = a[i] op b[(b_off + i) mod bn]: same-shape and trailing-suffix broadcasting.

struct Params {
    n: u32,
    bn: u32,
    op: u32,    // 0 add, 1 sub, 2 mul
    b_off: u32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> b: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;

@compute @workgroup_size(256)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let i = (wid.y * nwg.x + wid.x) * 256u + lid;
    if (i >= p.n) { return; }
    let bv = b[(p.b_off + i) % p.bn];
    let av = a[i];
    var r: f32;
    switch p.op {
        case 0u: { r = av + bv; }
        case 1u: { r = av - bv; }
        default: { r = av * bv; }
    }
    y[i] = r;
}
