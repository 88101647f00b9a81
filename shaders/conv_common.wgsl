// The convolutions' shared part (conv_gemm.wgsl, conv_gemm_sg.wgsl): parameters, bindings,
// the implicit-GEMM gathers and scatters, the bias and the packed-weight loads.

struct Params {
    n: u32, ci: u32, h: u32, w: u32,
    co: u32, oh: u32, ow: u32, kh: u32,
    kw: u32, stride: u32, pad: u32, flags: u32, // bit0 bias, bit1 residual
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> x: array<f32>;
// `WT`, the weight element type, is declared by each including shader (defines apply to a
// shader's own lines).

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
