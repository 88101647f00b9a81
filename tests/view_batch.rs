//! Both views as one batch: the trunk and neck run `[view 0 …, view 1 …]` as one
//! batch of `2B` where the backend batches views (the GPU; the CPU reference on request), the
//! fuser and decoder always do. These tests check that the schedules agree with each other, that
//! a batch of `B > 1` pairs equals its pairs run one by one (no op assumes B = 1), that the
//! stacked entry point equals the two-tensor one, and that a bad stacked input is an error.
//! Error metric: max|a − b| / max|b| (NaN fails).

mod support;

use samatcher::numerics::max_rel_err as rel_err;
use support::{golden_file, gpu_or_skip};

use samatcher::backend::Backend;
use samatcher::cpu::Cpu;
use samatcher::model::{Config, HostTensor, Output, SamMatcher, WeightFile};

/// Same arithmetic, another batch layout: a GEMM row or an attention group does not depend on
/// its neighbours, so only summation order inside a GEMM split can differ.
const CPU_TOL: f64 = 1e-5;
/// GPU against the CPU reference (as in `golden_gpu`).
const GPU_TOL: f64 = 1e-4;

fn inputs(file: &WeightFile) -> (HostTensor, HostTensor) {
    let get = |n: &str| {
        file.get(n)
            .unwrap()
            .unwrap_or_else(|| panic!("{n} missing"))
    };
    (get("input.img0"), get("input.img1"))
}

/// Host outputs of one forward: masks, boxes0, boxes1, iou, stability, mask index.
fn run<B: Backend>(be: &B, m: &SamMatcher<B>, a: &HostTensor, b: &HostTensor) -> Vec<Vec<f32>> {
    let o = m
        .forward(
            be,
            &be.upload(&a.shape, &a.data).unwrap(),
            &be.upload(&b.shape, &b.data).unwrap(),
        )
        .expect("forward");
    host(be, &o)
}

/// The outputs of `o` downloaded, in [`NAMES`] order.
fn host<B: Backend>(be: &B, o: &Output<B>) -> Vec<Vec<f32>> {
    [
        &o.masks,
        &o.boxes0,
        &o.boxes1,
        &o.iou,
        &o.stability,
        &o.mask_index,
    ]
    .iter()
    .map(|t| be.download(t).unwrap())
    .collect()
}

const NAMES: [&str; 6] = [
    "masks",
    "boxes0",
    "boxes1",
    "iou",
    "stability",
    "mask_index",
];

fn compare(what: &str, got: &[Vec<f32>], want: &[Vec<f32>], tol: f64) {
    for ((n, g), w) in NAMES.iter().zip(got).zip(want) {
        let e = rel_err(g, w);
        println!("{what}: {n} {e:.3e}");
        assert!(e <= tol, "{what}: {n} differs by {e:.3e} > {tol:e}");
    }
}

/// `(a, b)` stacked into a batch of two: pair 0 = `(a0, b0)`, pair 1 = `(a1, b1)`.
fn two(x: &HostTensor, y: &HostTensor) -> HostTensor {
    let mut sh = x.shape.clone();
    sh[0] *= 2;
    let mut d = x.data.clone();
    d.extend_from_slice(&y.data);
    HostTensor::new(sh, d)
}

/// Pair `p` of a batched output (every output has the pair on axis 0).
fn pair(outs: &[Vec<f32>], p: usize) -> Vec<Vec<f32>> {
    outs.iter()
        .map(|v| {
            let h = v.len() / 2;
            v[p * h..(p + 1) * h].to_vec()
        })
        .collect()
}

/// Checks one backend: a batch of two pairs `[(i0, i1), (i1, i0)]` against each pair alone,
/// and returns the single-pair outputs of `(i0, i1)`.
fn pairs_on<B: Backend>(be: &B, m: &SamMatcher<B>, file: &WeightFile, tol: f64) -> Vec<Vec<f32>> {
    let (i0, i1) = inputs(file);
    let single = run(be, m, &i0, &i1);
    let swapped = run(be, m, &i1, &i0);
    let batch = run(be, m, &two(&i0, &i1), &two(&i1, &i0));
    compare(
        &format!("{}: batch pair 0 vs alone", be.name()),
        &pair(&batch, 0),
        &single,
        tol,
    );
    compare(
        &format!("{}: batch pair 1 vs alone", be.name()),
        &pair(&batch, 1),
        &swapped,
        tol,
    );
    single
}

fn config(file: &WeightFile, view_aware: bool) -> Config {
    let mut c = file
        .config()
        .unwrap()
        .expect("golden file carries its config");
    c.paper_variant.view_aware_rope = view_aware;
    c
}

/// Per view vs batched trunk/neck on the CPU reference, B = 1 and B = 2 pairs, for the
/// official model and the view-aware RoPE variant (whose single blocks run view by view); the
/// GPU (views batched) against both.
#[test]
fn view_batching_and_pair_batches_agree() {
    for name in ["tiny_flash_seed7", "tiny_cosine_seed7"] {
        let file = WeightFile::open(golden_file(name)).unwrap();
        for view_aware in [false, true] {
            println!("--- {name}, view-aware RoPE {view_aware}");
            let per_view = Cpu::new();
            let batched = Cpu::new().with_view_batching(true);
            assert!(!per_view.batch_views() && batched.batch_views());
            let mp = SamMatcher::load(&per_view, &file, Some(config(&file, view_aware))).unwrap();
            let mb = SamMatcher::load(&batched, &file, Some(config(&file, view_aware))).unwrap();
            let a = pairs_on(&per_view, &mp, &file, CPU_TOL);
            let b = pairs_on(&batched, &mb, &file, CPU_TOL);
            compare("cpu: views batched vs per view", &b, &a, CPU_TOL);
            if let Some(g) = gpu_or_skip() {
                assert!(g.batch_views());
                let mg = SamMatcher::load(&g, &file, Some(config(&file, view_aware))).unwrap();
                let og = pairs_on(&g, &mg, &file, GPU_TOL);
                compare("gpu (views batched) vs cpu per view", &og, &a, GPU_TOL);
            }
        }
    }
}

/// `forward_stacked` on `[img0; img1]` is `forward(img0, img1)` (the same schedule after the
/// stacking copy), with and without a hook; every intermediate is recorded once, per view.
#[test]
fn stacked_entry_matches_two_tensor_entry() {
    let file = WeightFile::open(golden_file("tiny_flash_seed7")).unwrap();
    let cpu = Cpu::new().with_view_batching(true);
    let m = SamMatcher::load(&cpu, &file, None).unwrap();
    let (i0, i1) = inputs(&file);
    let want = run(&cpu, &m, &i0, &i1);
    let st = two(&i0, &i1);
    let x = cpu.upload(&st.shape, &st.data).unwrap();
    let mut names = std::collections::BTreeSet::new();
    let mut hook = |n: &str, _: &samatcher::cpu::CpuTensor| {
        assert!(names.insert(n.to_string()), "{n} recorded twice");
    };
    let o = m.forward_stacked(&cpu, &x, Some(&mut hook)).unwrap();
    let got = host(&cpu, &o);
    compare("stacked vs two tensors", &got, &want, 0.0);
    for v in 0..2 {
        for n in [
            format!("inter.trunk{v}.patch_embed"),
            format!("inter.trunk{v}.stage3"),
            format!("inter.neck{v}.level2"),
            format!("inter.fpn{v}.level0"),
            format!("inter.fuser.in{v}"),
            format!("inter.fuser.out{v}"),
        ] {
            assert!(names.contains(&n), "{n} not recorded");
        }
    }
}

#[test]
fn stacked_entry_rejects_bad_batches() {
    let file = WeightFile::open(golden_file("tiny_flash_seed7")).unwrap();
    let cpu = Cpu::new();
    let m = SamMatcher::load(&cpu, &file, None).unwrap();
    let s = m.config().image_size;
    for (shape, what) in [
        (vec![3, 3, s, s], "even"),
        (vec![2, 3, s, s + 1], "expected (B, 3"),
        (vec![2, 1, s, s], "expected (B, 3"),
        (vec![0, 3, s, s], "expected (B, 3"),
    ] {
        let n: usize = shape.iter().product();
        let x = cpu.upload(&shape, &vec![0.5; n]).unwrap();
        let e = match m.forward_stacked(&cpu, &x, None) {
            Ok(_) => panic!("{shape:?} accepted"),
            Err(e) => e.to_string(),
        };
        assert!(e.contains(what), "{shape:?}: {e}");
    }
}
