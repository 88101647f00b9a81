//! Linears, grouped linears, matmul and the AVX-512 GEMM (f32 and bf16) against f64.

use super::*;

fn naive_linear(x: &[f32], w: &[f32], b: &[f32], m: usize, n: usize, k: usize) -> Vec<f32> {
    let mut y = vec![0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut acc = b[j] as f64;
            for kk in 0..k {
                acc += x[i * k + kk] as f64 * w[j * k + kk] as f64;
            }
            y[i * n + j] = acc as f32;
        }
    }
    y
}

/// A grouped linear (`w (G, N, K)`, bias `(G, N)`) is group `g`'s naive linear on slice `g`,
/// with activation and residual; mismatched groups or bias are shape errors.
#[test]
fn grouped_linear_is_one_linear_per_group() {
    let cpu = Cpu::new();
    let (g, m, n, k) = (3, 5, 7, 11);
    let (xv, wv, bv, rv) = (
        rnd(g * m * k, 21),
        rnd(g * n * k, 22),
        rnd(g * n, 23),
        rnd(g * m * n, 24),
    );
    let y = cpu
        .linear(
            &t(&[g, m, k], xv.clone()),
            &t(&[g, n, k], wv.clone()),
            Some(&t(&[g, n], bv.clone())),
            Act::Relu,
            Some(&t(&[g, m, n], rv.clone())),
        )
        .unwrap();
    assert_eq!(y.shape(), &[g, m, n]);
    let mut want = Vec::new();
    for i in 0..g {
        let lin = naive_linear(
            &xv[i * m * k..(i + 1) * m * k],
            &wv[i * n * k..(i + 1) * n * k],
            &bv[i * n..(i + 1) * n],
            m,
            n,
            k,
        );
        let r = &rv[i * m * n..(i + 1) * m * n];
        want.extend(lin.iter().zip(r).map(|(v, r)| v.max(0.0) + r));
    }
    close(y.data(), &want, 1e-5);
    let x = t(&[g, m, k], xv);
    let w = t(&[g, n, k], wv.clone());
    // x must lead with the groups; the bias must hold G·N values.
    is_shape_err(cpu.linear(
        &t(&[g + 1, m, k], rnd((g + 1) * m * k, 25)),
        &w,
        None,
        Act::None,
        None,
    ));
    is_shape_err(cpu.linear(&x, &w, Some(&t(&[n], bv[..n].to_vec())), Act::None, None));
    is_shape_err(cpu.linear(&t(&[k], rnd(k, 26)), &w, None, Act::None, None));
}

#[test]
fn linear_and_matmul() {
    let cpu = Cpu::new();
    let (m, n, k) = (37, 19, 23);
    let (xv, wv, bv, rv) = (rnd(m * k, 2), rnd(n * k, 3), rnd(n, 4), rnd(m * n, 5));
    let x = t(&[m, k], xv.clone());
    let w = t(&[n, k], wv.clone());
    let b = t(&[n], bv.clone());
    let r = t(&[m, n], rv.clone());
    let want = naive_linear(&xv, &wv, &bv, m, n, k);
    let y = cpu.linear(&x, &w, Some(&b), Act::None, None).unwrap();
    close(y.data(), &want, 1e-5);
    let y = cpu.linear(&x, &w, Some(&b), Act::Relu, Some(&r)).unwrap();
    let want2: Vec<f32> = want.iter().zip(&rv).map(|(v, r)| v.max(0.0) + r).collect();
    close(y.data(), &want2, 1e-5);
    // Residual without activation (fused into the accumulator), with and without bias.
    let y = cpu.linear(&x, &w, Some(&b), Act::None, Some(&r)).unwrap();
    let want_r: Vec<f32> = want.iter().zip(&rv).map(|(v, r)| v + r).collect();
    close(y.data(), &want_r, 1e-5);
    let zero_b = vec![0f32; n];
    let want_nb = naive_linear(&xv, &wv, &zero_b, m, n, k);
    let y = cpu.linear(&x, &w, None, Act::None, Some(&r)).unwrap();
    let want_nbr: Vec<f32> = want_nb.iter().zip(&rv).map(|(v, r)| v + r).collect();
    close(y.data(), &want_nbr, 1e-5);
    let y = cpu.linear(&x, &w, None, Act::Gelu, Some(&r)).unwrap();
    let want_g: Vec<f32> = want_nb
        .iter()
        .zip(&rv)
        .map(|(&v, r)| (0.5 * v as f64 * (1.0 + libm::erf(v as f64 / 2f64.sqrt()))) as f32 + r)
        .collect();
    close(y.data(), &want_g, 1e-5);
    let y = cpu.linear(&x, &w, Some(&b), Act::Gelu, None).unwrap();
    let want3: Vec<f32> = want
        .iter()
        .map(|&v| (0.5 * v as f64 * (1.0 + libm::erf(v as f64 / 2f64.sqrt()))) as f32)
        .collect();
    close(y.data(), &want3, 1e-5);
    is_shape_err(cpu.linear(
        &x,
        &t(&[n, k + 1], rnd(n * (k + 1), 6)),
        None,
        Act::None,
        None,
    ));
    is_shape_err(cpu.linear(&x, &w, None, Act::None, Some(&t(&[n, m], rv.clone()))));

    // matmul, batch 3, shared and per-batch b, trans_b.
    let (bt, mm, kk, nn) = (3, 5, 4, 6);
    let av = rnd(bt * mm * kk, 7);
    let bvv = rnd(bt * kk * nn, 8);
    let a = t(&[bt, mm, kk], av.clone());
    let bb = t(&[bt, kk, nn], bvv.clone());
    let y = cpu.matmul(&a, &bb, false, 0.5).unwrap();
    let mut want = vec![0f32; bt * mm * nn];
    for i in 0..bt {
        for r in 0..mm {
            for c in 0..nn {
                let mut acc = 0f64;
                for q in 0..kk {
                    acc += av[(i * mm + r) * kk + q] as f64 * bvv[(i * kk + q) * nn + c] as f64;
                }
                want[(i * mm + r) * nn + c] = 0.5 * acc as f32;
            }
        }
    }
    close(y.data(), &want, 1e-5);
    // trans_b: pass bᵀ explicitly.
    let bt_t = cpu.permute(&bb, &[0, 2, 1]).unwrap();
    let y2 = cpu.matmul(&a, &bt_t, true, 0.5).unwrap();
    close(y2.data(), &want, 1e-5);
    // shared b (batch 1)
    let b1 = cpu.narrow(&bb, 0, 0, 1).unwrap();
    let y3 = cpu.matmul(&a, &b1, false, 1.0).unwrap();
    let y30 = cpu
        .matmul(&cpu.narrow(&a, 0, 2, 1).unwrap(), &b1, false, 1.0)
        .unwrap();
    close(&y3.data()[2 * mm * nn..], y30.data(), 1e-6);
    is_shape_err(cpu.matmul(&a, &a, false, 1.0));
}

/// The AVX-512 GEMM against an f64 triple loop: odd sizes (edges in every direction, `k` across
/// several KC passes), the model's (K, N) pairs, every epilogue combination, a row stride wider
/// than the row (the padding must stay untouched), output poisoned with NaN first.
#[cfg(target_arch = "x86_64")]
#[test]
fn sgemm_avx512_against_f64_all_epilogues() {
    use crate::cpu::sgemm::{available, PackedB};
    if !available() {
        println!("sgemm_avx512_against_f64_all_epilogues: no AVX-512F on this CPU, skipped");
        return;
    }
    sgemm_against_f64(
        "sgemm_avx512_against_f64_all_epilogues",
        PackedB::pack,
        |x| x,
    );
}

/// The same cases on the bf16 GEMM (`vdpbf16ps`, [`crate::cpu::sgemm::Bf16x2`] operands) against
/// the f64 product of the bf16-rounded operands (a product of two bf16 values is exact, so the
/// only error is the f32 summation: the same bound), plus a transposed (strided) A and the
/// weight packing's round trip.
#[cfg(target_arch = "x86_64")]
#[test]
fn sgemm_bf16_against_f64_on_rounded_operands() {
    use crate::cpu::gemm::Mat;
    use crate::cpu::sgemm::{available_bf16, sgemm, Bf16x2, Epilogue, PackedB};
    if !available_bf16() {
        println!("sgemm_bf16_against_f64_on_rounded_operands: no AVX512_BF16 on this CPU, skipped");
        return;
    }
    let name = "sgemm_bf16_against_f64_on_rounded_operands";
    sgemm_against_f64(
        name,
        PackedB::<Bf16x2>::pack_rounded,
        crate::cpu::bf16::round,
    );
    let seed = fresh_seed(name);
    for (m, n, k) in [
        (29, 45, 77),
        (14, 32, 1025),
        (3, 7, 2),
        (5, 70, 19),
        (2, 300, 301),
    ] {
        // A given transposed (column stride m): the element-wise packing path.
        let at = rnd(m * k, seed ^ 11);
        let b = rnd(k * n, seed ^ 12);
        let pb = PackedB::<Bf16x2>::pack_rounded(Mat::rm(&b, n), k, n).unwrap();
        let mut c = vec![f32::NAN; m * n];
        sgemm(
            m,
            n,
            k,
            Mat::rm_t(&at, m),
            pb.view(),
            &mut c,
            n,
            Epilogue::default(),
            true,
        )
        .unwrap();
        let r = crate::cpu::bf16::round;
        let mut want = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                want[i * n + j] = (0..k)
                    .map(|p| r(at[p * m + i]) as f64 * r(b[p * n + j]) as f64)
                    .sum();
            }
        }
        let err = rel_err(&c, &want, Norm::L2);
        assert!(
            err <= 1e-5,
            "transposed A m={m} n={n} k={k}: {err:e} (seed {seed})"
        );
        // Rounded packing: rows contiguous (V, a row-major B), columns contiguous (Kᵀ, a
        // transposed weight; also with a row stride past k whose gap holds NaN) and a strided
        // view (the element-wise path) give the packed layout itself, padding included: pair
        // `(2s, 2s + 1)` of column j at `(j / 32)·32·⌈k/2⌉ + 32·s + j % 32`, low k in the low
        // 16 bits, each value rounded alone, zero past k and past n.
        let bt: Vec<f32> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
        let steps = k.div_ceil(2);
        let mut want_raw = vec![0u32; n.div_ceil(32) * steps * 32];
        for j in 0..n {
            for s in 0..steps {
                let lo = crate::cpu::bf16::bits(b[2 * s * n + j]) as u32;
                let hi = if 2 * s + 1 < k {
                    crate::cpu::bf16::bits(b[(2 * s + 1) * n + j]) as u32
                } else {
                    0
                };
                want_raw[(j / 32) * steps * 32 + s * 32 + j % 32] = lo | hi << 16;
            }
        }
        let wide: Vec<f32> = b.iter().flat_map(|&v| [v, f32::NAN]).collect();
        let gap = 3;
        let bt_gap: Vec<f32> = (0..n * (k + gap))
            .map(|i| {
                let (j, p) = (i / (k + gap), i % (k + gap));
                if p < k {
                    bt[j * k + p]
                } else {
                    f32::NAN
                }
            })
            .collect();
        for (layout, packed) in [
            (
                "rows contiguous",
                PackedB::<Bf16x2>::pack_rounded(Mat::rm(&b, n), k, n),
            ),
            (
                "columns contiguous",
                PackedB::<Bf16x2>::pack_rounded(Mat::rm_t(&bt, k), k, n),
            ),
            (
                "columns contiguous, NaN past k",
                PackedB::<Bf16x2>::pack_rounded(
                    Mat {
                        data: &bt_gap,
                        rs: 1,
                        cs: k + gap,
                    },
                    k,
                    n,
                ),
            ),
            (
                "strided",
                PackedB::<Bf16x2>::pack_rounded(
                    Mat {
                        data: &wide,
                        rs: 2 * n,
                        cs: 2,
                    },
                    k,
                    n,
                ),
            ),
        ] {
            let raw: Vec<u32> = packed.unwrap().raw().iter().map(|e| e.0).collect();
            assert!(
                raw == want_raw,
                "{layout} packing m={m} n={n} k={k} differs from the layout (seed {seed})"
            );
        }
        // The weight packing round trip (odd k: the last pair's upper half is padding).
        let w: Vec<u16> = rnd(n * k, seed ^ 13)
            .iter()
            .map(|&v| crate::cpu::bf16::bits(v))
            .collect();
        assert_eq!(
            PackedB::pack_weight_bits(&w, n, k)
                .unwrap()
                .unpack_weight_bits(),
            w
        );
    }
}

/// The GEMM cases of the two tests above for one operand element type: `pack` packs B,
/// `round` is what the element does to each operand value.
#[cfg(target_arch = "x86_64")]
fn sgemm_against_f64<T: crate::cpu::sgemm::Elem>(
    name: &str,
    pack: fn(
        crate::cpu::gemm::Mat<'_, f32>,
        usize,
        usize,
    ) -> crate::error::Result<crate::cpu::sgemm::PackedB<T>>,
    round: fn(f32) -> f32,
) {
    use crate::cpu::gemm::Mat;
    use crate::cpu::sgemm::{sgemm, Bias, Epilogue, PackedB};
    const TOL: f64 = 1e-5;
    let seed = fresh_seed(name);
    let mut sizes: Vec<(usize, usize, usize)> = vec![
        (1, 1, 1),
        (7, 13, 31),
        (13, 33, 7),
        (14, 32, 256),
        (15, 31, 257),
        (31, 65, 33),
        (33, 127, 65),
        (127, 7, 600),
        (169, 65, 13),
        (1, 300, 513),
    ];
    // The model's (K, N) pairs (Hiera-L qkv / fc1 / fc2 per stage) with a short odd M.
    for (k, n) in [
        (144, 432),
        (144, 576),
        (576, 144),
        (288, 864),
        (1152, 288),
        (4608, 37),
    ] {
        sizes.push((23, n, k));
    }
    let mut checked = 0;
    for (si, &(m, n, k)) in sizes.iter().enumerate() {
        let s = seed.wrapping_add(si as u64 * 7919);
        let a = rnd(m * k, s);
        let b = rnd(k * n, s ^ 1);
        let bias_c = rnd(n, s ^ 2);
        let bias_r = rnd(m, s ^ 3);
        let res = rnd(m * n, s ^ 4);
        let ldc = n + 3;
        let init: Vec<f32> = rnd(m * ldc, s ^ 5);
        let pb = pack(Mat::rm(&b, n), k, n).unwrap();
        let (ar, br): (Vec<f32>, Vec<f32>) = (
            a.iter().map(|&v| round(v)).collect(),
            b.iter().map(|&v| round(v)).collect(),
        );
        // Every combination on the first sizes; a rotating subset on the others.
        let all = si < 4;
        let mut combo = 0usize;
        for bias in [Bias::None, Bias::Col(&bias_c), Bias::Row(&bias_r)] {
            for act in [Act::None, Act::Relu, Act::Gelu, Act::Sigmoid] {
                for with_res in [false, true] {
                    for accumulate in [false, true] {
                        for alpha in [1.0f32, 0.37] {
                            combo += 1;
                            if !all && !(combo + si).is_multiple_of(7) {
                                continue;
                            }
                            let mut c = if accumulate {
                                init.clone()
                            } else {
                                vec![f32::NAN; m * ldc]
                            };
                            for i in 0..m {
                                c[i * ldc + n..(i + 1) * ldc].fill(-7.25);
                            }
                            let epi = Epilogue {
                                alpha,
                                accumulate,
                                bias,
                                act,
                                residual: with_res.then_some((res.as_slice(), n)),
                            };
                            sgemm(m, n, k, Mat::rm(&a, k), pb.view(), &mut c, ldc, epi, true)
                                .unwrap();
                            let want = naive_epilogue(
                                &ar,
                                &br,
                                (m, n, k),
                                alpha,
                                &bias,
                                act,
                                accumulate.then_some(init.as_slice()),
                                with_res.then_some(res.as_slice()),
                                ldc,
                            );
                            let err = block_rel_err(&c, ldc, &want, m, n);
                            assert!(
                                err <= TOL,
                                "m={m} n={n} k={k} act={act:?} res={with_res} acc={accumulate} alpha={alpha}: rel err {err:e} (seed {seed})"
                            );
                            for i in 0..m {
                                assert!(
                                    c[i * ldc + n..(i + 1) * ldc].iter().all(|&v| v == -7.25),
                                    "padding written (m={m} n={n} k={k})"
                                );
                            }
                            checked += 1;
                        }
                    }
                }
            }
        }
    }
    println!("{name}: {checked} cases within {TOL:e}");
    if T::PER != 1 {
        return;
    }
    // A transposed (weight) operand and the unpacking that `CpuTensor::data` relies on.
    let (n, k) = (45, 77);
    let w = rnd(n * k, seed ^ 9);
    let pw = PackedB::pack_weight(&w, n, k).unwrap();
    assert_eq!(pw.unpack_weight(), w);
    // Bad bounds are an error, not a crash.
    let mut c = vec![0f32; 10];
    assert!(sgemm(
        4,
        n,
        k,
        Mat::rm(&w, k),
        pw.view(),
        &mut c,
        n,
        Epilogue::default(),
        false
    )
    .is_err());
}

/// `linear` on the AVX-512 GEMM (weights packed at load by `upload_param`, or per call) and on
/// the portable path (`gemm` crate + f64 activation): both against f64, same tolerance class;
/// a packed weight is never unpacked by `linear`, and reading it back gives the plain values.
#[test]
fn linear_fast_and_portable_paths_against_f64() {
    let cpu = Cpu::new();
    let seed = fresh_seed("linear_fast_and_portable_paths_against_f64");
    for (si, &(m, k, n)) in [
        (1usize, 1usize, 1usize),
        (37, 144, 432),
        (65, 33, 127),
        (130, 576, 144),
    ]
    .iter()
    .enumerate()
    {
        let s = seed.wrapping_add(si as u64);
        let (xv, wv, bv, rv) = (
            rnd(m * k, s),
            rnd(n * k, s ^ 1),
            rnd(n, s ^ 2),
            rnd(m * n, s ^ 3),
        );
        let x = t(&[m, k], xv.clone());
        let wp = cpu
            .upload_param(&[n, k], &wv, crate::backend::ParamRole::LinearWeight)
            .unwrap();
        let w = t(&[n, k], wv.clone());
        let b = t(&[n], bv.clone());
        let r = t(&[m, n], rv.clone());
        let wt: Vec<f32> = (0..k * n).map(|i| wv[(i % n) * k + i / n]).collect();
        for act in [Act::None, Act::Relu, Act::Gelu, Act::Sigmoid] {
            for res in [None, Some(&r)] {
                let mut want = vec![0f64; m * n];
                for i in 0..m {
                    for j in 0..n {
                        let mut acc = bv[j] as f64;
                        for p in 0..k {
                            acc += xv[i * k + p] as f64 * wt[p * n + j] as f64;
                        }
                        acc = match act {
                            Act::None => acc,
                            Act::Relu => acc.max(0.0),
                            Act::Gelu => {
                                0.5 * acc * libm::erfc(-acc * std::f64::consts::FRAC_1_SQRT_2)
                            }
                            Act::Sigmoid => 1.0 / (1.0 + (-acc).exp()),
                        };
                        want[i * n + j] = acc + res.map_or(0.0, |_| rv[i * n + j] as f64);
                    }
                }
                for (label, weight, fast) in [
                    ("packed", &wp, true),
                    ("plain", &w, true),
                    ("portable", &w, false),
                ] {
                    let y =
                        crate::cpu::dense::linear(&x, weight, Some(&b), act, res, fast).unwrap();
                    let err = rel_err(y.data(), &want, Norm::L2);
                    assert!(
                        err <= 1e-5,
                        "{label} m={m} k={k} n={n} {act:?}: rel err {err:e} (seed {seed})"
                    );
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::sgemm::available() {
            assert!(!wp.has_plain(), "linear unpacked a packed weight");
        }
        assert_eq!(wp.data(), wv.as_slice());
        assert_eq!(cpu.download(&wp).unwrap(), wv);
    }
}
