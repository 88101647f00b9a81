//! `cargo bench --bench cpu`: the CPU backend's GEMM (`linear`) and attention at the official
//! model's shapes (Hiera-L at 1024²: qkv / fc1 / fc2 of each stage, windowed and global
//! attention). Median of N (`SAMATCHER_BENCH_ITERS`, default 5) after one warm-up; GFLOP/s.
//! Threads: `SAMATCHER_THREADS` (default every core).

use std::time::Instant;

use samatcher::backend::{Act, AttnScale, AttnSpec, Cols};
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
    let cpu = Cpu::new();
    println!("{} (median of {iters})", cpu.name());
    println!(
        "{:<34} {:>28} {:>10} {:>10} {:>9}",
        "op", "shape", "median ms", "min ms", "GFLOP/s"
    );
    // Hiera-L at 1024²: tokens per image and width per stage (qkv = 3·dim, mlp = 4·dim).
    let stages = [
        (65536usize, 144usize),
        (16384, 288),
        (4096, 576),
        (1024, 1152),
    ];
    for (si, &(m, c)) in stages.iter().enumerate() {
        let x = tensor(&[m, c], 1);
        let h = tensor(&[m, 4 * c], 2);
        for (name, xin, n, k, act) in [
            ("qkv", &x, 3 * c, c, Act::None),
            ("fc1 (+GELU)", &x, 4 * c, c, Act::Gelu),
            ("fc2", &h, c, 4 * c, Act::None),
        ] {
            let w = tensor(&[n, k], 3);
            let b = tensor(&[n], 4);
            let (med, min) = time(iters, || {
                let y = cpu.linear(xin, &w, Some(&b), act, None).expect("linear");
                std::hint::black_box(y);
            });
            let fl = 2.0 * (m * n * k) as f64;
            println!(
                "{:<34} {:>28} {:>10.2} {:>10.2} {:>9.1}",
                format!("linear stage{} {name}", si + 1),
                format!("{m}x{k} · {k}x{n}"),
                med * 1e3,
                min * 1e3,
                fl / med / 1e9
            );
        }
    }
    // Attention: (groups, tokens per group, width, heads) of the trunk's windowed blocks per
    // stage and of its global blocks.
    for (label, g, n, w, heads) in [
        ("attn stage1 window 8", 1024usize, 64usize, 144usize, 2usize),
        ("attn stage2 window 4 (q-pool in)", 1024, 16, 288, 4),
        ("attn stage3 window 16", 16, 256, 576, 8),
        ("attn stage3 global", 1, 4096, 576, 8),
        ("attn stage4 window 8", 16, 64, 1152, 16),
    ] {
        let qkv = tensor(&[g, n, 3 * w], 5);
        let d = w / heads;
        let spec = AttnSpec {
            heads,
            head_dim: d,
            scale: AttnScale::Dot(1.0 / (d as f32).sqrt()),
            rope: None,
            mask: None,
        };
        let (med, min) = time(iters, || {
            let y = cpu
                .attention(
                    Cols::new(&qkv, 0, w),
                    Cols::new(&qkv, w, w),
                    Cols::new(&qkv, 2 * w, w),
                    &spec,
                )
                .expect("attention");
            std::hint::black_box(y);
        });
        let fl = 4.0 * (g * n * n * w) as f64;
        println!(
            "{:<34} {:>28} {:>10.2} {:>10.2} {:>9.1}",
            label,
            format!("{g}x{n}x{w} h{heads}"),
            med * 1e3,
            min * 1e3,
            fl / med / 1e9
        );
    }
    println!("threads: {threads}");
}
