// The tile attention kernels' common body (`// @include attn_tile`, after `attn_common`), in the
// flash-attention-2 structure: a workgroup owns BQ query rows of one head (one group, or
// several small groups packed when a group has fewer than BQ queries), streams the keys in
// tiles of TK rows and keeps the softmax state per row in f32 (running max Ms, sum Ls; the
// output accumulator is rescaled by exp(m_old − m_new) before each P·V). Per key tile:
//   stage K, V (RoPE, cosine normalisation applied on the way; element type ET)
//   → S = Q·Kᵀ (`tile_s`, the variant's tile product) → online softmax on S, P = exp(S − m)
//   rounded to ET (Ls sums the rounded values, so the weights and their sum agree)
//   → O = diag(corr)·O + P·V (`tile_pv`).
// The including shader defines ET, BQ, TK, WG, DH4 (DHP = 4·DH4 ≥ dh, zero-padded), PACK_KEYS,
// and the variant functions `tile_init`, `tile_s`, `tile_rescale` (row r's accumulator times
// corr, in the softmax phase), `tile_pv`, `tile_store`.
// Packing (nq < BQ): a workgroup holds ⌊BQ / nq⌋ groups; its key stream is their keys one
// group after another, and a score of a query and a key of different groups is left out (as a
// mask would). llvmpipe's loop limit (65535 iterations per invocation, all loops together;
// constant loops of ≤ ~32 trips are unrolled and free): per key tile an invocation runs O(1)
// loops with a runtime bound, element loops are DH4 × 4 with constant bounds; the launcher
// checks ⌈keys / TK⌉ tiles against the limit.

const DHP: u32 = 4u * DH4;
const NONE: u32 = 0xffffffffu;

var<workgroup> Qs: array<ET, BQ * DHP>;   // [row][d], scaled (dot scale or cosine factor)
var<workgroup> Ks: array<ET, TK * DHP>;   // [key][d], cosine-normalised
var<workgroup> Vs: array<ET, TK * DHP>;   // [key][d]
var<workgroup> Ss: array<f32, BQ * TK>;   // [row][key] logits of this tile
var<workgroup> Ps: array<ET, BQ * TK>;    // [row][key] exp(s − m)
var<workgroup> Ms: array<f32, BQ>;        // running row max
var<workgroup> Ls: array<f32, BQ>;        // running row sum
var<workgroup> Cs: array<f32, BQ>;        // this tile's rescale factor exp(m_old − m_new)
var<workgroup> Rg: array<u32, BQ>;        // row's group (dispatch-local), NONE if no row
var<workgroup> Rt: array<u32, BQ>;        // row's query token in its group
var<workgroup> Ro: array<u32, BQ>;        // row's output offset, NONE if nothing is stored
var<workgroup> Kg: array<u32, TK>;        // key's group (dispatch-local), NONE if no key
var<workgroup> Kt: array<u32, TK>;        // key's token in its group

// Groups per workgroup: ⌊BQ / nq⌋ when a group has fewer queries than the tile and at most
// PACK_KEYS keys (small windows; packing multiplies the keys a workgroup streams), else 1.
fn packed() -> u32 {
    if (p.nq >= BQ || p.nk > PACK_KEYS) { return 1u; }
    return BQ / max(p.nq, 1u);
}

// r · f, in place.
fn scale_row(r: ptr<function, array<f32, 4 * DH4>>, f: f32) {
    for (var i4 = 0u; i4 < DH4; i4++) { for (var c = 0u; c < 4u; c++) { (*r)[4u * i4 + c] *= f; } }
}

fn attn_tile_main(wid: vec3<u32>, lid: u32, sid: u32) {
    let h = wid.y;
    let pk = packed();
    let rope = p.rope != 0u;
    // Rows: (group, token), the q load (pool, RoPE, scale) and the output row.
    for (var r = lid; r < BQ; r += WG) {
        var g = NONE;
        var t = 0u;
        if (pk == 1u) {
            t = wid.x * BQ + r;
            if (t < p.nq) { g = wid.z; }
        } else {
            let j = fdiv(r, p.nq);
            t = r - j * p.nq;
            let gg = wid.z * pk + j;
            if (j < pk && gg < p.ng) { g = gg; }
        }
        Rg[r] = g;
        Rt[r] = t;
        Ms[r] = -0x1.fffffep+127f;
        Ls[r] = 0.0;
        var q: array<f32, 4 * DH4>;
        var o = NONE;
        if (g != NONE) {
            let ga = g + p.g_base;
            let qw = win_of(ga, max(p.qh, 1u), max(p.qw, 1u), max(p.qws, 1u));
            let qr = q_row(ga, qw, t);
            q = load_q(qr, h, t, rope);
            scale_row(&q, q_scale(h, q));
            if (qr != PADDED) { o = qr * p.o_rs + h * p.dh; }
        }
        Ro[r] = o;
        for (var i4 = 0u; i4 < DH4; i4++) { for (var c = 0u; c < 4u; c++) { Qs[r * DHP + 4u * i4 + c] = ET(q[4u * i4 + c]); } }
    }
    tile_init(lid);

    let nkeys = select(p.nk, pk * p.nk, pk > 1u);
    let ms = max(p.nw, 1u);
    for (var t0 = 0u; t0 < nkeys; t0 += TK) {
        // Stage K (invocations 0..TK of the stride) and V (TK..2·TK).
        for (var i0 = lid; i0 < 2u * TK; i0 += WG) {
            let isk = i0 < TK;
            let c = select(i0 - TK, i0, isk);
            let j = t0 + c;
            var g = NONE;
            var t = j;
            if (pk > 1u) {
                let jg = fdiv(j, p.nk);
                t = j - jg * p.nk;
                let gg = wid.z * pk + jg;
                if (j < nkeys && gg < p.ng) { g = gg; }
            } else if (j < p.nk) {
                g = wid.z;
            }
            var r: array<f32, 4 * DH4>;
            if (g != NONE) {
                let ga = g + p.g_base;
                let kw = win_of(ga, max(p.kh, 1u), max(p.kw, 1u), max(p.kws, 1u));
                let row = kv_row(ga, kw, t);
                if (isk) {
                    r = load_k(row, h, t, rope);
                    if (p.cosine != 0u) { scale_row(&r, k_scale(r)); }
                } else {
                    r = load_v(row, h);
                }
            }
            if (isk) {
                Kg[c] = g;
                Kt[c] = t;
                for (var i4 = 0u; i4 < DH4; i4++) { for (var e = 0u; e < 4u; e++) { Ks[c * DHP + 4u * i4 + e] = ET(r[4u * i4 + e]); } }
            } else {
                for (var i4 = 0u; i4 < DH4; i4++) { for (var e = 0u; e < 4u; e++) { Vs[c * DHP + 4u * i4 + e] = ET(r[4u * i4 + e]); } }
            }
        }
        workgroupBarrier();
        tile_s(lid, sid);
        workgroupBarrier();
        // Online softmax, one invocation per row.
        for (var r = lid; r < BQ; r += WG) {
            let g = Rg[r];
            let mo = Ms[r];
            var mt = mo;
            let mb = ((g + p.g_base + p.g_off) % ms) * p.nq * p.nk + Rt[r] * p.nk;
            for (var c = 0u; c < TK; c++) {
                let kg = Kg[c];
                var s = Ss[r * TK + c];
                if (p.nw != 0u && g != NONE && kg == g) { s += MASK[mb + Kt[c]]; }
                Ss[r * TK + c] = s;
                if (g != NONE && kg == g) { mt = max(mt, s); }
            }
            let corr = exp(mo - mt);
            var l = 0.0;
            for (var c = 0u; c < TK; c++) {
                var e = ET(0.0);
                if (g != NONE && Kg[c] == g) { e = ET(exp(Ss[r * TK + c] - mt)); }
                Ps[r * TK + c] = e;
                l += f32(e);
            }
            Ms[r] = mt;
            Ls[r] = Ls[r] * corr + l;
            Cs[r] = corr;
            tile_rescale(r, corr);
        }
        workgroupBarrier();
        tile_pv(lid, sid);
        workgroupBarrier();
    }
    tile_store(lid);
}
