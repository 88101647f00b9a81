// Interpolation with PyTorch semantics on (planes, H, W): bilinear (align_corners false/true),
// bicubic (A = −0.75, half-pixel, border-clamped taps), nearest (⌊dst·in/out⌋); and the fused
// mask upsampling of the dloc wrapper: logits → bilinear to (s, s) → crop → bilinear to the
// original size → optional sigmoid / threshold.

struct Params {
    planes: u32, ih: u32, iw: u32, oh: u32,
    ow: u32, mode: u32, s: u32, ch: u32,   // mode: 0 bilinear, 1 bilinear align_corners, 2 bicubic, 3 nearest
    cw: u32, post: u32, thresh: f32, e0: u32, // post: 0 logits, 1 sigmoid, 2 threshold
    count: u32, _p0: u32, _p1: u32, _p2: u32, // this dispatch: output elements e0..e0+count of
                                              // the bound planes, y bound from element e0
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;

// Half-pixel source coordinate, clamped below at 0 (PyTorch area_pixel_compute_source_index).
fn src_half(d: u32, inn: u32, out: u32) -> f32 {
    let s = (f32(d) + 0.5) * (f32(inn) / f32(out)) - 0.5;
    return max(s, 0.0);
}

fn cubic1(t: f32) -> f32 { let a = -0.75; return ((a + 2.0) * t - (a + 3.0)) * t * t + 1.0; }
fn cubic2(t: f32) -> f32 { let a = -0.75; return ((a * t - 5.0 * a) * t + 8.0 * a) * t - 4.0 * a; }

fn px(base: u32, yy: i32, xx: i32) -> f32 {
    let cy = u32(clamp(yy, 0, i32(p.ih) - 1));
    let cx = u32(clamp(xx, 0, i32(p.iw) - 1));
    return x[base + cy * p.iw + cx];
}

// The bilinear taps along one axis of `n` samples at source coordinate s ≥ 0: ⌊s⌋ and
// min(⌊s⌋+1, n−1), and the weight of the second, as PyTorch's upsample_bilinear2d.
struct Taps {
    i0: u32,
    i1: u32,
    l: f32,
}

fn taps(s: f32, n: u32) -> Taps {
    let i0 = min(u32(floor(s)), n - 1u);
    return Taps(i0, min(i0 + 1u, n - 1u), s - f32(i0));
}

// The bilinear blend of the samples v00 (ty.i0, tx.i0), v01 (ty.i0, tx.i1), v10, v11.
fn blend(ty: Taps, tx: Taps, v00: f32, v01: f32, v10: f32, v11: f32) -> f32 {
    let top = (1.0 - tx.l) * v00 + tx.l * v01;
    let bot = (1.0 - tx.l) * v10 + tx.l * v11;
    return (1.0 - ty.l) * top + ty.l * bot;
}

// Bilinear sample of input plane `base` at source coordinates (sy, sx) ≥ 0.
fn bilerp(base: u32, sy: f32, sx: f32) -> f32 {
    let ty = taps(sy, p.ih);
    let tx = taps(sx, p.iw);
    return blend(ty, tx, x[base + ty.i0 * p.iw + tx.i0], x[base + ty.i0 * p.iw + tx.i1],
                 x[base + ty.i1 * p.iw + tx.i0], x[base + ty.i1 * p.iw + tx.i1]);
}

// The output element of an invocation (one per element `e0 + idx` of the (oh, ow) planes): its
// index in the y binding, column, row and its input plane's offset; `ok` false past the last.
struct Out {
    idx: u32,
    ok: bool,
    ox: u32,
    oy: u32,
    base: u32,
}

fn out_at(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> Out {
    let idx = (wid.y * nwg.x + wid.x) * 256u + lid;
    let g = p.e0 + idx;
    let pl = g / (p.ow * p.oh);
    return Out(idx, idx < p.count, g % p.ow, (g / p.ow) % p.oh, pl * p.ih * p.iw);
}

@compute @workgroup_size(256)
fn resize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let o = out_at(wid, nwg, lid);
    if (!o.ok) { return; }
    let ox = o.ox;
    let oy = o.oy;
    let base = o.base;
    var r = 0.0;
    if (p.mode == 3u) {
        let sy = min(u32(floor(f32(oy) * (f32(p.ih) / f32(p.oh)))), p.ih - 1u);
        let sx = min(u32(floor(f32(ox) * (f32(p.iw) / f32(p.ow)))), p.iw - 1u);
        r = x[base + sy * p.iw + sx];
    } else if (p.mode == 2u) {
        let sy = (f32(oy) + 0.5) * (f32(p.ih) / f32(p.oh)) - 0.5;
        let sx = (f32(ox) + 0.5) * (f32(p.iw) / f32(p.ow)) - 0.5;
        let fy = floor(sy);
        let fx = floor(sx);
        let ty = sy - fy;
        let tx = sx - fx;
        let iy = i32(fy);
        let ix = i32(fx);
        let wy = array<f32, 4>(cubic2(ty + 1.0), cubic1(ty), cubic1(1.0 - ty), cubic2(2.0 - ty));
        let wx = array<f32, 4>(cubic2(tx + 1.0), cubic1(tx), cubic1(1.0 - tx), cubic2(2.0 - tx));
        for (var a = 0; a < 4; a++) {
            var row = 0.0;
            for (var b = 0; b < 4; b++) {
                row += wx[b] * px(base, iy - 1 + a, ix - 1 + b);
            }
            r += wy[a] * row;
        }
    } else {
        var sy: f32;
        var sx: f32;
        if (p.mode == 1u) {
            sy = select(0.0, f32(oy) * f32(p.ih - 1u) / f32(p.oh - 1u), p.oh > 1u);
            sx = select(0.0, f32(ox) * f32(p.iw - 1u) / f32(p.ow - 1u), p.ow > 1u);
        } else {
            sy = src_half(oy, p.ih, p.oh);
            sx = src_half(ox, p.iw, p.ow);
        }
        r = bilerp(base, sy, sx);
    }
    y[o.idx] = r;
}

// Value of the (s × s) bilinear upsampling of plane `base` at integer position (yy, xx).
fn up_s(base: u32, yy: u32, xx: u32) -> f32 {
    return bilerp(base, src_half(yy, p.ih, p.s), src_half(xx, p.iw, p.s));
}

@compute @workgroup_size(256)
fn upsample_mask(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let o = out_at(wid, nwg, lid);
    if (!o.ok) { return; }
    // Second resize: from the cropped (ch × cw) grid to (oh × ow).
    let ty = taps(src_half(o.oy, p.ch, p.oh), p.ch);
    let tx = taps(src_half(o.ox, p.cw, p.ow), p.cw);
    var r = blend(ty, tx, up_s(o.base, ty.i0, tx.i0), up_s(o.base, ty.i0, tx.i1),
                  up_s(o.base, ty.i1, tx.i0), up_s(o.base, ty.i1, tx.i1));
    if (p.post == 1u) {
        r = 1.0 / (1.0 + exp(-r));
    } else if (p.post == 2u) {
        r = select(0.0, 1.0, 1.0 / (1.0 + exp(-r)) > p.thresh);
    }
    y[o.idx] = r;
}
