// Cooperative-matrix GEMM (f16 operands, f32 accumulation) with the fused epilogue of gemm.wgsl:
//   C[b] = act(alpha · A[b]·op(B[b]) + bias) + R[b]
// A (`a_in`, M×K) row-major f32, B (`b_in`) either (N×K) ("trans_b", a Linear weight) or (K×N), f32 or f16 (`WT`) storage;
// C is `c_out` (A, B and C name the matrix roles in WGSL).
// A workgroup of 4 subgroups computes a TILE×TILE output tile (TILE = 4·CM); each subgroup owns a
// 2×2 block of CM×CM matrix tiles. K is walked in steps of TK: A and B tiles are staged in
// workgroup memory, converted f32→f16 on staging (zero-filled past M, N, K, so any M/N/K
// works), and multiplied with coopMultiplyAdd. The accumulators go through workgroup memory to
// the scalar epilogue, which bounds-checks every element. CM, SG (the fixed subgroup size) and
// the matrix types come from the launcher (`// @define`), picked from the adapter's
// cooperative_matrix_properties().

enable f16;
enable wgpu_cooperative_matrix;

// @include gemm_common

// Scalar bindings (gemm_common.wgsl).
alias AV = f32;
alias BV = WT;
const VW: u32 = 1u;

const CM: u32 = 8u; // @define CM (matrix tile edge: 8 or 16)
const SG: u32 = 8u; // @define SG (subgroup size)
alias CoopA = coop_mat8x8<f16, A>; // @define CoopA
alias CoopB = coop_mat8x8<f16, B>; // @define CoopB
alias CoopC = coop_mat8x8<f32, C>; // @define CoopC

const TILE: u32 = 4u * CM;  // workgroup output tile edge (M and N)
const TK: u32 = 32u;      // K per staged tile (a multiple of CM)
const WG: u32 = 4u * SG;  // invocations: 4 subgroups

var<workgroup> As: array<f16, TILE * TK>;  // [m][k], row-major
var<workgroup> Bs: array<f16, TK * TILE>;  // [k][n], row-major
var<workgroup> Cs: array<f32, TILE * TILE>;  // [m][n]: 4 KiB (CM 8) or 16 KiB (CM 16)
var<workgroup> ln_mu: array<f32, TILE>;      // LN prologue: mean and 1/σ of the tile's rows
var<workgroup> ln_rs: array<f32, TILE>;

@compute @workgroup_size(WG)
fn gemm_coop(@builtin(workgroup_id) wid: vec3<u32>,
             @builtin(local_invocation_index) lid: u32,
             @builtin(subgroup_id) sid: u32,
             @builtin(subgroup_invocation_id) lane: u32) {
    let n0 = wid.x * TILE;
    let m0 = wid.y * TILE;
    let o = operands(wid.z);
    // This subgroup's 2×2 block of matrix tiles.
    let sm = (sid / 2u) * 2u * CM;
    let sn = (sid % 2u) * 2u * CM;

    var c00: CoopC;
    var c01: CoopC;
    var c10: CoopC;
    var c11: CoopC;

    // LN prologue, f32 (before the f16 staging): each subgroup takes TILE/4 rows, one at a
    // time, its lanes striding over k (coalesced loads), two passes reduced by subgroupAdd.
    if (LN == 1u) {
        for (var rr = 0u; rr < TILE / 4u; rr++) {
            let r = sid * (TILE / 4u) + rr;
            let base = o.a + min(m0 + r, p.m - 1u) * p.k;
            var s = 0.0;
            for (var i = lane; i < p.k; i += SG) { s += a_in[base + i]; }
            let mean = subgroupAdd(s) / f32(p.k);
            var v = 0.0;
            for (var i = lane; i < p.k; i += SG) { let d = a_in[base + i] - mean; v += d * d; }
            let ss = subgroupAdd(v);
            if (lane == 0u) {
                ln_mu[r] = mean;
                ln_rs[r] = ln_rstd(ss);
            }
        }
        workgroupBarrier();
    }

    let ktiles = (p.k + TK - 1u) / TK;
    for (var kt = 0u; kt < ktiles; kt++) {
        let k0 = kt * TK;
        // A tile: consecutive invocations read consecutive k of one row.
        for (var i = lid; i < TILE * TK; i += WG) {
            let r = i / TK;
            let kk = i % TK;
            let gm = m0 + r;
            let gk = k0 + kk;
            var v = 0.0;
            if (gm < p.m && gk < p.k) {
                v = a_in[o.a + gm * p.k + gk];
                if (LN == 1u) { v = ln_affine(v, ln_mu[r], ln_rs[r], lng[gk], lnb[gk]); }
            }
            As[r * TK + kk] = f16(v);
        }
        // B tile, stored [k][n] (consecutive invocations read along k when B is (N×K), along n
        // otherwise).
        if (o.trans_b) {
            for (var i = lid; i < TILE * TK; i += WG) {
                let c = i / TK;
                let kk = i % TK;
                Bs[kk * TILE + c] = f16(b_elem(o.b, n0 + c, k0 + kk, p.k, 1u));
            }
        } else {
            for (var i = lid; i < TILE * TK; i += WG) {
                let kk = i / TILE;
                let c = i % TILE;
                Bs[kk * TILE + c] = f16(b_elem(o.b, n0 + c, k0 + kk, 1u, p.n));
            }
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk += CM) {
            let a0 = coopLoadT<CoopA>(&As[sm * TK + kk], TK);
            let a1 = coopLoadT<CoopA>(&As[(sm + CM) * TK + kk], TK);
            let b0 = coopLoadT<CoopB>(&Bs[kk * TILE + sn], TILE);
            let b1 = coopLoadT<CoopB>(&Bs[kk * TILE + sn + CM], TILE);
            c00 = coopMultiplyAdd(a0, b0, c00);
            c01 = coopMultiplyAdd(a0, b1, c01);
            c10 = coopMultiplyAdd(a1, b0, c10);
            c11 = coopMultiplyAdd(a1, b1, c11);
        }
        workgroupBarrier();
    }

    coopStoreT(c00, &Cs[sm * TILE + sn], TILE);
    coopStoreT(c01, &Cs[sm * TILE + sn + CM], TILE);
    coopStoreT(c10, &Cs[(sm + CM) * TILE + sn], TILE);
    coopStoreT(c11, &Cs[(sm + CM) * TILE + sn + CM], TILE);
    workgroupBarrier();

    let e = epilogue_of(wid.z);
    for (var i = lid; i < TILE * TILE; i += WG) {
        let gm = m0 + i / TILE;
        let gn = n0 + i % TILE;
        if (gm < p.m && gn < p.n) { epilogue_store(e, gm, gn, Cs[i]); }
    }
}
