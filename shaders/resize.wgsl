// Interpolation with PyTorch semantics on (planes, H, W): bilinear (align_corners false/true),
// bicubic (A = −0.75, half-pixel, border-clamped taps), nearest (⌊dst·in/out⌋); and the fused
// mask upsampling of the dloc wrapper: logits → bilinear to (s, s) → crop → bilinear to the
// original size → optional sigmoid / threshold.

struct Params {
    planes: u32, ih: u32, iw: u32, oh: u32,
    ow: u32, mode: u32, s: u32, ch: u32,   // mode: 0 bilinear, 1 bilinear align_corners, 2 bicubic, 3 nearest
    cw: u32, post: u32, thresh: f32, _pad: u32, // post: 0 logits, 1 sigmoid, 2 threshold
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

// Bilinear sample of input plane `base` at source coordinates (sy, sx) ≥ 0: taps ⌊s⌋ and
// min(⌊s⌋+1, in−1), as PyTorch's upsample_bilinear2d.
fn bilerp(base: u32, sy: f32, sx: f32) -> f32 {
    let y0 = min(u32(floor(sy)), p.ih - 1u);
    let x0 = min(u32(floor(sx)), p.iw - 1u);
    let y1 = min(y0 + 1u, p.ih - 1u);
    let x1 = min(x0 + 1u, p.iw - 1u);
    let ly = sy - f32(y0);
    let lx = sx - f32(x0);
    let top = (1.0 - lx) * x[base + y0 * p.iw + x0] + lx * x[base + y0 * p.iw + x1];
    let bot = (1.0 - lx) * x[base + y1 * p.iw + x0] + lx * x[base + y1 * p.iw + x1];
    return (1.0 - ly) * top + ly * bot;
}

@compute @workgroup_size(256)
fn resize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_index) lid: u32) {
    let idx = (wid.y * nwg.x + wid.x) * 256u + lid;
    if (idx >= p.planes * p.oh * p.ow) { return; }
    let ox = idx % p.ow;
    let oy = (idx / p.ow) % p.oh;
    let pl = idx / (p.ow * p.oh);
    let base = pl * p.ih * p.iw;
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
    y[idx] = r;
}

// Value of the (s × s) bilinear upsampling of plane `base` at integer position (yy, xx).
fn up_s(base: u32, yy: u32, xx: u32) -> f32 {
    return bilerp(base, src_half(yy, p.ih, p.s), src_half(xx, p.iw, p.s));
}

@compute @workgroup_size(256)
fn upsample_mask(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let idx = (wid.y * nwg.x + wid.x) * 256u + lid;
    if (idx >= p.planes * p.oh * p.ow) { return; }
    let ox = idx % p.ow;
    let oy = (idx / p.ow) % p.oh;
    let pl = idx / (p.ow * p.oh);
    let base = pl * p.ih * p.iw;
    // Second resize: from the cropped (ch × cw) grid to (oh × ow).
    let sy = src_half(oy, p.ch, p.oh);
    let sx = src_half(ox, p.cw, p.ow);
    let y0 = min(u32(floor(sy)), p.ch - 1u);
    let x0 = min(u32(floor(sx)), p.cw - 1u);
    let y1 = min(y0 + 1u, p.ch - 1u);
    let x1 = min(x0 + 1u, p.cw - 1u);
    let ly = sy - f32(y0);
    let lx = sx - f32(x0);
    let top = (1.0 - lx) * up_s(base, y0, x0) + lx * up_s(base, y0, x1);
    let bot = (1.0 - lx) * up_s(base, y1, x0) + lx * up_s(base, y1, x1);
    var r = (1.0 - ly) * top + ly * bot;
    if (p.post == 1u) {
        r = 1.0 / (1.0 + exp(-r));
    } else if (p.post == 2u) {
        r = select(0.0, 1.0, 1.0 / (1.0 + exp(-r)) > p.thresh);
    }
    y[idx] = r;
}
