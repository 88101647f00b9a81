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
// Two variants of the same product: `*_sg8` for CPU-style adapters with 8-lane subgroups
// (llvmpipe): one subgroup per block, each lane loads 4 rows of A and 4 columns of B per k and
// the A values are shared by subgroupBroadcast (32×4 multiply-adds per lane per 8 loads), and
// `*_sg8w`, their forms with 8 columns per lane where the output (conv2d) or input (conv_t2x2)
// width is a multiple of 8; `*_tiled`: 64 invocations, each owning a 4×4 sub-block (GPUs).

struct Params {
    n: u32, ci: u32, h: u32, w: u32,
    co: u32, oh: u32, ow: u32, kh: u32,
    kw: u32, stride: u32, pad: u32, flags: u32, // bit0 bias, bit1 residual
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> x: array<f32>;
// The weight element type: f32, or f16 for f16 weights (launcher `// @define`, which then
// also adds `enable f16;`); read into f32 registers, accumulation stays f32.
alias WT = f32; // @define WT

// conv2d: the packed weight; conv_t2x2: the dense (I, O, 2, 2) weight, whose 4·O rows (o, i, j)
// at one input channel are contiguous (4 | 4·O: whole vec4s).
@group(0) @binding(1) var<storage, read> wt: array<vec4<WT>>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
// Added to the output after the bias (flags bit 1): shaped like y, bound over the same range.
@group(0) @binding(3) var<storage, read> R: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn put(i: u32, v: f32) {
    var r = v;
    if ((p.flags & 2u) != 0u) { r += R[i]; }
    y[i] = r;
}

// One output column of conv2d: where its input window starts and its output goes.
struct Col2d {
    ok: bool,
    xb: u32,     // b·ci·h·w
    iy0: i32,
    ix0: i32,
    ob: u32,     // b·co·oh·ow + oy·ow + ox
}

fn col2d(col: u32) -> Col2d {
    let npix = p.oh * p.ow;
    let ncol = p.n * npix;
    var c: Col2d;
    c.ok = col < ncol;
    let cc = min(col, ncol - 1u);
    let b = cc / npix;
    let pix = cc % npix;
    let oy = pix / p.ow;
    let ox = pix % p.ow;
    c.xb = b * p.ci * p.h * p.w;
    c.iy0 = i32(oy * p.stride) - i32(p.pad);
    c.ix0 = i32(ox * p.stride) - i32(p.pad);
    c.ob = b * p.co * npix + pix;
    return c;
}

// Offset of input row (c, iy) of column `c`, or -1 when the row is padding / the column unused.
fn row2d(c: Col2d, ch: u32, ky: u32) -> i32 {
    let iy = c.iy0 + i32(ky);
    let ok = c.ok && iy >= 0 && iy < i32(p.h);
    return select(-1, i32(c.xb + (ch * p.h + u32(max(iy, 0))) * p.w), ok);
}

fn tap2d(c: Col2d, rowoff: i32, kx: u32) -> f32 {
    let ix = c.ix0 + i32(kx);
    let ok = rowoff >= 0 && ix >= 0 && ix < i32(p.w);
    let v = x[select(0u, u32(rowoff + ix), ok)];
    return select(0.0, v, ok);
}

// row2d of 4 columns.
fn rows4(c: array<Col2d, 4>, ch: u32, ky: u32) -> array<i32, 4> {
    return array<i32, 4>(row2d(c[0], ch, ky), row2d(c[1], ch, ky), row2d(c[2], ch, ky),
                         row2d(c[3], ch, ky));
}

// The taps at kx of 4 columns (their rows `ro` from rows4).
fn taps4(c: array<Col2d, 4>, ro: array<i32, 4>, kx: u32) -> vec4<f32> {
    return vec4<f32>(tap2d(c[0], ro[0], kx), tap2d(c[1], ro[1], kx), tap2d(c[2], ro[2], kx),
                     tap2d(c[3], ro[3], kx));
}

// One input column of conv_t2x2.
struct ColT {
    ok: bool,
    xb: u32,     // b·ci·h·w + y·w + x
    b: u32,
    iy: u32,
    ix: u32,
}

fn colt(col: u32) -> ColT {
    let npix = p.h * p.w;
    let ncol = p.n * npix;
    var c: ColT;
    c.ok = col < ncol;
    let cc = min(col, ncol - 1u);
    c.b = cc / npix;
    let pix = cc % npix;
    c.iy = pix / p.w;
    c.ix = pix % p.w;
    c.xb = c.b * p.ci * npix + pix;
    return c;
}

fn store_t(c: ColT, r: u32, v: f32) {
    let o = r / 4u;
    let i = (r / 2u) % 2u;
    let j = r % 2u;
    let ow = 2u * p.w;
    put(((c.b * p.co + o) * 2u * p.h + 2u * c.iy + i) * ow + 2u * c.ix + j, v);
}

fn bias_of(o: u32) -> f32 {
    return select(0.0, bias[o], (p.flags & 1u) != 0u);
}

// acc[4·s + i] += A[row 4·s + i] · bv for the rows lane s holds in `av`.
fn mac_sg8(acc: ptr<function, array<vec4<f32>, 32>>, av: vec4<f32>, bv: vec4<f32>) {
    { let a = subgroupBroadcast(av, 0u); (*acc)[0] = fma(vec4<f32>(a.x), bv, (*acc)[0]); (*acc)[1] = fma(vec4<f32>(a.y), bv, (*acc)[1]); (*acc)[2] = fma(vec4<f32>(a.z), bv, (*acc)[2]); (*acc)[3] = fma(vec4<f32>(a.w), bv, (*acc)[3]); }
    { let a = subgroupBroadcast(av, 1u); (*acc)[4] = fma(vec4<f32>(a.x), bv, (*acc)[4]); (*acc)[5] = fma(vec4<f32>(a.y), bv, (*acc)[5]); (*acc)[6] = fma(vec4<f32>(a.z), bv, (*acc)[6]); (*acc)[7] = fma(vec4<f32>(a.w), bv, (*acc)[7]); }
    { let a = subgroupBroadcast(av, 2u); (*acc)[8] = fma(vec4<f32>(a.x), bv, (*acc)[8]); (*acc)[9] = fma(vec4<f32>(a.y), bv, (*acc)[9]); (*acc)[10] = fma(vec4<f32>(a.z), bv, (*acc)[10]); (*acc)[11] = fma(vec4<f32>(a.w), bv, (*acc)[11]); }
    { let a = subgroupBroadcast(av, 3u); (*acc)[12] = fma(vec4<f32>(a.x), bv, (*acc)[12]); (*acc)[13] = fma(vec4<f32>(a.y), bv, (*acc)[13]); (*acc)[14] = fma(vec4<f32>(a.z), bv, (*acc)[14]); (*acc)[15] = fma(vec4<f32>(a.w), bv, (*acc)[15]); }
    { let a = subgroupBroadcast(av, 4u); (*acc)[16] = fma(vec4<f32>(a.x), bv, (*acc)[16]); (*acc)[17] = fma(vec4<f32>(a.y), bv, (*acc)[17]); (*acc)[18] = fma(vec4<f32>(a.z), bv, (*acc)[18]); (*acc)[19] = fma(vec4<f32>(a.w), bv, (*acc)[19]); }
    { let a = subgroupBroadcast(av, 5u); (*acc)[20] = fma(vec4<f32>(a.x), bv, (*acc)[20]); (*acc)[21] = fma(vec4<f32>(a.y), bv, (*acc)[21]); (*acc)[22] = fma(vec4<f32>(a.z), bv, (*acc)[22]); (*acc)[23] = fma(vec4<f32>(a.w), bv, (*acc)[23]); }
    { let a = subgroupBroadcast(av, 6u); (*acc)[24] = fma(vec4<f32>(a.x), bv, (*acc)[24]); (*acc)[25] = fma(vec4<f32>(a.y), bv, (*acc)[25]); (*acc)[26] = fma(vec4<f32>(a.z), bv, (*acc)[26]); (*acc)[27] = fma(vec4<f32>(a.w), bv, (*acc)[27]); }
    { let a = subgroupBroadcast(av, 7u); (*acc)[28] = fma(vec4<f32>(a.x), bv, (*acc)[28]); (*acc)[29] = fma(vec4<f32>(a.y), bv, (*acc)[29]); (*acc)[30] = fma(vec4<f32>(a.z), bv, (*acc)[30]); (*acc)[31] = fma(vec4<f32>(a.w), bv, (*acc)[31]); }
}

// The 4 packed weights of rows r..r+3 at k (4 | r; rows past O are the zero pad rows, blocks
// past opad read 0).
fn a2d(r: u32, k: u32) -> vec4<f32> {
    let o4 = (p.co + 3u) / 4u;
    let q = r / 4u;
    return select(vec4<f32>(0.0), vec4<f32>(wt[k * o4 + min(q, o4 - 1u)]), q < o4);
}

// Rows r..r+3 (4 | r) of conv_t2x2's A at input channel c.
fn at2x2(r: u32, c: u32) -> vec4<f32> {
    let q = r / 4u;
    return select(vec4<f32>(0.0), vec4<f32>(wt[c * p.co + min(q, p.co - 1u)]), q < p.co);
}

@compute @workgroup_size(8)
fn conv2d_sg8(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let col0 = wid.x * 32u + lane * 4u;
    let r0 = wid.y * 32u;
    var cols: array<Col2d, 4>;
    for (var j = 0u; j < 4u; j++) { cols[j] = col2d(col0 + j); }
    var acc: array<vec4<f32>, 32>;
    for (var i = 0u; i < 32u; i++) { acc[i] = vec4<f32>(0.0); }
    let ra = r0 + lane * 4u;
    var k = 0u;
    if (p.stride == 1u && p.ow % 4u == 0u) {
        // Sliding taps: columns col0..col0+3 sit at ix0..ix0+3 of one input row.
        for (var ch = 0u; ch < p.ci; ch++) {
            for (var ky = 0u; ky < p.kh; ky++) {
                let ro = row2d(cols[0], ch, ky);
                var bv = vec4<f32>(tap2d(cols[0], ro, 0u), tap2d(cols[0], ro, 1u),
                                   tap2d(cols[0], ro, 2u), tap2d(cols[0], ro, 3u));
                for (var kx = 0u; kx < p.kw; kx++) {
                    mac_sg8(&acc, a2d(ra, k), bv);
                    k++;
                    bv = vec4<f32>(bv.yzw, tap2d(cols[0], ro, kx + 4u));
                }
            }
        }
    } else {
        for (var ch = 0u; ch < p.ci; ch++) {
            for (var ky = 0u; ky < p.kh; ky++) {
                let ro = rows4(cols, ch, ky);
                for (var kx = 0u; kx < p.kw; kx++) {
                    mac_sg8(&acc, a2d(ra, k), taps4(cols, ro, kx));
                    k++;
                }
            }
        }
    }
    let npix = p.oh * p.ow;
    for (var r = 0u; r < 32u; r++) {
        let o = r0 + r;
        if (o >= p.co) { break; }
        let bo = bias_of(o);
        for (var j = 0u; j < 4u; j++) {
            if (cols[j].ok) { put(cols[j].ob + o * npix, acc[r][j] + bo); }
        }
    }
}

// conv2d on CPU adapters where 8 | ow: each lane owns 8 neighbouring output pixels of one row
// (a 32×64 block per subgroup, two accumulator blocks), so each weight vec4 — 4 gathered
// components per k, the loads that dominate — feeds twice the multiply-adds of `conv2d_sg8`
// (timings: the README's performance section). The 8 columns share one input row:
// with stride 1 their taps slide along it (one new input value per kx step), otherwise each
// kx step gathers the 8 taps kx + stride·j. With 8 | ow a lane's columns are all in or all
// out of the batch.
@compute @workgroup_size(8)
fn conv2d_sg8w(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let c0 = col2d(wid.x * 64u + lane * 8u);
    let r0 = wid.y * 32u;
    var acc0: array<vec4<f32>, 32>;
    var acc1: array<vec4<f32>, 32>;
    for (var i = 0u; i < 32u; i++) { acc0[i] = vec4<f32>(0.0); acc1[i] = vec4<f32>(0.0); }
    let ra = r0 + lane * 4u;
    let s = p.stride;
    var k = 0u;
    if (s == 1u) {
        for (var ch = 0u; ch < p.ci; ch++) {
            for (var ky = 0u; ky < p.kh; ky++) {
                // Taps kx..kx+7, sliding along the input row.
                let ro = row2d(c0, ch, ky);
                var b0 = vec4<f32>(tap2d(c0, ro, 0u), tap2d(c0, ro, 1u), tap2d(c0, ro, 2u), tap2d(c0, ro, 3u));
                var b1 = vec4<f32>(tap2d(c0, ro, 4u), tap2d(c0, ro, 5u), tap2d(c0, ro, 6u), tap2d(c0, ro, 7u));
                for (var kx = 0u; kx < p.kw; kx++) {
                    let av = a2d(ra, k);
                    mac_sg8(&acc0, av, b0);
                    mac_sg8(&acc1, av, b1);
                    k++;
                    b0 = vec4<f32>(b0.yzw, b1.x);
                    b1 = vec4<f32>(b1.yzw, tap2d(c0, ro, kx + 8u));
                }
            }
        }
    } else {
        for (var ch = 0u; ch < p.ci; ch++) {
            for (var ky = 0u; ky < p.kh; ky++) {
                let ro = row2d(c0, ch, ky);
                for (var kx = 0u; kx < p.kw; kx++) {
                    let b0 = vec4<f32>(tap2d(c0, ro, kx), tap2d(c0, ro, kx + s), tap2d(c0, ro, kx + 2u * s),
                                       tap2d(c0, ro, kx + 3u * s));
                    let b1 = vec4<f32>(tap2d(c0, ro, kx + 4u * s), tap2d(c0, ro, kx + 5u * s),
                                       tap2d(c0, ro, kx + 6u * s), tap2d(c0, ro, kx + 7u * s));
                    let av = a2d(ra, k);
                    mac_sg8(&acc0, av, b0);
                    mac_sg8(&acc1, av, b1);
                    k++;
                }
            }
        }
    }
    if (!c0.ok) { return; }
    let npix = p.oh * p.ow;
    for (var r = 0u; r < 32u; r++) {
        let o = r0 + r;
        if (o >= p.co) { break; }
        let bo = bias_of(o);
        let ob = c0.ob + o * npix;
        for (var j = 0u; j < 4u; j++) {
            put(ob + j, acc0[r][j] + bo);
            put(ob + 4u + j, acc1[r][j] + bo);
        }
    }
}

// conv_t2x2 on CPU adapters where 8 | w: each lane owns 8 neighbouring input pixels of one row
// (a 32×64 block per subgroup), so each weight vec4 feeds twice the multiply-adds of
// `conv_t2x2_sg8`.
@compute @workgroup_size(8)
fn conv_t2x2_sg8w(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let c0 = colt(wid.x * 64u + lane * 8u);
    let r0 = wid.y * 32u;
    let npix = p.h * p.w;
    var acc0: array<vec4<f32>, 32>;
    var acc1: array<vec4<f32>, 32>;
    for (var i = 0u; i < 32u; i++) { acc0[i] = vec4<f32>(0.0); acc1[i] = vec4<f32>(0.0); }
    let xb = select(0u, c0.xb, c0.ok);
    for (var ch = 0u; ch < p.ci; ch++) {
        let i = xb + ch * npix;
        let b0 = select(vec4<f32>(0.0), vec4<f32>(x[i], x[i + 1u], x[i + 2u], x[i + 3u]), c0.ok);
        let b1 = select(vec4<f32>(0.0), vec4<f32>(x[i + 4u], x[i + 5u], x[i + 6u], x[i + 7u]), c0.ok);
        let av = at2x2(r0 + lane * 4u, ch);
        mac_sg8(&acc0, av, b0);
        mac_sg8(&acc1, av, b1);
    }
    if (!c0.ok) { return; }
    for (var r = 0u; r < 32u; r++) {
        let rr = r0 + r;
        if (rr >= 4u * p.co) { break; }
        let bo = bias_of(rr / 4u);
        var c = c0;
        for (var j = 0u; j < 4u; j++) {
            c.ix = c0.ix + j;
            store_t(c, rr, acc0[r][j] + bo);
            c.ix = c0.ix + 4u + j;
            store_t(c, rr, acc1[r][j] + bo);
        }
    }
}

@compute @workgroup_size(8)
fn conv_t2x2_sg8(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let col0 = wid.x * 32u + lane * 4u;
    let r0 = wid.y * 32u;
    let npix = p.h * p.w;
    var cols: array<ColT, 4>;
    for (var j = 0u; j < 4u; j++) { cols[j] = colt(col0 + j); }
    var acc: array<vec4<f32>, 32>;
    for (var i = 0u; i < 32u; i++) { acc[i] = vec4<f32>(0.0); }
    for (var ch = 0u; ch < p.ci; ch++) {
        var bv: vec4<f32>;
        for (var j = 0u; j < 4u; j++) {
            bv[j] = select(0.0, x[cols[j].xb + ch * npix], cols[j].ok);
        }
        mac_sg8(&acc, at2x2(r0 + lane * 4u, ch), bv);
    }
    for (var r = 0u; r < 32u; r++) {
        let rr = r0 + r;
        if (rr >= 4u * p.co) { break; }
        let bo = bias_of(rr / 4u);
        for (var j = 0u; j < 4u; j++) {
            if (cols[j].ok) { store_t(cols[j], rr, acc[r][j] + bo); }
        }
    }
}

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
    let npix = p.oh * p.ow;
    for (var i = 0u; i < 4u; i++) {
        let o = r0 + i;
        if (o >= p.co) { break; }
        let bo = bias_of(o);
        for (var j = 0u; j < 4u; j++) {
            if (cols[j].ok) { put(cols[j].ob + o * npix, acc[i][j] + bo); }
        }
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
        let rr = r0 + i;
        if (rr >= 4u * p.co) { break; }
        let bo = bias_of(rr / 4u);
        for (var j = 0u; j < 4u; j++) {
            if (cols[j].ok) { store_t(cols[j], rr, acc[i][j] + bo); }
        }
    }
}
