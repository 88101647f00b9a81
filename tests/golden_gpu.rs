//! Golden parity of the GPU backend (WGSL kernels) against the official PyTorch outputs and every
//! stored intermediate (the checks of `support/parity.rs`, ceiling 1e-4 per tensor), plus what
//! only this backend has (pipelines and buffers reused across forwards, the kernel variants,
//! f16) and GPU-vs-CPU whole-model parity with fresh random weights.

mod support;

use samatcher::numerics::max_rel_err as rel_err;
use support::{golden_file, gpu_or_skip as gpu, parity};

use samatcher::backend::Backend;
use samatcher::cpu::Cpu;
use samatcher::gpu::Gpu;
use samatcher::model::{SamMatcher, WeightFile};

use parity::TOL;

fn gpu_parity(file_name: &str) {
    let Some(g) = gpu() else {
        return;
    };
    let file = WeightFile::open(golden_file(file_name)).expect("open golden file");
    let model = SamMatcher::load(&g, &file, None).expect("load model onto the GPU");
    let (img0, img1) = parity::inputs(&g, &file);
    // The load created the forward's pipelines (in parallel, from a planned forward): the
    // first forward creates none.
    let loaded_pipes = g.pipeline_count();
    if std::env::var("SAMATCHER_PRECOMPILE").as_deref() != Ok("0") {
        let pre = g
            .precompiled()
            .expect("the load precompiled the forward's pipelines");
        assert!(pre.pipelines > 0 && pre.threads >= 1, "{pre:?}");
    }
    // First forward (fills the pool), then one that must create nothing.
    let out = model.forward(&g, &img0, &img1).expect("forward");
    if std::env::var("SAMATCHER_PRECOMPILE").as_deref() != Ok("0") {
        assert_eq!(
            g.pipeline_count(),
            loaded_pipes,
            "the first forward created pipelines the load did not precompile"
        );
    }
    let first = g.download(&out.masks).unwrap();
    drop(out);
    g.wait().unwrap();
    let (pipes, allocs) = (g.pipeline_count(), g.pool_stats().allocations);
    let again = model.forward(&g, &img0, &img1).expect("second forward");
    g.wait().unwrap();
    assert_eq!(
        g.pipeline_count(),
        pipes,
        "the second forward compiled pipelines"
    );
    assert_eq!(
        g.pool_stats().allocations,
        allocs,
        "the second forward allocated GPU buffers"
    );
    assert_eq!(
        g.download(&again.masks).unwrap(),
        first,
        "forward is not deterministic"
    );
    // From the second forward on the pool hands buffers out in the same order, so the third
    // binds exactly what the second bound: no bind group is created.
    drop(again);
    g.wait().unwrap();
    let bgs = g.bind_group_count();
    let third = model.forward(&g, &img0, &img1).expect("third forward");
    g.wait().unwrap();
    assert_eq!(
        g.bind_group_count(),
        bgs,
        "the third forward created bind groups"
    );
    drop(third);
    // Through per-image embeddings: within 1e-5 relative of the forward, which runs both
    // views as one batch.
    let direct = model.forward(&g, &img0, &img1).expect("forward");
    parity::embeddings_match(&g, &model, (&img0, &img1), &direct, 1e-5, file_name);
    drop(direct);
    parity::against_file(&g, &model, &file, (&img0, &img1), file_name);
}

#[test]
fn golden_tiny_flash_gpu() {
    gpu_parity("tiny_flash_seed7");
}

#[test]
fn golden_tiny_cosine_gpu() {
    gpu_parity("tiny_cosine_seed7");
}

/// The whole model on GPU and CPU with fresh random weights (golden weights permuted by a new
/// seed each run: every tensor's values are shuffled and rescaled, so shapes and names stay
/// official while the numbers are new).
#[test]
fn gpu_matches_cpu_with_fresh_weights() {
    use rand::{seq::SliceRandom, Rng, SeedableRng};
    let Some(g) = gpu() else {
        return;
    };
    let seed: u64 = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    println!("fresh-weights seed {seed}");
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let file = WeightFile::open(golden_file("tiny_flash_seed7")).unwrap();
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    for name in file.names() {
        let t = file.get(name).unwrap().unwrap();
        let mut d = t.data.clone();
        let deterministic = name.ends_with("attn_mask") || name.ends_with("inv_freq");
        if !(name.starts_with("input.")
            || name.starts_with("output.")
            || name.starts_with("inter.")
            || name.starts_with("dloc.")
            || deterministic)
        {
            d.shuffle(&mut rng);
            let s: f32 = rng.gen_range(0.8..1.25);
            d.iter_mut().for_each(|v| *v *= s);
        }
        tensors.push((name.to_string(), t.shape.clone(), d));
    }
    let tmp = std::env::temp_dir().join(format!("samatcher-fresh-{seed}.safetensors"));
    {
        let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
            .iter()
            .map(|(n, s, d)| {
                (
                    n.clone(),
                    safetensors::tensor::TensorView::new(
                        safetensors::Dtype::F32,
                        s.clone(),
                        bytemuck::cast_slice(d),
                    )
                    .unwrap(),
                )
            })
            .collect();
        let meta = Some(file.metadata().clone());
        safetensors::serialize_to_file(views, meta, &tmp).unwrap();
    }
    let wf = WeightFile::open(&tmp).unwrap();
    let cpu = Cpu::new();
    let mc = SamMatcher::load(&cpu, &wf, None).unwrap();
    let mg = SamMatcher::load(&g, &wf, None).unwrap();
    let get = |n: &str| wf.get(n).unwrap().unwrap();
    let (i0, i1) = (get("input.img0"), get("input.img1"));
    let oc = mc
        .forward(
            &cpu,
            &cpu.upload(&i0.shape, &i0.data).unwrap(),
            &cpu.upload(&i1.shape, &i1.data).unwrap(),
        )
        .unwrap();
    let og = mg
        .forward(
            &g,
            &g.upload(&i0.shape, &i0.data).unwrap(),
            &g.upload(&i1.shape, &i1.data).unwrap(),
        )
        .unwrap();
    let _ = std::fs::remove_file(&tmp);
    for (n, a, b) in [
        ("masks", &og.masks, &oc.masks),
        ("boxes0", &og.boxes0, &oc.boxes0),
        ("boxes1", &og.boxes1, &oc.boxes1),
    ] {
        let e = rel_err(&g.download(a).unwrap(), &cpu.download(b).unwrap());
        println!("{n}: gpu vs cpu {e:.3e}");
        assert!(e <= TOL, "{n}: GPU vs CPU {e:.3e} > {TOL:e} (seed {seed})");
    }
}

/// Every GEMM of the model on the cooperative-matrix kernel (f16 operands, f32 accumulation)
/// on an adapter that has it: masks and boxes within the f16 bound (max|diff| / max|ref|
/// ≤ 1e-2) of the official fp32 outputs, on both golden files. Everything else
/// stays f32 (f32 precision), so this bounds what f16 GEMM operands cost.
#[test]
fn golden_with_coop_gemm_within_f16_tolerance() {
    let Some(g) = gpu() else {
        return;
    };
    if support::coop_or_skip(&g, "golden coop").is_none() {
        return;
    }
    g.set_gemm_choice(Some(samatcher::gpu::device::GemmChoice::Coop))
        .expect("coop supported");
    for name in ["tiny_flash_seed7", "tiny_cosine_seed7"] {
        let file = WeightFile::open(golden_file(name)).expect("open golden file");
        let model = SamMatcher::load(&g, &file, None).expect("load model");
        let input = |n: &str| {
            let t = file.get(n).unwrap().unwrap();
            g.upload(&t.shape, &t.data).unwrap()
        };
        let out = model
            .forward(&g, &input("input.img0"), &input("input.img1"))
            .expect("forward");
        for (key, t) in [
            ("output.masks", &out.masks),
            ("output.boxes0", &out.boxes0),
            ("output.boxes1", &out.boxes1),
        ] {
            let refv = file.get(key).unwrap().unwrap();
            let e = rel_err(&g.download(t).unwrap(), &refv.data);
            println!("{name} coop GEMM on {}: {key} {e:.3e}", g.adapter_name());
            assert!(e <= 1e-2, "{name}: {key} {e:.3e} > 1e-2 with the coop GEMM");
        }
    }
}

/// f16 precision (linear and conv weights stored as f16, activations and accumulation f32;
/// the adapter's automatic GEMM choice, and then the coop GEMM forced for every GEMM where the
/// adapter has cooperative matrices) on
/// every golden file: masks and boxes within the f16 bound 1e-2 (max|diff| / max|ref|) of the
/// official fp32 outputs, and the weights take less GPU memory than in f32. An adapter
/// without SHADER_F16 must refuse f16 precision with an error naming the feature.
#[test]
fn golden_f16_precision_within_f16_tolerance() {
    use samatcher::gpu::{AdapterChoice, Precision};
    let Some(g32) = gpu() else {
        return;
    };
    let mut choice = AdapterChoice::from_env().unwrap();
    choice.precision = Some(Precision::F16);
    let g = match Gpu::new(&choice) {
        Ok(g) => g,
        Err(e) => {
            assert!(
                !g32.info.shader_f16,
                "f16 precision refused on an adapter with SHADER_F16: {e}"
            );
            assert!(e.to_string().contains("SHADER_F16"), "{e}");
            println!("f16 precision: not supported here ({e})");
            return;
        }
    };
    assert_eq!(g.precision(), Precision::F16);
    let gemm = samatcher::kernels::gemm::linear_variant(&g, 256, 96, 64);
    println!(
        "f16 precision on {}: linear GEMM {:?} (coop: {})",
        g.adapter_name(),
        gemm,
        g.info.coop_unsupported().unwrap_or_else(|| "yes".into())
    );
    let mut choices = vec![None];
    if g.info.coop_unsupported().is_none() {
        choices.push(Some(samatcher::gpu::device::GemmChoice::Coop));
    }
    for (choice, name) in choices
        .into_iter()
        .flat_map(|c| ["tiny_flash_seed7", "tiny_cosine_seed7"].map(|n| (c, n)))
    {
        g.set_gemm_choice(choice).expect("gemm choice");
        let file = WeightFile::open(golden_file(name)).expect("open golden file");
        let load = |be: &Gpu| {
            be.wait().unwrap();
            let before = be.pool_stats().live_bytes;
            let m = SamMatcher::load(be, &file, None).expect("load model");
            be.wait().unwrap();
            (m, be.pool_stats().live_bytes - before)
        };
        let (_m32, w32) = load(&g32);
        let (model, w16) = load(&g);
        println!("{name}: weights {w32} B in f32, {w16} B in f16");
        assert!(
            (w16 as f64) < 0.75 * w32 as f64,
            "{name}: f16 weights take {w16} B vs {w32} B in f32"
        );
        let what = format!("f16 precision, gemm {choice:?}");
        forward_within(&g, &model, &file, name, &what, 1e-2);
    }
}

/// Each attention variant forced for the whole model on every golden file, as
/// `SAMATCHER_ATTN` does: `scalar` and `simt` (f32) within the f32 bound (1e-4, max|diff| /
/// max|ref|) of the official fp32 outputs; `coop` (f16 Q/K/P/V, f32 softmax and accumulation;
/// on an adapter with cooperative matrices) within the f16 bound 1e-2, in f32 precision
/// and in f16 precision with the coop GEMM forced as well (the whole matrix path).
#[test]
fn golden_with_each_attention_variant() {
    use samatcher::gpu::device::{AttnChoice, GemmChoice};
    use samatcher::gpu::{AdapterChoice, Precision};
    let Some(g) = gpu() else {
        return;
    };
    let coop = support::coop_or_skip(&g, "golden coop attention").is_some();
    let g16 = if coop {
        let mut c = AdapterChoice::from_env().unwrap();
        c.precision = Some(Precision::F16);
        let g16 = Gpu::new(&c).expect("f16 precision with cooperative matrices");
        g16.set_gemm_choice(Some(GemmChoice::Coop))
            .expect("coop GEMM");
        Some(g16)
    } else {
        None
    };
    let mut runs: Vec<(&Gpu, AttnChoice, f64, &str)> = vec![
        (&g, AttnChoice::Scalar, TOL, "f32"),
        (&g, AttnChoice::Simt, TOL, "f32"),
    ];
    if let Some(g16) = &g16 {
        runs.push((&g, AttnChoice::Coop, 1e-2, "f32"));
        runs.push((g16, AttnChoice::Coop, 1e-2, "f16 + coop GEMM"));
    } else {
        assert!(g.set_attn_choice(Some(AttnChoice::Coop)).is_err());
        println!("coop attention: not supported here");
    }
    for (be, attn, tol, what) in runs {
        be.set_attn_choice(Some(attn)).expect("attention choice");
        for name in ["tiny_flash_seed7", "tiny_cosine_seed7"] {
            let file = WeightFile::open(golden_file(name)).expect("open golden file");
            let model = SamMatcher::load(be, &file, None).expect("load model");
            let label = format!("attention {} ({what})", attn.name());
            forward_within(be, &model, &file, name, &label, tol);
        }
        be.set_attn_choice(None).unwrap();
    }
}

/// One forward of `model` on `file`'s inputs (free buffers poisoned with NaN first): masks and
/// boxes finite and within `tol` (max|diff| / max|ref|) of the official fp32 outputs; `what`
/// names the run in the printout and the failure. The forward is profiled (where the adapter
/// has timestamps): it must run no `conv_pack`, i.e. every conv weight the implicit-GEMM conv
/// reads was packed once at load, none is packed again per forward.
fn forward_within(
    be: &Gpu,
    model: &SamMatcher<Gpu>,
    file: &WeightFile,
    name: &str,
    what: &str,
    tol: f64,
) {
    let input = |n: &str| {
        let t = file.get(n).unwrap().unwrap();
        be.upload(&t.shape, &t.data).unwrap()
    };
    be.poison_free_buffers(f32::NAN).unwrap();
    be.take_profile().unwrap();
    be.set_profiling(true);
    let out = model
        .forward(be, &input("input.img0"), &input("input.img1"))
        .expect("forward");
    let prof = be.take_profile().unwrap();
    be.set_profiling(false);
    let kernels: Vec<&str> = prof.kernels.iter().map(|r| r.name.as_str()).collect();
    if kernels.is_empty() {
        println!(
            "{name} {what}: no per-kernel profile here ({})",
            prof.source
        );
    }
    assert!(
        !kernels.contains(&"conv_pack"),
        "{name}: the forward packs conv weights ({what}): {kernels:?}"
    );
    for (key, t) in [
        ("output.masks", &out.masks),
        ("output.boxes0", &out.boxes0),
        ("output.boxes1", &out.boxes1),
    ] {
        let refv = file.get(key).unwrap().unwrap();
        let ours = be.download(t).unwrap();
        assert!(
            ours.iter().all(|v| v.is_finite()),
            "{name}: {key} not finite ({what})"
        );
        let e = rel_err(&ours, &refv.data);
        println!("{name} {what} on {}: {key} {e:.3e}", be.adapter_name());
        assert!(e <= tol, "{name}: {key} {e:.3e} > {tol:e} ({what})");
    }
}
