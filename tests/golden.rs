//! Golden parity of the CPU backend against the official PyTorch outputs and every stored
//! intermediate (`tests/data/golden`, see `tests/data/README.md`): the checks of
//! `support/parity.rs` (ceiling 1e-4 per tensor), plus what only this backend has (its view
//! scheduling, bf16).

mod support;

use samatcher::numerics::max_rel_err as rel_err;
use support::{golden_file, parity};

use samatcher::cpu::{Cpu, CpuTensor};
use samatcher::model::{SamMatcher, SingleAttn, WeightFile};

/// `batch_views`: run trunk and neck on both views as one batch (the GPU's schedule) instead
/// of view by view (the CPU backend's default); the same parity either way.
fn parity(file_name: &str, expect: SingleAttn, batch_views: bool) {
    let file = WeightFile::open(golden_file(file_name)).expect("open golden file");
    let cpu = Cpu::new().with_view_batching(batch_views);
    eprintln!("{file_name}: views batched through trunk and neck: {batch_views}");
    let model = SamMatcher::load(&cpu, &file, None).expect("load model from the golden file");
    for st in model.single_attention() {
        assert!(
            st.iter().all(|&a| a == expect),
            "{file_name}: single-block variant {st:?}, expected {expect:?}"
        );
    }
    let (img0, img1) = parity::inputs(&cpu, &file);
    let out = parity::against_file(&cpu, &model, &file, (&img0, &img1), file_name);
    // A forward without the hook gives bit-identical outputs (the dead work is record-only).
    let plain = model
        .forward(&cpu, &img0, &img1)
        .expect("forward without hook");
    assert_eq!(
        plain.masks.data(),
        out.masks.data(),
        "outputs depend on the intermediate hook"
    );
    assert_eq!(plain.boxes0.data(), out.boxes0.data());
    assert_eq!(plain.boxes1.data(), out.boxes1.data());
    // Through per-image embeddings: the same kernels in the same order when views are not
    // batched (bit-identical), within 1e-6 when they are.
    let tol = if batch_views { 1e-6 } else { 0.0 };
    parity::embeddings_match(&cpu, &model, (&img0, &img1), &plain, tol, file_name);
}

#[test]
fn golden_tiny_flash() {
    parity("tiny_flash_seed7", SingleAttn::Dot, false);
}

#[test]
fn golden_tiny_cosine() {
    parity("tiny_cosine_seed7", SingleAttn::Cosine, false);
}

#[test]
fn golden_tiny_flash_views_batched() {
    parity("tiny_flash_seed7", SingleAttn::Dot, true);
}

#[test]
fn golden_tiny_cosine_views_batched() {
    parity("tiny_cosine_seed7", SingleAttn::Cosine, true);
}

/// `--precision bf16` on the tiny golden models: the bf16 forward against the official fp32
/// outputs (masks and boxes; max|diff| / max|ref|), anchored on the official model's own
/// `torch.autocast("cpu", dtype=torch.bfloat16)` forward on the same weights and inputs
/// against the same outputs (`scripts/bench_pytorch.py --golden`, PyTorch 2.16; its fp32
/// forward reproduces the files to 1.2e-6 (cosine) and 3.6e-4 (flash)). Measured, ours / PyTorch:
/// cosine masks 2.06e-2 / 2.10e-2, boxes 1.9e-3 / 3.9e-3 and 1.4e-3 / 1.1e-3; flash masks
/// 1.30e-2 / 1.81e-2, boxes 1.5e-3 / 3.7e-3 and 8.3e-4 / 3.0e-3.
///
/// The bounds are 1.25× PyTorch's error: on the masks per file, and on the boxes as the sum of
/// both views' errors (each view also within 2× PyTorch's, a guard against one view going
/// wrong). One view's box is 4 numbers from one random model: any change of the f32 summation
/// order (a kernel's blocking) flips some bf16 roundings of activations
/// downstream and redraws that sample (cosine boxes1 has read 1.2e-3 and 1.4e-3 against
/// PyTorch's 1.1e-3 with the same bf16 operands), so a per-view bound tests the draw, not the
/// arithmetic. The full config is compared in `scripts/bench_pytorch.sh`. Also: the bf16
/// forward really differs from the f32 one.
#[test]
fn golden_tiny_bf16_within_the_official_bf16_error() {
    const MARGIN: f64 = 1.25;
    const VIEW_MARGIN: f64 = 2.0;
    // PyTorch's bf16-autocast errors: masks, boxes0, boxes1.
    for (file_name, torch_bf16) in [
        ("tiny_cosine_seed7", [2.099e-2, 3.872e-3, 1.083e-3]),
        ("tiny_flash_seed7", [1.809e-2, 3.651e-3, 3.019e-3]),
    ] {
        let file = WeightFile::open(golden_file(file_name)).expect("open golden file");
        let cpu = Cpu::new()
            .with_precision(samatcher::gpu::Precision::Bf16)
            .unwrap();
        let model = SamMatcher::load(&cpu, &file, None).expect("load bf16 model");
        let input = |n: &str| {
            let t = file.get(n).unwrap().unwrap();
            CpuTensor::from_vec(&t.shape, t.data).unwrap()
        };
        let (img0, img1) = (input("input.img0"), input("input.img1"));
        let out = model.forward(&cpu, &img0, &img1).expect("bf16 forward");
        let f32cpu = Cpu::new();
        let exact = SamMatcher::load(&f32cpu, &file, None)
            .unwrap()
            .forward(&f32cpu, &img0, &img1)
            .unwrap();
        assert_ne!(
            out.masks.data(),
            exact.masks.data(),
            "{file_name}: the bf16 forward equals the f32 one"
        );
        let err = |name: &str, ours: &CpuTensor| {
            let refv = file.get(name).unwrap().unwrap();
            let e = rel_err(ours.data(), &refv.data);
            eprintln!("{file_name} bf16: {name} {e:.3e}");
            e
        };
        let masks = err("output.masks", &out.masks);
        let views = [
            err("output.boxes0", &out.boxes0),
            err("output.boxes1", &out.boxes1),
        ];
        // Each view on its own: a loose guard against one view's box going wrong (2×).
        for (v, e) in views.iter().enumerate() {
            let tol = VIEW_MARGIN * torch_bf16[1 + v];
            assert!(
                e.is_finite() && *e <= tol,
                "{file_name} bf16: boxes{v} {e:e} > {tol:e} ({VIEW_MARGIN}× PyTorch's)"
            );
        }
        let boxes = views[0] + views[1];
        for (what, e, torch) in [
            ("masks", masks, torch_bf16[0]),
            ("boxes (both views)", boxes, torch_bf16[1] + torch_bf16[2]),
        ] {
            let tol = MARGIN * torch;
            eprintln!(
                "{file_name} bf16: {what} {e:.3e} (PyTorch bf16 {torch:.3e}, bound {tol:.3e})"
            );
            assert!(
                e.is_finite() && e <= tol,
                "{file_name} bf16: {what} {e:e} > {tol:e}"
            );
        }
    }
}
