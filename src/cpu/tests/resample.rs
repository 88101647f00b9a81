//! Resampling: cubic weights, bicubic / bilinear / nearest resize, 2×2 max-pool.

use super::*;
use crate::cpu::resample::{cubic_weights, taps};

const BILINEAR: Interp = Interp::Bilinear {
    align_corners: false,
};
const BILINEAR_AC: Interp = Interp::Bilinear {
    align_corners: true,
};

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
    let y = cpu.resize(&x, 1, 4, BILINEAR).unwrap();
    close(y.data(), &[0.0, 0.25, 0.75, 1.0], 1e-7);
    let y = cpu.resize(&x, 1, 3, BILINEAR_AC).unwrap();
    close(y.data(), &[0.0, 0.5, 1.0], 1e-7);
    let x = t(&[1, 3], vec![0.0, 1.0, 4.0]);
    let y = cpu.resize(&x, 1, 2, BILINEAR_AC).unwrap();
    close(y.data(), &[0.0, 4.0], 1e-7);
    // Shrinking 3 → 2 (align_corners=false): src = 0.25, 1.75 → 0.25, 1 + 0.75·3 = 3.25.
    let y = cpu.resize(&x, 1, 2, BILINEAR).unwrap();
    close(y.data(), &[0.25, 3.25], 1e-7);
    // 2-D: 2×2 → 3×3 with align_corners=true is the midpoint grid.
    let x = t(&[1, 1, 2, 2], vec![0.0, 2.0, 4.0, 6.0]);
    let y = cpu.resize(&x, 3, 3, BILINEAR_AC).unwrap();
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

/// The pool of a channel range (the queries of a packed qkv tensor) equals the whole pool's
/// columns of that range, on odd sizes, with NaN (it propagates) and -inf among the values; a
/// range past the channels is a shape error.
#[test]
fn maxpool_of_a_channel_range() {
    let seed = fresh_seed("maxpool_of_a_channel_range");
    for &(b, h, w, c, start, len) in &[
        (1usize, 5usize, 7usize, 9usize, 2usize, 5usize),
        (2, 4, 4, 3, 0, 3),
        (1, 6, 3, 17, 16, 1),
        (2, 8, 6, 36, 12, 12),
    ] {
        let mut v = rnd(b * h * w * c, seed ^ (c as u64));
        v[c + start] = f32::NAN;
        v[2 * w * c + start + len - 1] = f32::NEG_INFINITY;
        let x = t(&[b, h, w, c], v);
        let whole = crate::cpu::resample::maxpool2x2(&x).unwrap();
        let part = crate::cpu::resample::maxpool2x2_cols(&x, start, len).unwrap();
        let (oh, ow) = (h / 2, w / 2);
        assert_eq!(part.shape(), &[b, oh, ow, len]);
        let want: Vec<f32> = whole
            .data()
            .chunks(c)
            .flat_map(|r| r[start..start + len].to_vec())
            .collect();
        assert!(part.data()[0].is_nan(), "NaN propagates");
        assert!(
            part.data()
                .iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "({b},{h},{w},{c}) {start}+{len}"
        );
    }
    let x = t(&[1, 2, 2, 4], vec![0.0; 16]);
    is_shape_err(crate::cpu::resample::maxpool2x2_cols(&x, 2, 3));
}
