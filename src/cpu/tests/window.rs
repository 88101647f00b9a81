//! Window ops: partition / roll / pad, and `window_attention` against its explicit composition.

use super::*;
use crate::cpu::{attention, window};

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
    let back = cpu
        .window_unpartition(&w, Windows::new(1, (4, 4, 2), 1))
        .unwrap();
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
    let back = cpu
        .window_unpartition(&w, Windows::new(1, (3, 3, 2), 0))
        .unwrap();
    close(back.data(), x.data(), 0.0);

    // Round trip with channels, batch 2, padding and shift together.
    let x = t(&[2, 5, 7, 3], rnd(2 * 5 * 7 * 3, 1));
    let w = cpu.window_partition(&x, 4, 2).unwrap();
    assert_eq!(w.shape(), &[2 * 2 * 2, 16, 3]);
    let back = cpu
        .window_unpartition(&w, Windows::new(2, (5, 7, 4), 2))
        .unwrap();
    close(back.data(), x.data(), 0.0);
    is_shape_err(cpu.window_unpartition(&w, Windows::new(2, (5, 9, 4), 2)));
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
        // q-pool with padded windows and a pad row, from a packed qkv tensor (Hiera's q-pool
        // blocks: q is pooled from the columns it starts at).
        Case {
            b: 2,
            q: g(5, 5, 2),
            kv: g(10, 10, 4),
            shift: 0,
            q_pool: true,
            packed: true,
            pad: true,
            cosine: false,
            rope: false,
            mask: false,
        },
    ];
    // Each case twice: f32, and reduced (the trunk's bf16 attention products) in bf16
    // precision, where both sides round the same values.
    let bf16_cpu = Cpu::new()
        .with_precision(crate::gpu::Precision::Bf16)
        .unwrap();
    for (ci, (c, reduced)) in cases
        .iter()
        .flat_map(|c| [(c, false), (c, true)])
        .enumerate()
    {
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
            reduced,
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
        let be = if reduced { &bf16_cpu } else { &cpu };
        let qkv = || {
            Qkv::new(
                Cols::new(qc.t, qc.start, qc.len),
                Cols::new(kc.t, kc.start, kc.len),
                Cols::new(vc.t, vc.start, vc.len),
            )
        };
        let got = be.window_attention(qkv(), &spec, &win).unwrap();
        // The row maps on the other attention paths (the fastest one is a register path at
        // these window sizes on AVX-512): f32 within 1e-5 of the largest value; reduced within
        // one bf16 ulp of every term, a numerator rounding the other way in a few rows at most.
        let vmax =
            vc.t.data()
                .chunks(vc.t.shape()[3])
                .flat_map(|r| &r[vc.start..vc.start + w])
                .fold(0f32, |m, x| m.max(x.abs()));
        for path in [attention::Path::F32Gemm, attention::Path::Portable] {
            let other = window::window_attention_on(qkv(), &spec, &win, reduced, path).unwrap();
            let (mut worst, mut differ) = (0f32, 0usize);
            for (x, y) in got.data().chunks(d).zip(other.data().chunks(d)) {
                let dr = x.iter().zip(y).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
                assert!(!dr.is_nan(), "case {ci} {path:?}: NaN");
                worst = worst.max(dr);
                differ += (dr > 1e-5 * vmax) as usize;
            }
            let rows = got.data().len() / d;
            println!("case {ci} (reduced {reduced}) {path:?}: max |diff| {worst:e}, {differ} of {rows} rows");
            if reduced {
                assert!(
                    worst <= vmax / 128.0 + 1e-6 && differ <= (rows / 8).max(12),
                    "case {ci} {path:?}: |diff| {worst:e}, {differ} of {rows} rows (seed {seed})"
                );
            } else {
                assert!(
                    worst <= 1e-5 * vmax,
                    "case {ci} {path:?}: |diff| {worst:e} (seed {seed})"
                );
            }
        }
        // The definition, op by op.
        let pr = c.pad.then(|| pad.data());
        let grid = |x: &CpuTensor, gr: WinGrid| {
            let ch = x.shape()[x.shape().len() - 1];
            t(&[c.b, gr.h, gr.w, ch], x.data().to_vec())
        };
        let qg = if c.q_pool {
            crate::cpu::resample::maxpool2x2(&grid(qc.t, qsrc)).unwrap()
        } else {
            grid(qc.t, c.q)
        };
        let qp = window::partition_padded(&qg, c.q.ws, c.shift, pr).unwrap();
        let kp = window::partition_padded(&grid(kc.t, c.kv), c.kv.ws, c.shift, pr).unwrap();
        let vp = window::partition_padded(&grid(vc.t, c.kv), c.kv.ws, c.shift, pr).unwrap();
        let o = attention::attention(
            Qkv::new(
                Cols::new(&qp, qc.start, w),
                Cols::new(&kp, kc.start, w),
                Cols::new(&vp, vc.start, w),
            ),
            &spec,
            reduced,
        )
        .unwrap();
        let win = Windows {
            batch: c.b,
            grid: c.q,
            shift: c.shift,
        };
        let want = window::unpartition(&o, win).unwrap();
        assert_eq!(got.shape(), want.shape(), "case {ci}");
        let (a, r) = (got.data(), want.data());
        let mx = r.iter().fold(0f32, |m, v| m.max(v.abs()));
        let err = rel_err(a, r, Norm::Max);
        println!("case {ci} (reduced {reduced}): max rel err {err:e}");
        assert!(
            mx > 0.0 && err <= 1e-6,
            "case {ci} (reduced {reduced}): rel err {err:e} (seed {seed})"
        );
    }
}
