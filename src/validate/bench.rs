//! `samatcher bench --kernels`: a case's median GPU time and the work its dispatches recorded.

use super::runner::{upload_inputs, with_forced};
use super::{make_inputs, unsupported_reason, Case};
use crate::error::Result;
use crate::gpu::Gpu;

/// Timing of one case on the GPU, with the work its dispatches recorded (FLOPs and bytes from
/// the launchers' shapes, see `gpu::roofline`).
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchRow {
    pub kernel: String,
    pub label: String,
    pub median_ms: f64,
    pub min_ms: f64,
    pub gflops: f64,
    pub gbps: f64,
    pub flops: f64,
    pub bytes: u64,
    pub dispatches: usize,
    /// Percent of the adapter's peak FLOP/s and bandwidth, when the peak is known.
    pub pct_peak_flops: Option<f64>,
    pub pct_peak_bw: Option<f64>,
}

/// Median wall time of `iters` runs after one warm-up (each run is submitted and waited for).
/// A case whose forced GEMM variant the adapter cannot run is an error saying
/// `not supported here` (check [`unsupported_reason`] first to list it instead).
pub fn bench_case(
    gpu: &Gpu,
    c: &Case,
    iters: usize,
    peak: Option<&crate::gpu::roofline::Peak>,
) -> Result<BenchRow> {
    if let Some(why) = unsupported_reason(gpu, c) {
        return Err(crate::error::Error::Other(format!(
            "not supported here: {why}"
        )));
    }
    with_forced(gpu, c, || bench_inner(gpu, c, iters, peak))?
}

fn bench_inner(
    gpu: &Gpu,
    c: &Case,
    iters: usize,
    peak: Option<&crate::gpu::roofline::Peak>,
) -> Result<BenchRow> {
    let data = make_inputs(&c.inputs, 1);
    let gi = upload_inputs(gpu, c, &data)?;
    let _ = gpu.take_work();
    drop(c.op.apply(gpu, &gi)?);
    gpu.wait()?;
    let work = gpu.take_work();
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let t0 = web_time::Instant::now();
        let o = c.op.apply(gpu, &gi)?;
        gpu.wait()?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        drop(o);
    }
    let _ = gpu.take_work();
    times.sort_by(|a, b| a.total_cmp(b));
    let med = times[times.len() / 2];
    let pct = peak.map(|p| p.percent(work.flops, work.bytes, med));
    Ok(BenchRow {
        kernel: c.kernel().to_string(),
        label: c.label.clone(),
        median_ms: med,
        min_ms: times[0],
        gflops: work.flops / (med * 1e-3) / 1e9,
        gbps: work.bytes / (med * 1e-3) / 1e9,
        flops: work.flops,
        bytes: work.bytes as u64,
        dispatches: work.dispatches,
        pct_peak_flops: pct.map(|p| p.0),
        pct_peak_bw: pct.map(|p| p.1),
    })
}
