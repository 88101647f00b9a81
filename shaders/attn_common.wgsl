// The attention kernels' shared part (`// @include attn_common`):
// the parameter block, the bindings, the window / padding / roll / q-pool address helpers and
// the row loads with RoPE. The including shader defines `DH4` (padded head dim / 4: the row
// arrays hold 4·DH4 values).

// @include nan

struct Params {
    nq: u32, nk: u32, heads: u32, nw: u32,       // nw: mask windows (0 = no mask)
    q_rs: u32, q_off: u32, k_rs: u32, k_off: u32,
    v_rs: u32, v_off: u32, o_rs: u32, g_off: u32, // g_off: mask index of group 0 of the bound ranges
    cosine: u32, rope: u32, scale: f32, dh: u32,  // dh: real head dim (≤ 4·DH4)
    // Window mode (win ≠ 0): q/k/v/O are un-partitioned channels-last grids; group g is window
    // (g mod nwh·nww) of batch item g / (nwh·nww), token t its row-major position; the rolled,
    // padded frame maps to grid rows in the loads and the store (win = 2: padded tokens read PAD).
    win: u32, g_base: u32, shift: u32, nwh: u32,
    nww: u32, qh: u32, qw: u32, qws: u32,
    kh: u32, kw: u32, kws: u32, qpool: u32,     // qpool: q = 2×2 max-pool of a (2qh, 2qw) grid
    ng: u32,                                    // groups in this dispatch (the tile kernels pack several)
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> Q: array<f32>;
@group(0) @binding(1) var<storage, read> K: array<f32>;
@group(0) @binding(2) var<storage, read> V: array<f32>;
@group(0) @binding(3) var<storage, read> LS: array<f32>;    // logit scale per head (cosine)
@group(0) @binding(4) var<storage, read> MASK: array<f32>;  // (nw, nq, nk)
@group(0) @binding(5) var<storage, read> ROPE: array<f32>;  // (positions, dh): cos | sin
@group(0) @binding(6) var<storage, read_write> O: array<f32>;
@group(0) @binding(7) var<storage, read> PAD: array<f32>;   // pad row (win = 2)

const PADDED: u32 = 0xffffffffu;

// Where window g (local to the bound range) of an h × w grid with window ws starts, per
// invocation once: (batch item, first row, first column, roll mod h, roll mod w). Integer
// division is scalarised on CPU adapters, so the per-token mapping below avoids it.
struct Win { b: u32, y0: u32, x0: u32, sh: u32, sw: u32, h: u32, w: u32, ws: u32 }

// a / b for a < 2²², b ≥ 1 in f32: (a + ½)/b is ≥ ½/b away from an integer, the rounding
// error (≈ 2⁻²³·a/b) is smaller. CPU adapters scalarise integer division; this stays SIMD.
fn fdiv(a: u32, b: u32) -> u32 {
    return u32((f32(a) + 0.5) / f32(b));
}

fn win_of(g: u32, h: u32, w: u32, ws: u32) -> Win {
    let nww = max(p.nww, 1u); // grouped mode (win = 0) passes no windows
    let per = max(p.nwh, 1u) * nww;
    let b = fdiv(g, per);
    let wi = g - b * per;
    let wy = fdiv(wi, nww);
    let wx = wi - wy * nww;
    let sh = p.shift - fdiv(p.shift, h) * h;
    let sw = p.shift - fdiv(p.shift, w) * w;
    return Win(b, wy * ws, wx * ws, sh, sw, h, w, ws);
}

// Grid row of token t (row-major inside the window), or PADDED for a token of the padding:
// partition rolls by −shift, so the token at (y, x) of the rolled frame is grid row
// ((y + shift) mod h, (x + shift) mod w); the reassembly rolls back by +shift, which puts the
// output of that token on the same row (t < ws² < 2¹⁶: the launcher checks ws < 256).
fn grid_row(o: Win, t: u32) -> u32 {
    let ty = fdiv(t, o.ws);
    let y = o.y0 + ty;
    let x = o.x0 + t - ty * o.ws;
    if (y >= o.h || x >= o.w) { return PADDED; }
    var ys = y + o.sh;
    if (ys >= o.h) { ys -= o.h; }
    var xs = x + o.sw;
    if (xs >= o.w) { xs -= o.w; }
    return (o.b * o.h + ys) * o.w + xs;
}

fn q_row(g: u32, o: Win, t: u32) -> u32 {
    if (p.win == 0u) { return g * p.nq + t; }
    return grid_row(o, t);
}

fn kv_row(g: u32, o: Win, t: u32) -> u32 {
    if (p.win == 0u) { return g * p.nk + t; }
    return grid_row(o, t);
}

// llvmpipe stops an invocation's loops after 65535 iterations in total (all loops together;
// loops with a constant trip count of at most ~32 are unrolled and do not count): the
// per-element loops below run DH4 × (4 or 2) with constant bounds, not 4·DH4 or dh / 2.

// RoPE's (cos θ, sin θ) of element pair (i, i + dh/2) at position `pos`, and the rotation of
// that pair (rotate-half: x1·c − x2·s, x1·s + x2·c).
fn rope_cs(pos: u32, i: u32) -> vec2<f32> {
    return vec2<f32>(ROPE[pos * p.dh + i], ROPE[pos * p.dh + p.dh / 2u + i]);
}

fn rope_rot(x1: f32, x2: f32, cs: vec2<f32>) -> vec2<f32> {
    return vec2<f32>(x1 * cs.x - x2 * cs.y, x1 * cs.y + x2 * cs.x);
}

// RoPE at position `pos`, in place.
fn rope_apply(r: ptr<function, array<f32, 4 * DH4>>, pos: u32) {
    let half = p.dh / 2u;
    for (var i4 = 0u; i4 < DH4; i4++) { for (var i2 = 0u; i2 < 2u; i2++) {
        let i = 2u * i4 + i2;
        if (i >= half) { continue; }
        let x = rope_rot((*r)[i], (*r)[i + half], rope_cs(pos, i));
        (*r)[i] = x.x;
        (*r)[i + half] = x.y;
    } }
}

// Cosine attention (F.normalize): max(‖r‖, 1e-12) of a head vector, the squares summed in
// element order; q is scaled by `logit_scale(h)` over it, k by its inverse.
fn row_norm(r: array<f32, 4 * DH4>) -> f32 {
    var ss = 0.0;
    for (var i4 = 0u; i4 < DH4; i4++) { for (var c = 0u; c < 4u; c++) { ss += r[4u * i4 + c] * r[4u * i4 + c]; } }
    return max(sqrt(ss), 1e-12);
}

// exp(min(logit_scale_h, ln 100)): the cosine logits' per-head scale.
fn logit_scale(h: u32) -> f32 {
    return exp(min(LS[h], 4.605170185988091));
}

// Element `i` of one head vector (row `row` of `rs` values, columns from `col`, of Q, K or V
// by `src`): 0 from dh on; a PADDED row is zeros, or the pad row's same column when win = 2.
fn row_elem(src: u32, row: u32, rs: u32, col: u32, i: u32) -> f32 {
    var v = 0.0;
    if (i < p.dh) {
        if (row == PADDED) {
            if (p.win == 2u) { v = PAD[col + i]; }
        } else {
            let b = row * rs + col + i;
            if (src == 0u) { v = Q[b]; } else if (src == 1u) { v = K[b]; } else { v = V[b]; }
        }
    }
    return v;
}

// Loads one head vector (`row_elem` for every element), applies RoPE at position `pos` if
// enabled, returns it as a scalar array padded with zeros.
fn load_row(src: u32, row: u32, rs: u32, col: u32, pos: u32, rope: bool) -> array<f32, 4 * DH4> {
    var r: array<f32, 4 * DH4>;
    for (var i4 = 0u; i4 < DH4; i4++) { for (var c = 0u; c < 4u; c++) {
        r[4u * i4 + c] = row_elem(src, row, rs, col, 4u * i4 + c);
    } }
    if (rope) { rope_apply(&r, pos); }
    return r;
}

// Where the 2×2 block of pooled-grid row `row` (not PADDED) starts in the (2qh, 2qw) grid the
// q binding holds, at column `col`; `pooled_elem` is element `i` of its max-pool: the
// NaN-propagating max of the block in the order of the max-pool kernel, 0 from dh on.
fn pooled_base(row: u32, col: u32) -> u32 {
    let b = row / (p.qh * p.qw);
    let y = (row / p.qw) % p.qh;
    let x = row % p.qw;
    return ((b * 2u * p.qh + 2u * y) * 2u * p.qw + 2u * x) * p.q_rs + col;
}

fn pooled_elem(s00: u32, i: u32) -> f32 {
    var v = 0.0;
    if (i < p.dh) {
        let s10 = s00 + 2u * p.qw * p.q_rs;
        v = max_nan(max_nan(Q[s00 + i], Q[s00 + p.q_rs + i]),
                    max_nan(Q[s10 + i], Q[s10 + p.q_rs + i]));
    }
    return v;
}

// The q head vector of pooled-grid row `row` (not PADDED), then RoPE.
fn load_q_pooled(row: u32, col: u32, pos: u32, rope: bool) -> array<f32, 4 * DH4> {
    let s00 = pooled_base(row, col);
    var r: array<f32, 4 * DH4>;
    for (var i4 = 0u; i4 < DH4; i4++) { for (var c = 0u; c < 4u; c++) {
        r[4u * i4 + c] = pooled_elem(s00, 4u * i4 + c);
    } }
    if (rope) { rope_apply(&r, pos); }
    return r;
}

// The q head vector of head h at grid row `qr` (from q_row; PADDED for a token of the
// padding), token t: max-pooled (qpool) or loaded, RoPE at t.
fn load_q(qr: u32, h: u32, t: u32, rope: bool) -> array<f32, 4 * DH4> {
    if (p.qpool != 0u && qr != PADDED) {
        return load_q_pooled(qr, p.q_off + h * p.dh, t, rope);
    }
    return load_row(0u, qr, p.q_rs, p.q_off + h * p.dh, t, rope);
}

// The k head vector of head h at grid row `row` (from kv_row), token t, RoPE at t.
fn load_k(row: u32, h: u32, t: u32, rope: bool) -> array<f32, 4 * DH4> {
    return load_row(1u, row, p.k_rs, p.k_off + h * p.dh, t, rope);
}

// The v head vector of head h at grid row `row`.
fn load_v(row: u32, h: u32) -> array<f32, 4 * DH4> {
    return load_row(2u, row, p.v_rs, p.v_off + h * p.dh, 0u, false);
}

// What q is scaled by: the dot scale, or for cosine attention logit_scale(h) / ‖q‖.
fn q_scale(h: u32, q: array<f32, 4 * DH4>) -> f32 {
    if (p.cosine != 0u) { return logit_scale(h) / row_norm(q); }
    return p.scale;
}

// What k is scaled by: 1, or for cosine attention 1 / ‖k‖.
fn k_scale(k: array<f32, 4 * DH4>) -> f32 {
    if (p.cosine != 0u) { return 1.0 / row_norm(k); }
    return 1.0;
}
