//! Norms, activations, elementwise ops, softmax, data movement and tensor construction.

use super::*;

#[test]
fn layer_norms() {
    let cpu = Cpu::new();
    let x = t(&[2, 3], vec![1., 2., 3., -1., -1., -1.]);
    let g = t(&[3], vec![1., 2., 1.]);
    let b = t(&[3], vec![0., 0., 0.5]);
    let y = cpu.layer_norm(&x, &Ln::new(&g, &b, 0.0)).unwrap();
    let s = (1.5f64).sqrt() as f32; // (x-μ)/σ with σ² = 2/3
    close(&y.data()[..3], &[-s, 0.0, s + 0.5], 1e-6);
    // constant row with eps: zeros + beta
    let y = cpu.layer_norm(&x, &Ln::new(&g, &b, 1e-5)).unwrap();
    close(&y.data()[3..], &[0.0, 0.0, 0.5], 1e-6);
    // LN2d = LN over channels of NCHW.
    let x4 = t(&[1, 3, 1, 2], vec![1., -1., 2., -1., 3., -1.]);
    let y = cpu
        .layer_norm2d(&x4, &Ln::new(&g, &b, 0.0), Act::None)
        .unwrap();
    let yp = cpu.permute(&y, &[0, 2, 3, 1]).unwrap();
    close(&yp.data()[..3], &[-s, 0.0, s + 0.5], 1e-6);
    // A fused activation is the activation op on the normalised values, bit for bit.
    let y = cpu
        .layer_norm2d(&x4, &Ln::new(&g, &b, 1e-5), Act::None)
        .unwrap();
    for act in [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid] {
        let fused = cpu.layer_norm2d(&x4, &Ln::new(&g, &b, 1e-5), act).unwrap();
        assert_eq!(fused.data(), cpu.unary(&y, act).unwrap().data(), "{act:?}");
    }
    let g2 = t(&[2], vec![1., 1.]);
    is_shape_err(cpu.layer_norm(&x, &Ln::new(&g2, &b, 1e-5)));
}

#[test]
fn gelu_matches_double_precision_erf() {
    // Dense sweep over [-12, 12]: relative error vs 0.5·x·erfc(-x/√2) in f64 (libm), which stays
    // accurate in the negative tail.
    let mut worst = 0f64;
    let n = 2_000_000;
    for i in 0..=n {
        let x = (-12.0 + 24.0 * i as f64 / n as f64) as f32;
        let xd = x as f64;
        let want = 0.5 * xd * libm::erfc(-xd * std::f64::consts::FRAC_1_SQRT_2);
        if want.abs() < 1e-35 {
            continue;
        }
        let got = gelu(x) as f64;
        worst = worst.max(((got - want) / want).abs());
    }
    assert!(worst < 3e-7, "worst relative GELU error {worst:e}");
    assert_eq!(gelu(0.0), 0.0);
    assert_eq!(gelu(f32::INFINITY), f32::INFINITY);
    assert_eq!(gelu(-100.0), 0.0);
}

#[test]
fn elementwise_and_softmax() {
    let cpu = Cpu::new();
    let x = t(&[4], vec![-1.0, 0.0, 1.0, 2.0]);
    close(
        cpu.unary(&x, Act::Gelu).unwrap().data(),
        &[-0.15865525, 0.0, 0.8413447, 1.9544997],
        1e-6,
    );
    close(
        cpu.unary(&x, Act::Relu).unwrap().data(),
        &[0.0, 0.0, 1.0, 2.0],
        0.0,
    );
    close(
        cpu.unary(&x, Act::Sigmoid).unwrap().data(),
        &[0.26894142, 0.5, 0.7310586, 0.8807971],
        1e-6,
    );
    let b = t(&[2], vec![10.0, 20.0]);
    close(
        cpu.binary(&x, &b, BinOp::Add).unwrap().data(),
        &[9.0, 20.0, 11.0, 22.0],
        0.0,
    );
    close(
        cpu.binary(&x, &b, BinOp::Sub).unwrap().data(),
        &[-11.0, -20.0, -9.0, -18.0],
        0.0,
    );
    close(
        cpu.binary(&x, &b, BinOp::Mul).unwrap().data(),
        &[-10.0, 0.0, 10.0, 40.0],
        0.0,
    );
    is_shape_err(cpu.binary(&x, &t(&[3], vec![0.0; 3]), BinOp::Add));
    close(
        cpu.affine(&x, 2.0, 1.0).unwrap().data(),
        &[-1.0, 1.0, 3.0, 5.0],
        0.0,
    );
    let s = cpu
        .softmax(&t(&[2, 2], vec![0.0, (3f32).ln(), 1000.0, 1000.0]))
        .unwrap();
    close(s.data(), &[0.25, 0.75, 0.5, 0.5], 1e-6);
}

#[test]
fn data_movement() {
    let cpu = Cpu::new();
    let x = t(&[2, 3], vec![0., 1., 2., 3., 4., 5.]);
    let p = cpu.permute(&x, &[1, 0]).unwrap();
    assert_eq!(p.shape(), &[3, 2]);
    close(p.data(), &[0., 3., 1., 4., 2., 5.], 0.0);
    let x3 = t(&[2, 2, 3], (0..12).map(|v| v as f32).collect());
    let p = cpu.permute(&x3, &[2, 0, 1]).unwrap();
    close(
        p.data(),
        &[0., 3., 6., 9., 1., 4., 7., 10., 2., 5., 8., 11.],
        0.0,
    );
    is_shape_err(cpu.permute(&x3, &[0, 0, 1]));
    let n = cpu.narrow(&x3, 2, 1, 2).unwrap();
    close(n.data(), &[1., 2., 4., 5., 7., 8., 10., 11.], 0.0);
    is_shape_err(cpu.narrow(&x3, 2, 2, 2));
    let c = cpu.concat(&[&x, &x], 1).unwrap();
    assert_eq!(c.shape(), &[2, 6]);
    close(
        c.data(),
        &[0., 1., 2., 0., 1., 2., 3., 4., 5., 3., 4., 5.],
        0.0,
    );
    is_shape_err(cpu.concat(&[&x, &x3], 0));
    let r = cpu.reshape(&x, &[3, 2]).unwrap();
    assert_eq!(r.shape(), &[3, 2]);
    is_shape_err(cpu.reshape(&x, &[4, 2]));
    // Width interleaving of two views as the fuser does it.
    let a = t(&[1, 1, 2, 1], vec![1., 2.]);
    let b = t(&[1, 1, 2, 1], vec![10., 20.]);
    let a5 = cpu.reshape(&a, &[1, 1, 2, 1, 1]).unwrap();
    let b5 = cpu.reshape(&b, &[1, 1, 2, 1, 1]).unwrap();
    let il = cpu.concat(&[&a5, &b5], 3).unwrap();
    close(il.data(), &[1., 10., 2., 20.], 0.0);
}

#[test]
fn upload_and_from_vec_validate() {
    let cpu = Cpu::new();
    is_shape_err(cpu.upload(&[2, 2], &[0.0; 3]));
    is_shape_err(CpuTensor::from_vec(&[3], vec![0.0; 2]));
    let x = cpu.upload(&[2], &[1.0, 2.0]).unwrap();
    assert_eq!(cpu.download(&x).unwrap(), vec![1.0, 2.0]);
    assert_eq!(x.clone().into_vec(), vec![1.0, 2.0]);
}

/// `0.5·x·erfc(−x/√2)` in f64: the GELU reference of the AVX-512 sweeps.
#[cfg(target_arch = "x86_64")]
fn gelu_f64(x: f32) -> f64 {
    let xd = x as f64;
    0.5 * xd * libm::erfc(-xd * std::f64::consts::FRAC_1_SQRT_2)
}

/// `n + 1` evenly spaced points from `lo` to `hi`.
#[cfg(target_arch = "x86_64")]
fn sweep(lo: f64, hi: f64, n: usize) -> Vec<f32> {
    (0..=n)
        .map(|i| (lo + (hi - lo) * i as f64 / n as f64) as f32)
        .collect()
}

/// Whether the AVX-512 sweep `name` runs on this CPU (it says so when it does not).
#[cfg(target_arch = "x86_64")]
fn avx512_sweep(name: &str) -> bool {
    let ok = crate::cpu::vmath::avx512();
    if !ok {
        println!("{name}: no AVX-512F, skipped");
    }
    ok
}

/// The AVX-512 f32 GELU against [`gelu_f64`] over a dense sweep of [−10, 10] plus edge
/// values; error in f32 ulps of the correctly rounded result.
#[cfg(target_arch = "x86_64")]
#[test]
fn gelu_f32_avx512_dense_sweep() {
    if !avx512_sweep("gelu_f32_avx512_dense_sweep") {
        return;
    }
    const MAX_ULP: u32 = 8;
    let want = |x: f32| gelu_f64(x) as f32;
    let ulps = |a: f32, b: f32| -> u32 {
        if a.is_nan() || b.is_nan() {
            return if a.is_nan() && b.is_nan() {
                0
            } else {
                u32::MAX
            };
        }
        let key = |v: f32| {
            let i = v.to_bits() as i32;
            if i < 0 {
                i32::MIN - i
            } else {
                i
            }
        };
        (key(a) as i64 - key(b) as i64)
            .unsigned_abs()
            .min(u32::MAX as u64) as u32
    };
    let mut xs = sweep(-10.0, 10.0, 4_000_000);
    xs.extend([
        0.0,
        -0.0,
        f32::MIN_POSITIVE,
        -f32::MIN_POSITIVE,
        1e-30,
        -1e-30,
        1e-7,
        -1e-7,
        -12.0,
        -13.0,
        -13.5,
        -14.0,
        -20.0,
        -30.0,
        15.0,
        20.0,
        1e30,
        f32::MAX,
        f32::INFINITY,
    ]);
    let mut got = xs.clone();
    // SAFETY: AVX-512F checked above.
    unsafe { crate::cpu::vmath::gelu_slice(&mut got) };
    let (mut worst, mut at) = (0u32, 0f32);
    for (&x, &g) in xs.iter().zip(&got) {
        let w = want(x);
        // Below ~1e-38 the reference itself is subnormal: compare absolutely there.
        let u = if w.abs() < f32::MIN_POSITIVE {
            if (g - w).abs() <= 2e-45 * 8.0 {
                0
            } else {
                ulps(g, w)
            }
        } else {
            ulps(g, w)
        };
        if u > worst {
            (worst, at) = (u, x);
        }
    }
    println!("gelu f32 AVX-512: max error {worst} ulp (at x = {at})");
    assert!(worst <= MAX_ULP, "GELU max error {worst} ulp at x = {at}");
    let mut nan = [f32::NAN, f32::NEG_INFINITY];
    unsafe { crate::cpu::vmath::gelu_slice(&mut nan) };
    assert!(nan[0].is_nan() && nan[1].is_nan(), "{nan:?}");
}

/// The bf16 epilogue's GELU ([`crate::cpu::vmath::gelu_fast_ps`]) against [`gelu_f64`] over a
/// dense sweep of [−12, 12] and edge values: absolute error ≤ 3e-7·max(|x|, 1), its documented
/// bound (the product after it rounds the value to bf16, a relative error of up to 2⁻⁸), and the
/// specials as the exact GELU gives them.
#[cfg(target_arch = "x86_64")]
#[test]
fn gelu_fast_avx512_dense_sweep() {
    use std::arch::x86_64::*;
    if !avx512_sweep("gelu_fast_avx512_dense_sweep") {
        return;
    }
    let fast = |xs: &[f32]| -> Vec<f32> {
        let mut out = vec![f32::NAN; xs.len()];
        for (src, dst) in xs.chunks(16).zip(out.chunks_mut(16)) {
            let m: __mmask16 = ((1u32 << src.len()) - 1) as __mmask16;
            // SAFETY: AVX-512F checked above; masked lanes are neither read nor written.
            unsafe {
                let v = crate::cpu::vmath::gelu_fast_ps(_mm512_maskz_loadu_ps(m, src.as_ptr()));
                _mm512_mask_storeu_ps(dst.as_mut_ptr(), m, v);
            }
        }
        out
    };
    let mut xs = sweep(-12.0, 12.0, 2_000_000);
    xs.extend([
        0.0,
        -0.0,
        1e-30,
        -1e-30,
        f32::MIN_POSITIVE,
        40.0,
        -40.0,
        1e30,
        -1e30,
    ]);
    let got = fast(&xs);
    let (mut worst, mut at) = (0f64, 0f32);
    for (&x, &g) in xs.iter().zip(&got) {
        // NaN never passes.
        let e = match (g as f64 - gelu_f64(x)).abs() / (x as f64).abs().max(1.0) {
            e if e.is_nan() => f64::INFINITY,
            e => e,
        };
        if e > worst {
            (worst, at) = (e, x);
        }
    }
    println!("gelu fast AVX-512: max |error| / max(|x|, 1) = {worst:e} (at x = {at})");
    assert!(worst <= 3e-7, "fast GELU error {worst:e} at x = {at}");
    let sp = fast(&[f32::INFINITY, f32::NEG_INFINITY, f32::NAN, -f32::NAN]);
    assert_eq!(sp[0], f32::INFINITY, "{sp:?}");
    assert!(sp[1].is_nan() && sp[2].is_nan() && sp[3].is_nan(), "{sp:?}");
}

/// The AVX-512 LayerNorm against the f64 formula (odd and model widths, offset rows).
#[test]
fn layer_norm_vectorised_against_f64() {
    let cpu = Cpu::new();
    let seed = fresh_seed("layer_norm_vectorised_against_f64");
    for (si, &c) in [1usize, 7, 37, 144, 1152].iter().enumerate() {
        let rows = 9;
        let s = seed.wrapping_add(si as u64);
        let xv: Vec<f32> = rnd(rows * c, s).iter().map(|v| v * 3.0 + 40.0).collect();
        let (gv, bv) = (rnd(c, s ^ 1), rnd(c, s ^ 2));
        let mut y = vec![f32::NAN; rows * c];
        y.copy_from_slice(
            cpu.layer_norm(
                &t(&[rows, c], xv.clone()),
                &Ln {
                    g: &t(&[c], gv.clone()),
                    b: &t(&[c], bv.clone()),
                    eps: 1e-6,
                },
            )
            .unwrap()
            .data(),
        );
        let mut want = Vec::with_capacity(rows * c);
        for r in 0..rows {
            let row = &xv[r * c..(r + 1) * c];
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / c as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / c as f64;
            let inv = 1.0 / (var + 1e-6).sqrt();
            for i in 0..c {
                want.push((row[i] as f64 - mean) * inv * gv[i] as f64 + bv[i] as f64);
            }
        }
        let err = rel_err(&y, &want, Norm::L2);
        assert!(err <= 2e-6, "c={c}: rel err {err:e} (seed {seed})");
    }
}
