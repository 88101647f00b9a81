//! `--precision bf16`: rounding, the bf16 storage of weights, and the bf16 linear and
//! convolution against an f64 evaluation on bf16-rounded operands (`cpu::bf16`, the bf16 GEMM).

use super::*;
use crate::cpu::bf16::{pack, round, Bf16Weight};
#[cfg(target_arch = "x86_64")]
use crate::cpu::sgemm;

/// Round-to-nearest-even against an f64 reference over the interesting bit patterns
/// (ties, near-ties, subnormals, the overflow edge, NaN, inf).
#[test]
fn rounding_is_nearest_even() {
    let mut seed = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(1);
    println!("rounding_is_nearest_even: seed {seed}");
    let mut next_u32 = || {
        // splitmix64
        seed = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = seed;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 32) as u32
    };
    let mut cases: Vec<u32> = vec![
        0,
        0x8000_0000,
        0x0000_8000,
        0x0001_8000,
        0x3f80_8000,
        0x3f81_8000,
        0x3f80_8001,
        0x3f80_7fff,
        0x7f7f_ffff,
        0x7f7f_8000,
        0x7f7f_7fff,
        0xff7f_ffff,
        0x0000_0001,
        0x007f_ffff,
        0x7f80_0000,
        0xff80_0000,
    ];
    cases.extend((0..100_000).map(|_| next_u32()));
    for &u in &cases {
        let x = f32::from_bits(u);
        let got = round(x);
        if x.is_nan() {
            assert!(got.is_nan(), "{u:#x}");
            continue;
        }
        // The two bf16 neighbours of x and the nearer (even on a tie).
        let lo = f32::from_bits(u & 0xffff_0000);
        let hi_bits = (u & 0xffff_0000).wrapping_add(0x1_0000);
        let hi = f32::from_bits(hi_bits);
        // Past the largest finite value the upper neighbour is infinity, at 2^128 for
        // the purpose of rounding (IEEE 754 overflow).
        let hi64 = if hi.is_infinite() {
            hi.signum() as f64 * 2f64.powi(128)
        } else {
            hi as f64
        };
        let (dl, dh) = ((x as f64 - lo as f64).abs(), (hi64 - x as f64).abs());
        let want = if u & 0xffff == 0 {
            x
        } else if dl < dh || (dl == dh && (u >> 16) & 1 == 0) {
            lo
        } else {
            hi
        };
        assert_eq!(
            got.to_bits(),
            want.to_bits(),
            "{u:#010x}: {got:e} vs {want:e}"
        );
    }
    // In place (16 lanes at a time with AVX-512, and a masked tail): the same bits as one
    // at a time, NaN payloads included, at every length and offset around the lane width.
    let xs: Vec<f32> = cases.iter().map(|&u| f32::from_bits(u)).collect();
    let want: Vec<u32> = xs.iter().map(|&x| round(x).to_bits()).collect();
    for (start, len) in [
        (0, xs.len()),
        (1, 15),
        (3, 16),
        (5, 17),
        (0, 1),
        (7, 0),
        (2, 33),
    ] {
        let mut v = xs[start..start + len].to_vec();
        crate::cpu::bf16::round_in_place(&mut v);
        for (i, x) in v.iter().enumerate() {
            let u = cases[start + i];
            assert_eq!(
                x.to_bits(),
                want[start + i],
                "in place, {u:#010x} at {i} of {len}"
            );
        }
    }
}

#[test]
fn unrepresentable_weights_are_refused() {
    assert!(pack(&[3], &[1.0, -2.5, f32::INFINITY]).is_ok());
    let e = pack(&[2, 2], &[1.0, 0.5, f32::MAX, 0.0])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bf16") && e.contains("element 2") && e.contains("[2, 2]"),
        "{e}"
    );
}

/// max|got − want| / max|want| (NaN never passes: [`crate::numerics`]).
fn rel<W: Copy + Into<f64>>(got: &[f32], want: &[W]) -> f64 {
    crate::numerics::max_rel_err(got, want)
}

/// How many `d`-wide rows of `a` differ from `b`'s by more than `tol` of `b`'s largest value
/// (NaN counts as differing).
fn differing_rows(a: &[f32], b: &[f64], d: usize, tol: f64) -> usize {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f64, |m, v| m.max(v.abs()));
    a.chunks(d)
        .zip(b.chunks(d))
        .filter(|(x, y)| {
            !x.iter()
                .zip(y.iter())
                .all(|(p, q)| (*p as f64 - q).abs() <= tol * scale)
        })
        .count()
}

/// A stream of values in [-1, 1) from a fresh seed (printed under `name`).
fn values(name: &str) -> impl FnMut(usize) -> Vec<f32> {
    let mut s = fresh_seed(name);
    move |n| {
        s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
        rnd(n, s)
    }
}

fn bf16_cpu() -> Cpu {
    Cpu::new()
        .with_precision(crate::gpu::Precision::Bf16)
        .unwrap()
}

/// Stale pooled buffers full of NaN: an op that leaves an output element unwritten fails.
pub(super) fn poison_pool(len: usize) {
    for _ in 0..3 {
        crate::cpu::pool_put(vec![f32::NAN; len.max(crate::cpu::POOL_MIN)]);
    }
}

/// bf16 `linear` (every epilogue) against an f64 evaluation on the bf16-rounded operands,
/// at odd sizes and the model's shapes, on the portable path and (where the CPU has it)
/// the AVX-512 one: the bf16 GEMM with AVX512_BF16, else the f32 GEMM on widened operands;
/// the weights stay bf16 (never widened into the tensor).
#[test]
fn linear_matches_f64_on_rounded_operands() {
    let mut values = values("bf16 linear");
    let cpu = bf16_cpu();
    // (m, n, k): odd sizes, Hiera-L stage-1 MLP (fc1, fc2 in one block of rows and in
    // several), a stage-4 projection, one row.
    let shapes = [
        (37, 29, 53),
        (1, 5, 3),
        (3001, 576, 144),
        (2100, 144, 576),
        (65, 1152, 1152),
    ];
    for &(m, n, k) in &shapes {
        for (act, with_res) in [
            (Act::None, false),
            (Act::None, true),
            (Act::Gelu, true),
            (Act::Relu, false),
        ] {
            let x = values(m * k);
            let w: Vec<f32> = values(n * k).iter().map(|v| v * 0.2).collect();
            let b = values(n);
            let r = values(m * n);
            let xt = cpu.upload(&[m, k], &x).unwrap();
            let wt = cpu
                .upload_param(&[n, k], &w, ParamRole::LinearWeight)
                .unwrap();
            match wt.bf16_weight() {
                // Where the CPU runs the bf16 GEMM, only its packed pairs are stored.
                #[cfg(target_arch = "x86_64")]
                Some(Bf16Weight::Packed(_)) => assert!(sgemm::available_bf16()),
                Some(_) => assert!(!cfg!(target_arch = "x86_64") || !sgemm::available_bf16()),
                None => panic!("the weight is not stored in bf16"),
            }
            let bt = cpu.upload(&[n], &b).unwrap();
            let rt = cpu.upload(&[m, n], &r).unwrap();
            let mut want = vec![0f64; m * n];
            for i in 0..m {
                for j in 0..n {
                    let mut acc = b[j] as f64;
                    for p in 0..k {
                        acc += round(x[i * k + p]) as f64 * round(w[j * k + p]) as f64;
                    }
                    let v = crate::cpu::activation(act, acc as f32) as f64;
                    want[i * n + j] = v + if with_res { r[i * n + j] as f64 } else { 0.0 };
                }
            }
            for fast in [false, true] {
                poison_pool(m * n);
                let y = crate::cpu::dense::linear(
                    &xt,
                    &wt,
                    Some(&bt),
                    act,
                    with_res.then_some(&rt),
                    fast,
                )
                .unwrap();
                let e = rel(y.data(), &want);
                // f32 sums of exact products against f64: a few ulp of the largest value.
                assert!(
                    e <= 2e-5,
                    "({m},{n},{k}) {act:?} res {with_res} fast {fast}: {e:e}"
                );
            }
            assert!(!wt.has_plain(), "linear widened the stored weight for good");
        }
    }
}

/// bf16 `conv2d` (the patch embedding's 7×7 stride 4, a 3×3, the neck's 1×1) against an
/// f64 evaluation on rounded operands, on both paths.
#[test]
fn conv2d_matches_f64_on_rounded_operands() {
    let mut values = values("bf16 conv2d");
    let cpu = bf16_cpu();
    for &(bn, ci, co, h, wd, kk, stride, pad) in &[
        (
            1usize, 3usize, 24usize, 67usize, 61usize, 7usize, 4usize, 3usize,
        ),
        (2, 5, 7, 9, 11, 3, 1, 1),
        (1, 48, 32, 33, 35, 1, 1, 0),
    ] {
        let x = values(bn * ci * h * wd);
        let w = values(co * ci * kk * kk);
        let b = values(co);
        let xt = cpu.upload(&[bn, ci, h, wd], &x).unwrap();
        let wt = cpu
            .upload_param(&[co, ci, kk, kk], &w, ParamRole::ConvWeight)
            .unwrap();
        assert!(wt.bf16_weight().is_some());
        let bt = cpu.upload(&[co], &b).unwrap();
        let oh = (h + 2 * pad - kk) / stride + 1;
        let ow = (wd + 2 * pad - kk) / stride + 1;
        let r = |v: &[f32]| v.iter().map(|&v| round(v)).collect::<Vec<f32>>();
        let want = super::conv::naive_conv(
            &r(&x),
            &r(&w),
            &b,
            (bn, ci, h, wd),
            (co, kk, kk),
            stride,
            pad,
        );
        // The backend's dispatch (the bf16 GEMM with AVX512_BF16), and the f32 convolution
        // on rounded operands that CPUs without it run.
        for portable in [false, true] {
            poison_pool(want.len());
            let y = if portable {
                let wb = wt.bf16_weight().unwrap();
                crate::cpu::bf16::conv2d(&xt, &ConvSpec::new(&wt, Some(&bt), stride, pad), wb)
                    .unwrap()
            } else {
                cpu.conv2d(&xt, &ConvSpec::new(&wt, Some(&bt), stride, pad), None)
                    .unwrap()
            };
            assert_eq!(y.shape, vec![bn, co, oh, ow]);
            let e = rel(y.data(), &want);
            assert!(
                e <= 2e-5,
                "conv ({ci}->{co}, {kk}x{kk}/{stride}) portable {portable}: {e:e}"
            );
        }
    }
}

/// The full-precision upload keeps f32 under bf16; other roles and shapes are never bf16;
/// an f32 backend never stores bf16.
#[test]
fn only_linear_and_conv_weights_are_stored_in_bf16() {
    let bf = bf16_cpu();
    let f32b = Cpu::new();
    let w = vec![0.1f32; 12];
    let t = bf
        .upload_param(&[3, 4], &w, ParamRole::LinearWeight)
        .unwrap();
    assert!(t.bf16_weight().is_some());
    assert_eq!(t.data()[0], round(0.1));
    for (be, shape, role) in [
        (&bf, &[3usize, 4][..], ParamRole::Other),
        (&bf, &[1, 3, 4][..], ParamRole::LinearWeight),
        (&bf, &[3, 4][..], ParamRole::ConvTransposeWeight),
        (&f32b, &[3, 4][..], ParamRole::LinearWeight),
    ] {
        let t = be.upload_param(shape, &w, role).unwrap();
        assert!(t.bf16_weight().is_none(), "{shape:?} {role:?}");
        assert_eq!(t.data()[0], 0.1);
    }
    let t = bf
        .upload_param_full(&[3, 4], &w, ParamRole::LinearWeight)
        .unwrap();
    assert!(t.bf16_weight().is_none());
    assert!(Cpu::new()
        .with_precision(crate::gpu::Precision::F16)
        .is_err());
}

/// A reduced attention (the trunk's, [`AttnSpec::reduced`]) in bf16 precision against an f64
/// evaluation on bf16-rounded Q, K, V and numerators (the softmax's sum and normalisation
/// unrounded), at odd sizes and Hiera-L's shapes (a stage-1 window, a stage-3 window, global
/// attention at 1024 keys, the online-softmax key blocks past 1024); a non-reduced one in bf16
/// precision is the f32 attention, bit for bit, and the reduced one differs from it.
#[test]
fn reduced_attention_matches_f64_on_rounded_operands() {
    let mut values = values("bf16 attention");
    let cpu = bf16_cpu();
    let f32_cpu = Cpu::new();
    // (groups, nq, nk, heads, d)
    for &(g, nq, nk, heads, d) in &[
        (3, 7, 11, 2, 5),
        (4, 64, 64, 2, 72),
        (2, 196, 196, 1, 144),
        (1, 33, 1024, 2, 64),
        (1, 20, 1500, 1, 36),
    ] {
        let w = heads * d;
        let q = CpuTensor::new(vec![g, nq, w], values(g * nq * w));
        // Scores of a few units: a softmax that is neither flat nor one-hot.
        let k = CpuTensor::new(
            vec![g, nk, w],
            values(g * nk * w).iter().map(|v| v * 3.0).collect(),
        );
        let v = CpuTensor::new(vec![g, nk, w], values(g * nk * w));
        let sc = 1.0 / (d as f32).sqrt();
        let spec = |reduced| AttnSpec {
            heads,
            head_dim: d,
            scale: AttnScale::Dot(sc),
            rope: None,
            mask: None,
            reduced,
        };
        let run = |be: &Cpu, reduced| {
            poison_pool(g * nq * w);
            be.attention(
                Qkv::new(
                    Cols::new(&q, 0, w),
                    Cols::new(&k, 0, w),
                    Cols::new(&v, 0, w),
                ),
                &spec(reduced),
            )
            .unwrap()
        };
        let on = |path| {
            poison_pool(g * nq * w);
            let (qc, kc, vc) = (
                Cols::new(&q, 0, w),
                Cols::new(&k, 0, w),
                Cols::new(&v, 0, w),
            );
            crate::cpu::attention::attend(&qc, &kc, &vc, &spec(true), g, nq, nk, None, true, path)
                .unwrap()
        };
        let got = run(&cpu, true);
        let (qd, kd, vd) = (q.data(), k.data(), v.data());
        let mut want = vec![0f64; g * nq * w];
        for gi in 0..g {
            for h in 0..heads {
                for i in 0..nq {
                    let qi = &qd[(gi * nq + i) * w + h * d..][..d];
                    let s: Vec<f64> = (0..nk)
                        .map(|j| {
                            let kj = &kd[(gi * nk + j) * w + h * d..][..d];
                            let dot: f64 = (0..d)
                                .map(|c| round(qi[c]) as f64 * round(kj[c]) as f64)
                                .sum();
                            dot * sc as f64
                        })
                        .collect();
                    let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - mx).exp()).collect();
                    let l: f64 = e.iter().sum();
                    for c in 0..d {
                        let o: f64 = (0..nk)
                            .map(|j| {
                                round(e[j] as f32) as f64
                                    * round(vd[(gi * nk + j) * w + h * d + c]) as f64
                            })
                            .sum();
                        want[(gi * nq + i) * w + h * d + c] = o / l;
                    }
                }
            }
        }
        let plain = run(&f32_cpu, false);
        // A numerator within a few f32 ulp of a bf16 rounding boundary may round the other way
        // than in another evaluation: f64, another summation order, or past 1024 keys the
        // blocked online softmax, which rounds each numerator against its key block's running
        // maximum and rescales it later (round(a)·f ≠ round(a·f)). Each such flip moves one
        // term by one bf16 ulp, at most 2⁻⁷ of it, so however many flip a row moves by at most
        // 2⁻⁷·max|v|. Away from the key blocks flips are rare, about one per 30 thousand terms
        // (at most 7 rows at these sizes over 400 seeds; 12 or an eighth of the rows allowed);
        // a path missing a rounding, of P or of V, moves every row.
        let vmax = v
            .data()
            .iter()
            .fold(0f64, |m, x| m.max((round(*x) as f64).abs()));
        let flip_bound = vmax / 128.0 + 1e-6;
        let rows = g * nq * heads;
        let differing = |a: &[f32], b: &[f64]| differing_rows(a, b, d, 1e-5);
        let got64: Vec<f64> = got.data().iter().map(|x| *x as f64).collect();
        let f32_rows = differing(plain.data(), &want);
        println!(
            "g {g} nq {nq} nk {nk} heads {heads} d {d}: the f32 attention differs from the \
             reference in {f32_rows} of {rows} rows"
        );
        assert!(
            f32_rows * 10 >= rows * 9,
            "({g},{nq},{nk},{heads},{d}): the reference is not rounded ({f32_rows} of {rows})"
        );
        use crate::cpu::attention::Path;
        for (name, out) in [
            ("fastest", got.data().to_vec()),
            ("F32Gemm", on(Path::F32Gemm)),
            ("Portable", on(Path::Portable)),
        ] {
            let worst = out
                .iter()
                .zip(&want)
                .fold(0f64, |m, (a, b)| m.max((*a as f64 - b).abs()));
            // Past 1024 keys the F32Gemm path is compared with the bf16 GEMM path, which
            // blocks the keys alike (and the fastest path, the bf16 GEMM there, with nothing); the portable path
            // rounds against the row's maximum, as the reference does.
            let twin = match (nk > 1024, name) {
                (false, _) | (true, "Portable") => Some(("the reference", &want)),
                (true, "F32Gemm") => Some(("the bf16 GEMM path", &got64)),
                _ => None,
            };
            let moved = twin.map(|(_, t)| differing(&out, t));
            println!(
                "  {name}: {:.2e} of max|v| off the reference (at most 2^-7 = 7.8e-3){}",
                worst / vmax,
                match (twin, moved) {
                    (Some((t, _)), Some(m)) => format!(", {m} of {rows} rows differ from {t}"),
                    _ => String::new(),
                }
            );
            assert!(
                worst <= flip_bound,
                "({g},{nq},{nk},{heads},{d}) {name}: {worst:e} off, more than one bf16 ulp of \
                 each term"
            );
            if let Some(m) = moved {
                assert!(
                    m <= (rows / 8).max(12),
                    "({g},{nq},{nk},{heads},{d}) {name}: {m} of {rows} rows differ"
                );
            }
        }
        assert_eq!(
            run(&cpu, false).data(),
            run(&f32_cpu, false).data(),
            "a non-reduced attention in bf16 precision is not the f32 one"
        );
    }
}
