//! `cargo bench --bench cpu`: the CPU backend's GEMM (`linear`, weights uploaded as the model
//! does, with `ParamRole::LinearWeight`) and attention at the official model's shapes (Hiera-L
//! at 1024²: qkv / fc1 / fc2 of each stage, windowed and global attention). Median of N
//! (`SAMATCHER_BENCH_ITERS`, default 5) after one warm-up; GFLOP/s. Each linear row also times
//! the `gemm` crate on the same product (plain `x·Wᵀ`, no epilogue; the CPU backend's fallback
//! GEMM), the two runs interleaved iteration by iteration so load drift hits both alike.
//! Threads: `SAMATCHER_THREADS` (default every core). `SAMATCHER_BENCH_ONLY=TEXT` runs only the
//! rows whose label contains TEXT.
//!
//! `% peak` is against this CPU's peak measured first, on every thread at once: a loop of
//! independent register-only `vfmadd231ps` (16 chains, zmm where the CPU has AVX-512F, else
//! ymm) for f32, and of `vdpbf16ps` for the bf16 rows (`--precision bf16`'s GEMM, CPUs with
//! AVX512_BF16), so the figure needs no clock rate or core count guess. The linear rows then run
//! again in bf16 where the CPU has AVX512_BF16.

use std::time::Instant;

use samatcher::backend::{mlp_composed, Act, AttnScale, AttnSpec, Ln, Mlp, ParamRole, Qkv};
use samatcher::cpu::{init_threads, Cpu, CpuTensor};
use samatcher::Backend;

fn rnd(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(6364136223846793005) | 1;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

fn tensor(shape: &[usize], seed: u64) -> CpuTensor {
    let n = shape.iter().product();
    CpuTensor::from_vec(shape, rnd(n, seed)).expect("shape")
}

fn time<F: FnMut()>(iters: usize, mut f: F) -> (f64, f64) {
    f();
    let mut t: Vec<f64> = (0..iters)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    (t[t.len() / 2], t[0])
}

/// CPU time of this process (all threads), seconds; 0 where the clock is missing.
fn cpu_time() -> f64 {
    #[cfg(unix)]
    {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: a plain clock query into a local.
        if unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) } == 0 {
            return ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9;
        }
    }
    0.0
}

/// Medians of `f` and `g`, run alternately (one warm-up each): `(wall f, wall g, cpu f, cpu g)`
/// (the CPU-time medians show the per-core speed even when other processes share the cores).
fn time2<F: FnMut(), G: FnMut()>(iters: usize, mut f: F, mut g: G) -> [f64; 4] {
    f();
    g();
    let mut t: [Vec<f64>; 4] = Default::default();
    for _ in 0..iters {
        let (s, c) = (Instant::now(), cpu_time());
        f();
        t[0].push(s.elapsed().as_secs_f64());
        t[2].push(cpu_time() - c);
        let (s, c) = (Instant::now(), cpu_time());
        g();
        t[1].push(s.elapsed().as_secs_f64());
        t[3].push(cpu_time() - c);
    }
    t.map(|mut t| {
        t.sort_by(|a, b| a.total_cmp(b));
        t[t.len() / 2]
    })
}

/// `c = x (m×k) · wᵀ` on the `gemm` crate, all threads.
fn gemm_crate(x: &[f32], w: &[f32], c: &mut [f32], m: usize, n: usize, k: usize) {
    let threads = rayon::current_num_threads();
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: x is m×k row-major, w is n×k row-major (read as its k×n transpose), c is m×n.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

/// Register-only multiply-add throughput of every thread at once, GFLOP/s (a multiply-add is
/// 2 FLOP; a `vdpbf16ps` lane does two of them): f32 FMA and, where the CPU has it, bf16 dot.
fn peaks() -> (f64, Option<f64>) {
    use rayon::prelude::*;
    const N: u64 = 20_000_000;
    let run = |bf16: bool| -> f64 {
        let t = Instant::now();
        let threads = rayon::current_num_threads();
        let flop: f64 = (0..threads)
            .into_par_iter()
            .map(|_| fma_loop(N, bf16))
            .sum();
        flop / t.elapsed().as_secs_f64() / 1e9
    };
    let f32p = (0..3).map(|_| run(false)).fold(0f64, f64::max);
    let bf = has_bf16().then(|| (0..3).map(|_| run(true)).fold(0f64, f64::max));
    (f32p, bf)
}

fn has_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bf16");
    #[allow(unreachable_code)]
    false
}

/// `iters` rounds of 16 independent multiply-adds on one thread; returns the FLOPs done.
fn fma_loop(iters: u64, bf16: bool) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::is_x86_feature_detected as has;
        // SAFETY: each variant runs only where its CPU features were detected.
        unsafe {
            if bf16 {
                return dp_zmm(iters);
            }
            if has!("avx512f") {
                return fma_zmm(iters);
            }
            if has!("avx2") && has!("fma") {
                return fma_ymm(iters);
            }
        }
    }
    let _ = bf16;
    // Scalar fallback: one chain per lane the compiler may vectorise.
    let mut a = [1.0f32; 16];
    for _ in 0..iters {
        for v in &mut a {
            *v = v.mul_add(0.999_999, 1e-7);
        }
    }
    std::hint::black_box(a);
    (iters * 16 * 2) as f64
}

#[cfg(target_arch = "x86_64")]
macro_rules! chains {
    ($iters:expr, $init:expr, $step:expr, $lanes:expr, $flop_per_lane:expr) => {{
        let mut acc = [$init; 16];
        for _ in 0..$iters {
            for a in acc.iter_mut() {
                *a = $step(*a);
            }
        }
        std::hint::black_box(&acc);
        ($iters * 16 * $lanes * $flop_per_lane) as f64
    }};
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_zmm(iters: u64) -> f64 {
    use std::arch::x86_64::*;
    let (m, c) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    chains!(
        iters,
        _mm512_set1_ps(1.0),
        |a| _mm512_fmadd_ps(a, m, c),
        16,
        2
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_ymm(iters: u64) -> f64 {
    use std::arch::x86_64::*;
    let (m, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    chains!(
        iters,
        _mm256_set1_ps(1.0),
        |a| _mm256_fmadd_ps(a, m, c),
        8,
        2
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn dp_zmm(iters: u64) -> f64 {
    use std::arch::x86_64::*;
    let x = _mm512_cvtne2ps_pbh(_mm512_set1_ps(1e-3), _mm512_set1_ps(1e-3));
    chains!(
        iters,
        _mm512_setzero_ps(),
        |a| _mm512_dpbf16_ps(a, x, x),
        16,
        4
    )
}

fn main() {
    let threads = match init_threads(None) {
        Ok(n) => n,
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(2);
        }
    };
    let iters = std::env::var("SAMATCHER_BENCH_ITERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let only = std::env::var("SAMATCHER_BENCH_ONLY").unwrap_or_default();
    let (peak, peak_bf16) = peaks();
    println!(
        "measured peak, {threads} threads: f32 FMA {peak:.0} GFLOP/s{}",
        peak_bf16
            .map(|p| format!(", bf16 dot (vdpbf16ps) {p:.0} GFLOP/s"))
            .unwrap_or_default()
    );
    // Hiera-L at 1024²: tokens per image and width per stage (qkv = 3·dim, mlp = 4·dim).
    let stages = [
        (65536usize, 144usize),
        (16384, 288),
        (4096, 576),
        (1024, 1152),
        // The fuser: both views' 64×64 tokens, width 256 (every block).
        (8192, 256),
    ];
    let precisions = [
        Some((samatcher::gpu::Precision::F32, peak)),
        peak_bf16.map(|p| (samatcher::gpu::Precision::Bf16, p)),
    ];
    for (precision, peak) in precisions.into_iter().flatten() {
        let cpu = Cpu::new()
            .with_precision(precision)
            .expect("a CPU precision");
        println!("{} (median of {iters})", cpu.name());
        println!(
            "{:<26} {:>24} {:>9} {:>8} {:>6} {:>10} | {:>8} {:>10}",
            "linear (fused epilogue)",
            "shape",
            "median ms",
            "GFLOP/s",
            "% peak",
            "GF/cpu-s",
            "gemm GF/s",
            "GF/cpu-s"
        );
        for (si, &(m, c)) in stages.iter().enumerate() {
            let x = tensor(&[m, c], 1);
            let h = tensor(&[m, 4 * c], 2);
            for (name, xin, n, k, act) in [
                ("qkv", &x, 3 * c, c, Act::None),
                ("fc1 (+GELU)", &x, 4 * c, c, Act::Gelu),
                ("fc2", &h, c, 4 * c, Act::None),
            ] {
                let label = if si < 4 {
                    format!("linear stage{} {name}", si + 1)
                } else {
                    format!("linear fuser {name}")
                };
                if !label.contains(&only) {
                    continue;
                }
                let wv = rnd(n * k, 3);
                let w = cpu
                    .upload_param(&[n, k], &wv, ParamRole::LinearWeight)
                    .expect("upload");
                let b = tensor(&[n], 4);
                let mut cbuf = vec![0f32; m * n];
                let [med, med_g, cpu, cpu_g] = time2(
                    iters,
                    || {
                        let y = cpu.linear(xin, &w, Some(&b), act, None).expect("linear");
                        std::hint::black_box(y);
                    },
                    || {
                        gemm_crate(xin.data(), &wv, &mut cbuf, m, n, k);
                        std::hint::black_box(&cbuf);
                    },
                );
                let fl = 2.0 * (m * n * k) as f64;
                println!(
                    "{:<26} {:>24} {:>9.2} {:>8.1} {:>6.1} {:>10.1} | {:>8.1} {:>10.1}",
                    label,
                    format!("{m}x{k}·{k}x{n}"),
                    med * 1e3,
                    fl / med / 1e9,
                    100.0 * fl / med / 1e9 / peak,
                    fl / cpu / 1e9,
                    fl / med_g / 1e9,
                    fl / cpu_g / 1e9
                );
            }
        }
    }
    // The blocks' MLP (`Backend::mlp`: LayerNorm → fc1 + GELU → fc2 + residual) fused row
    // block by row block against its composition, alternated call by call, per precision.
    for (precision, peak) in precisions.into_iter().flatten() {
        let cpu = Cpu::new()
            .with_precision(precision)
            .expect("a CPU precision");
        println!(
            "{:<28} {:>22} {:>9} {:>11} {:>8} {:>8} {:>6}  ({})",
            "mlp (LN, fc1+GELU, fc2+res)",
            "rows x dim -> hidden",
            "fused ms",
            "composed ms",
            "fused/c",
            "GFLOP/s",
            "% peak",
            cpu.name()
        );
        for (si, &(m, c)) in stages.iter().enumerate() {
            let label = if si < 4 {
                format!("mlp stage{}", si + 1)
            } else {
                "mlp fuser".to_string()
            };
            if !label.contains(&only) {
                continue;
            }
            let x = tensor(&[m, c], 5);
            let weight = |n: usize, k: usize, seed: u64| {
                cpu.upload_param(&[n, k], &rnd(n * k, seed), ParamRole::LinearWeight)
                    .expect("upload")
            };
            let (w1, w2) = (weight(4 * c, c, 6), weight(c, 4 * c, 7));
            let (b1, b2) = (tensor(&[4 * c], 8), tensor(&[c], 9));
            let (g, beta) = (tensor(&[c], 10), tensor(&[c], 11));
            let mlp = Mlp {
                ln: Some(Ln::new(&g, &beta, 1e-6)),
                w1: &w1,
                b1: Some(&b1),
                act: Act::Gelu,
                w2: &w2,
                b2: Some(&b2),
            };
            let [fused, composed, _, _] = time2(
                iters,
                || {
                    std::hint::black_box(cpu.mlp(&x, &mlp, Some(&x)).expect("mlp"));
                },
                || {
                    std::hint::black_box(mlp_composed(&cpu, &x, &mlp, Some(&x)).expect("mlp"));
                },
            );
            let fl = 2.0 * 2.0 * (m * c * 4 * c) as f64;
            println!(
                "{:<28} {:>22} {:>9.2} {:>11.2} {:>8.3} {:>8.1} {:>6.1}",
                label,
                format!("{m}x{c} -> {}", 4 * c),
                fused * 1e3,
                composed * 1e3,
                fused / composed,
                fl / fused / 1e9,
                100.0 * fl / fused / 1e9 / peak
            );
        }
    }
    // Convolutions of the pair step (f32 in every precision: the decoder stays f32): the
    // HQ mask-feature 3×3 convs at S/4 on both views, and the trunk's patch embedding.
    {
        let cpu = Cpu::new();
        println!(
            "{:<34} {:>28} {:>10} {:>10} {:>9} {:>6}",
            "conv2d (f32)", "shape", "median ms", "min ms", "GFLOP/s", "% peak"
        );
        for (label, n, ci, hw, co, k, stride, pad) in [
            (
                "conv decoder hq 3x3 32->64",
                2usize,
                32usize,
                256usize,
                64usize,
                3usize,
                1usize,
                1usize,
            ),
            ("conv decoder hq 3x3 64->32", 2, 64, 256, 32, 3, 1, 1),
            ("conv trunk patch 7x7/4 3->144", 2, 3, 1024, 144, 7, 4, 3),
        ] {
            if !label.contains(&only) {
                continue;
            }
            let x = tensor(&[n, ci, hw, hw], 6);
            let w = cpu
                .upload_param(
                    &[co, ci, k, k],
                    &rnd(co * ci * k * k, 7),
                    ParamRole::ConvWeight,
                )
                .expect("upload");
            let b = tensor(&[co], 8);
            let spec = samatcher::backend::ConvSpec::new(&w, Some(&b), stride, pad);
            let (med, min) = time(iters, || {
                let y = cpu.conv2d(&x, &spec, None).expect("conv2d");
                std::hint::black_box(y);
            });
            let o = (hw + 2 * pad - k) / stride + 1;
            let fl = 2.0 * (n * co * o * o * ci * k * k) as f64;
            println!(
                "{:<34} {:>28} {:>10.2} {:>10.2} {:>9.1} {:>6.1}",
                label,
                format!("{n}x{ci}x{hw}² k{k} s{stride} → {co}"),
                med * 1e3,
                min * 1e3,
                fl / med / 1e9,
                100.0 * fl / med / 1e9 / peak
            );
        }
    }
    // Attention in f32 and, where the CPU has AVX512_BF16, as the trunk's runs in bf16
    // precision (`AttnSpec::reduced`: bf16 products, f32 softmax; `docs/NUMERICS.md`), the two
    // timed interleaved iteration by iteration so load drift hits both alike.
    {
        let f32_cpu = Cpu::new();
        let bf16_cpu = peak_bf16.and_then(|_| {
            Cpu::new()
                .with_precision(samatcher::gpu::Precision::Bf16)
                .ok()
        });
        println!(
            "{:<34} {:>22} {:>9} {:>8} {:>6} | {:>9} {:>8} {:>6} {:>9}",
            "attention (f32 | bf16 products)",
            "shape",
            "median ms",
            "GFLOP/s",
            "% peak",
            "bf16 ms",
            "GFLOP/s",
            "% peak",
            "bf16/f32"
        );
        // Attention: (groups, tokens per group, width, heads) of the trunk's windowed blocks per
        // stage and of its global blocks.
        for (label, g, n, w, heads) in [
            ("attn stage1 window 8", 1024usize, 64usize, 144usize, 2usize),
            ("attn stage2 window 4 (q-pool in)", 1024, 16, 288, 4),
            ("attn stage3 window 16", 16, 256, 576, 8),
            ("attn stage3 global", 1, 4096, 576, 8),
            ("attn stage4 window 8", 16, 64, 1152, 16),
            // The fuser's 8×8 windows over both views (heads 8, 16, 32, 64 by stage): f32 in
            // every precision, its bf16 column for comparison only.
            ("attn fuser window 8 h8", 128, 64, 256, 8),
            ("attn fuser window 8 h64", 128, 64, 256, 64),
        ] {
            if !label.contains(&only) {
                continue;
            }
            let qkv = tensor(&[g, n, 3 * w], 5);
            let d = w / heads;
            let spec = |reduced| AttnSpec {
                reduced,
                heads,
                head_dim: d,
                scale: AttnScale::Dot(1.0 / (d as f32).sqrt()),
                rope: None,
                mask: None,
            };
            let (f32_spec, bf16_spec) = (spec(false), spec(true));
            let run = |cpu: &Cpu, spec: &AttnSpec<'_, CpuTensor>| {
                let y = cpu
                    .attention(Qkv::packed(&qkv, w), spec)
                    .expect("attention");
                std::hint::black_box(y);
            };
            let fl = 4.0 * (g * n * n * w) as f64;
            let shape = format!("{g}x{n}x{w} h{heads}");
            match (&bf16_cpu, peak_bf16) {
                (Some(bcpu), Some(bpeak)) => {
                    let [med, med_b, _, _] =
                        time2(iters, || run(&f32_cpu, &f32_spec), || run(bcpu, &bf16_spec));
                    println!(
                        "{:<34} {:>22} {:>9.2} {:>8.1} {:>6.1} | {:>9.2} {:>8.1} {:>6.1} {:>9.2}",
                        label,
                        shape,
                        med * 1e3,
                        fl / med / 1e9,
                        100.0 * fl / med / 1e9 / peak,
                        med_b * 1e3,
                        fl / med_b / 1e9,
                        100.0 * fl / med_b / 1e9 / bpeak,
                        med_b / med
                    );
                }
                _ => {
                    let (med, _) = time(iters, || run(&f32_cpu, &f32_spec));
                    println!(
                        "{:<34} {:>22} {:>9.2} {:>8.1} {:>6.1} |",
                        label,
                        shape,
                        med * 1e3,
                        fl / med / 1e9,
                        100.0 * fl / med / 1e9 / peak
                    );
                }
            }
        }
    }
    println!("threads: {threads}");
}
