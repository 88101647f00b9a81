//! Every WGSL kernel against its CPU reference on this machine's adapter (lavapipe in CI):
//! the fixed validation table plus randomly sized cases from a fresh seed (printed; replay with
//! `SAMATCHER_SEED=<seed>`). Under `CI=true` a missing adapter fails the test.

mod support;

use samatcher::backend::ConvSpec;
use samatcher::cpu::Cpu;
use samatcher::gpu::device::{AttnChoice, GemmChoice};
use samatcher::gpu::{AdapterChoice, Gpu};
use samatcher::validate::{cases, forced, random_cases, run_case, Case, Family, WinCase};
use support::gpu_or_skip as gpu;

fn seed() -> u64 {
    samatcher::numerics::fresh_seed()
}

/// Runs every case; a case whose forced GEMM variant this adapter cannot run is printed as
/// `not supported here` and counted, never passed. Returns how many were not supported.
fn run_all(gpu: &Gpu, list: &[Case], seed: u64) -> usize {
    let cpu = Cpu::new();
    let mut failed = Vec::new();
    let mut unsupported = 0;
    for (i, c) in list.iter().enumerate() {
        let o = run_case(gpu, &cpu, c, seed.wrapping_add(i as u64));
        println!(
            "{:<12} {:<60} rel {:>10.3e} tol {:>7.0e} {} {}",
            o.kernel,
            o.label,
            o.rel_err,
            o.tol,
            o.verdict(),
            o.note
        );
        if !o.supported {
            assert!(!o.pass, "an unsupported case must never pass");
            unsupported += 1;
            // Only a forced variant or f16 weights may be unsupported (f16 weights only
            // without SHADER_F16), and coop only where the adapter lacks it.
            assert!(
                c.gemm.is_some() || c.attn.is_some() || c.f16_weight,
                "{}: unsupported without a forced variant or f16 weights",
                c.label
            );
            if c.f16_weight && c.gemm.is_none() {
                assert!(
                    !gpu.info.shader_f16,
                    "{}: f16 weights refused on an adapter with SHADER_F16",
                    c.label
                );
            }
            if c.gemm == Some(GemmChoice::Coop) || c.attn == Some(AttnChoice::Coop) {
                assert!(
                    gpu.info.coop_unsupported().is_some(),
                    "{}: coop refused on an adapter that has it",
                    c.label
                );
            }
            continue;
        }
        if !o.pass {
            failed.push(format!(
                "{} [{}] seed {}: rel {:.3e} > {:.0e} {}",
                o.kernel, o.label, o.seed, o.rel_err, o.tol, o.note
            ));
        }
    }
    assert!(failed.is_empty(), "failed cases:\n{}", failed.join("\n"));
    println!("{} cases, {unsupported} not supported here", list.len());
    unsupported
}

#[test]
fn validation_table_matches_cpu() {
    let Some(g) = gpu() else { return };
    let s = seed();
    println!("seed {s} on {}", g.adapter_name());
    run_all(&g, &cases(false), s);
}

/// Random sizes in three rounds, with the shaders compiled without wgpu's bounds checks (the
/// default), and the first round once more with them: an out-of-bounds access shows up as a
/// difference between the two. (Every checked pipeline is a second compilation of its shader:
/// one checked round keeps that cost to the kernels one round draws.)
#[test]
fn random_sizes_match_cpu() {
    let Some(g) = gpu() else { return };
    let mut choice = AdapterChoice::from_env().unwrap();
    choice.checked = true;
    let gc = Gpu::new(&choice).expect("adapter opened above");
    let s = seed();
    for round in 0..3u64 {
        let rs = s.wrapping_add(round * 1_000_003);
        println!("random round {round}: seed {rs}");
        run_all(&g, &random_cases(rs), rs);
        if round == 0 {
            println!("random round {round} with bounds checks: seed {rs}");
            run_all(&gc, &random_cases(rs), rs);
        }
    }
}

/// Forcing a small storage-binding limit (256 KiB) exercises every split path: rows, batches,
/// planes, element bands of one plane larger than a binding, and attention groups (incl. the
/// window-mask index of later chunks).
#[test]
fn split_under_small_binding_limit() {
    if gpu().is_none() {
        return;
    }
    use samatcher::backend::*;
    use samatcher::validate::*;
    let mut choice = AdapterChoice::from_env().unwrap();
    choice.max_binding_override = Some(256 * 1024);
    let g = Gpu::new(&choice).expect("adapter opened above");
    assert_eq!(g.max_binding(), 256 * 1024);
    let u = |s: &[usize]| Input {
        shape: s.to_vec(),
        dist: Dist::Uniform(-1.0, 1.0),
    };
    let c = |l: &str, op: Op, inputs: Vec<Input>| Case {
        label: l.into(),
        ..case(op, inputs)
    };
    let list = vec![
        c(
            "linear 5000x64·96 gelu +res",
            Op::Linear {
                act: Act::Gelu,
                bias: true,
                residual: true,
            },
            vec![u(&[5000, 64]), u(&[96, 64]), u(&[96]), u(&[5000, 96])],
        ),
        c(
            "matmul 60x33x17·17x21",
            Op::Matmul {
                trans_b: false,
                alpha: 1.0,
            },
            vec![u(&[60, 33, 17]), u(&[60, 17, 21])],
        ),
        c("gelu 300001", Op::Unary(Act::Gelu), vec![u(&[300001])]),
        c(
            "unary none (a copy) 300001",
            Op::Unary(Act::None),
            vec![u(&[300001])],
        ),
        c(
            "add same 300001",
            Op::Binary(BinOp::Add),
            vec![u(&[300001]), u(&[300001])],
        ),
        c(
            "add bcast 1000x333 + 333",
            Op::Binary(BinOp::Add),
            vec![u(&[1000, 333]), u(&[333])],
        ),
        c("softmax 300x1031", Op::Softmax, vec![u(&[300, 1031])]),
        c(
            "layer_norm 5000x100",
            Op::LayerNorm(1e-6),
            vec![u(&[5000, 100]), u(&[100]), u(&[100])],
        ),
        c(
            "layer_norm2d 9x16x30x30",
            Op::LayerNorm2d(1e-6, Act::Gelu),
            vec![u(&[9, 16, 30, 30]), u(&[16]), u(&[16])],
        ),
        c(
            "conv2d 6x8x40x40 k3",
            Op::Conv2d {
                stride: 1,
                pad: 1,
                bias: true,
                residual: false,
            },
            vec![u(&[6, 8, 40, 40]), u(&[8, 8, 3, 3]), u(&[8])],
        ),
        c(
            "convT 6x16x20x20",
            Op::ConvT2x2 {
                bias: true,
                residual: false,
            },
            vec![u(&[6, 16, 20, 20]), u(&[16, 8, 2, 2]), u(&[8])],
        ),
        c(
            "bilinear 40x50x50→60x60",
            Op::Resize {
                oh: 60,
                ow: 60,
                mode: Interp::Bilinear {
                    align_corners: false,
                },
            },
            vec![u(&[40, 50, 50])],
        ),
        c(
            "upsample_mask 8x64x64",
            Op::upsample_mask(256, (200, 256), (150, 190), MaskPost::None),
            vec![u(&[8, 64, 64])],
        ),
        // One output plane (400×333 floats, 533 KB) beyond the binding: element bands, the
        // second and third plane starting mid-band.
        c(
            "upsample_mask 3x64x64 plane above the binding",
            Op::upsample_mask(256, (256, 213), (400, 333), MaskPost::Sigmoid),
            vec![u(&[3, 64, 64])],
        ),
        c(
            "window_partition 8x30x30x24 ws8",
            Op::WindowPartition { ws: 8, shift: 0 },
            vec![u(&[8, 30, 30, 24])],
        ),
        c(
            "window_unpartition 72x64x24",
            Op::window_unpartition(8, (20, 22, 8), 0),
            vec![u(&[72, 64, 24])],
        ),
        c(
            "maxpool 8x40x40x24",
            Op::MaxPool2x2,
            vec![u(&[8, 40, 40, 24])],
        ),
        c(
            "permute 8x64x30x30 →NHWC",
            Op::Permute(vec![0, 2, 3, 1]),
            vec![u(&[8, 64, 30, 30])],
        ),
        c(
            "narrow 8x300x100 axis2",
            Op::Narrow {
                axis: 2,
                start: 10,
                len: 50,
            },
            vec![u(&[8, 300, 100])],
        ),
        Case {
            label: "64 windows N64 h2 d24 cos rope mask(4)".into(),
            op: Op::Attention {
                heads: 2,
                dh: 24,
                cosine: true,
                rope: Some(Rope {
                    inv_freq: samatcher::rope::inv_freq(10000.0, 24).into(),
                    offset_even: 0.0,
                    offset_odd: 0.0,
                }),
                mask: true,
                scale: 1.0,
            },
            inputs: vec![
                u(&[64, 64, 144]),
                Input {
                    shape: vec![2],
                    dist: Dist::Uniform(1.0, 5.0),
                },
                Input {
                    shape: vec![4, 64, 64],
                    dist: Dist::Mask,
                },
            ],
            tol: 1e-5,
            gemm: None,
            attn: None,
            f16_emulated_tol: None,
            f16_weight: false,
            dense_weight: false,
            tiled_copy: None,
            automatic_only: false,
        },
        // Windowed attention: whole batch items per chunk (the mask index continues across
        // chunks), and grids beyond one binding: bands of window rows (right padding with a
        // pad row, cosine + RoPE, q-pool; a mask is bound whole, so none here).
        WinCase::new(8, (16, 16, 8), 2, 16)
            .shift(4)
            .fuser(true)
            .mask(true)
            .case(),
        WinCase::new(2, (40, 36, 8), 2, 24).pad(true).case(),
        WinCase::new(2, (40, 40, 8), 2, 24).fuser(true).case(),
        WinCase::new(2, (48, 48, 8), 2, 24).q_pool(true).case(),
    ];
    // Every GEMM variant through the split paths too.
    let mut list = list;
    let variants = gemm_variants(&list);
    list.extend(variants);
    // Every attention variant through the split paths too.
    let variants = samatcher::validate::attn_variants(&list);
    list.extend(variants);
    // And with f16 weights.
    let f16w = samatcher::validate::f16_weight_cases(&list);
    list.extend(f16w);
    let dense = samatcher::validate::dense_weight_cases(&list);
    list.extend(dense);
    let variants = copy_variants(&list);
    list.extend(variants);
    let s = seed();
    println!("seed {s}, max binding {} bytes", g.max_binding());
    run_all(&g, &list, s);
}

/// An op that cannot be split under the limit reports it instead of crashing.
#[test]
fn unsplittable_binding_is_a_clear_error() {
    if gpu().is_none() {
        return;
    }
    let mut choice = AdapterChoice::from_env().unwrap();
    choice.max_binding_override = Some(4096);
    let g = Gpu::new(&choice).unwrap();
    use samatcher::backend::*;
    let x = g.upload(&[2, 4096], &vec![1.0; 8192]).unwrap();
    let w = g.upload(&[4, 4096], &vec![1.0; 16384]).unwrap();
    let e = g
        .linear(&x, &w, None, Act::None, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("storage-binding limit"), "{e}");
    // Windowed attention on a rolled grid whose one batch item exceeds the limit.
    let qkv = g.upload(&[1, 16, 16, 12], &vec![0.5; 3072]).unwrap();
    let spec = AttnSpec {
        reduced: false,
        heads: 1,
        head_dim: 4,
        scale: AttnScale::Dot(0.5),
        rope: None,
        mask: None,
    };
    let grid = WinGrid {
        h: 16,
        w: 16,
        ws: 4,
    };
    let win = WindowAttn {
        batch: 1,
        q: grid,
        kv: grid,
        shift: 2,
        q_pool: false,
        pad: None,
    };
    let e = g
        .window_attention(
            Qkv::new(
                Cols::new(&qkv, 0, 4),
                Cols::new(&qkv, 4, 4),
                Cols::new(&qkv, 8, 4),
            ),
            &spec,
            &win,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("storage-binding limit"), "{e}");
}

/// Every GEMM variant forced device-wide, as `SAMATCHER_GEMM` does, on random sizes (the
/// per-case forcing of the table is covered above). `coop` on an adapter without cooperative
/// matrices refuses to open, with the reason; an unknown value is an error naming the valid
/// ones.
#[test]
fn every_gemm_variant_matches_cpu() {
    let Some(g0) = gpu() else { return };
    let e = GemmChoice::parse("tilde")
        .expect_err("unknown SAMATCHER_GEMM value")
        .to_string();
    assert!(
        e.contains("tilde") && e.contains("tiled, subgroup, simt, direct, coop"),
        "{e}"
    );
    let coop = g0.info.coop_unsupported();
    // The mesa-coop pass of scripts/test.sh must really run the coop kernel.
    let _ = support::coop_or_skip(&g0, "coop GEMM");
    println!(
        "{}: cooperative matrices {:?}, coop GEMM: {}",
        g0.adapter_name(),
        g0.info.coop_configs,
        coop.as_deref().unwrap_or("supported")
    );
    let s = seed();
    for (name, v) in GemmChoice::ALL {
        let mut choice = AdapterChoice::from_env().unwrap();
        choice.gemm = Some(v);
        let opened = Gpu::new(&choice);
        if v == GemmChoice::Coop {
            if let Some(why) = &coop {
                let e = opened
                    .err()
                    .expect("coop forced without support")
                    .to_string();
                assert!(e.contains("coop") && e.contains(why.as_str()), "{e}");
                let e = g0.set_gemm_choice(Some(v)).unwrap_err().to_string();
                assert!(e.contains(why.as_str()), "{e}");
                println!("gemm variant coop: not supported here ({why})");
                continue;
            }
        }
        let g = opened.expect("adapter opened above");
        assert_eq!(g.gemm_choice(), Some(v));
        let mut list: Vec<Case> = random_cases(s)
            .into_iter()
            .filter(|c| c.family() == Family::Gemm && c.gemm.is_none() && !c.f16_weight)
            .collect();
        if v == GemmChoice::Coop {
            list = list.iter().map(|c| forced(c, v)).collect();
            for c in &mut list {
                c.gemm = None; // device-wide, not per case
            }
        }
        println!("gemm variant {name} (device-wide): seed {s}");
        run_all(&g, &list, s);
    }
}

/// Every attention variant forced device-wide, as `SAMATCHER_ATTN` does, on the attention
/// cases of a random round (the per-case forcing of the tables is covered above), plus the
/// model's Hiera / fuser window shapes with small-window packing. `coop` on an adapter without
/// cooperative matrices refuses to open, with the reason; an unknown value is an error naming
/// the valid ones.
#[test]
fn every_attention_variant_matches_cpu() {
    let Some(g0) = gpu() else { return };
    let e = AttnChoice::parse("flash")
        .expect_err("unknown SAMATCHER_ATTN value")
        .to_string();
    assert!(
        e.contains("flash") && e.contains("scalar, subgroup, simt, coop"),
        "{e}"
    );
    let coop = g0.info.coop_unsupported();
    let _ = support::coop_or_skip(&g0, "coop attention");
    let s = seed();
    for (name, v) in AttnChoice::ALL {
        let mut choice = AdapterChoice::from_env().unwrap();
        choice.attn = Some(v);
        let opened = Gpu::new(&choice);
        if v == AttnChoice::Coop {
            if let Some(why) = &coop {
                let e = opened
                    .err()
                    .expect("coop forced without support")
                    .to_string();
                assert!(
                    e.contains("SAMATCHER_ATTN=coop") && e.contains(why.as_str()),
                    "{e}"
                );
                let e = g0.set_attn_choice(Some(v)).unwrap_err().to_string();
                assert!(e.contains(why.as_str()), "{e}");
                println!("attention variant coop: not supported here ({why})");
                continue;
            }
        }
        let g = opened.expect("adapter opened above");
        assert_eq!(g.attn_choice(), Some(v));
        if v == AttnChoice::Subgroup && samatcher::kernels::attention::variant(&g, 72).choice() != v
        {
            println!("attention variant subgroup: not supported here (no 8-lane subgroups)");
            continue;
        }
        let mut list: Vec<Case> = random_cases(s)
            .into_iter()
            .filter(|c| c.family() == Family::Attention && c.attn.is_none())
            .collect();
        // Packed small windows (4×4 and 5×5 tokens, padded, shifted, masked), q-pool.
        list.push(
            WinCase::new(2, (20, 12, 4), 2, 16)
                .shift(2)
                .fuser(true)
                .mask(true)
                .case(),
        );
        list.push(WinCase::new(1, (23, 17, 5), 1, 24).pad(true).case());
        list.push(WinCase::new(1, (32, 32, 8), 2, 72).q_pool(true).case());
        if v == AttnChoice::Coop {
            for c in &mut list {
                c.tol = c.tol.max(samatcher::validate::attn_coop_tol(&c.op));
            }
        }
        if g.info.adapter.device_type == samatcher::gpu::device::DeviceKind::Cpu {
            // On CPU adapters the longest key streams the loop budget admits (subgroup: keys
            // straight from K, and prepared with RoPE; scalar) run; one tile more is refused
            // with the reason, not cut short.
            let long = samatcher::validate::long_stream_cases(v, 72);
            for pair in long.chunks(2) {
                run_all(&g, &pair[..1], s);
                let o = samatcher::validate::run_case(&g, &Cpu::new(), &pair[1], s);
                assert!(
                    !o.pass && o.note.contains("loop limit") && o.note.contains("at most"),
                    "{}: {}",
                    o.label,
                    o.note
                );
                println!("{}: refused ({})", o.label, o.note);
            }
        }
        // Every case runs the forced variant, except where that variant has no kernel for the
        // case's head dim on this adapter (its rows or tiles exceed the workgroup memory, e.g.
        // the subgroup kernel at head dim 128 in 32 KiB): it then falls back to the scalar
        // kernel, which `validate` reports as "not supported here". Those limits only grow
        // with the head dim, so every served head dim lies below every refused one, and the
        // model's head dims (≤ 72, the packed windows above) are always served.
        let (mut served, mut refused) = (Vec::new(), Vec::new());
        for c in &list {
            let dh = samatcher::validate::attn_head_dim(&c.op).expect("attention cases only");
            let got = samatcher::kernels::attention::variant(&g, dh).choice();
            if got == v {
                served.push(dh);
            } else {
                assert_eq!(got, AttnChoice::Scalar, "{}: forced {name}", c.label);
                refused.push(dh);
            }
        }
        if let (Some(hi), Some(lo)) = (served.iter().max(), refused.iter().min()) {
            assert!(hi < lo, "{name}: head dim {lo} falls back while {hi} runs");
        }
        assert!(
            refused.iter().all(|&d| d > 72),
            "{name}: a model head dim falls back: {refused:?}"
        );
        if !refused.is_empty() {
            println!("attention variant {name}: head dims {refused:?} not supported here (scalar)");
        }
        println!("attention variant {name} (device-wide): seed {s}");
        run_all(&g, &list, s);
    }
}

/// Both implicit-GEMM convolution variants (subgroup: CPU adapters; workgroup: GPUs, forced here
/// through `SAMATCHER_GEMM`, whose choice they follow) and the 1×1 convolutions on each forced
/// GEMM variant: the conv cases of the table and random sizes against the CPU reference.
#[test]
fn both_conv_variants_match_cpu() {
    if gpu().is_none() {
        return;
    }
    let s = seed();
    // `simt` and `direct` too: a 1×1 convolution runs on the forced GEMM variant.
    for v in [
        GemmChoice::Tiled,
        GemmChoice::Subgroup,
        GemmChoice::Simt,
        GemmChoice::Direct,
    ] {
        let mut choice = AdapterChoice::from_env().unwrap();
        choice.gemm = Some(v);
        let g = Gpu::new(&choice).expect("adapter opened above");
        let mut list: Vec<Case> = cases(false)
            .into_iter()
            .filter(|c| c.family() == Family::Conv)
            .collect();
        for k in 0..4 {
            list.extend(
                random_cases(s.wrapping_add(k))
                    .into_iter()
                    .filter(|c| c.family() == Family::Conv),
            );
        }
        println!("conv variant {}: seed {s}", v.name());
        run_all(&g, &list, s);
    }
}

/// f16 tensors: a download converts to f32 (exactly the f16-rounded values), a value beyond
/// f16's range is refused at upload, and an f16 operand where a kernel reads f32 (an
/// activation op, the GEMM's A, a matmul output slot) is a clear error naming the dtypes,
/// never garbage. Without SHADER_F16 the upload itself is refused.
#[test]
fn f16_tensors_convert_and_mismatches_are_errors() {
    use samatcher::backend::*;
    let Some(g) = gpu() else { return };
    let data: Vec<f32> = (0..37).map(|i| (i as f32 - 18.3) * 0.731).collect();
    if !g.info.shader_f16 {
        let e = g.upload_f16(&[37], &data).unwrap_err().to_string();
        assert!(e.contains("SHADER_F16"), "{e}");
        return;
    }
    let t = g.upload_f16(&[37], &data).unwrap();
    assert_eq!(t.dtype(), samatcher::gpu::DType::F16);
    assert_eq!(t.bytes(), 74);
    let back = g.download(&t).unwrap();
    let want: Vec<f32> = data
        .iter()
        .map(|&v| half::f16::from_f32(v).to_f32())
        .collect();
    assert_eq!(back, want);
    let e = g.upload_f16(&[2], &[1.0, 70000.0]).unwrap_err().to_string();
    assert!(e.contains("70000") && e.contains("f16"), "{e}");
    // Activation ops read f32 only.
    let e = g.unary(&t, Act::Gelu).unwrap_err().to_string();
    assert!(e.contains("f16") && e.contains("wrong dtype"), "{e}");
    let t2 = g.reshape(&t, &[1, 37]).unwrap();
    let e = g.permute(&t2, &[1, 0]).unwrap_err().to_string();
    assert!(e.contains("wrong dtype"), "{e}");
    // The GEMM's A must be f32; its B (the weight) may be f16.
    let w = g.upload_f16(&[5, 8], &[0.25; 40]).unwrap();
    let x = g.upload(&[3, 8], &[1.0; 24]).unwrap();
    let e = g
        .linear(&w, &w, None, Act::None, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("binding 0") && e.contains("wrong dtype"), "{e}");
    let y = g.linear(&x, &w, None, Act::None, None).unwrap();
    assert_eq!(g.download(&y).unwrap(), vec![2.0; 15]);
    // A conv's input must be f32.
    let cw = g.upload_f16(&[2, 1, 1, 1], &[1.0, 2.0]).unwrap();
    let cx = g.upload_f16(&[1, 1, 2, 2], &[1.0; 4]).unwrap();
    let e = g
        .conv2d(&cx, &ConvSpec::new(&cw, None, 1, 0), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("wrong dtype"), "{e}");
}

/// A permute that moves only size-1 axes keeps the element order: the GPU returns the same
/// storage under the new shape (no copy) and the values equal the CPU permute; a permute that
/// moves a longer axis still copies.
#[test]
fn permute_of_size_one_axes_is_a_view() {
    use samatcher::backend::Backend;
    let Some(g) = gpu() else {
        return;
    };
    let cpu = Cpu::new();
    let s = seed();
    println!("seed {s}");
    let mut x = s | 1;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    };
    for (shape, perm, view) in [
        (vec![2, 1, 7], vec![1, 0, 2], true),
        (vec![1, 3, 1, 5], vec![2, 0, 1, 3], true),
        (vec![2, 3, 1, 5], vec![0, 2, 1, 3], true),
        (vec![2, 1, 7], vec![2, 1, 0], false),
        (vec![1, 3, 5], vec![0, 2, 1], false),
    ] {
        let n: usize = shape.iter().product();
        let d: Vec<f32> = (0..n).map(|_| next()).collect();
        let xg = g.upload(&shape, &d).unwrap();
        let yg = g.permute(&xg, &perm).unwrap();
        let yc = cpu
            .permute(&cpu.upload(&shape, &d).unwrap(), &perm)
            .unwrap();
        use samatcher::backend::TensorLike;
        assert_eq!(yg.shape(), yc.shape(), "{shape:?} {perm:?}");
        assert_eq!(
            g.download(&yg).unwrap(),
            yc.data(),
            "{shape:?} permuted by {perm:?}"
        );
        assert_eq!(yg.same_storage(&xg), view, "{shape:?} {perm:?}: view");
    }
}

/// A conv2d weight from `upload_param(.., ConvWeight)` is packed on the host (the model's
/// path); a dense upload is packed on the device by `conv_pack`. Both feed the same conv kernel,
/// so the outputs agree bit for bit (f32 and f16 weights, 3×3 and 7×7/4). The packed tensor is
/// refused by every other use: download, reshape, conv_transpose2x2 and linear name the problem.
#[test]
fn packed_conv_weights_match_device_packing_and_are_refused_elsewhere() {
    use samatcher::backend::{Backend, ParamRole};
    use samatcher::gpu::DType;
    use samatcher::kernels::conv::upload_packed;
    let Some(g) = gpu() else { return };
    let s = seed();
    println!("seed {s} on {}", g.adapter_name());
    let data = |n: usize, k: u64| -> Vec<f32> {
        let mut r = s.wrapping_add(k) | 1;
        (0..n)
            .map(|_| {
                r ^= r << 13;
                r ^= r >> 7;
                r ^= r << 17;
                (r >> 40) as f32 / (1u64 << 24) as f32 - 0.5
            })
            .collect()
    };
    // (x shape, w shape, stride, pad): the HQ mask-feature 3×3 (sliding taps), an odd-width
    // 3×3 and O % 4 != 0 (per-column taps, pad rows), the patch embedding 7×7/4.
    let shapes: [([usize; 4], [usize; 4], usize, usize); 3] = [
        ([2, 8, 16, 24], [12, 8, 3, 3], 1, 1),
        ([1, 5, 9, 11], [7, 5, 3, 3], 1, 1),
        ([1, 3, 35, 29], [24, 3, 7, 7], 4, 3),
    ];
    for (i, (xs, ws, stride, pad)) in shapes.into_iter().enumerate() {
        let xd = data(xs.iter().product(), 10 * i as u64);
        let wd = data(ws.iter().product(), 10 * i as u64 + 1);
        let x = g.upload(&xs, &xd).unwrap();
        for dt in [DType::F32, DType::F16] {
            if dt == DType::F16 && !g.info.shader_f16 {
                println!("{ws:?} f16: not supported here (no SHADER_F16)");
                continue;
            }
            let dense = match dt {
                DType::F32 => g.upload(&ws, &wd).unwrap(),
                DType::F16 => g.upload_f16(&ws, &wd).unwrap(),
            };
            let packed = upload_packed(&g, &ws, &wd, dt).unwrap();
            let a = g
                .download(
                    &g.conv2d(&x, &ConvSpec::new(&dense, None, stride, pad), None)
                        .unwrap(),
                )
                .unwrap();
            let b = g
                .download(
                    &g.conv2d(&x, &ConvSpec::new(&packed, None, stride, pad), None)
                        .unwrap(),
                )
                .unwrap();
            assert!(
                a.iter().all(|v| v.is_finite()),
                "{ws:?} {dt}: non-finite output"
            );
            assert!(
                a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits()),
                "{ws:?} {dt}: device-packed and host-packed weights differ"
            );
            println!(
                "{ws:?} {dt}: device and host packing agree on {} outputs",
                a.len()
            );
        }
    }
    // A 2×2 conv2d weight (8, 4, 2, 2) has the shape of a conv_transpose2x2 weight (I = 8,
    // O = 4), so only its layout can refuse it there.
    let w = g
        .upload_param(&[8, 4, 2, 2], &data(128, 99), ParamRole::ConvWeight)
        .unwrap();
    for e in [
        g.download(&w).unwrap_err(),
        g.reshape(&w, &[8, 16]).unwrap_err(),
        g.conv_transpose2x2(
            &g.upload(&[1, 8, 4, 4], &data(128, 7)).unwrap(),
            &w,
            None,
            None,
        )
        .unwrap_err(),
    ] {
        let e = e.to_string();
        assert!(e.contains("pre-packed conv weight"), "{e}");
        println!("refused: {e}");
    }
    // A 1×1 conv weight stays dense (it runs as a plain GEMM over it).
    let w1 = g
        .upload_param(&[8, 4, 1, 1], &data(32, 98), ParamRole::ConvWeight)
        .unwrap();
    assert_eq!(g.download(&w1).unwrap().len(), 32);
}

/// `Gpu::precompile` plans on its own thread only: the planned ops are collected, not run (their
/// output stays poisoned), while another thread's ops on the same device run as always; the
/// planned pipelines exist afterwards, and running the ops then creates none.
#[test]
fn precompile_plans_only_its_own_thread() {
    use samatcher::backend::Backend;
    let Some(g) = gpu() else { return };
    let x: Vec<f32> = (0..4096).map(|i| i as f32 * 0.25 - 3.0).collect();
    let t = g.upload(&[64, 64], &x).unwrap();
    let mut planned_out = Vec::new();
    let pre = g
        .precompile(&mut || {
            g.poison_free_buffers(f32::NAN)?;
            let y = g.softmax(&t)?;
            // Another thread meanwhile: its op runs and is exact.
            std::thread::scope(|s| {
                s.spawn(|| {
                    let z = g.download(&g.affine(&t, 2.0, 1.0).unwrap()).unwrap();
                    assert!(z.iter().zip(&x).all(|(a, b)| *a == 2.0 * b + 1.0));
                })
                .join()
                .unwrap();
            });
            planned_out = g.download(&y)?;
            Ok(())
        })
        .unwrap();
    // Its output is still the poison (or a fresh buffer's zeros): softmax gives neither.
    assert!(
        planned_out.iter().all(|v| v.is_nan() || *v == 0.0),
        "a planned op ran"
    );
    assert!(pre.pipelines >= 1, "{pre:?}");
    let n = g.pipeline_count();
    let y = g.download(&g.softmax(&t).unwrap()).unwrap();
    assert!(y.iter().all(|v| v.is_finite()));
    assert_eq!(
        g.pipeline_count(),
        n,
        "softmax's pipeline was not precompiled"
    );
    println!("{pre:?}");
}
