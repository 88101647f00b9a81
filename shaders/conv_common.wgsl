// The convolutions' shared part (conv_gemm.wgsl, conv_gemm_sg.wgsl): the weight type,
// parameters, bindings, the implicit-GEMM gathers and scatters, the bias and the packed-weight
// loads.

// @include flags
// @include wt

struct Params {
    n: u32, ci: u32, h: u32, w: u32,
    co: u32, oh: u32, ow: u32, kh: u32,
    kw: u32, stride: u32, pad: u32, flags: u32, // FLAG_BIAS, FLAG_RESIDUAL (flags.wgsl)
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> x: array<f32>;

// conv2d: the packed weight; conv_t2x2: the dense (I, O, 2, 2) weight, whose 4·O rows (o, i, j)
// at one input channel are contiguous (4 | 4·O: whole vec4s).
@group(0) @binding(1) var<storage, read> wt: array<vec4<WT>>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
// Added to the output after the bias (FLAG_RESIDUAL): shaped like y, bound over the same range.
@group(0) @binding(3) var<storage, read> R: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn put(i: u32, v: f32) {
    var r = v;
    if ((p.flags & FLAG_RESIDUAL) != 0u) { r += R[i]; }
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

// Column `col` of a GEMM whose columns are the `npix` pixels of each batch item: whether it
// is one (col < N·npix), and the batch item and pixel of it (of the last column if not).
struct ColPos {
    ok: bool,
    b: u32,
    pix: u32,
}

fn col_pos(col: u32, npix: u32) -> ColPos {
    let ncol = p.n * npix;
    let cc = min(col, ncol - 1u);
    return ColPos(col < ncol, cc / npix, cc % npix);
}

fn col2d(col: u32) -> Col2d {
    let npix = p.oh * p.ow;
    let cp = col_pos(col, npix);
    let oy = cp.pix / p.ow;
    let ox = cp.pix % p.ow;
    var c: Col2d;
    c.ok = cp.ok;
    c.xb = cp.b * p.ci * p.h * p.w;
    c.iy0 = i32(oy * p.stride) - i32(p.pad);
    c.ix0 = i32(ox * p.stride) - i32(p.pad);
    c.ob = cp.b * p.co * npix + cp.pix;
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
    let cp = col_pos(col, npix);
    return ColT(cp.ok, cp.b * p.ci * npix + cp.pix, cp.b, cp.pix / p.w, cp.pix % p.w);
}

fn store_t(c: ColT, r: u32, v: f32) {
    let o = r / 4u;
    let i = (r / 2u) % 2u;
    let j = r % 2u;
    let ow = 2u * p.w;
    put(((c.b * p.co + o) * 2u * p.h + 2u * c.iy + i) * ow + 2u * c.ix + j, v);
}

fn bias_of(o: u32) -> f32 {
    return select(0.0, bias[o], (p.flags & FLAG_BIAS) != 0u);
}

// Stores output channel o (< co) of the 4 conv2d columns `cols` (those in the batch): v + bias.
fn store_cols2d(cols: ptr<function, array<Col2d, 4>>, o: u32, v: vec4<f32>) {
    let npix = p.oh * p.ow;
    let bo = bias_of(o);
    for (var j = 0u; j < 4u; j++) {
        if ((*cols)[j].ok) { put((*cols)[j].ob + o * npix, v[j] + bo); }
    }
}

// Stores row rr (< 4·co) of conv_t2x2's product at the 4 columns `cols` (those in the batch):
// v + bias.
fn store_cols_t(cols: ptr<function, array<ColT, 4>>, rr: u32, v: vec4<f32>) {
    let bo = bias_of(rr / 4u);
    for (var j = 0u; j < 4u; j++) {
        if ((*cols)[j].ok) { store_t((*cols)[j], rr, v[j] + bo); }
    }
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
