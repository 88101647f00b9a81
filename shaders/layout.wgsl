// Data movement: strided copy (permute / narrow / concat pieces: rows or tiled transpose), Hiera/Swin window partition
// and reverse (cyclic roll, zero padding, crop), 2×2 max-pool on channels-last grids.

// @include nan

struct Params {
    shape_lo: vec4<u32>,   // copy: iteration shape, innermost last (up to 8 axes)
    shape_hi: vec4<u32>,
    in_lo: vec4<u32>,      // copy: input strides (elements)
    in_hi: vec4<u32>,
    out_lo: vec4<u32>,     // copy: output strides
    out_hi: vec4<u32>,
    in_off: u32,
    out_off: u32,
    n: u32,
    rank: u32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;

fn pick(lo: vec4<u32>, hi: vec4<u32>, i: u32) -> u32 {
    if (i < 4u) { return lo[i]; }
    return hi[i - 4u];
}

// Strided copy: (si, so) plus the input and output offsets of iteration index `idx` over the
// outer axes 0..n (axis n − 1 varying fastest).
fn offsets(idx: u32, n: u32, si: u32, so: u32) -> vec2<u32> {
    var rem = idx;
    var o = vec2<u32>(si, so);
    for (var d = i32(n) - 1; d >= 0; d--) {
        let ud = u32(d);
        let s = pick(p.shape_lo, p.shape_hi, ud);
        let c = rem % s;
        rem = rem / s;
        o += c * vec2<u32>(pick(p.in_lo, p.in_hi, ud), pick(p.out_lo, p.out_hi, ud));
    }
    return o;
}

// Window partition / reverse: the grid and windows, packed in the generic fields as
// shape_lo = (B, H, W, C), shape_hi = (ws, shift, nWh, nWw).
struct Windows {
    h: u32,
    w: u32,
    c: u32,
    ws: u32,
    sh: u32,
    nwh: u32,
    nww: u32,
}

fn windows() -> Windows {
    return Windows(p.shape_lo.y, p.shape_lo.z, p.shape_lo.w, p.shape_hi.x, p.shape_hi.y,
                   p.shape_hi.z, p.shape_hi.w);
}

// Strided copy, rows: one invocation copies 4 consecutive elements of the innermost axis (one
// index decomposition per 4 elements; unit strides on both sides, as narrow and concat have
// them after the host merged axes, make the 4 accesses of an invocation and of neighbouring
// invocations contiguous). Correct for any strides. n = rows · ⌈inner/4⌉ invocations.
@compute @workgroup_size(256)
fn copy_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let idx = (wid.y * nwg.x + wid.x) * 256u + lid;
    if (idx >= p.n) { return; }
    let last = p.rank - 1u;
    let inner = pick(p.shape_lo, p.shape_hi, last);
    let quads = (inner + 3u) / 4u;
    let c0 = (idx % quads) * 4u;
    let is = pick(p.in_lo, p.in_hi, last);
    let os = pick(p.out_lo, p.out_hi, last);
    let o = offsets(idx / quads, last, p.in_off + c0 * is, p.out_off + c0 * os);
    let m = min(4u, inner - c0);
    for (var j = 0u; j < m; j++) { y[o.y + j * os] = x[o.x + j * is]; }
}

// Strided copy, tiled transpose over the two innermost iteration axes (the host puts the axis
// that is contiguous in the input second-innermost and the one contiguous in the output
// innermost): a 16×16 tile is read along the input's contiguous axis and written along the
// output's, through workgroup memory, so both sides are coalesced (NCHW ⇄ NHWC). Correct for
// any strides. n = outer · ⌈A/16⌉ · ⌈I/16⌉ workgroups (rank ≥ 2).
var<workgroup> tile: array<f32, 272>; // 16 × 17 (padded against bank conflicts)

@compute @workgroup_size(256)
fn copy_transpose(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_index) lid: u32) {
    let t = wid.y * nwg.x + wid.x;
    if (t >= p.n) { return; }
    let lx = lid % 16u;
    let ly = lid / 16u;
    let ra = p.rank - 2u;
    let ri = p.rank - 1u;
    let na = pick(p.shape_lo, p.shape_hi, ra);
    let ni = pick(p.shape_lo, p.shape_hi, ri);
    let tan = (na + 15u) / 16u;
    let tin = (ni + 15u) / 16u;
    let ti = t % tin;
    let ta = (t / tin) % tan;
    let o = offsets(t / (tin * tan), ra, p.in_off, p.out_off);
    let ar = ta * 16u + lx;
    let ir = ti * 16u + ly;
    if (ar < na && ir < ni) {
        tile[ly * 17u + lx] = x[o.x + ar * pick(p.in_lo, p.in_hi, ra) + ir * pick(p.in_lo, p.in_hi, ri)];
    }
    workgroupBarrier();
    let aw = ta * 16u + ly;
    let iw = ti * 16u + lx;
    if (aw < na && iw < ni) {
        y[o.y + aw * pick(p.out_lo, p.out_hi, ra) + iw * pick(p.out_lo, p.out_hi, ri)] = tile[lx * 17u + ly];
    }
}

// Window partition: (B, H, W, C) → (B·nWh·nWw, ws·ws, C); roll by −shift, then zero pad
// (`windows`).
@compute @workgroup_size(256)
fn window_partition(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_index) lid: u32) {
    let idx = (wid.y * nwg.x + wid.x) * 256u + lid;
    if (idx >= p.n) { return; }
    let g = windows();
    let ch = idx % g.c;
    let t = (idx / g.c) % (g.ws * g.ws);
    let win = idx / (g.c * g.ws * g.ws);
    let b = win / (g.nwh * g.nww);
    let wy = (win / g.nww) % g.nwh;
    let wx = win % g.nww;
    let yy = wy * g.ws + t / g.ws;
    let xx = wx * g.ws + t % g.ws;
    var v = 0.0;
    if (yy < g.h && xx < g.w) {
        let sy = (yy + g.sh) % g.h;
        let sx = (xx + g.sh) % g.w;
        v = x[((b * g.h + sy) * g.w + sx) * g.c + ch];
    }
    y[idx] = v;
}

// Window reverse: (B·nWh·nWw, ws·ws, C) → (B, h, w, C): crop the padded grid, roll by +shift
// (`windows`: (H, W) = (h, w)). One thread per output element.
@compute @workgroup_size(256)
fn window_unpartition(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_index) lid: u32) {
    let idx = (wid.y * nwg.x + wid.x) * 256u + lid;
    if (idx >= p.n) { return; }
    let g = windows();
    let ch = idx % g.c;
    let ox = (idx / g.c) % g.w;
    let oy = (idx / (g.c * g.w)) % g.h;
    let b = idx / (g.c * g.w * g.h);
    // Output (oy, ox) holds the unrolled value at ((oy − shift) mod h, (ox − shift) mod w).
    let yy = (oy + g.h - g.sh % g.h) % g.h;
    let xx = (ox + g.w - g.sh % g.w) % g.w;
    let win = (b * g.nwh + yy / g.ws) * g.nww + xx / g.ws;
    let t = (yy % g.ws) * g.ws + xx % g.ws;
    y[idx] = x[(win * g.ws * g.ws + t) * g.c + ch];
}

// 2×2 max-pool, stride 2, floor, channels-last: shape_lo = (B, H, W, C), out (B, H/2, W/2, C).
@compute @workgroup_size(256)
fn maxpool2x2(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let idx = (wid.y * nwg.x + wid.x) * 256u + lid;
    if (idx >= p.n) { return; }
    let h = p.shape_lo.y;
    let w = p.shape_lo.z;
    let c = p.shape_lo.w;
    let oh = h / 2u;
    let ow = w / 2u;
    let ch = idx % c;
    let ox = (idx / c) % ow;
    let oy = (idx / (c * ow)) % oh;
    let b = idx / (c * ow * oh);
    let i00 = ((b * h + 2u * oy) * w + 2u * ox) * c + ch;
    let a = max_nan(x[i00], x[i00 + c]);
    let bb = max_nan(x[i00 + w * c], x[i00 + w * c + c]);
    y[idx] = max_nan(a, bb);
}
