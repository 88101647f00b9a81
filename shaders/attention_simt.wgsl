// Tile attention, SIMT variant (f32 throughout), for GPUs without cooperative matrices: the
// flash-attention-2 body of attn_tile.wgsl with register-tiled products. 64 invocations; each
// computes 4 query rows × 4 keys of S = Q·Kᵀ per micro-tile, and owns OPT micro-tiles of
// 4 rows × 4 head channels of the output O in registers across the whole key stream (rescaled
// by the row's exp(m_old − m_new), then O += P·V over the tile's TK keys).

alias ET = f32;
const DH4: u32 = 16u; // @define DH4 (head dim rounded up to 4, divided by 4)
const BQ: u32 = 32u;  // @define BQ  (query rows per workgroup, a multiple of 4)
const TK: u32 = 16u;  // @define TK  (keys per tile, a multiple of 4)
const OPT: u32 = 2u;  // @define OPT (output micro-tiles per invocation: ⌈BQ·DHP / (16·WG)⌉)
const WG: u32 = 64u;
const PACK_KEYS: u32 = 256u; // @define PACK_KEYS (pack groups of at most this many keys)

// @include attn_common
// @include attn_tile

var<private> acc: array<array<vec4<f32>, 4>, OPT>;

fn tile_init(lid: u32) {
    for (var u = 0u; u < OPT; u++) {
        for (var i = 0u; i < 4u; i++) { acc[u][i] = vec4<f32>(0.0); }
    }
}

fn tile_s(lid: u32, sid: u32) {
    let nc = TK / 4u;
    for (var mt = lid; mt < (BQ / 4u) * nc; mt += WG) {
        let r0 = (mt / nc) * 4u;
        let c0 = (mt % nc) * 4u;
        // Zeroed explicitly: Chromium's WebGPU (on SwiftShader) did not re-zero a `var` without
        // an initializer on each iteration of the loop, as WGSL requires (10-90 % errors).
        var s = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
        for (var d4 = 0u; d4 < DH4; d4++) { for (var e = 0u; e < 4u; e++) {
            let d = 4u * d4 + e;
            let k = vec4<f32>(Ks[c0 * DHP + d], Ks[(c0 + 1u) * DHP + d],
                              Ks[(c0 + 2u) * DHP + d], Ks[(c0 + 3u) * DHP + d]);
            for (var i = 0u; i < 4u; i++) { s[i] = fma(vec4<f32>(Qs[(r0 + i) * DHP + d]), k, s[i]); }
        } }
        for (var i = 0u; i < 4u; i++) {
            for (var c = 0u; c < 4u; c++) { Ss[(r0 + i) * TK + c0 + c] = s[i][c]; }
        }
    }
}

fn tile_rescale(r: u32, corr: f32) {} // the accumulators rescale in tile_pv (Cs)

// Output micro-tile u of invocation lid (u < OPT): its first row and head channel, or none
// past the (BQ/4)·DH4 micro-tiles of the tile.
fn out_tile(lid: u32, u: u32) -> vec2<u32> {
    let mt = lid + u * WG;
    if (mt >= (BQ / 4u) * DH4) { return vec2<u32>(NONE); }
    return vec2<u32>((mt / DH4) * 4u, (mt % DH4) * 4u);
}

fn tile_pv(lid: u32, sid: u32) {
    for (var u = 0u; u < OPT; u++) {
        let rc = out_tile(lid, u);
        if (rc.x == NONE) { break; }
        let r0 = rc.x;
        let c0 = rc.y;
        var a = acc[u];
        for (var i = 0u; i < 4u; i++) { a[i] *= Cs[r0 + i]; }
        for (var j = 0u; j < TK; j++) {
            let v = vec4<f32>(Vs[j * DHP + c0], Vs[j * DHP + c0 + 1u],
                              Vs[j * DHP + c0 + 2u], Vs[j * DHP + c0 + 3u]);
            for (var i = 0u; i < 4u; i++) { a[i] = fma(vec4<f32>(Ps[(r0 + i) * TK + j]), v, a[i]); }
        }
        acc[u] = a;
    }
}

fn tile_store(lid: u32) {
    for (var u = 0u; u < OPT; u++) {
        let rc = out_tile(lid, u);
        if (rc.x == NONE) { break; }
        let r0 = rc.x;
        let c0 = rc.y;
        for (var i = 0u; i < 4u; i++) {
            let o = Ro[r0 + i];
            if (o == NONE) { continue; }
            let inv = 1.0 / Ls[r0 + i];
            for (var c = 0u; c < 4u; c++) {
                if (c0 + c < p.dh) { O[o + c0 + c] = acc[u][i][c] * inv; }
            }
        }
    }
}

@compute @workgroup_size(64)
fn attention_simt(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    attn_tile_main(wid, lid, 0u);
}
