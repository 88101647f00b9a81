//! The golden-parity checks, written once over [`Backend`]: `tests/golden.rs` runs them on the
//! CPU backend, `tests/golden_gpu.rs` on the WGSL kernels (each adds what only its backend
//! has: the CPU's view scheduling, the GPU's pipeline and buffer reuse).
//!
//! Error metric per tensor: max|ours − ref| / max|ref| (NaN-aware: a non-finite output fails).

use std::collections::BTreeMap;

use samatcher::backend::{Backend, MaskPost, MaskUpsample, TensorLike};
use samatcher::model::{Features, Output, SamMatcher, WeightFile};
use samatcher::numerics::max_rel_err as rel_err;

/// The ceiling per tensor against the official PyTorch outputs (aim 1e-5).
pub const TOL: f64 = 1e-4;

/// The golden file's two input images, uploaded to `be`.
pub fn inputs<B: Backend>(be: &B, file: &WeightFile) -> (B::Tensor, B::Tensor) {
    let input = |n: &str| {
        let t = file
            .get(n)
            .unwrap()
            .unwrap_or_else(|| panic!("{n} missing"));
        be.upload(&t.shape, &t.data).unwrap()
    };
    (input("input.img0"), input("input.img1"))
}

/// The forward through per-image embeddings (each view's trunk + neck alone, then the pair step
/// on the stacked features) against the direct forward's `direct`: bit-identical where `tol` is
/// 0 (the same kernels in the same order), else within `tol` relative.
pub fn embeddings_match<B: Backend>(
    be: &B,
    model: &SamMatcher<B>,
    (img0, img1): (&B::Tensor, &B::Tensor),
    direct: &Output<B>,
    tol: f64,
    what: &str,
) {
    let (e0, e1) = (
        model.embed(be, img0, None).expect("embed img0"),
        model.embed(be, img1, None).expect("embed img1"),
    );
    let cat = |a: &B::Tensor, b: &B::Tensor| be.concat(&[a, b], 0).unwrap();
    let both = Features {
        feat_s0: cat(&e0.feat_s0, &e1.feat_s0),
        feat_s1: cat(&e0.feat_s1, &e1.feat_s1),
        level2: cat(&e0.level2, &e1.level2),
    };
    let via = model.pair(be, &both, None).expect("pair step");
    for (a, b, name) in [
        (&via.masks, &direct.masks, "masks"),
        (&via.boxes0, &direct.boxes0, "boxes0"),
        (&via.boxes1, &direct.boxes1, "boxes1"),
    ] {
        let (a, b) = (be.download(a).unwrap(), be.download(b).unwrap());
        if tol == 0.0 {
            assert_eq!(a, b, "{what}: {name} through embeddings");
        } else {
            let e = rel_err(&a, &b);
            assert!(e <= tol, "{what}: {name} through embeddings: {e:e}");
        }
    }
}

/// Every stored intermediate, the outputs and the dloc-upsampled masks of `model` on the golden
/// file's inputs against the file: each one produced, at least 70 compared, each within [`TOL`].
/// Prints the worst and returns the forward's outputs.
pub fn against_file<B: Backend>(
    be: &B,
    model: &SamMatcher<B>,
    file: &WeightFile,
    (img0, img1): (&B::Tensor, &B::Tensor),
    what: &str,
) -> Output<B> {
    let mut got: BTreeMap<String, B::Tensor> = BTreeMap::new();
    let t0 = std::time::Instant::now();
    let out = {
        let mut hook = |n: &str, t: &B::Tensor| {
            assert!(
                got.insert(n.to_string(), t.clone()).is_none(),
                "intermediate {n} recorded twice"
            );
        };
        model
            .forward_with(be, img0, img1, Some(&mut hook))
            .expect("forward with intermediates")
    };
    let fwd_s = t0.elapsed().as_secs_f64();
    // dloc's upsampling of the output masks to the input size.
    let s = model.config().image_size;
    let (mh, mw) = (out.masks.shape()[2], out.masks.shape()[3]);
    for v in 0..2 {
        let mv = be.narrow(&out.masks, 1, v, 1).unwrap();
        let mv = be.reshape(&mv, &[1, mh, mw]).unwrap();
        let m = MaskUpsample::new(s, (s, s), (s, s), MaskPost::None);
        let up = be.upsample_mask(&mv, &m).unwrap();
        got.insert(format!("dloc.mask{v}"), be.reshape(&up, &[s, s]).unwrap());
    }
    got.insert("output.masks".into(), out.masks.clone());
    got.insert("output.boxes0".into(), out.boxes0.clone());
    got.insert("output.boxes1".into(), out.boxes1.clone());
    let mut rows = Vec::new();
    let mut missing = Vec::new();
    for name in file.names() {
        let compared = ["inter.", "output.", "dloc.mask"]
            .iter()
            .any(|p| name.starts_with(p));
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
            "{what}: shape of {name}"
        );
        let e = rel_err(&be.download(ours).unwrap(), &refv.data);
        rows.push((e, name.to_string()));
    }
    rows.sort_by(|a, b| b.0.total_cmp(&a.0));
    eprintln!(
        "{what} on {}: {} tensors compared (forward with intermediates {fwd_s:.2}s); worst:",
        be.name(),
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
        "{what}: intermediates not produced: {missing:?}"
    );
    assert!(
        rows.len() >= 70,
        "{what}: too few tensors compared ({})",
        rows.len()
    );
    let bad: Vec<_> = rows.iter().filter(|(e, _)| !(*e <= TOL)).collect();
    assert!(bad.is_empty(), "{what}: tensors above {TOL:e}: {bad:?}");
    out
}
