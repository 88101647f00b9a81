//! `cargo bench --bench kernels`: every kernel of the validation table on the chosen adapter
//! (median of N after warm-up): ms, GFLOP/s, GB/s. `SAMATCHER_BENCH_FULL=1` adds the official
//! model's largest shapes; `SAMATCHER_BENCH_ITERS` sets N (default 5);
//! `SAMATCHER_BENCH_ONLY=TEXT` runs only the rows whose label contains TEXT.

use samatcher::gpu::Gpu;
use samatcher::validate::{bench_case, cases};

fn main() {
    let gpu = match Gpu::from_env() {
        Ok(g) => g,
        Err(e) => {
            eprintln!("no adapter: {e}");
            std::process::exit(1);
        }
    };
    let iters = std::env::var("SAMATCHER_BENCH_ITERS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let full = std::env::var("SAMATCHER_BENCH_FULL").is_ok();
    println!("adapter: {}", gpu.adapter_name());
    let peak = samatcher::gpu::roofline::peak(&gpu.info.adapter.name, None, None);
    println!(
        "{:<12} {:<58} {:>10} {:>9} {:>9} {:>12}",
        "kernel", "shape", "median ms", "GFLOP/s", "GB/s", "bytes"
    );
    let only = std::env::var("SAMATCHER_BENCH_ONLY").ok();
    for c in cases(full)
        .into_iter()
        .filter(|c| only.as_deref().is_none_or(|t| c.label.contains(t)))
    {
        match bench_case(&gpu, &c, iters, peak.as_ref()) {
            Ok(r) => println!(
                "{:<12} {:<58} {:>10.3} {:>9.2} {:>9.2} {:>12}",
                r.kernel, r.label, r.median_ms, r.gflops, r.gbps, r.bytes
            ),
            Err(e) => println!("{:<12} {:<58} error: {e}", c.kernel(), c.label),
        }
    }
}
