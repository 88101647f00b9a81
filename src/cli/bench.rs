//! `bench`: the kernel and whole-model benchmarks (GPU path, CPU backend, collections).

use std::path::PathBuf;
use web_time::Instant;

use clap::Args;

use super::forward::load_config;
use super::AdapterArgs;
use crate::backend::{Backend, TensorLike};
use crate::cpu::Cpu;
use crate::gpu::{profiler, roofline, Gpu};
use crate::model::random::{bench_images, random_weights};
use crate::model::{Config, SamMatcher, SingleAttn, WeightFile};
use crate::validate;
use crate::{Error, Result};

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[command(flatten)]
    pub adapter: AdapterArgs,
    /// The model's precision (`--model`); the other precision's weights and peak tensor bytes
    /// are reported too, where the adapter can run it.
    #[command(flatten)]
    pub precision: super::PrecisionArgs,
    /// Benchmark every kernel of the validation table.
    #[arg(long)]
    pub kernels: bool,
    /// Benchmark the whole model: a model file, or `random` for seeded random weights at the
    /// config given by `--config` (default: the tiny golden config).
    #[arg(long)]
    pub model: Option<String>,
    /// Model config JSON (for `--model random`, or to override the file's).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Use the official full config (1024², Hiera-L) for `--model random`.
    #[arg(long)]
    pub full: bool,
    /// Timed iterations (median reported).
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Include the largest real shapes in the kernel bench.
    #[arg(long)]
    pub full_shapes: bool,
    /// The adapter's peak f32 TFLOP/s, for the % of peak columns (default: the built-in table of
    /// common GPUs, matched by adapter name).
    #[arg(long)]
    pub peak_tflops: Option<f64>,
    /// The adapter's peak memory bandwidth in GB/s (default: the built-in table).
    #[arg(long)]
    pub peak_gbs: Option<f64>,
    /// Skip the CPU backend in the model bench.
    #[arg(long)]
    pub no_cpu: bool,
    /// One profiled GPU forward only (no warm-up, no repeats): for very slow adapters such as
    /// lavapipe at the full 1024² config. Its time includes pipeline compilation.
    #[arg(long)]
    pub once: bool,
    /// The CPU backend only (no adapter is opened, no GPU forward): load, per-stage times,
    /// median forward and peak RSS. Needs `--model`.
    #[arg(long, conflicts_with_all = ["kernels", "no_cpu", "once"], requires = "model")]
    pub cpu_only: bool,
    /// CPU backend threads (default: `SAMATCHER_THREADS`, else every core).
    #[arg(long)]
    pub threads: Option<usize>,
    /// A collection of N synthetic images: per-image embeddings + pair steps vs the per-pair
    /// path (images/s, pairs/s, wall time, ideal and measured speed-up). With `--cpu-only` on
    /// the CPU backend.
    #[arg(long, requires = "model", conflicts_with_all = ["kernels", "once"])]
    pub collection: Option<usize>,
    /// With `--collection`: each image is paired with its next K images (cyclically; K ≥ N−1:
    /// every pair, as an exhaustive list).
    #[arg(long, default_value_t = 4, requires = "collection")]
    pub pairs_per_image: usize,
    /// With `--collection`: how many pairs run the per-pair path (its mean time per pair is
    /// extrapolated to the collection), from 1 to the number of pairs [default: 3, or every
    /// pair of a smaller collection]
    #[arg(long, requires = "collection")]
    pub per_pair_sample: Option<usize>,
    /// With `--model random`: also write the seeded random weights to this safetensors file
    /// (official names; e.g. for `scripts/bench_pytorch.py`, so both sides run the same weights).
    #[arg(long)]
    pub write_model: Option<PathBuf>,
    /// With `--model random`: the fuser's single blocks use cosine attention (`logit_scale`
    /// keys), as the official code does without flash-attn (on a CPU); default: dot product.
    #[arg(long)]
    pub cosine_fuser: bool,
    /// Machine-readable output.
    #[arg(long)]
    pub json: bool,
}

/// A human-readable line: stdout, or stderr when stdout carries the JSON document.
macro_rules! say {
    ($json:expr, $($t:tt)*) => {
        if $json {
            eprintln!($($t)*)
        } else {
            println!($($t)*)
        }
    };
}

pub fn bench(a: &BenchArgs) -> Result<()> {
    if !a.kernels && a.model.is_none() {
        return Err(Error::Input(
            "nothing to bench: pass --kernels and/or --model FILE|random".into(),
        ));
    }
    for (flag, v) in [("--peak-tflops", a.peak_tflops), ("--peak-gbs", a.peak_gbs)] {
        if let Some(v) = v.filter(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(Error::Input(format!(
                "{flag} must be a positive number, got {v}"
            )));
        }
    }
    if (a.write_model.is_some() || a.cosine_fuser) && a.model.as_deref() != Some("random") {
        return Err(Error::Input(
            "--write-model and --cosine-fuser are about seeded random weights: they need --model random".into(),
        ));
    }
    crate::cpu::init_threads(a.threads)?;
    // The kernel bench measures the WGSL kernels: the GPU path on the best adapter of any kind
    // (as `validate`). The model bench follows the commands' backend rule.
    let cpu = !a.kernels && super::wants_cpu_for(a.cpu_only, &a.adapter, a.precision.precision)?;
    if cpu && !a.cpu_only && (a.no_cpu || a.once) {
        return Err(Error::Input(format!(
            "{} is an option of the GPU model bench, but no real GPU adapter was found and the \
             CPU backend was chosen: pass --gpu to bench the GPU path on a CPU adapter, or drop it",
            if a.no_cpu { "--no-cpu" } else { "--once" }
        )));
    }
    if let Some(n) = a.collection {
        let m = a.model.as_deref().unwrap_or("random");
        let (file, cfg) = bench_weights(m, a)?;
        fn on<B: crate::backend::Backend>(
            e: crate::pipeline::Engine<B>,
            file: WeightFile,
            cfg: Option<Config>,
            m: &str,
            n: usize,
            a: &BenchArgs,
        ) -> Result<()> {
            let model = e.load_weights(&file, cfg, m)?;
            drop(file);
            let k = (a.pairs_per_image, a.per_pair_sample);
            let v = super::collection::bench_collection(&e, &model, n, k.0, k.1, a.json)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
            }
            Ok(())
        }
        return if cpu {
            a.precision.check_cpu()?;
            on(
                crate::pipeline::Engine::cpu_with(a.precision.precision)?,
                file,
                cfg,
                m,
                n,
                a,
            )
        } else {
            on(
                crate::pipeline::Engine::new(a.precision.open(&a.adapter)?),
                file,
                cfg,
                m,
                n,
                a,
            )
        };
    }
    if cpu {
        a.precision.check_cpu()?;
        return bench_cpu_only(a);
    }
    let gpu = a.precision.open(&a.adapter)?;
    let peak = roofline::peak(&gpu.info.adapter.name, a.peak_tflops, a.peak_gbs);
    let mut report = serde_json::Map::new();
    report.insert(
        "adapter".into(),
        serde_json::to_value(&gpu.info.adapter).unwrap_or_default(),
    );
    report.insert(
        "peak".into(),
        serde_json::to_value(&peak).unwrap_or_default(),
    );
    say!(a.json, "{}", peak_line(&peak));
    if a.kernels {
        say!(
            a.json,
            "kernel bench on {} (median of {} after warm-up)",
            gpu.adapter_name(),
            a.iters
        );
        say!(
            a.json,
            "{:<12} {:<58} {:>10} {:>10} {:>9} {:>9} {:>7} {:>7}",
            "kernel",
            "shape",
            "median ms",
            "min ms",
            "GFLOP/s",
            "GB/s",
            "%FLOP",
            "%BW"
        );
        let mut rows = Vec::new();
        for c in validate::cases(a.full_shapes) {
            if let Some(why) = validate::unsupported_reason(&gpu, &c) {
                say!(
                    a.json,
                    "{:<12} {:<58} not supported here ({why})",
                    c.kernel(),
                    c.label
                );
                continue;
            }
            let r = validate::bench_case(&gpu, &c, a.iters, peak.as_ref())?;
            say!(
                a.json,
                "{:<12} {:<58} {:>10.3} {:>10.3} {:>9} {:>9.2} {:>7} {:>7}",
                r.kernel,
                r.label,
                r.median_ms,
                r.min_ms,
                rate(r.gflops),
                r.gbps,
                pct(r.pct_peak_flops.filter(|_| r.flops > 0.0)),
                pct(r.pct_peak_bw)
            );
            rows.push(r);
        }
        report.insert(
            "kernels".into(),
            serde_json::to_value(&rows).unwrap_or_default(),
        );
    }
    if let Some(m) = &a.model {
        let (file, cfg) = bench_weights(m, a)?;
        report.insert(
            "model".into(),
            bench_model(&gpu, &file, cfg.clone(), a, peak.as_ref())?,
        );
        if !a.once {
            report.insert("precisions".into(), precision_memory(&file, cfg, a)?);
        }
    }
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::Value::Object(report)).unwrap_or_default()
        );
    }
    Ok(())
}

fn peak_line(p: &Option<roofline::Peak>) -> String {
    match p {
        Some(p) => format!(
            "peak: {} TFLOP/s f32, {} GB/s ({})",
            p.tflops, p.gbs, p.source
        ),
        None => "peak: unknown for this adapter (pass --peak-tflops and --peak-gbs for % of peak)"
            .into(),
    }
}

fn rate(v: f64) -> String {
    if v > 0.0 {
        format!("{v:.2}")
    } else {
        "-".into()
    }
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.1}"))
}

/// A profile row as printed and as carried in `--json` (with % of peak when known).
fn row_json(r: &profiler::Row, peak: Option<&roofline::Peak>) -> serde_json::Value {
    let p = peak.map(|p| p.percent(r.flops, r.bytes, r.ms));
    serde_json::json!({
        "name": r.name, "ms": r.ms, "dispatches": r.dispatches, "flops": r.flops,
        "bytes": r.bytes, "gflops": r.gflops, "gbps": r.gbps,
        "pct_peak_flops": p.map(|p| p.0), "pct_peak_bw": p.map(|p| p.1),
    })
}

fn say_row(json: bool, r: &profiler::Row, peak: Option<&roofline::Peak>) {
    let p = peak.map(|p| p.percent(r.flops, r.bytes, r.ms));
    say!(
        json,
        "    {:<22} {:>10.2} ms {:>6} disp {:>9} GFLOP/s {:>9.2} GB/s {:>6} %FLOP {:>6} %BW",
        r.name,
        r.ms,
        r.dispatches,
        rate(r.gflops),
        r.gbps,
        pct(p.map(|p| p.0).filter(|_| r.flops > 0.0)),
        pct(p.map(|p| p.1))
    );
}

/// The weight file and config of `bench --model M`: a file, or seeded random weights (written
/// to `--write-model` when asked).
fn bench_weights(m: &str, a: &BenchArgs) -> Result<(WeightFile, Option<Config>)> {
    let mut cfg = load_config(&a.config)?;
    if a.full {
        cfg = Some(Config::official());
    }
    if m != "random" {
        return Ok((WeightFile::open(m)?, cfg));
    }
    let c = match &cfg {
        Some(c) => c.clone(),
        None => Config::shipped("tiny")?,
    };
    say!(
        a.json,
        "model: seeded random weights (outputs are not meaningful), config image {} d_model {}",
        c.image_size,
        c.d_model
    );
    let single = if a.cosine_fuser {
        SingleAttn::Cosine
    } else {
        SingleAttn::Dot
    };
    let f = random_weights(&c, 7, single)?;
    if let Some(path) = &a.write_model {
        write_weights(&f, path)?;
        say!(a.json, "  wrote the random weights to {}", path.display());
    }
    Ok((f, Some(c)))
}

/// Writes a weight file (its tensors as f32 and its metadata) to `path`, atomically; `path`
/// is checked first (a writable file in a folder). Returns the bytes written.
pub(super) fn write_weights(f: &WeightFile, path: &std::path::Path) -> Result<usize> {
    crate::fsutil::prepare_out_file(path)?;
    let mut tensors = Vec::new();
    for n in f.names() {
        if let Some(t) = f.get(n)? {
            tensors.push((n.to_string(), t.shape, t.data));
        }
    }
    let meta = f.metadata().clone();
    let bytes = crate::pipeline::output::f32_safetensors(&tensors, Some(meta))
        .map_err(|e| Error::Other(format!("writing {}: {e}", path.display())))?;
    drop(tensors);
    crate::fsutil::write::write_atomic(path, &bytes)?;
    Ok(bytes.len())
}

/// Resets the kernel's peak-RSS mark of this process (`VmHWM`), so that a later
/// [`crate::cpu::peak_rss_bytes`] covers only what follows. Returns whether it worked.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

fn gb(b: Option<u64>) -> String {
    b.map(|b| format!("{:.2} GB", b as f64 / 1e9))
        .unwrap_or_else(|| "n/a".into())
}

/// The CPU backend's precision for a report line: `f32`, or `bf16: <which instructions>`.
fn cpu_precision_line(cpu: &Cpu) -> String {
    match cpu.precision() {
        crate::gpu::Precision::Bf16 => format!("bf16: {}", Cpu::bf16_path()),
        p => p.name().to_string(),
    }
}

/// `bench --cpu-only`: the CPU backend alone (no adapter).
fn bench_cpu_only(a: &BenchArgs) -> Result<()> {
    let m = a.model.as_deref().unwrap_or("random");
    let cpu = a.precision.cpu()?;
    let t0 = Instant::now();
    let (file, cfg) = bench_weights(m, a)?;
    let model = SamMatcher::load(&cpu, &file, cfg)?;
    // The model holds its own copy of every weight: the file is not needed any more.
    drop(file);
    let load_s = t0.elapsed().as_secs_f64();
    let load_rss = crate::cpu::peak_rss_bytes();
    let s = model.config().image_size;
    let [img, img2] = bench_images(s);
    let c0 = cpu.upload(&[1, 3, s, s], &img)?;
    let c1 = cpu.upload(&[1, 3, s, s], &img2)?;
    drop((img, img2));
    let reset = reset_peak_rss();
    say!(
        a.json,
        "CPU backend ({}), {} threads, image {s}: load {load_s:.2}s, peak RSS after load {}",
        cpu_precision_line(&cpu),
        rayon::current_num_threads(),
        gb(load_rss)
    );
    let mut times = Vec::new();
    let mut stages: Vec<Vec<(String, f64)>> = Vec::new();
    let mut boxes = Vec::new();
    for it in 0..a.iters.max(1) {
        let _ = cpu.take_stage_times();
        let t = Instant::now();
        let o = model.forward(&cpu, &c0, &c1)?;
        let sec = t.elapsed().as_secs_f64();
        let st = cpu.take_stage_times();
        boxes = cpu.download(&o.boxes0)?;
        drop(o);
        let line: Vec<String> = st.iter().map(|(n, x)| format!("{n} {x:.2}")).collect();
        say!(
            a.json,
            "  forward {}: {sec:.2} s ({})",
            it + 1,
            line.join(", ")
        );
        times.push(sec);
        stages.push(st);
    }
    let fwd_rss = crate::cpu::peak_rss_bytes();
    let mut sorted = times.clone();
    sorted.sort_by(|x, y| x.total_cmp(y));
    let med = sorted[sorted.len() / 2];
    say!(
        a.json,
        "  forward median {med:.2} s, min {:.2} s over {}; peak RSS {} {}",
        sorted[0],
        times.len(),
        gb(fwd_rss),
        if reset {
            "(during the forwards: weights + inputs + activations)"
        } else {
            "(whole process: the peak mark could not be reset)"
        }
    );
    say!(a.json, "  boxes0 {boxes:?}");
    if a.json {
        let v = serde_json::json!({
            "backend": cpu.name(), "precision": cpu.precision().name(),
            "bf16_path": (cpu.precision() == crate::gpu::Precision::Bf16).then(Cpu::bf16_path),
            "threads": rayon::current_num_threads(), "image_size": s,
            "load_s": load_s, "peak_rss_load_bytes": load_rss,
            "forward_s": times, "forward_s_median": med, "forward_s_min": sorted[0],
            "stages_s": stages, "peak_rss_forward_bytes": fwd_rss, "peak_rss_reset": reset,
            "boxes0": boxes,
        });
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
    }
    Ok(())
}

fn bench_model(
    gpu: &Gpu,
    file: &WeightFile,
    cfg: Option<Config>,
    a: &BenchArgs,
    peak: Option<&roofline::Peak>,
) -> Result<serde_json::Value> {
    let t0 = Instant::now();
    let model = SamMatcher::load(gpu, file, cfg.clone())?;
    gpu.wait()?;
    let load_s = t0.elapsed().as_secs_f64();
    let s = model.config().image_size;
    let weights_bytes = gpu.pool_stats().live_bytes;
    let [img, img2] = bench_images(s);
    let i0 = gpu.upload(&[1, 3, s, s], &img)?;
    let i1 = gpu.upload(&[1, 3, s, s], &img2)?;
    let cache_line = super::pipeline_cache_line(gpu);
    let first_result_s: f64;
    let (warm_s, times, prof, gpu_masks) = if a.once {
        gpu.set_profiling(true);
        let t = Instant::now();
        let o = model.forward(gpu, &i0, &i1)?;
        let m = gpu.download(&o.masks)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        first_result_s = super::process_start().elapsed().as_secs_f64();
        let prof = gpu.take_profile()?;
        gpu.set_profiling(false);
        (ms / 1e3, vec![ms], prof, m)
    } else {
        // Warm-up: pipelines compile on first use (or come from the pipeline cache).
        let t1 = Instant::now();
        drop(model.forward(gpu, &i0, &i1)?);
        gpu.wait()?;
        let warm_s = t1.elapsed().as_secs_f64();
        first_result_s = super::process_start().elapsed().as_secs_f64();
        if let Some(n) = gpu.save_pipeline_cache()? {
            say!(a.json, "  pipeline cache written ({n} bytes)");
        }
        let mut times = Vec::new();
        let mut last = Vec::new();
        for _ in 0..a.iters.max(1) {
            let t = Instant::now();
            let o = model.forward(gpu, &i0, &i1)?;
            last = gpu.download(&o.masks)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(|x, y| x.total_cmp(y));
        gpu.set_profiling(true);
        drop(model.forward(gpu, &i0, &i1)?);
        let prof = gpu.take_profile()?;
        gpu.set_profiling(false);
        (warm_s, times, prof, last)
    };
    let med = times[times.len() / 2];
    let stats = gpu.pool_stats();
    say!(
        a.json,
        "GPU {} ({} precision): load {:.2}s, first forward {:.2}s, forward median {:.1} ms over {} (min {:.1}){}",
        gpu.adapter_name(),
        gpu.precision(),
        load_s,
        warm_s,
        med,
        times.len(),
        times[0],
        if a.once {
            " [single profiled run incl. pipeline compilation]"
        } else {
            ""
        }
    );
    let pre = gpu.precompiled();
    let pre_line = match pre {
        Some(p) => format!(
            "load created {} pipelines in {:.2} s on {} threads",
            p.pipelines, p.seconds, p.threads
        ),
        None => "no pipelines created at load (SAMATCHER_PRECOMPILE=0)".to_string(),
    };
    say!(
        a.json,
        "  cold start: process start → first forward result {:.2} s; first forward {:.2} s = {:.2}× the warm median; {}; {}",
        first_result_s,
        warm_s,
        warm_s * 1e3 / med,
        pre_line,
        cache_line
    );
    say!(a.json, "  weights {:.1} MB, peak GPU tensors {:.1} MB, pool reserved {:.1} MB, {} buffers, {} pipelines", weights_bytes as f64 / 1e6, stats.peak_live_bytes as f64 / 1e6, stats.reserved_bytes as f64 / 1e6, stats.allocations, gpu.pipeline_count());
    say!(a.json, "  stages ({}):", prof.source);
    for r in &prof.stages {
        say_row(a.json, r, peak);
    }
    let total = prof.total();
    say_row(a.json, &total, peak);
    if !prof.kernels.is_empty() {
        say!(a.json, "  kernels:");
        for r in &prof.kernels {
            say_row(a.json, r, peak);
        }
    }
    let mut cpu_v = serde_json::Value::Null;
    if !a.no_cpu {
        let cpu = Cpu::new();
        let mc = SamMatcher::load(&cpu, file, cfg)?;
        let c0 = cpu.upload(&[1, 3, s, s], &img)?;
        let c1 = cpu.upload(&[1, 3, s, s], &img2)?;
        let _ = cpu.take_stage_times();
        let t = Instant::now();
        let o = mc.forward(&cpu, &c0, &c1)?;
        let cpu_ms = t.elapsed().as_secs_f64() * 1e3;
        let st = cpu.take_stage_times();
        say!(
            a.json,
            "CPU backend ({} threads): forward {:.1} ms",
            rayon::current_num_threads(),
            cpu_ms
        );
        for (n, sec) in &st {
            say!(a.json, "    {n:<10} {:>10.2} ms", sec * 1e3);
        }
        let cm = cpu.download(&o.masks)?;
        let e = crate::numerics::rel_err(&gpu_masks, &cm, crate::numerics::Norm::L2);
        let e = if e.is_finite() { e } else { f64::NAN };
        say!(
            a.json,
            "  GPU vs CPU masks: rel. error {e:.2e} ({} values)",
            o.masks.numel()
        );
        cpu_v = serde_json::json!({ "forward_ms": cpu_ms, "stages_ms": st.iter().map(|(n, s)| (n.clone(), s * 1e3)).collect::<Vec<_>>(), "gpu_vs_cpu_rel_err": e });
    }
    Ok(serde_json::json!({
        "image_size": s,
        "gpu": { "adapter": gpu.adapter_name(), "precision": gpu.precision(), "load_s": load_s, "first_forward_s": warm_s,
                 "process_start_to_first_result_s": first_result_s, "first_over_warm": warm_s * 1e3 / med, "precompile": pre.map(|p| serde_json::json!({"pipelines": p.pipelines, "threads": p.threads, "seconds": p.seconds})),
                 "pipeline_cache": gpu.pipeline_cache().0, "pipeline_cache_line": cache_line, "forward_ms_median": med, "forward_ms_all": times,
                 "weights_bytes": weights_bytes, "peak_tensor_bytes": stats.peak_live_bytes, "reserved_bytes": stats.reserved_bytes,
                 "profile": { "source": prof.source,
                              "stages": prof.stages.iter().map(|r| row_json(r, peak)).collect::<Vec<_>>(),
                              "kernels": prof.kernels.iter().map(|r| row_json(r, peak)).collect::<Vec<_>>(),
                              "total": row_json(&total, peak) } },
        "cpu": cpu_v,
    }))
}

/// Weights bytes and peak tensor bytes (the pool's high-water mark over a load and one
/// forward) per precision, each on a freshly opened device; a precision the adapter cannot
/// run is reported with the reason.
fn precision_memory(
    file: &WeightFile,
    cfg: Option<Config>,
    a: &BenchArgs,
) -> Result<serde_json::Value> {
    use crate::gpu::Precision;
    say!(
        a.json,
        "memory per precision (fresh device, load + one forward):"
    );
    let mut rows = Vec::new();
    for (name, p) in Precision::ALL {
        let gpu = match Gpu::new(&super::gpu_choice(&a.adapter, Some(p))?) {
            Ok(g) => g,
            Err(e) => {
                say!(a.json, "  {name}: not supported here ({e})");
                rows.push(serde_json::json!({ "precision": name, "error": e.to_string() }));
                continue;
            }
        };
        let model = SamMatcher::load(&gpu, file, cfg.clone())?;
        gpu.wait()?;
        let weights = gpu.pool_stats().live_bytes;
        let s = model.config().image_size;
        let [img, img2] = bench_images(s);
        let i0 = gpu.upload(&[1, 3, s, s], &img)?;
        let i1 = gpu.upload(&[1, 3, s, s], &img2)?;
        let o = model.forward(&gpu, &i0, &i1)?;
        let masks = gpu.download(&o.masks)?;
        crate::finite::check_values(&format!("the model's masks in {name} precision"), &masks)?;
        drop(o);
        let st = gpu.pool_stats();
        say!(
            a.json,
            "  {name}: weights {:.2} MB, peak GPU tensors {:.2} MB (pool reserved {:.2} MB)",
            weights as f64 / 1e6,
            st.peak_live_bytes as f64 / 1e6,
            st.reserved_bytes as f64 / 1e6
        );
        rows.push(
            serde_json::json!({ "precision": name, "weights_bytes": weights,
            "peak_tensor_bytes": st.peak_live_bytes, "reserved_bytes": st.reserved_bytes }),
        );
    }
    Ok(serde_json::Value::Array(rows))
}
