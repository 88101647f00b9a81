//! Running a case: inputs drawn and uploaded as the op under test reads them, the forced
//! variants set, the GPU against the CPU reference (and the f16-rounded reference).

use rand::{Rng, SeedableRng};

use super::{gemm_dims, Case, Dist, Input, Op};
use crate::backend::*;
use crate::cpu::Cpu;
use crate::error::Result;
use crate::gpu::device::{AttnChoice, GemmChoice};
use crate::gpu::{Gpu, GpuTensor};
use crate::numerics::{rel_err, Norm};

/// The element type a case's weight (input 1) is uploaded in.
pub(super) fn weight_dtype(c: &Case) -> crate::gpu::DType {
    if c.f16_weight {
        crate::gpu::DType::F16
    } else {
        crate::gpu::DType::F32
    }
}

/// Uploads the inputs of `c` (host `data`) as the op under test reads them: input 1 (the
/// weight of a weight op) as the model's parameters are stored ([`Gpu::upload_weight`]: a
/// conv2d weight pre-packed unless `dense_weight`, f16 for `f16_weight`), the others dense
/// f32.
pub(super) fn upload_inputs(gpu: &Gpu, c: &Case, data: &[Vec<f32>]) -> Result<Vec<GpuTensor>> {
    let role = match c.op {
        Op::Conv2d { .. } if !c.dense_weight => ParamRole::ConvWeight,
        _ => ParamRole::LinearWeight,
    };
    (c.inputs.iter().zip(data).enumerate())
        .map(|(j, (i, d))| match j {
            1 => gpu.upload_weight(&i.shape, d, role, weight_dtype(c)),
            _ => gpu.upload(&i.shape, d),
        })
        .collect()
}

/// Host data for the inputs of a case.
pub fn make_inputs(inputs: &[Input], seed: u64) -> Vec<Vec<f32>> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    inputs
        .iter()
        .map(|i| {
            let n: usize = i.shape.iter().product();
            (0..n)
                .map(|_| match i.dist {
                    Dist::Uniform(lo, hi) => rng.gen_range(lo..hi),
                    Dist::Mask => {
                        if rng.gen_bool(0.7) {
                            0.0
                        } else {
                            -100.0
                        }
                    }
                    Dist::Logits => {
                        if rng.gen_bool(0.5) {
                            rng.gen_range(-0.08..0.08)
                        } else {
                            rng.gen_range(-4.0..4.0)
                        }
                    }
                })
                .collect()
        })
        .collect()
}

/// Result of one case.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Outcome {
    pub kernel: String,
    pub label: String,
    pub seed: u64,
    pub rel_err: f64,
    pub tol: f64,
    pub pass: bool,
    /// False when the case needs a kernel variant this adapter cannot run (then `pass` is
    /// false too, and the case is listed as `not supported here`, never as a pass).
    pub supported: bool,
    pub gpu_ms: f64,
    pub note: String,
}

impl Outcome {
    /// `PASS`, `FAIL` or `not supported here`.
    pub fn verdict(&self) -> &'static str {
        if !self.supported {
            "not supported here"
        } else if self.pass {
            "PASS"
        } else {
            "FAIL"
        }
    }
}

/// Why `c`'s forced GEMM variant cannot run on `gpu` (`None` when it can, or nothing is forced).
pub fn unsupported_reason(gpu: &Gpu, c: &Case) -> Option<String> {
    if c.f16_weight && !gpu.info.shader_f16 {
        return Some("no SHADER_F16 (f16 weights)".into());
    }
    if let Some(want) = c.attn {
        let Some(dh) = super::attn_head_dim(&c.op) else {
            return Some("an attention variant forced on a non-attention op".into());
        };
        if want == AttnChoice::Coop {
            if let Some(why) = gpu.info.coop_unsupported() {
                return Some(why);
            }
        }
        let prev = gpu.set_attn_choice(Some(want)).ok()?;
        let got = crate::kernels::attention::variant(gpu, dh).choice();
        let _ = gpu.set_attn_choice(prev);
        return (got != want).then(|| {
            format!(
                "{} would run the {} kernel (head dim {dh})",
                want.name(),
                got.name()
            )
        });
    }
    let want = c.gemm?;
    if matches!(c.op, Op::Conv2d { .. } | Op::ConvT2x2 { .. }) {
        // The convolutions follow the GEMM's subgroup-or-not choice.
        return match want {
            GemmChoice::Tiled => None,
            GemmChoice::Subgroup => {
                let prev = gpu.set_gemm_choice(Some(want)).ok()?;
                let got = crate::kernels::gemm::variant(gpu, 4, 4, 4, true).choice();
                let _ = gpu.set_gemm_choice(prev);
                (got != want).then(|| "no 8-lane subgroups for the conv kernel".into())
            }
            g => Some(format!("the convolutions have no {} variant", g.name())),
        };
    }
    if want == GemmChoice::Coop {
        if let Some(why) = gpu.info.coop_unsupported() {
            return Some(why);
        }
    }
    let Some((m, n, k, tb)) = gemm_dims(&c.op, &c.inputs) else {
        return Some("a GEMM variant forced on a non-GEMM op".into());
    };
    let prev = gpu.set_gemm_choice(Some(want)).ok()?;
    let got = crate::kernels::gemm::variant(gpu, m, n, k, tb).choice();
    let _ = gpu.set_gemm_choice(prev);
    (got != want).then(|| format!("{} would run the {} kernel", want.name(), got.name()))
}

/// Runs `f` with `c`'s forced GEMM, copy and attention variants set on `gpu`, then sets the
/// previous choices back.
pub(super) fn with_forced<R>(gpu: &Gpu, c: &Case, f: impl FnOnce() -> R) -> Result<R> {
    let prev = match c.gemm {
        Some(g) => Some(gpu.set_gemm_choice(Some(g))?),
        None => None,
    };
    let prev_copy = gpu.set_tiled_copy(c.tiled_copy)?;
    let prev_attn = match c.attn {
        Some(a) => Some(gpu.set_attn_choice(Some(a))?),
        None => None,
    };
    let r = f();
    if let Some(a) = prev_attn {
        gpu.set_attn_choice(a)?;
    }
    gpu.set_tiled_copy(prev_copy)?;
    if let Some(p) = prev {
        gpu.set_gemm_choice(p)?;
    }
    Ok(r)
}

/// Runs one case on both backends (blocking on [`run_case_async`]; in the browser, which
/// cannot block, the outcome is a failure naming the async call).
pub fn run_case(gpu: &Gpu, cpu: &Cpu, c: &Case, seed: u64) -> Outcome {
    #[cfg(not(target_arch = "wasm32"))]
    return pollster::block_on(run_case_async(gpu, cpu, c, seed));
    #[cfg(target_arch = "wasm32")]
    let _ = (gpu, cpu);
    #[cfg(target_arch = "wasm32")]
    Outcome {
        kernel: c.kernel().to_string(),
        label: c.label.clone(),
        seed,
        rel_err: f64::NAN,
        tol: c.tol,
        pass: false,
        supported: true,
        gpu_ms: 0.0,
        note: format!("error: {}", crate::gpu::device::browser_is_async()),
    }
}

/// Runs one case on both backends: the GPU's outputs are read back asynchronously, so the
/// browser runs the same table.
pub async fn run_case_async(gpu: &Gpu, cpu: &Cpu, c: &Case, seed: u64) -> Outcome {
    let mk = |rel: f64, pass: bool, ms: f64, note: String| Outcome {
        kernel: c.kernel().to_string(),
        label: c.label.clone(),
        seed,
        rel_err: rel,
        tol: c.tol,
        pass,
        supported: true,
        gpu_ms: ms,
        note,
    };
    if let Some(why) = unsupported_reason(gpu, c) {
        return Outcome {
            supported: false,
            ..mk(f64::NAN, false, 0.0, why)
        };
    }
    let data = make_inputs(&c.inputs, seed);
    let cpu_ref = |data: &[Vec<f32>]| -> Result<Vec<Vec<f32>>> {
        let ci: Vec<_> = c
            .inputs
            .iter()
            .zip(data)
            .map(|(i, d)| cpu.upload(&i.shape, d))
            .collect::<Result<_>>()?;
        let co = c.op.apply(cpu, &ci)?;
        co.iter().map(|t| cpu.download(t)).collect()
    };
    let run = async || -> Result<(Vec<Vec<f32>>, Vec<Vec<f32>>, f64, bool)> {
        let cv = cpu_ref(&data)?;
        let gi = upload_inputs(gpu, c, &data)?;
        gpu.poison_free_buffers(f32::NAN)?;
        gpu.wait_async().await?;
        let (go, t0, coop) = with_forced(gpu, c, || {
            // Whether the coop kernel (which rounds A to f16 too) serves this GEMM.
            let coop = gemm_dims(&c.op, &c.inputs).is_some_and(|(m, n, k, tb)| {
                let v = match c.op {
                    Op::Linear { .. } | Op::LayerNormLinear { .. } => {
                        crate::kernels::gemm::linear_variant(gpu, m, n, k)
                    }
                    _ => crate::kernels::gemm::variant(gpu, m, n, k, tb),
                };
                matches!(v, crate::kernels::gemm::Variant::Coop { .. })
            });
            let t0 = web_time::Instant::now();
            // Recorded under the forced variants; submitted and waited for below.
            (c.op.apply(gpu, &gi), t0, coop)
        })?;
        let waited = gpu.wait_async().await;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let go = go?;
        waited?;
        let mut gv = Vec::with_capacity(go.len());
        for t in &go {
            gv.push(gpu.download_f32_async(t).await?);
        }
        Ok((gv, cv, ms, coop))
    };
    // The f16-emulated reference: the operands the kernel rounds to f16 (the weight, input 1;
    // with the coop GEMM input 0 too, or LN(x) for its LN prologue) rounded, then the f32 CPU
    // op.
    let emulated = |gv: &[Vec<f32>], coop: bool| -> Result<Option<(f64, f64)>> {
        let Some(mut tol) = c.f16_emulated_tol else {
            return Ok(None);
        };
        let mut d16 = data.clone();
        let round = |d: &mut Vec<f32>| {
            for v in d.iter_mut() {
                *v = half::f16::from_f32(*v).to_f32();
            }
        };
        let ev = match c.op {
            // The coop kernel rounds the normalised rows, LN(x), as it stages them: the
            // reference is the linear on f16(LN(x)) and the (rounded) weight.
            Op::LayerNormLinear {
                eps,
                act,
                bias,
                residual,
            } if coop => {
                // GPU and CPU LN agree to ε ≲ 1e-6 relative, not bit for bit, so a fraction
                // ≈ ε/u of the values rounds to the neighbouring f16 (u = 2⁻¹¹), each off by
                // ≈ u: normwise ≈ √(ε·u) ≈ 2e-5; bounded at 1e-4 (ε up to 2e-5).
                tol = tol.max(1e-4);
                let n = c.inputs.len();
                let up = |j: usize| cpu.upload(&c.inputs[j].shape, &data[j]);
                let (g, b) = (up(n - 2)?, up(n - 1)?);
                let u = cpu.layer_norm(&up(0)?, &Ln { g: &g, b: &b, eps })?;
                d16[0] = cpu.download(&u)?;
                round(&mut d16[0]);
                round(&mut d16[1]);
                let ci: Vec<_> = c.inputs[..n - 2]
                    .iter()
                    .zip(&d16)
                    .map(|(i, d)| cpu.upload(&i.shape, d))
                    .collect::<Result<_>>()?;
                let lin = Op::Linear {
                    act,
                    bias,
                    residual,
                };
                let co = lin.apply(cpu, &ci)?;
                co.iter()
                    .map(|t| cpu.download(t))
                    .collect::<Result<Vec<_>>>()?
            }
            _ => {
                let first = if coop { 0 } else { 1 };
                for d in d16.iter_mut().take(2).skip(first) {
                    round(d);
                }
                cpu_ref(&d16)?
            }
        };
        let mut worst = 0f64;
        for (g, e) in gv.iter().zip(&ev) {
            match rel_err(g, e, Norm::L2) {
                x if x.is_finite() => worst = worst.max(x),
                _ => return Ok(Some((f64::NAN, tol))),
            }
        }
        Ok(Some((worst, tol)))
    };
    match run().await {
        Err(e) => mk(f64::NAN, false, 0.0, format!("error: {e}")),
        Ok((gv, cv, ms, coop)) => {
            let em = match emulated(&gv, coop) {
                Ok(v) => v,
                Err(e) => return mk(f64::NAN, false, ms, format!("error (f16 reference): {e}")),
            };
            let mut worst = 0f64;
            for (g, cc) in gv.iter().zip(&cv) {
                match rel_err(g, cc, Norm::L2) {
                    e if e.is_finite() => worst = worst.max(e),
                    _ => {
                        return mk(
                            f64::NAN,
                            false,
                            ms,
                            "non-finite GPU output (unwritten or NaN)".into(),
                        )
                    }
                }
            }
            match em {
                None => mk(worst, worst <= c.tol, ms, String::new()),
                Some((e16, t16)) => mk(
                    worst,
                    worst <= c.tol && e16 <= t16,
                    ms,
                    format!("vs f16-rounded operands: rel {e16:.2e} (tol {t16:.0e})"),
                ),
            }
        }
    }
}
