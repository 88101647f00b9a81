// Dynamic multimask selection via stability (SAM 2 mask decoder in eval mode):
// σ = #{m₀ > δ} / #{m₀ > −δ} (1 if the denominator is 0); token 0 if σ ≥ thresh, else
// 1 + argmax(iou[1..4]) (first on ties). One workgroup per sample.

struct Params {
    n: u32,
    hw: u32,
    mode: u32,     // 0 official (stability fallback), 1 always token 0
    _pad: u32,
    delta: f32,
    thresh: f32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> masks: array<f32>;   // (N, 4, HW)
@group(0) @binding(1) var<storage, read> iou: array<f32>;     // (N, 4)
@group(0) @binding(2) var<storage, read_write> sel: array<f32>;   // (N, HW)
@group(0) @binding(3) var<storage, read_write> stab: array<f32>;  // (N)
@group(0) @binding(4) var<storage, read_write> index: array<f32>; // (N)

var<workgroup> ci: array<u32, 256>;
var<workgroup> cu: array<u32, 256>;

@compute @workgroup_size(256)
fn select_masks(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let n = wid.x;
    if (n >= p.n) { return; }
    let base = n * 4u * p.hw;
    var a = 0u;
    var u = 0u;
    for (var i = lid; i < p.hw; i += 256u) {
        let v = masks[base + i];
        a += select(0u, 1u, v > p.delta);
        u += select(0u, 1u, v > -p.delta);
    }
    ci[lid] = a;
    cu[lid] = u;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s >>= 1u) {
        if (lid < s) {
            ci[lid] += ci[lid + s];
            cu[lid] += cu[lid + s];
        }
        workgroupBarrier();
    }
    let area_i = f32(ci[0]);
    let area_u = f32(cu[0]);
    let sigma = select(1.0, area_i / area_u, area_u > 0.0);
    var k = 0u;
    if (p.mode == 0u && !(sigma >= p.thresh)) {
        k = 1u;
        var best = iou[n * 4u + 1u];
        for (var t = 2u; t < 4u; t++) {
            let v = iou[n * 4u + t];
            if (v > best) { best = v; k = t; }
        }
    }
    if (lid == 0u) {
        stab[n] = sigma;
        index[n] = f32(k);
    }
    let src = base + k * p.hw;
    for (var i = lid; i < p.hw; i += 256u) {
        sel[n * p.hw + i] = masks[src + i];
    }
}
