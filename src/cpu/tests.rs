//! Unit tests of the CPU reference ops against small hand-computed values and naive loops.
#![allow(clippy::excessive_precision)]

use super::resample::{cubic_weights, taps};
use super::*;
use crate::backend::{AttnScale, Rope};
use crate::numerics::{rel_err, Norm};
use crate::Error;

fn t(shape: &[usize], data: Vec<f32>) -> CpuTensor {
    CpuTensor::from_vec(shape, data).unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len(), "length mismatch");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= tol * (1.0 + y.abs()),
            "element {i}: {x} vs {y}\n got {a:?}\nwant {b:?}"
        );
    }
}

/// Deterministic pseudo-random values in [-1, 1).
fn rnd(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn is_shape_err<T: std::fmt::Debug>(r: Result<T>) {
    match r {
        Err(Error::Shape { .. }) => {}
        other => panic!("expected a shape error, got {other:?}"),
    }
}

#[test]
fn cubic_weights_hand_values() {
    close(
        &cubic_weights(0.0).map(|v| v as f32),
        &[0.0, 1.0, 0.0, 0.0],
        1e-7,
    );
    // c2(1.5) = -0.09375, c1(0.5) = 0.59375
    close(
        &cubic_weights(0.5).map(|v| v as f32),
        &[-0.09375, 0.59375, 0.59375, -0.09375],
        1e-7,
    );
    // t = 0.25: c2(1.25) = -0.10546875, c1(0.25) = 0.87890625, c1(0.75) = 0.26171875, c2(1.75) = -0.03515625
    close(
        &cubic_weights(0.25).map(|v| v as f32),
        &[-0.10546875, 0.87890625, 0.26171875, -0.03515625],
        1e-7,
    );
}

#[test]
fn bicubic_resize_matches_pytorch() {
    // F.interpolate([[0, 1]], size=(1, 4), mode="bicubic", align_corners=False)
    //   = [-0.10546875, 0.2265625, 0.7734375, 1.10546875]
    let cpu = Cpu::new();
    let x = t(&[1, 1, 1, 2], vec![0.0, 1.0]);
    let y = cpu.resize(&x, 1, 4, Interp::Bicubic).unwrap();
    assert_eq!(y.shape(), &[1, 1, 1, 4]);
    close(
        y.data(),
        &[-0.10546875, 0.2265625, 0.7734375, 1.10546875],
        1e-6,
    );
    // taps at the left border are clamped: s = -0.25 → i = -1, taps -2..1 → 0,0,0,1
    let tp = taps(Interp::Bicubic, 2, 4, 0);
    assert_eq!(tp.idx, [0, 0, 0, 1]);
    // Downsampling 4 → 2: s = 0.5, 2.5; i = 0, 2; t = 0.5.
    let x = t(&[1, 4], vec![1.0, 2.0, 4.0, 8.0]);
    let y = cpu.resize(&x, 1, 2, Interp::Bicubic).unwrap();
    let w = [-0.09375f32, 0.59375, 0.59375, -0.09375];
    let e0 = w[0] * 1.0 + w[1] * 1.0 + w[2] * 2.0 + w[3] * 4.0;
    let e1 = w[0] * 2.0 + w[1] * 4.0 + w[2] * 8.0 + w[3] * 8.0;
    close(y.data(), &[e0, e1], 1e-6);
}

#[test]
fn bilinear_resize_both_conventions() {
    let cpu = Cpu::new();
    let x = t(&[1, 2], vec![0.0, 1.0]);
    let y = cpu
        .resize(
            &x,
            1,
            4,
            Interp::Bilinear {
                align_corners: false,
            },
        )
        .unwrap();
    close(y.data(), &[0.0, 0.25, 0.75, 1.0], 1e-7);
    let y = cpu
        .resize(
            &x,
            1,
            3,
            Interp::Bilinear {
                align_corners: true,
            },
        )
        .unwrap();
    close(y.data(), &[0.0, 0.5, 1.0], 1e-7);
    let x = t(&[1, 3], vec![0.0, 1.0, 4.0]);
    let y = cpu
        .resize(
            &x,
            1,
            2,
            Interp::Bilinear {
                align_corners: true,
            },
        )
        .unwrap();
    close(y.data(), &[0.0, 4.0], 1e-7);
    // Shrinking 3 → 2 (align_corners=false): src = 0.25, 1.75 → 0.25, 1 + 0.75·3 = 3.25.
    let y = cpu
        .resize(
            &x,
            1,
            2,
            Interp::Bilinear {
                align_corners: false,
            },
        )
        .unwrap();
    close(y.data(), &[0.25, 3.25], 1e-7);
    // 2-D: 2×2 → 3×3 with align_corners=true is the midpoint grid.
    let x = t(&[1, 1, 2, 2], vec![0.0, 2.0, 4.0, 6.0]);
    let y = cpu
        .resize(
            &x,
            3,
            3,
            Interp::Bilinear {
                align_corners: true,
            },
        )
        .unwrap();
    close(
        y.data(),
        &[0.0, 1.0, 2.0, 2.0, 3.0, 4.0, 4.0, 5.0, 6.0],
        1e-7,
    );
}

#[test]
fn nearest_resize() {
    let cpu = Cpu::new();
    let x = t(&[1, 1, 2, 2], vec![1.0, 2.0, 3.0, 4.0]);
    let y = cpu.resize(&x, 4, 4, Interp::Nearest).unwrap();
    close(
        y.data(),
        &[
            1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0, 3.0, 3.0, 4.0, 4.0,
        ],
        0.0,
    );
    let x = t(&[1, 3], vec![1.0, 2.0, 3.0]);
    let y = cpu.resize(&x, 1, 2, Interp::Nearest).unwrap();
    close(y.data(), &[1.0, 2.0], 0.0);
}

#[test]
fn window_partition_roll_and_pad() {
    let cpu = Cpu::new();
    // 4×4 grid, value = 4y + x, one channel; ws 2, shift 1: u'[y,x] = u[(y+1)%4, (x+1)%4].
    let x = t(&[1, 4, 4, 1], (0..16).map(|v| v as f32).collect());
    let w = cpu.window_partition(&x, 2, 1).unwrap();
    assert_eq!(w.shape(), &[4, 4, 1]);
    close(&w.data()[0..4], &[5.0, 6.0, 9.0, 10.0], 0.0);
    // window 1 (top-right): u'[0,2]=u[1,3]=7, u'[0,3]=u[1,0]=4, u'[1,2]=u[2,3]=11, u'[1,3]=u[2,0]=8
    close(&w.data()[4..8], &[7.0, 4.0, 11.0, 8.0], 0.0);
    // window 3 (bottom-right) wraps both axes: u[3,3]=15, u[3,0]=12, u[0,3]=3, u[0,0]=0
    close(&w.data()[12..16], &[15.0, 12.0, 3.0, 0.0], 0.0);
    let back = cpu.window_unpartition(&w, 1, 4, 4, 2, 1).unwrap();
    close(back.data(), x.data(), 0.0);

    // 3×3 grid padded to 4×4 with zeros, no shift.
    let x = t(&[1, 3, 3, 1], (1..=9).map(|v| v as f32).collect());
    let w = cpu.window_partition(&x, 2, 0).unwrap();
    assert_eq!(w.shape(), &[4, 4, 1]);
    close(
        w.data(),
        &[
            1., 2., 4., 5., 3., 0., 6., 0., 7., 8., 0., 0., 9., 0., 0., 0.,
        ],
        0.0,
    );
    let back = cpu.window_unpartition(&w, 1, 3, 3, 2, 0).unwrap();
    close(back.data(), x.data(), 0.0);

    // Round trip with channels, batch 2, padding and shift together.
    let x = t(&[2, 5, 7, 3], rnd(2 * 5 * 7 * 3, 1));
    let w = cpu.window_partition(&x, 4, 2).unwrap();
    assert_eq!(w.shape(), &[2 * 2 * 2, 16, 3]);
    let back = cpu.window_unpartition(&w, 2, 5, 7, 4, 2).unwrap();
    close(back.data(), x.data(), 0.0);
    is_shape_err(cpu.window_unpartition(&w, 2, 5, 9, 4, 2));
}

#[test]
fn maxpool_floor_channels_last() {
    let cpu = Cpu::new();
    // 3×3 single channel → 1×1: max of the top-left 2×2.
    let x = t(&[1, 3, 3, 1], vec![1., 5., 9., 3., 2., 9., 9., 9., 9.]);
    let y = cpu.maxpool2x2(&x).unwrap();
    assert_eq!(y.shape(), &[1, 1, 1, 1]);
    close(y.data(), &[5.0], 0.0);
    // Two channels are pooled independently.
    let x = t(&[1, 2, 2, 2], vec![1., -1., 2., -2., 3., -3., 4., -4.]);
    close(cpu.maxpool2x2(&x).unwrap().data(), &[4.0, -1.0], 0.0);
    is_shape_err(cpu.maxpool2x2(&t(&[1, 1, 4, 1], vec![0.0; 4])));
}

#[test]
fn layer_norms() {
    let cpu = Cpu::new();
    let x = t(&[2, 3], vec![1., 2., 3., -1., -1., -1.]);
    let g = t(&[3], vec![1., 2., 1.]);
    let b = t(&[3], vec![0., 0., 0.5]);
    let y = cpu.layer_norm(&x, &g, &b, 0.0).unwrap();
    let s = (1.5f64).sqrt() as f32; // (x-μ)/σ with σ² = 2/3
    close(&y.data()[..3], &[-s, 0.0, s + 0.5], 1e-6);
    // constant row with eps: zeros + beta
    let y = cpu.layer_norm(&x, &g, &b, 1e-5).unwrap();
    close(&y.data()[3..], &[0.0, 0.0, 0.5], 1e-6);
    // LN2d = LN over channels of NCHW.
    let x4 = t(&[1, 3, 1, 2], vec![1., -1., 2., -1., 3., -1.]);
    let y = cpu.layer_norm2d(&x4, &g, &b, 0.0, Act::None).unwrap();
    let yp = cpu.permute(&y, &[0, 2, 3, 1]).unwrap();
    close(&yp.data()[..3], &[-s, 0.0, s + 0.5], 1e-6);
    // A fused activation is the activation op on the normalised values, bit for bit.
    let y = cpu.layer_norm2d(&x4, &g, &b, 1e-5, Act::None).unwrap();
    for (act, u) in [
        (Act::Gelu, Unary::Gelu),
        (Act::Relu, Unary::Relu),
        (Act::Sigmoid, Unary::Sigmoid),
    ] {
        let fused = cpu.layer_norm2d(&x4, &g, &b, 1e-5, act).unwrap();
        assert_eq!(fused.data(), cpu.unary(&y, u).unwrap().data(), "{act:?}");
    }
    is_shape_err(cpu.layer_norm(&x, &t(&[2], vec![1., 1.]), &b, 1e-5));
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
        cpu.unary(&x, Unary::Gelu).unwrap().data(),
        &[-0.15865525, 0.0, 0.8413447, 1.9544997],
        1e-6,
    );
    close(
        cpu.unary(&x, Unary::Relu).unwrap().data(),
        &[0.0, 0.0, 1.0, 2.0],
        0.0,
    );
    close(
        cpu.unary(&x, Unary::Sigmoid).unwrap().data(),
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

fn naive_conv(
    x: &[f32],
    w: &[f32],
    b: &[f32],
    (bn, ci, h, wd): (usize, usize, usize, usize),
    (co, kh, kw): (usize, usize, usize),
    stride: usize,
    pad: usize,
) -> Vec<f32> {
    let oh = (h + 2 * pad - kh) / stride + 1;
    let ow = (wd + 2 * pad - kw) / stride + 1;
    let mut y = vec![0f32; bn * co * oh * ow];
    for s in 0..bn {
        for o in 0..co {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = b[o] as f64;
                    for c in 0..ci {
                        for ky in 0..kh {
                            for kx in 0..kw {
                                let iy = (oy * stride + ky) as isize - pad as isize;
                                let ix = (ox * stride + kx) as isize - pad as isize;
                                if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < wd {
                                    acc += x[((s * ci + c) * h + iy as usize) * wd + ix as usize]
                                        as f64
                                        * w[((o * ci + c) * kh + ky) * kw + kx] as f64;
                                }
                            }
                        }
                    }
                    y[((s * co + o) * oh + oy) * ow + ox] = acc as f32;
                }
            }
        }
    }
    y
}

#[test]
fn conv2d_general_and_pointwise() {
    let cpu = Cpu::new();
    for &(bn, ci, h, wd, co, k, stride, pad) in &[
        (2, 3, 11, 9, 5, 7, 4, 3),
        (1, 4, 6, 6, 3, 3, 1, 1),
        (2, 6, 5, 4, 7, 1, 1, 0),
        (1, 2, 5, 5, 2, 2, 2, 0),
    ] {
        let xv = rnd(bn * ci * h * wd, 10 + k as u64);
        let wv = rnd(co * ci * k * k, 20 + k as u64);
        let bv = rnd(co, 30);
        let y = cpu
            .conv2d(
                &t(&[bn, ci, h, wd], xv.clone()),
                &t(&[co, ci, k, k], wv.clone()),
                Some(&t(&[co], bv.clone())),
                stride,
                pad,
                None,
            )
            .unwrap();
        let want = naive_conv(&xv, &wv, &bv, (bn, ci, h, wd), (co, k, k), stride, pad);
        assert_eq!(
            y.shape(),
            &[
                bn,
                co,
                (h + 2 * pad - k) / stride + 1,
                (wd + 2 * pad - k) / stride + 1
            ]
        );
        close(y.data(), &want, 1e-5);
    }
    // Hand value: 1 channel 2×2 input, 3×3 all-ones kernel, pad 1 → every output is the sum of
    // the in-bounds neighbourhood = the total 10.
    let y = cpu
        .conv2d(
            &t(&[1, 1, 2, 2], vec![1., 2., 3., 4.]),
            &t(&[1, 1, 3, 3], vec![1.0; 9]),
            None,
            1,
            1,
            None,
        )
        .unwrap();
    close(y.data(), &[10.0; 4], 0.0);
    // A residual is added after the bias: the conv, then `binary(Add)`, bit for bit.
    let r = t(&[1, 1, 2, 2], vec![0.25, -1.0, 3.0, f32::NAN]);
    let y = cpu
        .conv2d(
            &t(&[1, 1, 2, 2], vec![1., 2., 3., 4.]),
            &t(&[1, 1, 3, 3], vec![1.0; 9]),
            Some(&t(&[1], vec![0.5])),
            1,
            1,
            Some(&r),
        )
        .unwrap();
    assert_eq!(&y.data()[..3], &[10.75, 9.5, 13.5]);
    assert!(y.data()[3].is_nan());
    is_shape_err(cpu.conv2d(
        &t(&[1, 1, 2, 2], vec![0.0; 4]),
        &t(&[1, 1, 3, 3], vec![1.0; 9]),
        None,
        1,
        1,
        Some(&t(&[1, 1, 2, 1], vec![0.0; 2])),
    ));
    is_shape_err(cpu.conv2d(
        &t(&[1, 2, 2, 2], vec![0.0; 8]),
        &t(&[1, 1, 3, 3], vec![1.0; 9]),
        None,
        1,
        1,
        None,
    ));
}

#[test]
fn conv_transpose_hand_values() {
    let cpu = Cpu::new();
    // 1 in-channel 1×1 input of value 2, 2 out-channels; W[0, o, i, j] = o*10 + 2i + j.
    let w: Vec<f32> = (0..2)
        .flat_map(|o| (0..4).map(move |ij| (o * 10 + ij) as f32))
        .collect();
    let y = cpu
        .conv_transpose2x2(
            &t(&[1, 1, 1, 1], vec![2.0]),
            &t(&[1, 2, 2, 2], w.clone()),
            Some(&t(&[2], vec![0.5, -0.5])),
            None,
        )
        .unwrap();
    assert_eq!(y.shape(), &[1, 2, 2, 2]);
    close(y.data(), &[0.5, 2.5, 4.5, 6.5, 19.5, 21.5, 23.5, 25.5], 0.0);
    let yr = cpu
        .conv_transpose2x2(
            &t(&[1, 1, 1, 1], vec![2.0]),
            &t(&[1, 2, 2, 2], w),
            Some(&t(&[2], vec![0.5, -0.5])),
            Some(&t(&[1, 2, 2, 2], (0..8).map(|i| i as f32).collect())),
        )
        .unwrap();
    close(
        yr.data(),
        &[0.5, 3.5, 6.5, 9.5, 23.5, 26.5, 29.5, 32.5],
        0.0,
    );
    // Random check against the definition.
    let (bn, ci, h, wd, co) = (2, 3, 2, 3, 4);
    let xv = rnd(bn * ci * h * wd, 40);
    let wv = rnd(ci * co * 4, 41);
    let y = cpu
        .conv_transpose2x2(
            &t(&[bn, ci, h, wd], xv.clone()),
            &t(&[ci, co, 2, 2], wv.clone()),
            None,
            None,
        )
        .unwrap();
    for s in 0..bn {
        for o in 0..co {
            for yy in 0..2 * h {
                for xx in 0..2 * wd {
                    let mut acc = 0f64;
                    for c in 0..ci {
                        acc += xv[((s * ci + c) * h + yy / 2) * wd + xx / 2] as f64
                            * wv[((c * co + o) * 2 + yy % 2) * 2 + xx % 2] as f64;
                    }
                    let got = y.data()[((s * co + o) * 2 * h + yy) * 2 * wd + xx];
                    assert!((got as f64 - acc).abs() < 1e-6, "{got} vs {acc}");
                }
            }
        }
    }
}

#[test]
fn attention_dot_mask_and_rope() {
    let cpu = Cpu::new();
    // One group, one head, d = 2, two tokens; q = k = v rows.
    let x = t(&[1, 2, 2], vec![1.0, 0.0, 0.0, 1.0]);
    fn c(t: &CpuTensor) -> Cols<'_, CpuTensor> {
        Cols::new(t, 0, 2)
    }
    let spec = AttnSpec {
        heads: 1,
        head_dim: 2,
        scale: AttnScale::Dot(2.0),
        rope: None,
        mask: None,
    };
    let y = cpu.attention(c(&x), c(&x), c(&x), &spec).unwrap();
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
    let y = cpu.attention(c(&x), c(&x), c(&x), &spec_m).unwrap();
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
        heads: 1,
        head_dim: 2,
        scale: AttnScale::Dot(1.0),
        rope: Some(rope.clone()),
        mask: None,
    };
    let y = cpu.attention(c(&ones), c(&ones), c(&vv), &spec_r).unwrap();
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
    let y = cpu.attention(c(&ones), c(&ones), c(&vv), &spec_r2).unwrap();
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
        heads,
        head_dim: d,
        scale: AttnScale::Cosine { logit_scale: &ls },
        rope: None,
        mask: Some(&mask),
    };
    let y = cpu
        .attention(
            Cols::new(&q, 3, w),
            Cols::new(&kvt, 0, w),
            Cols::new(&kvt, w, w),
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
        Cols::new(&q, 3, w),
        Cols::new(&kvt, 0, w),
        Cols::new(&kvt, w + 1, w),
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
        Cols::new(&q, 3, w),
        Cols::new(&kvt, 0, w),
        Cols::new(&kvt, w, w),
        &spec_bad,
    ));
}

/// A fresh seed per run (printed, so a failure can be replayed).
fn fresh_seed(name: &str) -> u64 {
    let s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(1);
    println!("{name}: seed {s}");
    s
}

#[test]
fn attention_exp_matches_f64() {
    let mut worst = 0f64;
    for i in 0..=200_000 {
        let x = -87.0 * i as f32 / 200_000.0;
        let got = super::attention::exp_nonpos_for_test(x) as f64;
        let want = (x as f64).exp();
        worst = worst.max((got - want).abs() / want);
    }
    assert!(worst < 4e-7, "worst relative error {worst:e}");
    assert!(super::attention::exp_nonpos_for_test(f32::NAN).is_nan());
    assert!(super::attention::exp_nonpos_for_test(-1e30) < 1e-37);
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
            heads,
            head_dim: d,
            scale: AttnScale::Dot(scale),
            rope: None,
            mask: if masked { Some(&mask) } else { None },
        };
        let y = cpu
            .attention(
                Cols::new(&q, 0, w),
                Cols::new(&kvt, 0, w),
                Cols::new(&kvt, w, w),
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
        heads: 1,
        head_dim: 8,
        scale: AttnScale::Dot(0.3),
        rope: None,
        mask: None,
    };
    let y = cpu
        .attention(
            Cols::new(&q, 0, 8),
            Cols::new(&kvt, 0, 8),
            Cols::new(&kvt, 8, 8),
            &spec,
        )
        .unwrap();
    assert!(y.data()[8..16].iter().all(|v| v.is_nan()));
    assert!(y.data()[..8]
        .iter()
        .chain(&y.data()[16..])
        .all(|v| v.is_finite()));
}

#[test]
fn select_masks_both_branches() {
    let cpu = Cpu::new();
    let hw = 4;
    // sample 0: token 0 = [1, 1, 1, -1] → #>0.05 = 3, #>-0.05 = 3 → stable (1.0).
    // sample 1: token 0 = [1, 0, 0, -1] → 1 / 3 → unstable; iou[1..] = [0.2, 0.7, 0.7] → token 2.
    let mut m = vec![0f32; 2 * 4 * hw];
    m[0..4].copy_from_slice(&[1., 1., 1., -1.]);
    m[16..20].copy_from_slice(&[1., 0., 0., -1.]);
    for tok in 1..4 {
        for p in 0..hw {
            m[tok * hw + p] = (10 * tok + p) as f32;
            m[16 + tok * hw + p] = (100 * tok + p) as f32;
        }
    }
    let masks = t(&[2, 4, hw], m);
    let iou = t(&[2, 4], vec![0.1, 0.9, 0.9, 0.9, 0.0, 0.2, 0.7, 0.7]);
    let s = cpu
        .select_masks(&masks, &iou, 0.05, 0.98, MaskSelect::Official)
        .unwrap();
    close(s.stability.data(), &[1.0, 1.0 / 3.0], 1e-7);
    close(s.index.data(), &[0.0, 2.0], 0.0);
    close(&s.selected.data()[..4], &[1., 1., 1., -1.], 0.0);
    close(&s.selected.data()[4..], &[200., 201., 202., 203.], 0.0);
    let s = cpu
        .select_masks(&masks, &iou, 0.05, 0.98, MaskSelect::Token0)
        .unwrap();
    close(s.index.data(), &[0.0, 0.0], 0.0);
    close(&s.selected.data()[4..], &[1., 0., 0., -1.], 0.0);
    // Empty union → stability 1.
    let z = t(&[1, 4, 1], vec![-1.0, 5.0, 6.0, 7.0]);
    let s = cpu
        .select_masks(
            &z,
            &t(&[1, 4], vec![0.0; 4]),
            0.05,
            0.98,
            MaskSelect::Official,
        )
        .unwrap();
    close(s.stability.data(), &[1.0], 0.0);
    is_shape_err(cpu.select_masks(
        &masks,
        &t(&[2, 3], vec![0.0; 6]),
        0.05,
        0.98,
        MaskSelect::Official,
    ));
}

#[test]
fn upsample_mask_chain() {
    let cpu = Cpu::new();
    let x = t(&[1, 2, 2], vec![0.0, 1.0, 2.0, 3.0]);
    // 2×2 → 4×4 bilinear, crop 3×2, → 3×2 (identity), logits.
    let y = cpu
        .upsample_mask(&x, 4, 3, 2, 3, 2, MaskPost::None)
        .unwrap();
    let full = cpu.resize(
        &t(&[1, 1, 2, 2], vec![0.0, 1.0, 2.0, 3.0]),
        4,
        4,
        Interp::Bilinear {
            align_corners: false,
        },
    );
    let f = full.unwrap();
    let want: Vec<f32> = (0..3)
        .flat_map(|r| f.data()[r * 4..r * 4 + 2].to_vec())
        .collect();
    close(y.data(), &want, 1e-7);
    let y = cpu
        .upsample_mask(&x, 2, 2, 2, 2, 2, MaskPost::Threshold(0.8))
        .unwrap();
    // sigmoid([0,1,2,3]) = [0.5, 0.73, 0.88, 0.95] > 0.8 → [0, 0, 1, 1]
    close(y.data(), &[0.0, 0.0, 1.0, 1.0], 0.0);
    let y = cpu
        .upsample_mask(&x, 2, 2, 2, 2, 2, MaskPost::Sigmoid)
        .unwrap();
    close(y.data(), &[0.5, 0.7310586, 0.8807971, 0.95257413], 1e-6);
    is_shape_err(cpu.upsample_mask(&x, 4, 5, 2, 3, 2, MaskPost::None));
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

/// `act(alpha·a·b + bias + init) + res` in f64 (the AVX-512 GEMM's contract).
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
fn naive_epilogue(
    a: &[f32],
    b: &[f32],
    (m, n, k): (usize, usize, usize),
    alpha: f32,
    bias: &super::sgemm::Bias<'_>,
    act: Act,
    init: Option<&[f32]>,
    res: Option<&[f32]>,
    ldc: usize,
) -> Vec<f64> {
    use super::sgemm::Bias;
    let mut out = vec![0f64; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0f64;
            for p in 0..k {
                s += a[i * k + p] as f64 * b[p * n + j] as f64;
            }
            s *= alpha as f64;
            s += match bias {
                Bias::None => 0.0,
                Bias::Col(v) => v[j] as f64,
                Bias::Row(v) => v[i] as f64,
            };
            if let Some(c) = init {
                s += c[i * ldc + j] as f64;
            }
            s = match act {
                Act::None => s,
                Act::Relu => s.max(0.0),
                Act::Gelu => 0.5 * s * libm::erfc(-s * std::f64::consts::FRAC_1_SQRT_2),
                Act::Sigmoid => 1.0 / (1.0 + (-s).exp()),
            };
            if let Some(r) = res {
                s += r[i * n + j] as f64;
            }
            out[i * n + j] = s;
        }
    }
    out
}

/// [`crate::numerics::rel_err`] (L2) over an `m × n` block of `got` with row stride `ldc`.
#[cfg(target_arch = "x86_64")]
fn block_rel_err(got: &[f32], ldc: usize, want: &[f64], m: usize, n: usize) -> f64 {
    let block: Vec<f32> = (0..m)
        .flat_map(|i| got[i * ldc..i * ldc + n].iter().copied())
        .collect();
    rel_err(&block, want, Norm::L2)
}

/// The AVX-512 GEMM against an f64 triple loop: odd sizes (edges in every direction, `k` across
/// several KC passes), the model's (K, N) pairs, every epilogue combination, a row stride wider
/// than the row (the padding must stay untouched), output poisoned with NaN first.
#[cfg(target_arch = "x86_64")]
#[test]
fn sgemm_avx512_against_f64_all_epilogues() {
    use super::sgemm::{available, PackedB};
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

/// The same cases on the bf16 GEMM (`vdpbf16ps`, [`super::sgemm::Bf16x2`] operands) against
/// the f64 product of the bf16-rounded operands (a product of two bf16 values is exact, so the
/// only error is the f32 summation: the same bound), plus a transposed (strided) A and the
/// weight packing's round trip.
#[cfg(target_arch = "x86_64")]
#[test]
fn sgemm_bf16_against_f64_on_rounded_operands() {
    use super::gemm::Mat;
    use super::sgemm::{available_bf16, sgemm, Bf16x2, Epilogue, PackedB};
    if !available_bf16() {
        println!("sgemm_bf16_against_f64_on_rounded_operands: no AVX512_BF16 on this CPU, skipped");
        return;
    }
    let name = "sgemm_bf16_against_f64_on_rounded_operands";
    sgemm_against_f64(name, PackedB::<Bf16x2>::pack_rounded, super::bf16::round);
    let seed = fresh_seed(name);
    for (m, n, k) in [(29, 45, 77), (14, 32, 1025), (3, 7, 2)] {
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
        let r = super::bf16::round;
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
        // The weight packing round trip (odd k: the last pair's upper half is padding).
        let w: Vec<u16> = rnd(n * k, seed ^ 13)
            .iter()
            .map(|&v| super::bf16::bits(v))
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
fn sgemm_against_f64<T: super::sgemm::Elem>(
    name: &str,
    pack: fn(
        super::gemm::Mat<'_, f32>,
        usize,
        usize,
    ) -> crate::error::Result<super::sgemm::PackedB<T>>,
    round: fn(f32) -> f32,
) {
    use super::gemm::Mat;
    use super::sgemm::{sgemm, Bias, Epilogue, PackedB};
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
                        super::dense::linear_with(&x, weight, Some(&b), act, res, fast).unwrap();
                    let err = rel_err(y.data(), &want, Norm::L2);
                    assert!(
                        err <= 1e-5,
                        "{label} m={m} k={k} n={n} {act:?}: rel err {err:e} (seed {seed})"
                    );
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if super::sgemm::available() {
            assert!(!wp.has_plain(), "linear unpacked a packed weight");
        }
        assert_eq!(wp.data(), wv.as_slice());
        assert_eq!(cpu.download(&wp).unwrap(), wv);
    }
}

/// The AVX-512 f32 GELU against `0.5·x·erfc(−x/√2)` in f64 over a dense sweep of [−10, 10]
/// plus edge values; error in f32 ulps of the correctly rounded result.
#[cfg(target_arch = "x86_64")]
#[test]
fn gelu_f32_avx512_dense_sweep() {
    if !super::vmath::avx512() {
        println!("gelu_f32_avx512_dense_sweep: no AVX-512F, skipped");
        return;
    }
    const MAX_ULP: u32 = 8;
    let want = |x: f32| {
        let xd = x as f64;
        (0.5 * xd * libm::erfc(-xd * std::f64::consts::FRAC_1_SQRT_2)) as f32
    };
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
    let n = 4_000_000usize;
    let mut xs: Vec<f32> = (0..=n)
        .map(|i| (-10.0 + 20.0 * i as f64 / n as f64) as f32)
        .collect();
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
    unsafe { super::vmath::gelu_slice(&mut got) };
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
    unsafe { super::vmath::gelu_slice(&mut nan) };
    assert!(nan[0].is_nan() && nan[1].is_nan(), "{nan:?}");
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
                &t(&[c], gv.clone()),
                &t(&[c], bv.clone()),
                1e-6,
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

/// The CPU `window_attention` addresses window tokens through row maps (no partition or
/// reassembly copies); it must equal its definition spelled out as explicit ops: max-pool q
/// (q-pool), `partition_padded` of q, k and v (padded tokens = the pad row, or zeros), the
/// plain attention, `unpartition`. Covered: padded windows, a cyclic shift with a mask,
/// cosine scale with RoPE, q-pool onto a coarser grid, q and k/v in one packed tensor or
/// apart, batch 2. Fresh seed per run (printed); the error is max|a − b| / max|b|, NaN fails.
#[test]
fn window_attention_row_maps_match_the_explicit_composition() {
    use crate::backend::{WinGrid, WindowAttn};
    let cpu = Cpu::new();
    let seed = fresh_seed("window_attention_row_maps_match_the_explicit_composition");
    struct Case {
        b: usize,
        q: WinGrid,
        kv: WinGrid,
        shift: usize,
        q_pool: bool,
        packed: bool,
        pad: bool,
        cosine: bool,
        rope: bool,
        mask: bool,
    }
    let g = |h, w, ws| WinGrid { h, w, ws };
    let cases = [
        // Hiera-like: packed qkv, 10×7 grid in 4×4 windows (padded), pad row.
        Case {
            b: 2,
            q: g(10, 7, 4),
            kv: g(10, 7, 4),
            shift: 0,
            q_pool: false,
            packed: true,
            pad: true,
            cosine: false,
            rope: false,
            mask: false,
        },
        // Swin-like: shifted 8×8 grid, mask per window, cosine + RoPE, zero padding impossible.
        Case {
            b: 1,
            q: g(8, 8, 4),
            kv: g(8, 8, 4),
            shift: 2,
            q_pool: false,
            packed: true,
            pad: false,
            cosine: true,
            rope: true,
            mask: true,
        },
        // Shift with padded windows and zeros as padding, q and k/v apart.
        Case {
            b: 2,
            q: g(9, 6, 4),
            kv: g(9, 6, 4),
            shift: 3,
            q_pool: false,
            packed: false,
            pad: false,
            cosine: false,
            rope: true,
            mask: false,
        },
        // q-pool: q from a 12×12 grid pooled to 6×6 in 3×3 windows, k/v on 12×12 in 6×6.
        Case {
            b: 1,
            q: g(6, 6, 3),
            kv: g(12, 12, 6),
            shift: 0,
            q_pool: true,
            packed: false,
            pad: false,
            cosine: false,
            rope: false,
            mask: false,
        },
        // q-pool with padded windows and a pad row.
        Case {
            b: 2,
            q: g(5, 5, 2),
            kv: g(10, 10, 4),
            shift: 0,
            q_pool: true,
            packed: false,
            pad: true,
            cosine: false,
            rope: false,
            mask: false,
        },
    ];
    for (ci, c) in cases.iter().enumerate() {
        let s = seed.wrapping_add(ci as u64 * 1009);
        let (heads, d) = (2, 6);
        let w = heads * d;
        let qsrc = if c.q_pool {
            g(2 * c.q.h, 2 * c.q.w, c.q.ws)
        } else {
            c.q
        };
        let (nq_rows, nkv_rows) = (c.b * qsrc.h * qsrc.w, c.b * c.kv.h * c.kv.w);
        // Packed: one (B, h, w, 3w + 2) tensor holds q at 1.., k at 1 + w.., v at 1 + 2w..
        let packed = t(
            &[c.b, c.kv.h, c.kv.w, 3 * w + 2],
            rnd(nkv_rows * (3 * w + 2), s),
        );
        // Apart: q in the first w of 2w columns (as wide as the k/v tensor, for the pad row).
        let qt = t(&[c.b, qsrc.h, qsrc.w, 2 * w], rnd(nq_rows * 2 * w, s ^ 1));
        let kvt = t(&[c.b, c.kv.h, c.kv.w, 2 * w], rnd(nkv_rows * 2 * w, s ^ 2));
        let (qc, kc, vc) = if c.packed {
            (
                Cols::new(&packed, 1, w),
                Cols::new(&packed, 1 + w, w),
                Cols::new(&packed, 1 + 2 * w, w),
            )
        } else {
            (
                Cols::new(&qt, 0, w),
                Cols::new(&kvt, 0, w),
                Cols::new(&kvt, w, w),
            )
        };
        let row_w = qc.t.shape()[3];
        assert!(
            !c.pad || kc.t.shape()[3] == row_w,
            "case {ci}: a pad row needs equal widths"
        );
        let pad = t(&[row_w], rnd(row_w, s ^ 3));
        let ls = t(&[heads], vec![(10f32).ln(), 2.0]);
        let (nwin, nq) = (
            c.q.h.div_ceil(c.q.ws) * c.q.w.div_ceil(c.q.ws),
            c.q.ws * c.q.ws,
        );
        let nk = c.kv.ws * c.kv.ws;
        let mask = t(
            &[nwin, nq, nk],
            rnd(nwin * nq * nk, s ^ 4).iter().map(|v| v * 4.0).collect(),
        );
        let spec = AttnSpec {
            heads,
            head_dim: d,
            scale: if c.cosine {
                AttnScale::Cosine { logit_scale: &ls }
            } else {
                AttnScale::Dot(0.4)
            },
            rope: c.rope.then(|| Rope {
                inv_freq: crate::rope::inv_freq(100.0, d).into(),
                offset_even: 0.0,
                offset_odd: 0.5,
            }),
            mask: c.mask.then_some(&mask),
        };
        let win = WindowAttn {
            batch: c.b,
            q: c.q,
            kv: c.kv,
            shift: c.shift,
            q_pool: c.q_pool,
            pad: c.pad.then_some(&pad),
        };
        let got = cpu
            .window_attention(
                Cols::new(qc.t, qc.start, qc.len),
                Cols::new(kc.t, kc.start, kc.len),
                Cols::new(vc.t, vc.start, vc.len),
                &spec,
                &win,
            )
            .unwrap();
        // The definition, op by op.
        let pr = c.pad.then(|| pad.data());
        let grid = |x: &CpuTensor, gr: WinGrid| {
            let ch = x.shape()[x.shape().len() - 1];
            t(&[c.b, gr.h, gr.w, ch], x.data().to_vec())
        };
        let qg = if c.q_pool {
            super::resample::maxpool2x2(&grid(qc.t, qsrc)).unwrap()
        } else {
            grid(qc.t, c.q)
        };
        let qp = window::partition_padded(&qg, c.q.ws, c.shift, pr).unwrap();
        let kp = window::partition_padded(&grid(kc.t, c.kv), c.kv.ws, c.shift, pr).unwrap();
        let vp = window::partition_padded(&grid(vc.t, c.kv), c.kv.ws, c.shift, pr).unwrap();
        let o = attention::attention(
            Cols::new(&qp, qc.start, w),
            Cols::new(&kp, kc.start, w),
            Cols::new(&vp, vc.start, w),
            &spec,
        )
        .unwrap();
        let want = window::unpartition(&o, c.b, c.q.h, c.q.w, c.q.ws, c.shift).unwrap();
        assert_eq!(got.shape(), want.shape(), "case {ci}");
        let (a, r) = (got.data(), want.data());
        let mx = r.iter().fold(0f32, |m, v| m.max(v.abs()));
        let err = rel_err(a, r, Norm::Max);
        println!("case {ci}: max rel err {err:e}");
        assert!(
            mx > 0.0 && err <= 1e-6,
            "case {ci}: rel err {err:e} (seed {seed})"
        );
    }
}
