// Attention variant for CPU-style adapters with 8-lane subgroups (llvmpipe), built like the
// subgroup GEMM (`gemm_sg.wgsl`): such drivers run a workgroup of 8 as one SIMD thread, turn
// every load inside a loop into a per-lane gather and a `subgroupBroadcast` from a constant
// lane into a register splat, so what limits them is loads per FMA. One subgroup per
// workgroup owns RQ = 8·RPL query rows of one (group, head); lane L prepares rows L·RPL + i
// (q-pool, RoPE, scale or cosine factor, as the scalar kernel) into Qs. Per tile of 32 keys:
//   S = Q·Kᵀ as the GEMM computes A·Bᵀ: per 4 head channels, lane L reads its RPL query rows
//     and its keys 4L..4L+3, the rows are shared by broadcast (16 FMAs per broadcast vec4);
//     lane L holds the scores of its 4 keys for all RQ rows. The keys come straight from K
//     (cosine attention then scales the scores by the keys' inverse norms), or, with RoPE or
//     padded windows, are first prepared by their lane into Ks (`row_elem`, RoPE);
//   online softmax in f32: the row max over the subgroup (subgroupMax), P = exp(S − m) into
//     Ps; each lane keeps its partial row sums (summed over the subgroup at the end);
//   O += P·V as the GEMM computes A·B with B (K, N): lane L owns output columns
//     L·CPL .. L·CPL + CPL of every row; per 4 keys it reads its RPL rows of P (broadcast to
//     all lanes) and its CPL values of the 4 V rows (4·CPL FMAs per broadcast value).
// Every value loaded feeds up to RQ FMAs (32 at RPL = 4). Qs and Ks are read only by the lane
// that wrote them; Ps crosses lanes (two barriers per tile). Keys past the end of the stream
// score nothing: P is 0 and the key loads are clamped to the last key. The product loops over
// head channels and key chunks have runtime bounds so they stay rolled (unrolled, their bodies
// made pipelines compile for minutes), and so have the loops that prepare the rows and keys:
// llvmpipe compiles every load site into a loop over the lanes, and loading element by element
// in unrolled loops made one pipeline compile for 35 s (head dim 72; 8 s rolled). llvmpipe's
// loop limit (65535 iterations per invocation) then bounds the key stream: `sg_max_keys` in
// src/kernels/attention.rs.

const DH4: u32 = 16u; // @define DH4 (head dim rounded up to 4, divided by 4)
const RPL: u32 = 4u;  // @define RPL (query rows per lane: the workgroup owns 8·RPL)
const RQ: u32 = 8u * RPL;
const DHP: u32 = 4u * DH4;
const CPL: u32 = (DHP + 7u) / 8u; // output columns per lane

// @include attn_common

var<workgroup> Qs: array<vec4<f32>, RQ * DH4>;  // [row][d/4], prepared
var<workgroup> Ks: array<vec4<f32>, 32u * DH4>; // [key][d/4], prepared
var<workgroup> Ps: array<vec4<f32>, RQ * 8u>;   // [row][key/4]: exp(s − m)

var<private> s: array<vec4<f32>, RQ>;        // this tile's scores: [row] over my 4 keys
var<private> o: array<array<f32, CPL>, RQ>;  // output accumulator: [row][my columns]
var<private> mx: array<f32, RQ>;             // running row max (uniform over the subgroup)
var<private> ls: array<f32, RQ>;             // running row sums over this lane's keys

// s[rows of lane src] += q(row)[4 channels] · my 4 keys (b0..b3: channel-major over the keys).
fn s_rows(a: array<vec4<f32>, RPL>, src: u32, b0: vec4<f32>, b1: vec4<f32>, b2: vec4<f32>, b3: vec4<f32>) {
    for (var i = 0u; i < RPL; i++) {
        let r = src * RPL + i;
        s[r] = fma(vec4<f32>(a[i].x), b0, fma(vec4<f32>(a[i].y), b1, fma(vec4<f32>(a[i].z), b2, fma(vec4<f32>(a[i].w), b3, s[r]))));
    }
}

// s[every row] += q(row)[channels 4·kk ..] · my 4 keys: the rows of each lane broadcast.
fn s_chunk(kk: u32, b0: vec4<f32>, b1: vec4<f32>, b2: vec4<f32>, b3: vec4<f32>, lane: u32) {
    var qa: array<vec4<f32>, RPL>;
    for (var i = 0u; i < RPL; i++) { qa[i] = Qs[(lane * RPL + i) * DH4 + kk]; }
    var a: array<vec4<f32>, RPL>;
    for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(qa[i], 0u); } s_rows(a, 0u, b0, b1, b2, b3);
    for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(qa[i], 1u); } s_rows(a, 1u, b0, b1, b2, b3);
    for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(qa[i], 2u); } s_rows(a, 2u, b0, b1, b2, b3);
    for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(qa[i], 3u); } s_rows(a, 3u, b0, b1, b2, b3);
    for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(qa[i], 4u); } s_rows(a, 4u, b0, b1, b2, b3);
    for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(qa[i], 5u); } s_rows(a, 5u, b0, b1, b2, b3);
    for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(qa[i], 6u); } s_rows(a, 6u, b0, b1, b2, b3);
    for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(qa[i], 7u); } s_rows(a, 7u, b0, b1, b2, b3);
}

// o[rows of lane src][my columns] += P(row)[4 keys] · V[4 keys][my columns].
fn pv_rows(a: array<vec4<f32>, RPL>, src: u32, v: array<array<f32, CPL>, 4>) {
    for (var i = 0u; i < RPL; i++) {
        let r = src * RPL + i;
        for (var c = 0u; c < CPL; c++) {
            o[r][c] = fma(a[i].x, v[0][c], fma(a[i].y, v[1][c], fma(a[i].z, v[2][c], fma(a[i].w, v[3][c], o[r][c]))));
        }
    }
}

// This lane's CPL values of V row `row` (a grid row, or PADDED: zeros, or the pad row): head
// columns col0 .. col0 + CPL (those below dh) of head `h`. Branch-free per element: a row is
// the same for every lane, the column test differs per lane.
fn v_part(row: u32, h: u32, col0: u32) -> array<f32, CPL> {
    var r: array<f32, CPL>;
    let hb = p.v_off + h * p.dh;
    if (row != PADDED) {
        let rb = row * p.v_rs + hb;
        for (var c = 0u; c < CPL; c++) {
            let cc = col0 + c;
            r[c] = select(0.0, V[rb + min(cc, p.dh - 1u)], cc < p.dh);
        }
    } else if (p.win == 2u) {
        for (var c = 0u; c < CPL; c++) {
            let cc = col0 + c;
            r[c] = select(0.0, PAD[hb + min(cc, p.dh - 1u)], cc < p.dh);
        }
    }
    return r;
}

@compute @workgroup_size(8)
fn attention_sg8(@builtin(workgroup_id) wid: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let g = wid.z + p.g_base;
    let h = wid.y;
    let rope = p.rope != 0u;
    let qw = win_of(g, max(p.qh, 1u), max(p.qw, 1u), max(p.qws, 1u));
    let kw = win_of(g, max(p.kh, 1u), max(p.kw, 1u), max(p.kws, 1u));
    let row0 = wid.x * RQ;
    let hcol = h * p.dh;

    // Runtime trip counts keep the loops over head channels rolled (one load site each, see
    // above); `one` (= 1: heads ≥ 1) does the same for the loop over this lane's rows.
    let one = min(1u, p.heads);
    let nkk = (p.dh + 3u) / 4u;
    let half = p.dh / 2u;
    // This lane's RPL query rows into Qs (q-pool, RoPE, scale or cosine factor, as the scalar
    // kernel): rows past nq are zeros.
    for (var i = 0u; i < one * RPL; i++) {
        let qi = row0 + lane * RPL + i;
        let qb = (lane * RPL + i) * DH4;
        let live = qi < p.nq;
        var qr = PADDED;
        if (live) { qr = q_row(g, qw, qi); }
        let pooled = p.qpool != 0u && qr != PADDED;
        var s00 = 0u;
        if (pooled) { s00 = pooled_base(qr, p.q_off + hcol); }
        for (var i4 = 0u; i4 < nkk; i4++) {
            var x = vec4<f32>(0.0);
            if (live) {
                for (var c = 0u; c < 4u; c++) {
                    if (pooled) {
                        x[c] = pooled_elem(s00, 4u * i4 + c);
                    } else {
                        x[c] = row_elem(0u, qr, p.q_rs, p.q_off + hcol, 4u * i4 + c);
                    }
                }
            }
            Qs[qb + i4] = x;
        }
        if (rope && live) {
            for (var e = 0u; e < half; e++) {
                let e2 = e + half;
                let x = rope_rot(Qs[qb + e / 4u][e % 4u], Qs[qb + e2 / 4u][e2 % 4u], rope_cs(qi, e));
                Qs[qb + e / 4u][e % 4u] = x.x;
                Qs[qb + e2 / 4u][e2 % 4u] = x.y;
            }
        }
        var f = p.scale;
        if (p.cosine != 0u) {
            // row_norm's sum, in element order.
            var ss = 0.0;
            for (var i4 = 0u; i4 < nkk; i4++) {
                let x = Qs[qb + i4];
                for (var c = 0u; c < 4u; c++) { ss += x[c] * x[c]; }
            }
            f = logit_scale(h) / max(sqrt(ss), 1e-12);
        }
        for (var i4 = 0u; i4 < nkk; i4++) { Qs[qb + i4] *= f; }
    }
    for (var r = 0u; r < RQ; r++) {
        mx[r] = -0x1.fffffep+127f;
        ls[r] = 0.0;
        for (var c = 0u; c < CPL; c++) { o[r][c] = 0.0; }
    }
    let mb0 = ((g + p.g_off) % max(p.nw, 1u)) * p.nq * p.nk;
    let col0 = lane * CPL;
    // Keys come straight from K unless RoPE or padded windows need the prepared copy.
    let kpad = p.win != 0u && (p.kh % max(p.kws, 1u) != 0u || p.kw % max(p.kws, 1u) != 0u);
    let direct = !rope && !kpad;

    for (var t0 = 0u; t0 < p.nk; t0 += 32u) {
        // S = Q·Kᵀ over my 4 keys for all RQ rows.
        for (var r = 0u; r < RQ; r++) { s[r] = vec4<f32>(0.0); }
        var kro: array<u32, 4>;  // this lane's 4 key rows (grid rows, or PADDED)
        for (var e = 0u; e < 4u; e++) { kro[e] = kv_row(g, kw, min(t0 + lane * 4u + e, p.nk - 1u)); }
        let kb = lane * 4u * DH4;
        if (!direct) {
            // RoPE or padded windows: this lane's 4 keys prepared into Ks first.
            for (var i4 = 0u; i4 < nkk; i4++) {
                for (var e = 0u; e < 4u; e++) {
                    var x: vec4<f32>;
                    for (var c = 0u; c < 4u; c++) { x[c] = row_elem(1u, kro[e], p.k_rs, p.k_off + hcol, 4u * i4 + c); }
                    Ks[kb + e * DH4 + i4] = x;
                }
            }
            if (rope) {
                for (var i = 0u; i < half; i++) {
                    let i2 = i + half;
                    for (var e = 0u; e < 4u; e++) {
                        let b = kb + e * DH4;
                        let x = rope_rot(Ks[b + i / 4u][i % 4u], Ks[b + i2 / 4u][i2 % 4u],
                                         rope_cs(min(t0 + lane * 4u + e, p.nk - 1u), i));
                        Ks[b + i / 4u][i % 4u] = x.x;
                        Ks[b + i2 / 4u][i2 % 4u] = x.y;
                    }
                }
            }
        }
        // Read from K where the products take them (or from Ks, prepared); cosine attention
        // scales the scores by the keys' inverse norms after.
        var kad: array<u32, 4>;  // direct: where my 4 keys start in K
        if (direct) {
            for (var e = 0u; e < 4u; e++) { kad[e] = kro[e] * p.k_rs + p.k_off + hcol; }
        }
        var ss = vec4<f32>(0.0);
        for (var kk = 0u; kk < nkk; kk++) {
            var b: array<vec4<f32>, 4>;  // b[c]: channel 4·kk + c of my 4 keys
            if (direct) {
                for (var c = 0u; c < 4u; c++) {
                    let d = 4u * kk + c;
                    let dd = min(d, p.dh - 1u);
                    b[c] = select(vec4<f32>(0.0), vec4<f32>(K[kad[0] + dd], K[kad[1] + dd], K[kad[2] + dd], K[kad[3] + dd]), d < p.dh);
                }
            } else {
                let k0 = Ks[kb + kk];
                let k1 = Ks[kb + DH4 + kk];
                let k2 = Ks[kb + 2u * DH4 + kk];
                let k3 = Ks[kb + 3u * DH4 + kk];
                b = array<vec4<f32>, 4>(vec4<f32>(k0.x, k1.x, k2.x, k3.x), vec4<f32>(k0.y, k1.y, k2.y, k3.y),
                                        vec4<f32>(k0.z, k1.z, k2.z, k3.z), vec4<f32>(k0.w, k1.w, k2.w, k3.w));
            }
            for (var c = 0u; c < 4u; c++) { ss = fma(b[c], b[c], ss); }
            s_chunk(kk, b[0], b[1], b[2], b[3], lane);
        }
        if (p.cosine != 0u) {
            let kf = vec4<f32>(1.0) / max(sqrt(ss), vec4<f32>(1e-12));
            for (var r = 0u; r < RQ; r++) { s[r] *= kf; }
        }
        // Online softmax: mask, row max over the subgroup, P = exp(S − m) into Ps.
        let kin = vec4<u32>(t0 + lane * 4u) + vec4<u32>(0u, 1u, 2u, 3u) < vec4<u32>(p.nk);
        for (var r = 0u; r < RQ; r++) {
            var sr = s[r];
            if (p.nw != 0u) {
                let mb = mb0 + min(row0 + r, p.nq - 1u) * p.nk;
                for (var e = 0u; e < 4u; e++) {
                    sr[e] += MASK[mb + min(t0 + lane * 4u + e, p.nk - 1u)];
                }
            }
            sr = select(vec4<f32>(-0x1.fffffep+127f), sr, kin);
            let mt = max(mx[r], subgroupMax(max(max(sr.x, sr.y), max(sr.z, sr.w))));
            let corr = exp(mx[r] - mt);
            let pe = select(vec4<f32>(0.0), exp(sr - vec4<f32>(mt)), kin);
            ls[r] = ls[r] * corr + ((pe.x + pe.y) + (pe.z + pe.w));
            mx[r] = mt;
            for (var c = 0u; c < CPL; c++) { o[r][c] *= corr; }
            Ps[r * 8u + lane] = pe;
        }
        workgroupBarrier();
        // O += P·V, 4 keys at a time (the chunks that hold keys of the stream).
        let nkc = min(8u, (p.nk - t0 + 3u) / 4u);
        for (var kk = 0u; kk < nkc; kk++) {
            var v: array<array<f32, CPL>, 4>;
            for (var e = 0u; e < 4u; e++) {
                let j = min(t0 + 4u * kk + e, p.nk - 1u);
                v[e] = v_part(kv_row(g, kw, j), h, col0);
            }
            var pa: array<vec4<f32>, RPL>;
            for (var i = 0u; i < RPL; i++) { pa[i] = Ps[(lane * RPL + i) * 8u + kk]; }
            var a: array<vec4<f32>, RPL>;
            for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(pa[i], 0u); } pv_rows(a, 0u, v);
            for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(pa[i], 1u); } pv_rows(a, 1u, v);
            for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(pa[i], 2u); } pv_rows(a, 2u, v);
            for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(pa[i], 3u); } pv_rows(a, 3u, v);
            for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(pa[i], 4u); } pv_rows(a, 4u, v);
            for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(pa[i], 5u); } pv_rows(a, 5u, v);
            for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(pa[i], 6u); } pv_rows(a, 6u, v);
            for (var i = 0u; i < RPL; i++) { a[i] = subgroupBroadcast(pa[i], 7u); } pv_rows(a, 7u, v);
        }
        workgroupBarrier();
    }
    for (var r = 0u; r < RQ; r++) { ls[r] = subgroupAdd(ls[r]); }
    for (var r = 0u; r < RQ; r++) {
        let qi = row0 + r;
        if (qi >= p.nq) { break; }
        let orow = q_row(g, qw, qi);
        if (orow == PADDED) { continue; }
        let ob = orow * p.o_rs + hcol;
        let inv = 1.0 / ls[r];
        for (var c = 0u; c < CPL; c++) {
            if (col0 + c < p.dh) { O[ob + col0 + c] = o[r][c] * inv; }
        }
    }
}
