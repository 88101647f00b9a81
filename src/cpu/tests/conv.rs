//! Convolutions: general, pointwise and transposed.

use super::*;

/// The convolution in f64 sums, rounded once (the reference of the conv tests).
pub(super) fn naive_conv(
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
        // Several pixel blocks of the AVX-512 path, the last one partial: the decoder's
        // 32 → 64 3×3 shape on a small grid, and a patch embedding's 7×7 / 4 on 3 channels.
        (1, 32, 23, 21, 64, 3, 1, 1),
        (2, 3, 67, 61, 48, 7, 4, 3),
    ] {
        let xv = rnd(bn * ci * h * wd, 10 + k as u64);
        let wv = rnd(co * ci * k * k, 20 + k as u64);
        let bv = rnd(co, 30);
        let y = cpu
            .conv2d(
                &t(&[bn, ci, h, wd], xv.clone()),
                &ConvSpec::new(
                    &t(&[co, ci, k, k], wv.clone()),
                    Some(&t(&[co], bv.clone())),
                    stride,
                    pad,
                ),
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
            &ConvSpec::new(&t(&[1, 1, 3, 3], vec![1.0; 9]), None, 1, 1),
            None,
        )
        .unwrap();
    close(y.data(), &[10.0; 4], 0.0);
    // A residual is added after the bias: the conv, then `binary(Add)`, bit for bit.
    let r = t(&[1, 1, 2, 2], vec![0.25, -1.0, 3.0, f32::NAN]);
    let y = cpu
        .conv2d(
            &t(&[1, 1, 2, 2], vec![1., 2., 3., 4.]),
            &ConvSpec::new(
                &t(&[1, 1, 3, 3], vec![1.0; 9]),
                Some(&t(&[1], vec![0.5])),
                1,
                1,
            ),
            Some(&r),
        )
        .unwrap();
    assert_eq!(&y.data()[..3], &[10.75, 9.5, 13.5]);
    assert!(y.data()[3].is_nan());
    is_shape_err(cpu.conv2d(
        &t(&[1, 1, 2, 2], vec![0.0; 4]),
        &ConvSpec::new(&t(&[1, 1, 3, 3], vec![1.0; 9]), None, 1, 1),
        Some(&t(&[1, 1, 2, 1], vec![0.0; 2])),
    ));
    is_shape_err(cpu.conv2d(
        &t(&[1, 2, 2, 2], vec![0.0; 8]),
        &ConvSpec::new(&t(&[1, 1, 3, 3], vec![1.0; 9]), None, 1, 1),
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
