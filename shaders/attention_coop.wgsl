// Tile attention, cooperative-matrix variant: the flash-attention-2 body of attn_tile.wgsl with
// S = Q·Kᵀ and O += P·V as CM×CM matrix products (f16 operands Q, K, P, V staged in workgroup
// memory, f32 accumulation; softmax state f32). NSG subgroups of SG lanes; subgroup s owns the
// query rows [s·CM, s·CM + CM) of the tile (BQ = NSG·CM): it computes their TK/CM logit tiles
// (DHP/CM products each) and their DHP/CM output tiles. The output accumulator lives in
// workgroup memory (f32) because a row rescale cannot be applied to a matrix held in
// registers; it is rescaled by the softmax's exp(m_old − m_new) before each P·V. CM, SG, NSG
// and the matrix types come from the launcher (`// @define`), picked from the adapter's
// cooperative_matrix_properties() as the coop GEMM does.

enable f16;
enable wgpu_cooperative_matrix;

alias ET = f16;
const DH4: u32 = 18u; // @define DH4 (head dim rounded up to CM, divided by 4)
const TK: u32 = 32u;  // @define TK  (keys per tile, a multiple of CM)
const CM: u32 = 8u;   // @define CM  (matrix tile edge: 8 or 16)
const SG: u32 = 8u;   // @define SG  (subgroup size)
const NSG: u32 = 4u;  // @define NSG (subgroups per workgroup)
alias CoopA = coop_mat8x8<f16, A>; // @define CoopA
alias CoopB = coop_mat8x8<f16, B>; // @define CoopB
alias CoopC = coop_mat8x8<f32, C>; // @define CoopC
const PACK_KEYS: u32 = 256u; // @define PACK_KEYS (pack groups of at most this many keys)
const BQ: u32 = NSG * CM;
const WG: u32 = NSG * SG;

// @include attn_common
// @include attn_tile

var<workgroup> Os: array<f32, BQ * DHP>;  // [row][d] output accumulator

fn tile_init(lid: u32) {
    for (var i = lid; i < BQ * DHP; i += WG) { Os[i] = 0.0; }
}

fn tile_s(lid: u32, sid: u32) {
    let r0 = sid * CM;
    for (var jt = 0u; jt < TK / CM; jt++) {
        var c: CoopC;
        for (var dt = 0u; dt < DHP / CM; dt++) {
            let a = coopLoadT<CoopA>(&Qs[r0 * DHP + dt * CM], DHP);
            // Kᵀ tile: column n of B is key jt·CM + n, i.e. K's rows read column-major.
            let b = coopLoad<CoopB>(&Ks[jt * CM * DHP + dt * CM], DHP);
            c = coopMultiplyAdd(a, b, c);
        }
        coopStoreT(c, &Ss[r0 * TK + jt * CM], TK);
    }
}

fn tile_rescale(r: u32, corr: f32) {
    for (var i4 = 0u; i4 < DH4; i4++) { for (var e = 0u; e < 4u; e++) { Os[r * DHP + 4u * i4 + e] *= corr; } }
}

fn tile_pv(lid: u32, sid: u32) {
    let r0 = sid * CM;
    for (var dt = 0u; dt < DHP / CM; dt++) {
        var c = coopLoadT<CoopC>(&Os[r0 * DHP + dt * CM], DHP);
        for (var kt = 0u; kt < TK / CM; kt++) {
            let a = coopLoadT<CoopA>(&Ps[r0 * TK + kt * CM], TK);
            let b = coopLoadT<CoopB>(&Vs[kt * CM * DHP + dt * CM], DHP);
            c = coopMultiplyAdd(a, b, c);
        }
        coopStoreT(c, &Os[r0 * DHP + dt * CM], DHP);
    }
}

fn tile_store(lid: u32) {
    for (var i = lid; i < BQ * DHP; i += WG) {
        let r = i / DHP;
        let d = i - r * DHP;
        let o = Ro[r];
        if (o != NONE && d < p.dh) { O[o + d] = Os[i] / Ls[r]; }
    }
}

@compute @workgroup_size(WG)
fn attention_coop(@builtin(workgroup_id) wid: vec3<u32>,
                  @builtin(local_invocation_index) lid: u32,
                  @builtin(subgroup_id) sid: u32) {
    attn_tile_main(wid, lid, sid);
}
