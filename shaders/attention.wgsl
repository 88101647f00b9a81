// Flash-style multi-head attention (online softmax; scores never leave registers) for windowed
// and global attention alike. One workgroup = 64 queries of one (group, head); keys and values
// stream through workgroup memory in tiles of TK rows. Optional 1-D rotate-half RoPE (host-built
// cos/sin table, f32 angles as the reference computes them), cosine attention
// (q̂·k̂·exp(min(ls_h, ln 100))) or dot attention (q·k·scale), additive mask per window.
//
// Head vectors live in vec4 registers (DH4 = padded head dim / 4) so the per-key loops have a
// small constant trip count: drivers unroll them (llvmpipe also caps the loop iterations of one
// invocation at 65535, which long scalar loops over 4096 keys would exceed).

const DH4: u32 = 16u; // @define DH4 (head dim rounded up to 4, divided by 4)
const TK: u32 = 32u;  // @define TK  (keys per tile)

// @include attn_common

var<workgroup> Ks: array<vec4<f32>, TK * DH4>;
var<workgroup> Vs: array<vec4<f32>, TK * DH4>;

@compute @workgroup_size(64)
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = wid.z + p.g_base;
    let h = wid.y;
    let qi = wid.x * 64u + lid;
    let valid = qi < p.nq;
    let rope = p.rope != 0u;
    let qw = win_of(g, max(p.qh, 1u), max(p.qw, 1u), max(p.qws, 1u));
    let kw = win_of(g, max(p.kh, 1u), max(p.kw, 1u), max(p.kws, 1u));

    var q: array<vec4<f32>, DH4>;
    var o: array<vec4<f32>, DH4>;
    for (var i = 0u; i < DH4; i++) { o[i] = vec4<f32>(0.0); q[i] = vec4<f32>(0.0); }
    if (valid) {
        let r = load_q(q_row(g, qw, qi), h, qi, rope);
        let f = q_scale(h, r);
        for (var i = 0u; i < DH4; i++) { q[i] = vec4<f32>(r[4u * i], r[4u * i + 1u], r[4u * i + 2u], r[4u * i + 3u]) * f; }
    }

    var m = -0x1.fffffep+127f;
    var l = 0.0;
    for (var t0 = 0u; t0 < p.nk; t0 += TK) {
        for (var rr0 = lid; rr0 < 2u * TK; rr0 += 64u) {
            let isk = rr0 < TK;
            let rr = select(rr0 - TK, rr0, isk);
            let j = t0 + rr;
            if (j < p.nk) {
                if (isk) {
                    let r = load_k(kv_row(g, kw, j), h, j, rope);
                    let f = k_scale(r);
                    for (var i = 0u; i < DH4; i++) {
                        Ks[rr * DH4 + i] = vec4<f32>(r[4u * i], r[4u * i + 1u], r[4u * i + 2u], r[4u * i + 3u]) * f;
                    }
                } else {
                    let r = load_v(kv_row(g, kw, j), h);
                    for (var i = 0u; i < DH4; i++) { Vs[rr * DH4 + i] = vec4<f32>(r[4u * i], r[4u * i + 1u], r[4u * i + 2u], r[4u * i + 3u]); }
                }
            }
        }
        workgroupBarrier();
        if (valid) {
            let nt = min(TK, p.nk - t0);
            let mb = ((g + p.g_off) % max(p.nw, 1u)) * p.nq * p.nk + qi * p.nk + t0;
            for (var jj = 0u; jj < nt; jj++) {
                var acc = vec4<f32>(0.0);
                for (var i = 0u; i < DH4; i++) { acc = fma(q[i], Ks[jj * DH4 + i], acc); }
                var d = (acc.x + acc.y) + (acc.z + acc.w);
                if (p.nw != 0u) { d += MASK[mb + jj]; }
                if (d > m) {
                    let corr = exp(m - d);
                    l *= corr;
                    for (var i = 0u; i < DH4; i++) { o[i] *= corr; }
                    m = d;
                }
                let e = exp(d - m);
                l += e;
                for (var i = 0u; i < DH4; i++) { o[i] = fma(vec4<f32>(e), Vs[jj * DH4 + i], o[i]); }
            }
        }
        workgroupBarrier();
    }
    let orow = select(PADDED, q_row(g, qw, qi), valid);
    if (orow != PADDED) {
        let ob = orow * p.o_rs + h * p.dh;
        let inv = 1.0 / l;
        for (var i = 0u; i < DH4; i++) {
            let v = o[i] * inv;
            for (var c = 0u; c < 4u; c++) {
                if (4u * i + c < p.dh) { O[ob + 4u * i + c] = v[c]; }
            }
        }
    }
}
