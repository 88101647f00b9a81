//! Cases with random (odd, ragged) sizes for the randomized kernel tests.

use rand::{Rng, SeedableRng};

use super::*;
use crate::backend::*;

/// Cases with random (odd, ragged) sizes drawn from `seed`, for the randomized tests; the GEMM
/// cases once more per forced variant that fits their shape.
pub fn random_cases(seed: u64) -> Vec<Case> {
    let mut v = random_base_cases(seed);
    let mut r = rand::rngs::StdRng::seed_from_u64(seed ^ 0x9e37_79b9);
    // A (K×N) matmul with N % 4 == 0 and a batched (N×K) one, for the SIMT kernel.
    let (b, m, n, k) = (
        r.gen_range(1..4),
        r.gen_range(1..300),
        4 * r.gen_range(1..60),
        4 * r.gen_range(1..120),
    );
    v.push(case(Op::matmul(false, 1.3), uniform(&[&[b, m, k], &[b, k, n]])).note("N, K % 4 = 0"));
    v.push(case(Op::matmul(true, 0.6), uniform(&[&[b, m, k], &[b, n, k]])).note("K % 4 = 0"));
    let g = gemm_variants(&v);
    v.extend(g);
    // Attention at the tile kernels' head dims (padding to 4, 8 and 16 lanes, the model's 72)
    // with query / key counts that are not multiples of the tiles.
    // (Head dims of the table's `DH4` classes: see `random_head_dim`.)
    let dh = [16usize, 24, 32, 72, 128][r.gen_range(0..5)];
    let (ng, nt) = (r.gen_range(1..4), r.gen_range(1..150));
    let (cosine, rope) = (r.gen_bool(0.5), r.gen_bool(0.5));
    let mask = r.gen_bool(0.5).then(|| r.gen_range(1..=ng));
    v.push(attn_case(
        ng,
        nt,
        r.gen_range(1..4),
        dh,
        cosine,
        rope,
        mask,
        1e-5,
    ));
    with_variants(v)
}

/// The padded head-dim classes (`DH4` = ⌈dh / 4⌉, the attention kernels' specialisation)
/// of the validation table's attention cases, ascending.
fn table_dh4_classes() -> Vec<usize> {
    let mut v: Vec<usize> = cases(false)
        .iter()
        .filter_map(|c| attn_head_dim(&c.op))
        .map(|d| d.div_ceil(4))
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// A random even head dim (RoPE rotates halves) of at most `max` (≥ 4): 4·d4 or 4·d4 − 2 for
/// a `d4` of the table's classes ([`table_dh4_classes`]). Every runtime size of a randomized
/// case stays random, but its head dim falls in a class the table compiles anyway: each new
/// class is a new pipeline per attention kernel (5–30 s of shader compilation on llvmpipe),
/// and the rounds drew new ones every time.
fn random_head_dim(r: &mut impl Rng, max: usize) -> usize {
    let classes: Vec<usize> = table_dh4_classes()
        .into_iter()
        .filter(|&d| 4 * d <= max)
        .collect();
    let d4 = classes[r.gen_range(0..classes.len())];
    4 * d4 - 2 * r.gen_range(0..2)
}

fn random_base_cases(seed: u64) -> Vec<Case> {
    let mut r = rand::rngs::StdRng::seed_from_u64(seed ^ 0x5eed_cafe);
    let mut v = Vec::new();
    {
        // LayerNorm-prologue linear: any act, bias and residual; K a multiple of 4 half the
        // time (the subgroup and SIMT kernels), else any (the tiled kernel).
        let (m, n) = (r.gen_range(1..300), r.gen_range(1..200));
        let k = if r.gen_bool(0.5) {
            4 * r.gen_range(1..100)
        } else {
            r.gen_range(2..300)
        };
        let act = [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid][r.gen_range(0..4)];
        let (bias, res) = (r.gen_bool(0.7), r.gen_bool(0.5));
        v.push(ln_linear(&[m], k, n, 1e-6, act, bias, res));
    }
    let (m, n, k) = (
        r.gen_range(1..300),
        r.gen_range(1..200),
        r.gen_range(1..400),
    );
    let act = [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid][r.gen_range(0..4)];
    v.push(case(
        Op::linear(act, true, true),
        uniform(&[&[m, k], &[n, k], &[n], &[m, n]]),
    ));
    let (g, mg, ng, kg) = (
        r.gen_range(2..7),
        r.gen_range(1..40),
        r.gen_range(1..90),
        4 * r.gen_range(1..70),
    );
    let act_g = [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid][r.gen_range(0..4)];
    v.push(case(
        Op::linear(act_g, true, true),
        uniform(&[&[g, mg, kg], &[g, ng, kg], &[g, ng], &[g, mg, ng]]),
    ));
    let (m4, n4, k4) = (
        r.gen_range(1..200),
        r.gen_range(1..150),
        4 * r.gen_range(1..100),
    );
    v.push(
        case(
            Op::linear(Act::Gelu, true, false),
            uniform(&[&[m4, k4], &[n4, k4], &[n4]]),
        )
        .note("K % 4 = 0"),
    );
    let (b, m2, n2, k2) = (
        r.gen_range(1..5),
        r.gen_range(1..70),
        r.gen_range(1..90),
        r.gen_range(1..130),
    );
    let tb = r.gen_bool(0.5);
    let bshape = if tb { [b, n2, k2] } else { [b, k2, n2] };
    v.push(case(
        Op::matmul(tb, 0.7),
        vec![inp(&[b, m2, k2]), inp(&bshape)],
    ));
    let (rows, c) = (r.gen_range(1..200), r.gen_range(1..700));
    v.push(case(
        Op::LayerNorm(1e-6),
        uniform(&[&[rows, c], &[c], &[c]]),
    ));
    let (nb, cc, h, w) = (
        r.gen_range(1..3),
        r.gen_range(1..40),
        r.gen_range(1..30),
        r.gen_range(1..30),
    );
    let ln_act = [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid][r.gen_range(0..4)];
    v.push(case(
        Op::LayerNorm2d(1e-6, ln_act),
        uniform(&[&[nb, cc, h, w], &[cc], &[cc]]),
    ));
    let (kk, st, pd) = (
        [1usize, 3, 5, 7][r.gen_range(0..4)],
        r.gen_range(1..4),
        r.gen_range(0..4),
    );
    let (hh, ww) = (r.gen_range(kk..40), r.gen_range(kk..40));
    let (ci, co) = (r.gen_range(1..9), r.gen_range(1..17));
    let with_res = r.gen_bool(0.5);
    let (coh, cow) = ((hh + 2 * pd - kk) / st + 1, (ww + 2 * pd - kk) / st + 1);
    let mut conv_in = vec![inp(&[nb, ci, hh, ww]), inp(&[co, ci, kk, kk]), inp(&[co])];
    if with_res {
        conv_in.push(inp(&[nb, co, coh, cow]));
    }
    v.push(case(Op::conv(st, pd, true, with_res), conv_in));
    // A stride-1 conv with 4 | ow, the sliding-tap kernels' case (8 | ow: 8 columns per lane on
    // CPU adapters, else 4), at any kernel size, padding and output channels (over 32: two row
    // blocks).
    let (ks, ms) = ([1usize, 3, 5, 7][r.gen_range(0..4)], r.gen_range(1..12));
    let ps = r.gen_range(0..=ks / 2);
    let (hs, wsl) = (r.gen_range(ks..30), 4 * ms + ks - 1 - 2 * ps);
    let (cis, cos) = (r.gen_range(1..9), r.gen_range(1..45));
    v.push(
        case(
            Op::conv(1, ps, true, false),
            uniform(&[&[nb, cis, hs, wsl], &[cos, cis, ks, ks], &[cos]]),
        )
        .note(&format!("sliding taps, ow {}", 4 * ms)),
    );
    // A 1×1 convolution on the GEMM path (I and H·W multiples of 4; bias per output channel,
    // maybe a residual), at odd output channels.
    let (c1, o1, h1, w1) = (
        4 * r.gen_range(1..40),
        r.gen_range(1..70),
        r.gen_range(1..30),
        4 * r.gen_range(1..10),
    );
    let (bias1, res1) = (r.gen_bool(0.7), r.gen_bool(0.5));
    let mut c1_in = vec![inp(&[nb, c1, h1, w1]), inp(&[o1, c1, 1, 1])];
    if bias1 {
        c1_in.push(inp(&[o1]));
    }
    if res1 {
        c1_in.push(inp(&[nb, o1, h1, w1]));
    }
    v.push(case(Op::conv(1, 0, bias1, res1), c1_in).note("as GEMM"));
    let mut convt_in = vec![inp(&[nb, ci, h, w]), inp(&[ci, co, 2, 2]), inp(&[co])];
    if with_res {
        convt_in.push(inp(&[nb, co, 2 * h, 2 * w]));
    }
    v.push(case(Op::convt(true, with_res), convt_in));
    let (oh, ow) = (r.gen_range(1..70), r.gen_range(1..70));
    let mode = [
        Interp::Bilinear {
            align_corners: false,
        },
        Interp::Bilinear {
            align_corners: true,
        },
        Interp::Bicubic,
        Interp::Nearest,
    ][r.gen_range(0..4)];
    v.push(case(Op::resize(oh, ow, mode), uniform(&[&[nb, cc, h, w]])));
    let s = r.gen_range(8..80);
    let (ch, cw) = (r.gen_range(1..=s), r.gen_range(1..=s));
    v.push(case(
        Op::upsample_mask(s, (ch, cw), (oh, ow), MaskPost::Sigmoid),
        vec![inp_d(&[nb, h, w], Dist::Uniform(-5.0, 5.0))],
    ));
    let ws = r.gen_range(1..9);
    let (gh, gw) = (r.gen_range(1..30), r.gen_range(1..30));
    v.push(case(
        Op::WindowPartition { ws, shift: 0 },
        uniform(&[&[nb, gh, gw, cc]]),
    ));
    let shift = r.gen_range(1..=ws);
    let (sh, sw) = (ws * r.gen_range(1..4), ws * r.gen_range(1..4));
    v.push(case(
        Op::WindowPartition { ws, shift },
        uniform(&[&[nb, sh, sw, cc]]),
    ));
    let nw = nb * gh.div_ceil(ws) * gw.div_ceil(ws);
    v.push(case(
        Op::window_unpartition(nb, (gh, gw, ws), 0),
        uniform(&[&[nw, ws * ws, cc]]),
    ));
    let ph = 2 * r.gen_range(1..12) + r.gen_range(0..2);
    let pw = 2 * r.gen_range(1..12) + r.gen_range(0..2);
    v.push(case(Op::MaxPool2x2, uniform(&[&[nb, ph, pw, cc]])));
    let g = r.gen_range(1..7);
    let nt = r.gen_range(1..260);
    let heads = r.gen_range(1..5);
    let dh = random_head_dim(&mut r, 72);
    let cosine = r.gen_bool(0.5);
    let rope = r.gen_bool(0.5);
    let mask = if r.gen_bool(0.5) {
        Some(r.gen_range(1..=g))
    } else {
        None
    };
    v.push(attn_case(g, nt, heads, dh, cosine, rope, mask, 1e-5));
    // Strided copies: a random permute of a random rank-2..5 shape (rows or tiled transpose,
    // edge tiles), a narrow and a concat along a random axis.
    let rank = r.gen_range(2..6);
    let pshape: Vec<usize> = (0..rank)
        .map(|_| r.gen_range(1..(if rank > 3 { 9 } else { 40 })))
        .collect();
    let mut perm: Vec<usize> = (0..rank).collect();
    for i in (1..rank).rev() {
        perm.swap(i, r.gen_range(0..=i));
    }
    v.push(case(Op::Permute(perm), vec![inp(&pshape)]));
    let ax = r.gen_range(0..rank);
    let start = r.gen_range(0..pshape[ax]);
    let len = r.gen_range(1..=pshape[ax] - start);
    v.push(case(Op::narrow(ax, start, len), vec![inp(&pshape)]));
    let times = r.gen_range(2..6);
    v.push(case(Op::Repeat { times }, vec![inp(&pshape)]));
    let mut other = pshape.clone();
    other[ax] = r.gen_range(1..7);
    v.push(case(
        Op::Concat { axis: ax },
        vec![inp(&pshape), inp(&other)],
    ));
    // Windowed attention on a random grid: odd sizes with padding (zeros or a pad row), a
    // shift, a mask; or a q-pool layout (q on the pooled grid, half the window).
    let (wb, wheads, wdh) = (
        r.gen_range(1..4),
        r.gen_range(1..4),
        random_head_dim(&mut r, 38),
    );
    let style = r.gen_bool(0.5);
    if r.gen_bool(0.3) {
        let ws = 2 * r.gen_range(1..5);
        let (h, w) = (ws * r.gen_range(1..5), ws * r.gen_range(1..5));
        v.push(
            WinCase::new(wb, (h, w, ws), wheads, wdh)
                .fuser(style)
                .mask(r.gen_bool(0.5))
                .q_pool(true)
                .case(),
        );
    } else {
        let ws = r.gen_range(1..9);
        let (h, w) = (r.gen_range(1..30), r.gen_range(1..30));
        v.push(
            WinCase::new(wb, (h, w, ws), wheads, wdh)
                .shift(r.gen_range(0..ws))
                .fuser(style)
                .mask(r.gen_bool(0.5))
                .pad(r.gen_bool(0.5))
                .case(),
        );
    }
    let nq = r.gen_range(1..80);
    let nk = r.gen_range(1..600);
    let hd = [4usize, 8, 16, 32][r.gen_range(0..4)];
    v.push(case(
        Op::cross(heads, hd, false),
        uniform(&[&[g, nq, heads * hd], &[g, nk, 2 * heads * hd]]),
    ));
    let n = r.gen_range(1..100_000);
    v.push(case(
        Op::Unary(Act::Gelu),
        vec![inp_d(&[n], Dist::Uniform(-6.0, 6.0))],
    ));
    let (sr, sc) = (r.gen_range(1..50), r.gen_range(1..3000));
    v.push(case(
        Op::Softmax,
        vec![inp_d(&[sr, sc], Dist::Uniform(-20.0, 20.0))],
    ));
    v.push(case(
        Op::Binary(BinOp::Mul),
        uniform(&[&[nb, cc, h, w], &[cc, h, w]]),
    ));
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The randomized rounds compile no attention specialisation the table does not: their
    /// head dims (even, for RoPE) fall in the table's `DH4` classes.
    #[test]
    fn random_attention_head_dims_fall_in_the_tables_classes() {
        let classes = table_dh4_classes();
        assert!(classes.len() >= 8, "{classes:?}");
        let mut seen = std::collections::BTreeSet::new();
        for seed in 0..64 {
            for c in random_cases(seed) {
                if let Some(d) = attn_head_dim(&c.op) {
                    assert!(d > 0 && d % 2 == 0, "{}: head dim {d}", c.label);
                    assert!(classes.contains(&d.div_ceil(4)), "{}: dh {d}", c.label);
                    seen.insert(d);
                }
            }
        }
        // The draws spread over the classes, and dims with dh % 4 = 2 (padding inside a vec4)
        // occur, not only multiples of 4.
        assert!(
            seen.iter().any(|d| d % 4 == 2) && seen.len() >= 12,
            "{seen:?}"
        );
    }
}
