// Flash-style multi-head attention (online softmax; scores never leave registers) for windowed
// and global attention alike. One workgroup = 64 queries of one (group, head); keys and values
// stream through workgroup memory in tiles of TK rows. Optional 1-D rotate-half RoPE (host-built
// cos/sin table, f32 angles as the reference computes them), cosine attention
// (q̂·k̂·exp(min(ls_h, ln 100))) or dot attention (q·k·scale), additive mask per window.

const DH: u32 = 64u; // @define DH  (head dim; one pipeline per head dim)
const TK: u32 = 32u; // @define TK  (keys per tile)
const HALF: u32 = DH / 2u;

struct Params {
    nq: u32, nk: u32, heads: u32, nw: u32,       // nw: mask windows (0 = no mask)
    q_rs: u32, q_off: u32, k_rs: u32, k_off: u32,
    v_rs: u32, v_off: u32, o_rs: u32, g_off: u32, // g_off: group index of this chunk's first group
    cosine: u32, rope: u32, scale: f32, _pad: u32,
}

var<immediate> p: Params;

@group(0) @binding(0) var<storage, read> Q: array<f32>;
@group(0) @binding(1) var<storage, read> K: array<f32>;
@group(0) @binding(2) var<storage, read> V: array<f32>;
@group(0) @binding(3) var<storage, read> LS: array<f32>;    // logit scale per head (cosine)
@group(0) @binding(4) var<storage, read> MASK: array<f32>;  // (nw, nq, nk)
@group(0) @binding(5) var<storage, read> ROPE: array<f32>;  // (positions, DH): cos | sin
@group(0) @binding(6) var<storage, read_write> O: array<f32>;

var<workgroup> Ks: array<f32, TK * DH>;
var<workgroup> Vs: array<f32, TK * DH>;

@compute @workgroup_size(64)
fn attention(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let g = wid.z;
    let h = wid.y;
    let qi = wid.x * 64u + lid;
    let valid = qi < p.nq;

    var q: array<f32, DH>;
    var o: array<f32, DH>;
    for (var i = 0u; i < DH; i++) { o[i] = 0.0; q[i] = 0.0; }
    if (valid) {
        let qb = (g * p.nq + qi) * p.q_rs + p.q_off + h * DH;
        for (var i = 0u; i < DH; i++) { q[i] = Q[qb + i]; }
        if (p.rope != 0u) {
            for (var i = 0u; i < HALF; i++) {
                let c = ROPE[qi * DH + i];
                let s = ROPE[qi * DH + HALF + i];
                let x1 = q[i];
                let x2 = q[i + HALF];
                q[i] = x1 * c - x2 * s;
                q[i + HALF] = x1 * s + x2 * c;
            }
        }
        var f = p.scale;
        if (p.cosine != 0u) {
            var ss = 0.0;
            for (var i = 0u; i < DH; i++) { ss += q[i] * q[i]; }
            f = exp(min(LS[h], 4.605170185988091)) / max(sqrt(ss), 1e-12);
        }
        for (var i = 0u; i < DH; i++) { q[i] *= f; }
    }

    var m = -3.4028235e38;
    var l = 0.0;
    var s: array<f32, TK>;
    for (var t0 = 0u; t0 < p.nk; t0 += TK) {
        for (var r = lid; r < 2u * TK; r += 64u) {
            let isk = r < TK;
            let rr = select(r - TK, r, isk);
            let j = t0 + rr;
            if (j < p.nk) {
                if (isk) {
                    let kb = (g * p.nk + j) * p.k_rs + p.k_off + h * DH;
                    var kr: array<f32, DH>;
                    for (var i = 0u; i < DH; i++) { kr[i] = K[kb + i]; }
                    if (p.rope != 0u) {
                        for (var i = 0u; i < HALF; i++) {
                            let c = ROPE[j * DH + i];
                            let sn = ROPE[j * DH + HALF + i];
                            let x1 = kr[i];
                            let x2 = kr[i + HALF];
                            kr[i] = x1 * c - x2 * sn;
                            kr[i + HALF] = x1 * sn + x2 * c;
                        }
                    }
                    var f = 1.0;
                    if (p.cosine != 0u) {
                        var ss = 0.0;
                        for (var i = 0u; i < DH; i++) { ss += kr[i] * kr[i]; }
                        f = 1.0 / max(sqrt(ss), 1e-12);
                    }
                    for (var i = 0u; i < DH; i++) { Ks[rr * DH + i] = kr[i] * f; }
                } else {
                    let vb = (g * p.nk + j) * p.v_rs + p.v_off + h * DH;
                    for (var i = 0u; i < DH; i++) { Vs[rr * DH + i] = V[vb + i]; }
                }
            }
        }
        workgroupBarrier();
        if (valid) {
            let nt = min(TK, p.nk - t0);
            var mt = -3.4028235e38;
            let mb = ((g + p.g_off) % max(p.nw, 1u)) * p.nq * p.nk + qi * p.nk + t0;
            for (var jj = 0u; jj < nt; jj++) {
                var d = 0.0;
                for (var i = 0u; i < DH; i++) { d = fma(q[i], Ks[jj * DH + i], d); }
                if (p.nw != 0u) { d += MASK[mb + jj]; }
                s[jj] = d;
                mt = max(mt, d);
            }
            let mn = max(m, mt);
            let corr = exp(m - mn);
            l *= corr;
            for (var i = 0u; i < DH; i++) { o[i] *= corr; }
            for (var jj = 0u; jj < nt; jj++) {
                let e = exp(s[jj] - mn);
                l += e;
                for (var i = 0u; i < DH; i++) { o[i] = fma(e, Vs[jj * DH + i], o[i]); }
            }
            m = mn;
        }
        workgroupBarrier();
    }
    if (valid) {
        let ob = (g * p.nq + qi) * p.o_rs + h * DH;
        let inv = 1.0 / l;
        for (var i = 0u; i < DH; i++) { O[ob + i] = o[i] * inv; }
    }
}
