//! Attention: dot / cosine scale, masks, RoPE, heads, the exp kernel and long f32 rows.

use super::*;

#[test]
fn attention_dot_mask_and_rope() {
    let cpu = Cpu::new();
    // One group, one head, d = 2, two tokens; q = k = v rows.
    let x = t(&[1, 2, 2], vec![1.0, 0.0, 0.0, 1.0]);
    fn c(t: &CpuTensor) -> Cols<'_, CpuTensor> {
        Cols::new(t, 0, 2)
    }
    let spec = AttnSpec {
        reduced: false,
        heads: 1,
        head_dim: 2,
        scale: AttnScale::Dot(2.0),
        rope: None,
        mask: None,
    };
    let y = cpu.attention(Qkv::new(c(&x), c(&x), c(&x)), &spec).unwrap();
    // token 0: logits [2, 0] → p = [e²/(e²+1), 1/(e²+1)], out = p (since v = I).
    let p = (2f64).exp() / ((2f64).exp() + 1.0);
    close(
        y.data(),
        &[p as f32, (1.0 - p) as f32, (1.0 - p) as f32, p as f32],
        1e-6,
    );
    // With a mask of -100 on the off-diagonal the result is ~the identity.
    let m = t(&[1, 2, 2], vec![0.0, -100.0, -100.0, 0.0]);
    let spec_m = AttnSpec {
        mask: Some(&m),
        ..spec.clone()
    };
    let y = cpu
        .attention(Qkv::new(c(&x), c(&x), c(&x)), &spec_m)
        .unwrap();
    close(y.data(), &[1.0, 0.0, 0.0, 1.0], 1e-6);
    // RoPE with base 1: f_0 = 1, θ = p. q (p=0) = (1,0) is unrotated; k rows (1,0) at p=0, 1
    // become (1,0) and (cos 1, sin 1) → logits [1, cos 1] (scale 1).
    let ones = t(&[1, 2, 2], vec![1.0, 0.0, 1.0, 0.0]);
    let vv = t(&[1, 2, 2], vec![1.0, 0.0, 0.0, 1.0]);
    let rope = Rope {
        inv_freq: crate::rope::inv_freq(1.0, 2).into(),
        offset_even: 0.0,
        offset_odd: 0.0,
    };
    let spec_r = AttnSpec {
        reduced: false,
        heads: 1,
        head_dim: 2,
        scale: AttnScale::Dot(1.0),
        rope: Some(rope.clone()),
        mask: None,
    };
    let y = cpu
        .attention(Qkv::new(c(&ones), c(&ones), c(&vv)), &spec_r)
        .unwrap();
    let (l0, l1) = (1f64, (1f64).cos());
    let p0 = l0.exp() / (l0.exp() + l1.exp());
    close(&y.data()[..2], &[p0 as f32, (1.0 - p0) as f32], 1e-6);
    // offset_odd shifts odd positions: θ(p=1) = 1 + 0.5.
    let rope2 = Rope {
        offset_odd: 0.5,
        ..rope.clone()
    };
    let spec_r2 = AttnSpec {
        rope: Some(rope2),
        ..spec_r.clone()
    };
    let y = cpu
        .attention(Qkv::new(c(&ones), c(&ones), c(&vv)), &spec_r2)
        .unwrap();
    let l1 = (1.5f64).cos();
    let p0 = l0.exp() / (l0.exp() + l1.exp());
    close(&y.data()[..2], &[p0 as f32, (1.0 - p0) as f32], 1e-6);
}

#[test]
fn attention_cosine_and_heads_against_naive() {
    let cpu = Cpu::new();
    let (g, nq, nk, heads, d) = (3, 5, 7, 2, 4);
    let w = heads * d;
    // q packed at columns 3.. of a wider tensor to exercise Cols.
    let qv = rnd(g * nq * (w + 3), 50);
    let kv = rnd(g * nk * 2 * w, 51);
    let q = t(&[g, nq, w + 3], qv.clone());
    let kvt = t(&[g, nk, 2 * w], kv.clone());
    let ls = t(&[heads, 1, 1], vec![(10f32).ln(), 5.0]); // second is clamped at ln 100
    let mask_v = rnd(2 * nq * nk, 52);
    let mask = t(&[2, nq, nk], mask_v.clone());
    let spec = AttnSpec {
        reduced: false,
        heads,
        head_dim: d,
        scale: AttnScale::Cosine { logit_scale: &ls },
        rope: None,
        mask: Some(&mask),
    };
    let y = cpu
        .attention(
            Qkv::new(
                Cols::new(&q, 3, w),
                Cols::new(&kvt, 0, w),
                Cols::new(&kvt, w, w),
            ),
            &spec,
        )
        .unwrap();
    assert_eq!(y.shape(), &[g, nq, w]);
    let sc = [10f64, 100f64];
    for gi in 0..g {
        for h in 0..heads {
            for i in 0..nq {
                let qi: Vec<f64> = (0..d)
                    .map(|j| qv[(gi * nq + i) * (w + 3) + 3 + h * d + j] as f64)
                    .collect();
                let qn = qi.iter().map(|v| v * v).sum::<f64>().sqrt();
                let mut logits = vec![0f64; nk];
                for (jk, l) in logits.iter_mut().enumerate() {
                    let kj: Vec<f64> = (0..d)
                        .map(|j| kv[(gi * nk + jk) * 2 * w + h * d + j] as f64)
                        .collect();
                    let kn = kj.iter().map(|v| v * v).sum::<f64>().sqrt();
                    let dot: f64 = qi.iter().zip(&kj).map(|(a, b)| a * b).sum();
                    *l = dot / qn / kn * sc[h] + mask_v[((gi % 2) * nq + i) * nk + jk] as f64;
                }
                let mx = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = logits.iter().map(|l| (l - mx).exp()).collect();
                let s: f64 = e.iter().sum();
                for j in 0..d {
                    let o: f64 = (0..nk)
                        .map(|jk| e[jk] / s * kv[(gi * nk + jk) * 2 * w + w + h * d + j] as f64)
                        .sum();
                    let got = y.data()[(gi * nq + i) * w + h * d + j];
                    assert!(
                        (got as f64 - o).abs() < 1e-5,
                        "g{gi} h{h} i{i} j{j}: {got} vs {o}"
                    );
                }
            }
        }
    }
    is_shape_err(cpu.attention(
        Qkv::new(
            Cols::new(&q, 3, w),
            Cols::new(&kvt, 0, w),
            Cols::new(&kvt, w + 1, w),
        ),
        &spec,
    ));
    let bad_ls = t(&[3], vec![0.0; 3]);
    let spec_bad = AttnSpec {
        scale: AttnScale::Cosine {
            logit_scale: &bad_ls,
        },
        ..spec.clone()
    };
    is_shape_err(cpu.attention(
        Qkv::new(
            Cols::new(&q, 3, w),
            Cols::new(&kvt, 0, w),
            Cols::new(&kvt, w, w),
        ),
        &spec_bad,
    ));
}

#[test]
fn attention_exp_matches_f64() {
    let mut worst = 0f64;
    for i in 0..=200_000 {
        let x = -87.0 * i as f32 / 200_000.0;
        let got = crate::cpu::attention::exp_nonpos_for_test(x) as f64;
        let want = (x as f64).exp();
        worst = worst.max((got - want).abs() / want);
    }
    assert!(worst < 4e-7, "worst relative error {worst:e}");
    assert!(crate::cpu::attention::exp_nonpos_for_test(f32::NAN).is_nan());
    assert!(crate::cpu::attention::exp_nonpos_for_test(-1e30) < 1e-37);
}

/// f32 accumulation at the model's longest softmax rows: a global Hiera-L block at 1024²
/// (4096 tokens, head dim 72), peaked logits (std ≈ 4), against an f64 evaluation of sampled
/// query rows. Also an odd shape (nk = 1031 with a mask) and NaN propagation.
#[test]
fn attention_f32_long_rows_against_f64() {
    let cpu = Cpu::new();
    for &(nq, nk, heads, d, masked) in &[
        (4096usize, 4096usize, 2usize, 72usize, false),
        (37, 1031, 3, 36, true),
    ] {
        let seed = fresh_seed("attention_f32_long_rows_against_f64");
        let w = heads * d;
        let qv: Vec<f32> = rnd(nq * w, seed).iter().map(|v| v * 2.0).collect();
        let kv: Vec<f32> = rnd(nk * 2 * w, seed ^ 0x9e37)
            .iter()
            .map(|v| v * 2.0)
            .collect();
        let mask_v: Vec<f32> = rnd(nq * nk, seed ^ 0x51).iter().map(|v| v * 3.0).collect();
        let q = t(&[1, nq, w], qv.clone());
        let kvt = t(&[1, nk, 2 * w], kv.clone());
        let mask = t(&[1, nq, nk], mask_v.clone());
        let scale = 1.0 / (d as f32).sqrt();
        let spec = AttnSpec {
            reduced: false,
            heads,
            head_dim: d,
            scale: AttnScale::Dot(scale),
            rope: None,
            mask: if masked { Some(&mask) } else { None },
        };
        let y = cpu
            .attention(
                Qkv::new(
                    Cols::new(&q, 0, w),
                    Cols::new(&kvt, 0, w),
                    Cols::new(&kvt, w, w),
                ),
                &spec,
            )
            .unwrap();
        let (mut got_rows, mut want_rows) = (Vec::new(), Vec::new());
        let rows: Vec<usize> = (0..nq).step_by((nq / 24).max(1)).chain([nq - 1]).collect();
        for h in 0..heads {
            for &i in &rows {
                let mut l: Vec<f64> = (0..nk)
                    .map(|j| {
                        let dot: f64 = (0..d)
                            .map(|c| {
                                qv[i * w + h * d + c] as f64 * kv[j * 2 * w + h * d + c] as f64
                            })
                            .sum();
                        dot * scale as f64
                            + if masked {
                                mask_v[i * nk + j] as f64
                            } else {
                                0.0
                            }
                    })
                    .collect();
                let mx = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let mut sum = 0f64;
                for x in l.iter_mut() {
                    *x = (*x - mx).exp();
                    sum += *x;
                }
                for c in 0..d {
                    let o: f64 = (0..nk)
                        .map(|j| l[j] / sum * kv[j * 2 * w + w + h * d + c] as f64)
                        .sum();
                    let got = y.data()[i * w + h * d + c];
                    assert!(got.is_finite(), "h{h} i{i} c{c}: {got}");
                    got_rows.push(got);
                    want_rows.push(o);
                }
            }
        }
        let rel = rel_err(&got_rows, &want_rows, Norm::L2);
        println!("nq {nq} nk {nk} heads {heads} d {d} mask {masked}: rel. error {rel:.2e}");
        assert!(rel < 1e-5, "relative error {rel:e} (tolerance 1e-5)");
    }
    // A NaN in one query poisons that query's output row, and only it.
    let mut qv = rnd(4 * 8, 3);
    qv[8] = f32::NAN;
    let q = t(&[1, 4, 8], qv);
    let kvt = t(&[1, 5, 16], rnd(5 * 16, 4));
    let spec = AttnSpec {
        reduced: false,
        heads: 1,
        head_dim: 8,
        scale: AttnScale::Dot(0.3),
        rope: None,
        mask: None,
    };
    let y = cpu
        .attention(
            Qkv::new(
                Cols::new(&q, 0, 8),
                Cols::new(&kvt, 0, 8),
                Cols::new(&kvt, 8, 8),
            ),
            &spec,
        )
        .unwrap();
    assert!(y.data()[8..16].iter().all(|v| v.is_nan()));
    assert!(y.data()[..8]
        .iter()
        .chain(&y.data()[16..])
        .all(|v| v.is_finite()));
}

/// The per-thread scratch buffers carry stale values from task to task and call to call: with
/// every thread's buffers poisoned (NaN) between calls, and a larger call before smaller ones,
/// each path (the fastest, the f32 GEMM, the portable one; dot and cosine scale, a mask, odd
/// sizes, several query splits) gives the same bits as on fresh buffers, and no NaN.
#[test]
fn attention_scratch_reuse_is_invisible() {
    use crate::cpu::attention::{attend, poison_scratch, Path};
    let seed = fresh_seed("attention_scratch_reuse_is_invisible");
    // (groups, queries, keys, heads, head dim, masked, cosine, reduced)
    let cases = [
        (
            2usize, 300usize, 1100usize, 2usize, 72usize, false, false, true,
        ),
        (5, 37, 41, 3, 8, true, false, false),
        (9, 16, 16, 4, 72, false, true, true),
        (1, 3, 5, 1, 4, false, true, false),
    ];
    let run = |ci: usize, path: Path| {
        let (g, nq, nk, heads, d, masked, cosine, reduced) = cases[ci];
        let s = seed.wrapping_add(ci as u64 * 7919);
        let w = heads * d;
        let q = t(&[g, nq, w], rnd(g * nq * w, s));
        let kv = t(&[g, nk, 2 * w], rnd(g * nk * 2 * w, s ^ 1));
        let mask = t(&[g, nq, nk], rnd(g * nq * nk, s ^ 2));
        let ls = t(&[heads], rnd(heads, s ^ 3));
        let spec = AttnSpec {
            reduced,
            heads,
            head_dim: d,
            scale: scale_of(cosine, &ls, 1.0 / (d as f32).sqrt()),
            rope: None,
            mask: masked.then_some(&mask),
        };
        let (qc, kc, vc) = (
            Cols::new(&q, 0, w),
            Cols::new(&kv, 0, w),
            Cols::new(&kv, w, w),
        );
        attend(&qc, &kc, &vc, &spec, g, nq, nk, None, reduced, path).unwrap()
    };
    for path in [Path::Fast, Path::F32Gemm, Path::Portable] {
        let fresh: Vec<Vec<f32>> = (0..cases.len()).map(|ci| run(ci, path)).collect();
        for (ci, want) in fresh.iter().enumerate() {
            assert!(
                want.iter().all(|v| v.is_finite()),
                "case {ci} {path:?}: NaN"
            );
            rayon::broadcast(|_| poison_scratch(1 << 20));
            poison_scratch(1 << 20);
            let got = run(ci, path);
            assert!(
                got.iter()
                    .zip(want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "case {ci} {path:?}: stale scratch changed the result (seed {seed})"
            );
        }
    }
}

/// Cosine scale with `logit_scale` where `cosine`, else the dot product scaled by `dot`.
fn scale_of(cosine: bool, logit_scale: &CpuTensor, dot: f32) -> AttnScale<'_, CpuTensor> {
    if cosine {
        AttnScale::Cosine { logit_scale }
    } else {
        AttnScale::Dot(dot)
    }
}

/// An attention evaluated in f64: `(g·nq, heads·d)` values from `(g·n, heads·d)` operands, with
/// per-head scales, RoPE (from the f32 table) and the cosine normalisation where given, and a
/// `(nw, nq, nk)` mask (group `gi` takes window `gi % nw`). A row whose logits are all `-inf`
/// or hold a NaN is NaN.
#[allow(clippy::too_many_arguments)]
fn attention_f64(
    (qd, kd, vd): (&[f32], &[f32], &[f32]),
    (g, nq, nk, heads, d): (usize, usize, usize, usize, usize),
    scales: &[f64],
    rope: Option<&crate::rope::RopeTable>,
    cosine: bool,
    mask: Option<(usize, &[f32])>,
) -> Vec<f64> {
    let w = heads * d;
    let prep = |x: &[f32], p: usize| -> Vec<f64> {
        let mut v: Vec<f64> = x.iter().map(|&a| a as f64).collect();
        if let Some(t) = rope {
            let h = t.half;
            let r = v.clone();
            for i in 0..h {
                let (c, s) = (t.cos[p * h + i] as f64, t.sin[p * h + i] as f64);
                v[i] = r[i] * c - r[i + h] * s;
                v[i + h] = r[i] * s + r[i + h] * c;
            }
        }
        if cosine {
            let n = v.iter().map(|a| a * a).sum::<f64>().sqrt().max(1e-12);
            v.iter_mut().for_each(|a| *a /= n);
        }
        v
    };
    let mut out = vec![0f64; g * nq * w];
    for gi in 0..g {
        for h in 0..heads {
            let ks: Vec<Vec<f64>> = (0..nk)
                .map(|j| prep(&kd[(gi * nk + j) * w + h * d..][..d], j))
                .collect();
            for i in 0..nq {
                let qi = prep(&qd[(gi * nq + i) * w + h * d..][..d], i);
                let l: Vec<f64> = ks
                    .iter()
                    .enumerate()
                    .map(|(j, kj)| {
                        let dot: f64 = qi.iter().zip(kj).map(|(a, b)| a * b).sum();
                        dot * scales[h]
                            + mask.map_or(0.0, |(nw, m)| m[((gi % nw) * nq + i) * nk + j] as f64)
                    })
                    .collect();
                let mx = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let o = &mut out[(gi * nq + i) * w + h * d..][..d];
                if mx == f64::NEG_INFINITY || l.iter().any(|x| x.is_nan()) {
                    o.fill(f64::NAN);
                    continue;
                }
                let e: Vec<f64> = l.iter().map(|x| (x - mx).exp()).collect();
                let s: f64 = e.iter().sum();
                for (c, oc) in o.iter_mut().enumerate() {
                    *oc = (0..nk)
                        .map(|j| e[j] * vd[(gi * nk + j) * w + h * d + c] as f64)
                        .sum::<f64>()
                        / s;
                }
            }
        }
    }
    out
}

/// Attentions of at most 64 keys (the trunk's 4×4 and 8×8 windows, the fuser's windows, the
/// decoder's token keys) take a register path on AVX-512 ([`Path::Fast`]): against an f64
/// evaluation, and against the f32 GEMM and portable paths (f32: within 1e-5 of the
/// largest output; reduced bf16: within one bf16 ulp of every term, a numerator rounding the
/// other way in a few rows at most), at odd key counts around the register widths (1, 5, 16,
/// 17, 33, 63, 64), head dims around them (4, 5, 17, 81 and the model's 16, 32, 72, 128,
/// 256), query blocks past 64, masks (one row fully `-inf`: a NaN row, as torch's softmax), a
/// NaN query (its row only), dot and cosine scale, RoPE; on poisoned scratch and a poisoned
/// output buffer (a value read before it is written, or an output left unwritten, fails).
#[test]
fn small_key_attention_matches_f64_and_the_gemm_paths() {
    use crate::cpu::attention::{attend, poison_scratch, Path};
    let seed = fresh_seed("small_key_attention_matches_f64_and_the_gemm_paths");
    // (groups, nq, nk, heads, d, masked, cosine, rope)
    let cases = [
        (3usize, 1usize, 1usize, 1usize, 4usize, false, false, false),
        (2, 17, 16, 2, 5, true, false, false),
        (5, 16, 17, 3, 8, false, true, false),
        (1, 130, 63, 1, 72, true, false, true),
        (3, 64, 64, 2, 81, false, false, false),
        (2, 70, 33, 2, 128, true, true, false),
        (1, 9, 49, 1, 256, false, false, true),
        (2, 65, 5, 4, 17, true, false, false),
        // The trunk's stage-1 8×8 windows and stage-2 4×4 windows (head dim 72).
        (16, 64, 64, 2, 72, false, false, false),
        (25, 16, 16, 4, 72, false, false, false),
        // Image tokens against the decoder's 7 tokens (8 heads of 16); its output is as
        // large as a pooled buffer, so it lands in a poisoned one.
        (2, 4096, 7, 8, 16, false, false, false),
        (1, 40, 64, 1, 32, true, true, true),
    ];
    for (ci, &(g, nq, nk, heads, d, masked, cosine, roped)) in cases.iter().enumerate() {
        let s = seed.wrapping_add(ci as u64 * 7919);
        let w = heads * d;
        let mut qv = rnd(g * nq * w, s);
        // Scores of a few units: a softmax neither flat nor one-hot.
        let kv: Vec<f32> = rnd(g * nk * 2 * w, s ^ 1).iter().map(|v| v * 3.0).collect();
        let nw = 2.min(g);
        let mut mv: Vec<f32> = rnd(nw * nq * nk, s ^ 2).iter().map(|v| v * 4.0).collect();
        if masked && nq > 2 {
            // Query 2 of window 0: every key masked (a NaN row); key 0 masked for query 1.
            mv[2 * nk..3 * nk].fill(f32::NEG_INFINITY);
            mv[nk] = f32::NEG_INFINITY;
        }
        if ci % 3 == 1 {
            // A NaN in the last query's first head: that row of that head only.
            qv[(g * nq - 1) * w] = f32::NAN;
        }
        let ls = t(
            &[heads],
            rnd(heads, s ^ 3).iter().map(|v| v + 2.0).collect(),
        );
        let q = t(&[g, nq, w], qv.clone());
        let kvt = t(&[g, nk, 2 * w], kv.clone());
        let mask = t(&[nw, nq, nk], mv.clone());
        let rope = Rope {
            inv_freq: crate::rope::inv_freq(100.0, d).into(),
            offset_even: 0.0,
            offset_odd: 0.5,
        };
        let dot = 1.0 / (d as f32).sqrt();
        let spec = |reduced| AttnSpec {
            reduced,
            heads,
            head_dim: d,
            scale: scale_of(cosine, &ls, dot),
            rope: roped.then(|| rope.clone()),
            mask: masked.then_some(&mask),
        };
        let run = |path: Path, reduced: bool| {
            rayon::broadcast(|_| poison_scratch(1 << 16));
            poison_scratch(1 << 16);
            for _ in 0..2 {
                crate::cpu::pool_put(vec![f32::NAN; (g * nq * w).max(crate::cpu::POOL_MIN)]);
            }
            let (qc, kc, vc) = (
                Cols::new(&q, 0, w),
                Cols::new(&kvt, 0, w),
                Cols::new(&kvt, w, w),
            );
            attend(
                &qc,
                &kc,
                &vc,
                &spec(reduced),
                g,
                nq,
                nk,
                None,
                reduced,
                path,
            )
            .unwrap()
        };
        let scales: Vec<f64> = if cosine {
            ls.data()
                .iter()
                .map(|&l| l.min(100f32.ln()).exp() as f64)
                .collect()
        } else {
            vec![dot as f64; heads]
        };
        let table = crate::rope::RopeTable::new(&rope, d, nq.max(nk));
        let (kd, vd): (Vec<f32>, Vec<f32>) = {
            let (mut k, mut v) = (Vec::new(), Vec::new());
            for r in kv.chunks(2 * w) {
                k.extend_from_slice(&r[..w]);
                v.extend_from_slice(&r[w..]);
            }
            (k, v)
        };
        let want = attention_f64(
            (&qv, &kd, &vd),
            (g, nq, nk, heads, d),
            &scales,
            roped.then_some(&table),
            cosine,
            masked.then_some((nw, mv.as_slice())),
        );
        let vmax = vd.iter().fold(0f64, |m, x| m.max(x.abs() as f64));
        let tag = format!("case {ci} ({g},{nq},{nk},{heads},{d}) seed {seed}");
        // NaN exactly where the reference has NaN.
        let nan_at =
            |o: &[f32]| -> Vec<usize> { (0..o.len()).filter(|&i| o[i].is_nan()).collect() };
        let want_nan: Vec<usize> = (0..want.len()).filter(|&i| want[i].is_nan()).collect();
        assert_eq!(
            want_nan.is_empty(),
            !(masked && nq > 2) && ci % 3 != 1,
            "{tag}: the reference's NaN rows"
        );
        let fast = run(Path::Fast, false);
        for (name, out) in [
            ("fastest", fast.clone()),
            ("F32Gemm", run(Path::F32Gemm, false)),
            ("Portable", run(Path::Portable, false)),
        ] {
            assert_eq!(nan_at(&out), want_nan, "{tag} {name}: NaN elements");
            let worst = out
                .iter()
                .zip(&want)
                .filter(|(_, b)| !b.is_nan())
                .fold(0f64, |m, (a, b)| m.max((*a as f64 - b).abs()));
            println!("{tag} {name}: max |err| {worst:.2e} of max |v| {vmax:.2}");
            assert!(worst <= 1e-5 * vmax, "{tag} {name}: max |err| {worst:e}");
        }
        // Reduced (the trunk's bf16 products): the fastest path against the f32 GEMM path,
        // which rounds the same operands and numerators and sums in another order.
        let (a, b) = (run(Path::Fast, true), run(Path::F32Gemm, true));
        assert_eq!(nan_at(&a), want_nan, "{tag} reduced: NaN elements");
        assert_eq!(nan_at(&b), want_nan, "{tag} reduced F32Gemm: NaN elements");
        let (mut worst, mut differ, mut moved) = (0f64, 0usize, 0usize);
        for ((x, y), f) in a.chunks(d).zip(b.chunks(d)).zip(fast.chunks(d)) {
            let dr = x
                .iter()
                .zip(y)
                .filter(|(p, _)| !p.is_nan())
                .fold(0f64, |m, (p, q)| m.max((*p as f64 - *q as f64).abs()));
            worst = worst.max(dr);
            differ += (dr > 1e-5 * vmax) as usize;
            moved += x
                .iter()
                .zip(f)
                .any(|(p, q)| (*p as f64 - *q as f64).abs() > 1e-5 * vmax)
                as usize;
        }
        let rows = g * nq * heads;
        println!("{tag} reduced: max |diff| {worst:.2e}, {differ} of {rows} rows differ");
        assert!(
            worst <= vmax / 128.0 + 1e-6,
            "{tag} reduced: |diff| {worst:e}"
        );
        assert!(
            differ <= (rows / 8).max(12),
            "{tag} reduced: {differ} of {rows} rows differ"
        );
        // The reduced path rounds: most rows move from the f32 result.
        assert!(
            nk == 1 || moved * 10 >= rows * 9,
            "{tag} reduced: only {moved} of {rows} rows moved from f32"
        );
    }
}
