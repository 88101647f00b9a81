//! The CPU backend's fused MLP (`Backend::mlp`) against its composition.

use super::bf16::poison_pool;
use super::*;
use crate::backend::{mlp_composed, Mlp};

/// Whether `a` and `b` hold the same values bit for bit (any NaN matches any NaN).
fn same_bits(a: &[f32], b: &[f32]) -> Option<usize> {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .position(|(x, y)| x.to_bits() != y.to_bits() && !(x.is_nan() && y.is_nan()))
}

/// `Cpu::mlp` against the composition (`layer_norm` → `linear` → `linear`) bit for bit, in f32
/// and bf16 (where the CPU runs the AVX-512 GEMM, the fused row blocks must run, not the
/// composition): rows across task boundaries and a single row; hidden widths across the
/// 256-value (f32) and 256-pair (bf16) chunks, a hidden width below one panel and widths
/// that are not a multiple of 32; output widths below and across a panel; with and without
/// the pre-norm, the biases and the residual; GELU, ReLU and none; a row holding a NaN and
/// a row of a large offset; NaN-poisoned pooled outputs; called from inside a rayon task
/// (the row blocks then run on that thread). The model's shapes: a stage-1 MLP
/// (144 → 576 → 144) on more rows than one pooled buffer, a stage-3 one, the decoder's
/// (256 → 2048 → 256 on 7 tokens).
#[test]
fn fused_mlp_is_the_composition_bit_for_bit() {
    let seed = fresh_seed("fused mlp");
    // (rows, k, hidden, out)
    let shapes = [
        (1, 16, 32, 5),
        (13, 33, 100, 17),
        (169, 72, 1030, 40),
        (337, 31, 20, 33),
        (2051, 64, 257, 33),
        (7300, 144, 576, 144),
        (61, 576, 2304, 576),
        (7, 256, 2048, 256),
        // Several chunks in both precisions, the last partial, on a pooled (poisoned) output.
        (8192, 64, 1030, 144),
    ];
    let cases = [
        (true, true, Act::Gelu, true),
        (false, true, Act::Relu, true),
        (true, false, Act::None, false),
        (false, false, Act::Gelu, false),
    ];
    for precision in [Precision::F32, Precision::Bf16] {
        let cpu = Cpu::new().with_precision(precision).unwrap();
        for (si, &(m, k, n1, n2)) in shapes.iter().enumerate() {
            for (ci, &(with_ln, with_b, act, with_res)) in cases.iter().enumerate() {
                let s = seed.wrapping_add(((si * cases.len() + ci) as u64).wrapping_mul(7919));
                let mut x = rnd(m * k, s);
                if m > 3 {
                    x[2 * k + 1] = f32::NAN;
                    x[3 * k..4 * k].iter_mut().for_each(|v| *v += 1e3);
                }
                let scaled = |n: usize, s: u64, f: f32| -> Vec<f32> {
                    rnd(n, s).iter().map(|v| v * f).collect()
                };
                let w1 = scaled(n1 * k, s ^ 1, 1.0 / (k as f32).sqrt());
                let w2 = scaled(n2 * n1, s ^ 2, 1.0 / (n1 as f32).sqrt());
                let up = |shape: &[usize], v: &[f32]| cpu.upload(shape, v).unwrap();
                let weight = |shape: &[usize], v: &[f32]| {
                    cpu.upload_param(shape, v, ParamRole::LinearWeight).unwrap()
                };
                let xt = up(&[m, k], &x);
                let (w1t, w2t) = (weight(&[n1, k], &w1), weight(&[n2, n1], &w2));
                let (b1, b2) = (up(&[n1], &rnd(n1, s ^ 3)), up(&[n2], &rnd(n2, s ^ 4)));
                let g = scaled(k, s ^ 5, 2.0);
                let (gt, bt) = (up(&[k], &g), up(&[k], &rnd(k, s ^ 6)));
                let rt = up(&[m, n2], &rnd(m * n2, s ^ 7));
                let mlp = Mlp {
                    ln: with_ln.then(|| Ln::new(&gt, &bt, 1e-6)),
                    w1: &w1t,
                    b1: with_b.then_some(&b1),
                    act,
                    w2: &w2t,
                    b2: with_b.then_some(&b2),
                };
                let res = with_res.then_some(&rt);
                let want = mlp_composed(&cpu, &xt, &mlp, res).unwrap();
                poison_pool(m * n2);
                let got = cpu.mlp(&xt, &mlp, res).unwrap();
                // Inside a rayon task the row blocks run on the calling thread.
                let inner = rayon::scope(|_| cpu.mlp(&xt, &mlp, res)).unwrap();
                assert_eq!(
                    same_bits(inner.data(), want.data()),
                    None,
                    "in a rayon task"
                );
                let what = format!(
                    "{precision:?} ({m}, {k}, {n1}, {n2}) ln {with_ln} bias {with_b} {act:?} res {with_res}"
                );
                assert_eq!(got.shape(), want.shape(), "{what}");
                if let Some(i) = same_bits(got.data(), want.data()) {
                    panic!(
                        "{what}: element {i} is {} fused, {} composed",
                        got.data()[i],
                        want.data()[i]
                    );
                }
                // The NaN row is NaN where the composition has it, and the rest is finite.
                if m > 3 {
                    assert!(
                        got.data()[2 * n2..3 * n2].iter().all(|v| v.is_nan()),
                        "{what}"
                    );
                }
                assert!(
                    got.data()[..(2 * n2).min(got.data().len())]
                        .iter()
                        .all(|v| v.is_finite()),
                    "{what}"
                );
                #[cfg(target_arch = "x86_64")]
                {
                    let fast = match precision {
                        Precision::F32 => sgemm::available(),
                        _ => sgemm::available_bf16(),
                    };
                    let ran = crate::cpu::mlp::fused::run(&xt, &mlp, res).unwrap();
                    assert_eq!(
                        ran.is_some(),
                        fast,
                        "{what}: the fused path ran: {}",
                        ran.is_some()
                    );
                }
            }
        }
    }
}

/// Bad shapes are the composition's shape errors, whichever path runs.
#[test]
fn fused_mlp_refuses_bad_shapes() {
    let cpu = Cpu::new();
    let xt = cpu.upload(&[5, 8], &rnd(40, 1)).unwrap();
    let w = |n: usize, k: usize| {
        cpu.upload_param(&[n, k], &rnd(n * k, 2), ParamRole::LinearWeight)
            .unwrap()
    };
    let (w1, w2, w1_bad) = (w(16, 8), w(8, 16), w(16, 9));
    let b16 = cpu.upload(&[16], &rnd(16, 3)).unwrap();
    let b7 = cpu.upload(&[7], &rnd(7, 3)).unwrap();
    let g7 = cpu.upload(&[7], &rnd(7, 4)).unwrap();
    let r_bad = cpu.upload(&[5, 9], &rnd(45, 5)).unwrap();
    let ok = Mlp {
        ln: None,
        w1: &w1,
        b1: Some(&b16),
        act: Act::Gelu,
        w2: &w2,
        b2: None,
    };
    assert!(cpu.mlp(&xt, &ok, None).is_ok());
    is_shape_err(cpu.mlp(&xt, &Mlp { w1: &w1_bad, ..ok }, None));
    is_shape_err(cpu.mlp(&xt, &Mlp { w2: &w1, ..ok }, None));
    is_shape_err(cpu.mlp(
        &xt,
        &Mlp {
            b2: Some(&b7),
            ..ok
        },
        None,
    ));
    is_shape_err(cpu.mlp(
        &xt,
        &Mlp {
            ln: Some(Ln::new(&g7, &g7, 1e-6)),
            ..ok
        },
        None,
    ));
    is_shape_err(cpu.mlp(&xt, &ok, Some(&r_bad)));
}
