//! Golden parity of the CPU backend against the official PyTorch outputs and every stored
//! intermediate (`tests/data/golden`, see `tests/data/README.md`).
//!
//! Error metric per tensor: max|ours − ref| / max|ref|; the ceiling is 1e-4 (aim 1e-5).

mod support;

use std::collections::BTreeMap;

use samatcher::numerics::max_rel_err as rel_err;
use support::golden_file;

use samatcher::backend::{Backend, MaskPost, MaskUpsample, TensorLike};
use samatcher::cpu::{Cpu, CpuTensor};
use samatcher::model::{Features, SamMatcher, SingleAttn, WeightFile};

const TOL: f64 = 1e-4;

/// `batch_views`: run trunk and neck on both views as one batch (the GPU's schedule) instead
/// of view by view (the CPU backend's default); the same parity either way.
fn parity(file_name: &str, expect: SingleAttn, batch_views: bool) {
    let file = WeightFile::open(golden_file(file_name)).expect("open golden file");
    let cpu = Cpu::new().with_view_batching(batch_views);
    eprintln!("{file_name}: views batched through trunk and neck: {batch_views}");
    let t0 = std::time::Instant::now();
    let model = SamMatcher::load(&cpu, &file, None).expect("load model from the golden file");
    let load_s = t0.elapsed().as_secs_f64();
    for st in model.single_attention() {
        assert!(
            st.iter().all(|&a| a == expect),
            "{file_name}: single-block variant {st:?}, expected {expect:?}"
        );
    }
    let input = |n: &str| {
        let t = file
            .get(n)
            .unwrap()
            .unwrap_or_else(|| panic!("{n} missing"));
        CpuTensor::from_vec(&t.shape, t.data).unwrap()
    };
    let (img0, img1) = (input("input.img0"), input("input.img1"));
    let mut got: BTreeMap<String, CpuTensor> = BTreeMap::new();
    let t1 = std::time::Instant::now();
    let out = {
        let mut hook = |n: &str, t: &CpuTensor| {
            assert!(
                got.insert(n.to_string(), t.clone()).is_none(),
                "intermediate {n} recorded twice"
            );
        };
        model
            .forward_with(&cpu, &img0, &img1, Some(&mut hook))
            .expect("forward")
    };
    let fwd_s = t1.elapsed().as_secs_f64();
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
    // Through per-image embeddings (each view's trunk + neck alone, then the pair step on the
    // stacked features): bit-identical to the forward, which runs the same kernels in the same
    // order when views are not batched (and within 1e-6 when they are).
    let via = {
        let (e0, e1) = (
            model.embed(&cpu, &img0, None).expect("embed img0"),
            model.embed(&cpu, &img1, None).expect("embed img1"),
        );
        let cat = |a: &CpuTensor, b: &CpuTensor| cpu.concat(&[a, b], 0).unwrap();
        let both = Features {
            feat_s0: cat(&e0.feat_s0, &e1.feat_s0),
            feat_s1: cat(&e0.feat_s1, &e1.feat_s1),
            level2: cat(&e0.level2, &e1.level2),
        };
        model.pair(&cpu, &both, None).expect("pair step")
    };
    for (a, b, what) in [
        (&via.masks, &plain.masks, "masks"),
        (&via.boxes0, &plain.boxes0, "boxes0"),
        (&via.boxes1, &plain.boxes1, "boxes1"),
    ] {
        if batch_views {
            let e = rel_err(a.data(), b.data());
            assert!(e <= 1e-6, "{file_name}: {what} through embeddings: {e:e}");
        } else {
            assert_eq!(a.data(), b.data(), "{file_name}: {what} through embeddings");
        }
    }

    // dloc upsampling of the output masks to the input size.
    let s = model.config().image_size;
    let (ms, mh) = (out.masks.shape()[2], out.masks.shape()[3]);
    for v in 0..2 {
        let mv = cpu.narrow(&out.masks, 1, v, 1).unwrap();
        let mv = cpu.reshape(&mv, &[1, ms, mh]).unwrap();
        let up = cpu
            .upsample_mask(&mv, &MaskUpsample::new(s, (s, s), (s, s), MaskPost::None))
            .unwrap();
        got.insert(format!("dloc.mask{v}"), cpu.reshape(&up, &[s, s]).unwrap());
    }
    got.insert("output.masks".into(), out.masks);
    got.insert("output.boxes0".into(), out.boxes0);
    got.insert("output.boxes1".into(), out.boxes1);

    let mut rows = Vec::new();
    let mut missing = Vec::new();
    for name in file.names() {
        let compared = name.starts_with("inter.")
            || name.starts_with("output.")
            || name.starts_with("dloc.mask");
        if !compared {
            continue;
        }
        let refv = file.get(name).unwrap().unwrap();
        let Some(ours) = got.get(name) else {
            missing.push(name.to_string());
            continue;
        };
        assert_eq!(
            ours.shape(),
            refv.shape.as_slice(),
            "{file_name}: shape of {name}"
        );
        rows.push((rel_err(ours.data(), &refv.data), name.to_string()));
    }
    rows.sort_by(|a, b| b.0.total_cmp(&a.0));
    eprintln!(
        "{file_name}: {} tensors compared (load {load_s:.2}s, forward with intermediates {fwd_s:.2}s); worst:",
        rows.len()
    );
    for (e, n) in rows.iter().take(6) {
        eprintln!("  {e:.3e}  {n}");
    }
    for (e, n) in rows.iter().filter(|r| r.1.starts_with("output.")) {
        eprintln!("  {e:.3e}  {n}");
    }
    assert!(
        missing.is_empty(),
        "{file_name}: intermediates not produced: {missing:?}"
    );
    assert!(
        rows.len() >= 70,
        "{file_name}: too few tensors compared ({})",
        rows.len()
    );
    let bad: Vec<_> = rows
        .iter()
        .filter(|(e, _)| !e.is_finite() || *e > TOL)
        .collect();
    assert!(
        bad.is_empty(),
        "{file_name}: tensors above {TOL:e}: {bad:?}"
    );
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
/// cosine masks 2.11e-2 / 2.10e-2, boxes 2.0e-3 / 3.9e-3 and 1.2e-3 / 1.1e-3; flash masks
/// 1.34e-2 / 1.81e-2, boxes 1.3e-3 / 3.7e-3 and 7.2e-4 / 3.0e-3. The bound is 1.25× PyTorch's
/// error per output (one random tiny model is a noisy sample: the full config is compared in
/// `scripts/bench_pytorch.sh`). Also: the bf16 forward really differs from the f32 one.
#[test]
fn golden_tiny_bf16_within_the_official_bf16_error() {
    const MARGIN: f64 = 1.25;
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
        for ((name, ours), torch) in [
            ("output.masks", &out.masks),
            ("output.boxes0", &out.boxes0),
            ("output.boxes1", &out.boxes1),
        ]
        .into_iter()
        .zip(torch_bf16)
        {
            let tol = MARGIN * torch;
            let refv = file.get(name).unwrap().unwrap();
            let e = rel_err(ours.data(), &refv.data);
            eprintln!(
                "{file_name} bf16: {name} {e:.3e} (PyTorch bf16 {torch:.3e}, bound {tol:.3e})"
            );
            assert!(
                e.is_finite() && e <= tol,
                "{file_name} bf16: {name} {e:e} > {tol:e}"
            );
        }
    }
}
