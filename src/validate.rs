//! Kernel validation: every GPU op against the CPU reference on seeded random inputs.
//!
//! One table of cases serves `samatcher validate` (fixed shapes, including the full model's real
//! shapes), the randomized kernel tests (fresh seeds, odd sizes) and `samatcher bench --kernels`.
//! Output buffers are poisoned with NaN before each GPU run; a non-finite GPU value where the
//! reference is finite fails the case.

use rand::{Rng, SeedableRng};

use crate::backend::*;
use crate::cpu::Cpu;
use crate::error::Result;
use crate::gpu::device::{AttnChoice, GemmChoice};
use crate::gpu::{Gpu, GpuTensor};
use crate::numerics::{rel_err, Norm};

/// How to draw an input.
#[derive(Clone, Debug)]
pub enum Dist {
    /// Uniform in `[lo, hi)`.
    Uniform(f32, f32),
    /// A Swin-style mask: 0 or −100.
    Mask,
    /// Values near the stability thresholds (±0.05) and far from them.
    Logits,
}

#[derive(Clone, Debug)]
pub struct Input {
    pub shape: Vec<usize>,
    pub dist: Dist,
}

fn inp(shape: &[usize]) -> Input {
    Input {
        shape: shape.to_vec(),
        dist: Dist::Uniform(-1.0, 1.0),
    }
}
fn inp_d(shape: &[usize], dist: Dist) -> Input {
    Input {
        shape: shape.to_vec(),
        dist,
    }
}

/// An op with its static parameters; inputs come separately.
#[derive(Clone, Debug)]
pub enum Op {
    Linear {
        act: Act,
        bias: bool,
        residual: bool,
    },
    Matmul {
        trans_b: bool,
        alpha: f32,
    },
    /// `linear(layer_norm(x, γ, β, eps), w, …)` (`Backend::layer_norm_linear`). Inputs: x,
    /// weight [, bias] [, residual], γ, β (the weight stays input 1, as in `Linear`).
    LayerNormLinear {
        eps: f32,
        act: Act,
        bias: bool,
        residual: bool,
    },
    Unary(Unary),
    Binary(BinOp),
    Affine(f32, f32),
    Softmax,
    LayerNorm(f32),
    LayerNorm2d(f32, Act),
    /// Inputs: x, weight [, bias] [, residual].
    Conv2d {
        stride: usize,
        pad: usize,
        bias: bool,
        residual: bool,
    },
    /// Inputs: x, weight [, bias] [, residual].
    ConvT2x2 {
        bias: bool,
        residual: bool,
    },
    Resize {
        oh: usize,
        ow: usize,
        mode: Interp,
    },
    UpsampleMask {
        s: usize,
        ch: usize,
        cw: usize,
        oh: usize,
        ow: usize,
        post: MaskPost,
    },
    MaxPool2x2,
    WindowPartition {
        ws: usize,
        shift: usize,
    },
    WindowUnpartition {
        b: usize,
        h: usize,
        w: usize,
        ws: usize,
        shift: usize,
    },
    Permute(Vec<usize>),
    Narrow {
        axis: usize,
        start: usize,
        len: usize,
    },
    Concat {
        axis: usize,
    },
    /// `times` copies of the one input concatenated along axis 0 (a broadcast copy on the GPU).
    Repeat {
        times: usize,
    },
    /// Inputs: qkv packed `(G, N, 3·h·d)` [, logit_scale (h)] [, mask (nW, N, N)].
    Attention {
        heads: usize,
        dh: usize,
        cosine: bool,
        rope: Option<Rope>,
        mask: bool,
        scale: f32,
    },
    /// Windowed attention on un-partitioned grids (`Backend::window_attention`). Inputs:
    /// qkv packed `(B, kv.h, kv.w, 3·h·d)` (with `q_pool`, q is its 2×2 max-pool on the grid
    /// `q`) [, logit_scale (h)] [, mask (nW, Nq, Nk)] [, pad row (3·h·d)].
    WindowAttention {
        heads: usize,
        dh: usize,
        cosine: bool,
        rope: Option<Rope>,
        mask: bool,
        batch: usize,
        q: WinGrid,
        kv: WinGrid,
        shift: usize,
        pad: bool,
        q_pool: bool,
    },
    /// Inputs: q `(G, Nq, h·d)`, kv packed `(G, Nk, 2·h·d)`; `rope`: 1-D RoPE (base 10000) at
    /// the query and key indices.
    CrossAttention {
        heads: usize,
        dh: usize,
        rope: bool,
    },
    Select(MaskSelect),
}

/// The optional bias and residual inputs that follow inputs 0 and 1.
fn bias_residual<T>(x: &[T], bias: bool, residual: bool) -> (Option<&T>, Option<&T>) {
    let b = bias.then(|| &x[2]);
    let r = residual.then(|| &x[2 + bias as usize]);
    (b, r)
}

impl Op {
    /// Runs the op on any backend. Multi-output ops return every output.
    pub fn apply<B: Backend>(&self, be: &B, x: &[B::Tensor]) -> Result<Vec<B::Tensor>> {
        Ok(match self {
            Op::Linear {
                act,
                bias,
                residual,
            } => {
                let (b, r) = bias_residual(x, *bias, *residual);
                vec![be.linear(&x[0], &x[1], b, *act, r)?]
            }
            Op::Matmul { trans_b, alpha } => vec![be.matmul(&x[0], &x[1], *trans_b, *alpha)?],
            Op::LayerNormLinear {
                eps,
                act,
                bias,
                residual,
            } => {
                let (b, r) = bias_residual(x, *bias, *residual);
                let n = x.len();
                vec![be.layer_norm_linear(&x[0], &x[n - 2], &x[n - 1], *eps, &x[1], b, *act, r)?]
            }
            Op::Unary(u) => vec![be.unary(&x[0], *u)?],
            Op::Binary(o) => vec![be.binary(&x[0], &x[1], *o)?],
            Op::Affine(s, b) => vec![be.affine(&x[0], *s, *b)?],
            Op::Softmax => vec![be.softmax(&x[0])?],
            Op::LayerNorm(eps) => vec![be.layer_norm(&x[0], &x[1], &x[2], *eps)?],
            Op::LayerNorm2d(eps, act) => vec![be.layer_norm2d(&x[0], &x[1], &x[2], *eps, *act)?],
            Op::Conv2d {
                stride,
                pad,
                bias,
                residual,
            } => {
                let (b, r) = bias_residual(x, *bias, *residual);
                vec![be.conv2d(&x[0], &x[1], b, *stride, *pad, r)?]
            }
            Op::ConvT2x2 { bias, residual } => {
                let (b, r) = bias_residual(x, *bias, *residual);
                vec![be.conv_transpose2x2(&x[0], &x[1], b, r)?]
            }
            Op::Resize { oh, ow, mode } => vec![be.resize(&x[0], *oh, *ow, *mode)?],
            Op::UpsampleMask {
                s,
                ch,
                cw,
                oh,
                ow,
                post,
            } => vec![be.upsample_mask(&x[0], *s, *ch, *cw, *oh, *ow, *post)?],
            Op::MaxPool2x2 => vec![be.maxpool2x2(&x[0])?],
            Op::WindowPartition { ws, shift } => vec![be.window_partition(&x[0], *ws, *shift)?],
            Op::WindowUnpartition { b, h, w, ws, shift } => {
                vec![be.window_unpartition(&x[0], *b, *h, *w, *ws, *shift)?]
            }
            Op::Permute(p) => vec![be.permute(&x[0], p)?],
            Op::Narrow { axis, start, len } => vec![be.narrow(&x[0], *axis, *start, *len)?],
            Op::Concat { axis } => {
                let r: Vec<&B::Tensor> = x.iter().collect();
                vec![be.concat(&r, *axis)?]
            }
            Op::Repeat { times } => vec![be.concat(&vec![&x[0]; *times], 0)?],
            Op::Attention {
                heads,
                dh,
                cosine,
                rope,
                mask,
                scale,
            } => {
                let w = heads * dh;
                let ls_idx = 1;
                let mask_idx = if *cosine { 2 } else { 1 };
                let spec = AttnSpec {
                    heads: *heads,
                    head_dim: *dh,
                    scale: if *cosine {
                        AttnScale::Cosine {
                            logit_scale: &x[ls_idx],
                        }
                    } else {
                        AttnScale::Dot(*scale)
                    },
                    rope: rope.clone(),
                    mask: if *mask { Some(&x[mask_idx]) } else { None },
                };
                vec![be.attention(
                    Cols::new(&x[0], 0, w),
                    Cols::new(&x[0], w, w),
                    Cols::new(&x[0], 2 * w, w),
                    &spec,
                )?]
            }
            Op::WindowAttention {
                heads,
                dh,
                cosine,
                rope,
                mask,
                batch,
                q,
                kv,
                shift,
                pad,
                q_pool,
            } => {
                let w = heads * dh;
                let mut i = 1;
                let mut next = |on: bool| {
                    let r = on.then_some(i);
                    i += on as usize;
                    r
                };
                let (ls_idx, mask_idx, pad_idx) = (next(*cosine), next(*mask), next(*pad));
                let spec = AttnSpec {
                    heads: *heads,
                    head_dim: *dh,
                    scale: match ls_idx {
                        Some(l) => AttnScale::Cosine { logit_scale: &x[l] },
                        None => AttnScale::Dot(1.0 / (*dh as f32).sqrt()),
                    },
                    rope: rope.clone(),
                    mask: mask_idx.map(|m| &x[m]),
                };
                let win = WindowAttn {
                    batch: *batch,
                    q: *q,
                    kv: *kv,
                    shift: *shift,
                    q_pool: *q_pool,
                    pad: pad_idx.map(|p| &x[p]),
                };
                vec![be.window_attention(
                    Cols::new(&x[0], 0, w),
                    Cols::new(&x[0], w, w),
                    Cols::new(&x[0], 2 * w, w),
                    &spec,
                    &win,
                )?]
            }
            Op::CrossAttention { heads, dh, rope } => {
                let w = heads * dh;
                let spec = AttnSpec {
                    heads: *heads,
                    head_dim: *dh,
                    scale: AttnScale::Dot(1.0 / (*dh as f32).sqrt()),
                    rope: rope.then(|| test_rope(*dh)),
                    mask: None,
                };
                vec![be.attention(
                    Cols::new(&x[0], 0, w),
                    Cols::new(&x[1], 0, w),
                    Cols::new(&x[1], w, w),
                    &spec,
                )?]
            }
            Op::Select(mode) => {
                let s = be.select_masks(&x[0], &x[1], 0.05, 0.98, *mode)?;
                vec![s.selected, s.stability, s.index]
            }
        })
    }
}

/// One validation case.
#[derive(Clone, Debug)]
pub struct Case {
    pub kernel: &'static str,
    pub label: String,
    pub op: Op,
    pub inputs: Vec<Input>,
    /// Bound on ‖gpu − cpu‖₂ / ‖cpu‖₂ ([`crate::numerics::rel_err`] in [`Norm::L2`]).
    pub tol: f64,
    /// A GEMM variant forced for this case (`None`: the adapter's automatic choice). A forced
    /// variant the adapter (or the shape) cannot run is reported `not supported here`.
    pub gemm: Option<GemmChoice>,
    /// An attention variant forced for this case (`None`: the adapter's automatic choice); one
    /// the adapter (or the head dim) cannot run is reported `not supported here`.
    pub attn: Option<AttnChoice>,
    /// For kernels that round their operands to f16 (the coop GEMM): a second bound, against
    /// the CPU reference run on the f16-rounded operands (inputs 0 and 1) with f32 arithmetic.
    pub f16_emulated_tol: Option<f64>,
    /// The weight (input 1 of a linear or conv) is uploaded as f16, as in f16 precision: the
    /// f16-weight build of the kernel runs, and `f16_emulated_tol` bounds the error against the
    /// reference on the f16-rounded weight. Needs `SHADER_F16` (else `not supported here`).
    pub f16_weight: bool,
    /// A conv2d weight (input 1) with a spatial kernel is uploaded dense, as a caller's own
    /// `upload` gives it, so conv2d packs it on the device (`conv_pack`) before the product;
    /// otherwise it is packed on the host as the model's `upload_param` does.
    pub dense_weight: bool,
    /// The copy kernel forced for this case (`Some(true)`: tiled transpose, `Some(false)`:
    /// rows; `None`: the adapter's choice, see `Gpu::tiled_copy`).
    pub tiled_copy: Option<bool>,
}

/// The coop GEMM's bound against the f32 reference. Rounding A and B to f16 (unit roundoff
/// u = 2⁻¹¹) perturbs each product a·b by a relative ≤ 2u, RMS √(2/3)·u for independent
/// round-offs; over a K-term sum of random-signed products the perturbation and the result
/// both grow as √K, so the normwise relative error stays ≈ √(2/3)·u ≈ 4.0e-4 at any K (bias
/// and residual only shrink it; GELU's slope is ≤ 1.13). The bound is 4u = 2⁻⁹ ≈ 1.95e-3.
pub const COOP_F32_TOL: f64 = 1.0 / 512.0;

/// The f16-weight kernels' bound against the f32 reference. Only the weight is rounded to f16
/// (unit roundoff u = 2⁻¹¹; the activations and the f32 accumulation are exact as in the f32
/// kernels): each product a·b becomes a·b·(1+δ), |δ| ≤ u, RMS u/√3 for uniform round-off,
/// so by the argument of [`COOP_F32_TOL`] the normwise relative error is ≈ u/√3 ≈ 2.8e-4 at
/// any K. The bound is 2u = 2⁻¹⁰ ≈ 9.8e-4. Against the reference computed on the f16-rounded
/// weight, the f32 kernels' own tolerance applies unchanged (1e-5: the weight is converted
/// exactly, f16 → f32).
pub const F16W_F32_TOL: f64 = 1.0 / 1024.0;

/// The coop attention's bound against the f32 reference for `op` (an attention op). The kernel
/// rounds the scaled q, the (normalised) k, the weights p = exp(s − m) and v to f16 (unit
/// roundoff u = 2⁻¹¹, RMS u/√3 per uniform round-off); the softmax state and both products
/// accumulate in f32. A logit s = Σᵢ qᵢkᵢ moves by δs = Σᵢ qᵢkᵢ(εqᵢ + εkᵢ), RMS u·√(2/3)·S with
/// S = ‖q∘k‖₂; each weight then moves by a relative δs + εp and each value by εv, and the output
/// o = Σⱼ wⱼvⱼ by a relative ≈ √(RMS(δs)² + 2u²/3) (the weights' errors average like the
/// values). For the validation inputs (q, k, v uniform in [−1, 1)): dot attention with scale
/// 1/√dh has S ≈ 1/3; cosine attention S ≈ λ/√dh with λ = exp(min(ls, ln 100)) ≤ 100. The
/// bound is 4× that estimate: 4u·√((2/3)·S² + 2/3) (dot: 1.7e-3; cosine dh 32: 2.8e-2).
pub fn attn_coop_tol(op: &Op) -> f64 {
    let u = 1.0 / 2048.0;
    let (cosine, dh) = match op {
        Op::Attention { cosine, dh, .. } | Op::WindowAttention { cosine, dh, .. } => (*cosine, *dh),
        Op::CrossAttention { dh, .. } => (false, *dh),
        _ => return 0.0,
    };
    let s = if cosine {
        100.0 / (dh as f64).sqrt()
    } else {
        1.0 / 3.0
    };
    4.0 * u * ((2.0 / 3.0) * s * s + 2.0 / 3.0).sqrt()
}

fn case(
    kernel: &'static str,
    label: impl Into<String>,
    op: Op,
    inputs: Vec<Input>,
    tol: f64,
) -> Case {
    Case {
        kernel,
        label: label.into(),
        op,
        inputs,
        tol,
        gemm: None,
        attn: None,
        f16_emulated_tol: None,
        f16_weight: false,
        dense_weight: false,
        tiled_copy: None,
    }
}

/// The element type a case's weight (input 1) is uploaded in.
fn weight_dtype(c: &Case) -> crate::gpu::DType {
    if c.f16_weight {
        crate::gpu::DType::F16
    } else {
        crate::gpu::DType::F32
    }
}

/// Uploads input `j` of `c` as the op under test reads it: a conv2d weight packed on the host
/// where the model's [`crate::backend::Backend::upload_param`] stores it so
/// ([`crate::kernels::conv::stores_packed`]; unless `dense_weight`), a linear or conv weight as
/// f16 for `f16_weight`, anything else dense f32.
fn upload_input(gpu: &Gpu, c: &Case, j: usize, shape: &[usize], d: &[f32]) -> Result<GpuTensor> {
    let dtype = if j == 1 {
        weight_dtype(c)
    } else {
        crate::gpu::DType::F32
    };
    if j == 1
        && !c.dense_weight
        && matches!(c.op, Op::Conv2d { .. })
        && crate::kernels::conv::stores_packed(shape, dtype)
    {
        return crate::kernels::conv::upload_packed(gpu, shape, d, dtype);
    }
    match dtype {
        crate::gpu::DType::F16 => gpu.upload_f16(shape, d),
        crate::gpu::DType::F32 => gpu.upload(shape, d),
    }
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

/// (m, n, k, trans_b) of a GEMM op, `None` for other ops.
fn gemm_dims(op: &Op, inputs: &[Input]) -> Option<(usize, usize, usize, bool)> {
    match op {
        Op::Linear { .. } | Op::LayerNormLinear { .. } => {
            let (_, m, n, k) = crate::shape::linear_dims(&inputs[0].shape, &inputs[1].shape);
            Some((m, n, k, true))
        }
        Op::Matmul { trans_b, .. } => {
            let a = &inputs[0].shape;
            let b = &inputs[1].shape;
            Some((a[1], if *trans_b { b[1] } else { b[2] }, a[2], *trans_b))
        }
        _ => None,
    }
}

/// Why `c`'s forced GEMM variant cannot run on `gpu` (`None` when it can, or nothing is forced).
pub fn unsupported_reason(gpu: &Gpu, c: &Case) -> Option<String> {
    if c.f16_weight && !gpu.info.shader_f16 {
        return Some("no SHADER_F16 (f16 weights)".into());
    }
    if let Some(want) = c.attn {
        let Some(dh) = attn_head_dim(&c.op) else {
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

/// The head dim of an attention op, `None` for other ops.
pub fn attn_head_dim(op: &Op) -> Option<usize> {
    match op {
        Op::Attention { dh, .. }
        | Op::WindowAttention { dh, .. }
        | Op::CrossAttention { dh, .. } => Some(*dh),
        _ => None,
    }
}

/// Runs one case on both backends.
pub fn run_case(gpu: &Gpu, cpu: &Cpu, c: &Case, seed: u64) -> Outcome {
    let mk = |rel: f64, pass: bool, ms: f64, note: String| Outcome {
        kernel: c.kernel.to_string(),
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
    let run = || -> Result<(Vec<Vec<f32>>, Vec<Vec<f32>>, f64, bool)> {
        let cv = cpu_ref(&data)?;
        let gi: Vec<_> = c
            .inputs
            .iter()
            .zip(&data)
            .enumerate()
            .map(|(j, (i, d))| upload_input(gpu, c, j, &i.shape, d))
            .collect::<Result<_>>()?;
        gpu.poison_free_buffers(f32::NAN)?;
        gpu.wait()?;
        let prev = match c.gemm {
            Some(g) => Some(gpu.set_gemm_choice(Some(g))?),
            None => None,
        };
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
        let prev_copy = gpu.set_tiled_copy(c.tiled_copy)?;
        let prev_attn = match c.attn {
            Some(a) => Some(gpu.set_attn_choice(Some(a))?),
            None => None,
        };
        let t0 = std::time::Instant::now();
        let go = c.op.apply(gpu, &gi);
        let waited = gpu.wait();
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if let Some(a) = prev_attn {
            gpu.set_attn_choice(a)?;
        }
        gpu.set_tiled_copy(prev_copy)?;
        if let Some(p) = prev {
            gpu.set_gemm_choice(p)?;
        }
        let go = go?;
        waited?;
        let gv: Vec<Vec<f32>> = go.iter().map(|t| gpu.download(t)).collect::<Result<_>>()?;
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
                let u = cpu.layer_norm(&up(0)?, &up(n - 2)?, &up(n - 1)?, eps)?;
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
    match run() {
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

/// The tables' 1-D RoPE for head dim `dh` (base 10000, no offsets).
fn test_rope(dh: usize) -> Rope {
    Rope {
        inv_freq: crate::rope::inv_freq(10000.0, dh).into(),
        offset_even: 0.0,
        offset_odd: 0.0,
    }
}

fn attn_case(
    kernel: &'static str,
    g: usize,
    n: usize,
    heads: usize,
    dh: usize,
    cosine: bool,
    rope: bool,
    mask: Option<usize>,
    tol: f64,
) -> Case {
    let mut inputs = vec![inp(&[g, n, 3 * heads * dh])];
    if cosine {
        inputs.push(inp_d(&[heads], Dist::Uniform(1.0, 5.5)));
    }
    if let Some(nw) = mask {
        inputs.push(inp_d(&[nw, n, n], Dist::Mask));
    }
    let r = rope.then(|| test_rope(dh));
    case(
        kernel,
        format!(
            "G{g} N{n} h{heads} d{dh}{}{}{}",
            if cosine { " cos" } else { " dot" },
            if rope { " rope" } else { "" },
            if mask.is_some() { " mask" } else { "" }
        ),
        Op::Attention {
            heads,
            dh,
            cosine,
            rope: r,
            mask: mask.is_some(),
            scale: 1.0 / (dh as f32).sqrt(),
        },
        inputs,
        tol,
    )
}

/// A windowed-attention case on a `(B, h, w)` grid with window `ws`: Hiera-style (dot, no
/// RoPE) or fuser-style (cosine + RoPE); `mask` adds a mask over every window, `pad` reads the
/// padded tokens from a pad row, `q_pool` max-pools q onto the 2×-pooled grid with half the
/// window.
#[allow(clippy::too_many_arguments)]
pub fn win_case(
    batch: usize,
    (h, w, ws): (usize, usize, usize),
    shift: usize,
    heads: usize,
    dh: usize,
    fuser_style: bool,
    mask: bool,
    pad: bool,
    q_pool: bool,
    tol: f64,
) -> Case {
    let kv = WinGrid { h, w, ws };
    let q = if q_pool {
        WinGrid {
            h: h / 2,
            w: w / 2,
            ws: ws / 2,
        }
    } else {
        kv
    };
    let nw = h.div_ceil(ws) * w.div_ceil(ws);
    let mut inputs = vec![inp(&[batch, h, w, 3 * heads * dh])];
    if fuser_style {
        inputs.push(inp_d(&[heads], Dist::Uniform(1.0, 5.5)));
    }
    if mask {
        inputs.push(inp_d(&[nw, q.ws * q.ws, ws * ws], Dist::Mask));
    }
    if pad {
        inputs.push(inp(&[3 * heads * dh]));
    }
    let rope = fuser_style.then(|| Rope {
        inv_freq: crate::rope::inv_freq(10000.0, dh).into(),
        offset_even: 0.0,
        offset_odd: 0.1,
    });
    case(
        "attention",
        format!(
            "windows B{batch} {h}x{w} ws{ws}{}{} h{heads} d{dh}{}{}{}",
            if shift > 0 {
                format!(" shift{shift}")
            } else {
                String::new()
            },
            if q_pool { " q-pool" } else { "" },
            if fuser_style { " cos rope" } else { " dot" },
            if mask { " mask" } else { "" },
            if pad { " pad-row" } else { "" },
        ),
        Op::WindowAttention {
            heads,
            dh,
            cosine: fuser_style,
            rope,
            mask,
            batch,
            q,
            kv,
            shift,
            pad,
            q_pool,
        },
        inputs,
        tol,
    )
}

/// Both copy kernels for every permute of `base` (labels prefixed `[copy tiled]` /
/// `[copy rows]`): the adapter runs one of them by default, so each is validated on every
/// adapter.
pub fn copy_variants(base: &[Case]) -> Vec<Case> {
    let mut v = Vec::new();
    for c in base.iter().filter(|c| matches!(c.op, Op::Permute(_))) {
        for tiled in [true, false] {
            let mut f = c.clone();
            f.label = format!(
                "[copy {}] {}",
                if tiled { "tiled" } else { "rows" },
                c.label
            );
            f.tiled_copy = Some(tiled);
            v.push(f);
        }
    }
    v
}

/// `c` with GEMM variant `g` forced (label prefixed with the variant); the coop variant gets
/// the f16 tolerance against the f32 reference and keeps `c.tol` against the f16-rounded one.
pub fn forced(c: &Case, g: GemmChoice) -> Case {
    let mut f = c.clone();
    f.label = format!("[{}] {}", g.name(), c.label);
    f.gemm = Some(g);
    if g == GemmChoice::Coop {
        f.f16_emulated_tol = Some(c.tol);
        f.tol = COOP_F32_TOL;
    }
    f
}

/// `c` (an attention case) with attention variant `a` forced (label prefixed `[attn NAME]`);
/// the coop variant gets the f16 bound [`attn_coop_tol`] (or `c.tol`, if larger).
pub fn attn_forced(c: &Case, a: AttnChoice) -> Case {
    let mut f = c.clone();
    f.label = format!("[attn {}] {}", a.name(), c.label);
    f.attn = Some(a);
    if a == AttnChoice::Coop {
        f.tol = c.tol.max(attn_coop_tol(&c.op));
    }
    f
}

/// Every attention case of `base` once per forced attention variant.
pub fn attn_variants(base: &[Case]) -> Vec<Case> {
    let mut v = Vec::new();
    for (_, a) in AttnChoice::ALL {
        for c in base
            .iter()
            .filter(|c| c.attn.is_none() && attn_head_dim(&c.op).is_some())
        {
            v.push(attn_forced(c, a));
        }
    }
    v
}

/// `c` with its weight (input 1) stored as f16 (label prefixed `[f16w]`): bounded by
/// [`F16W_F32_TOL`] (or the coop bound, if larger) against the f32 reference and by `c.tol`
/// against the reference on the f16-rounded operands.
///
/// A sigmoid output without a residual gets 4× the bound: σ'(y)/σ(y) = 1 − σ(y) ≤ 1, so the
/// output's relative error is the pre-activation's *absolute* error |Δy| (not its relative
/// one), ≈ u/√3 · ‖x ⊙ w‖ per output; the table's sigmoid head (weights at a trained head's
/// scale, ‖x ⊙ w‖ ≈ 1.3) has |Δy| ≈ 3.8e-4 RMS, so with few outputs 2u is only ≈ 2.6σ and
/// 8u ≈ 10σ.
pub fn f16_weight(c: &Case) -> Case {
    let mut f = c.clone();
    f.label = format!("[f16w] {}", c.label);
    f.f16_weight = true;
    if f.f16_emulated_tol.is_none() {
        f.f16_emulated_tol = Some(c.tol);
    }
    let sigmoid_out = matches!(
        c.op,
        Op::Linear {
            act: Act::Sigmoid,
            residual: false,
            ..
        } | Op::LayerNormLinear {
            act: Act::Sigmoid,
            residual: false,
            ..
        }
    );
    f.tol = c
        .tol
        .max(F16W_F32_TOL * if sigmoid_out { 4.0 } else { 1.0 });
    f
}

/// The f16-weight rows of a table: every linear GEMM case (automatic and each forced variant
/// already in `all`) and every convolution (automatic, and forced `tiled` / `subgroup`, the
/// two conv kernels).
pub fn f16_weight_cases(all: &[Case]) -> Vec<Case> {
    let mut v = Vec::new();
    for c in all {
        match c.op {
            Op::Linear { .. } | Op::LayerNormLinear { .. } => v.push(f16_weight(c)),
            Op::Conv2d { .. } | Op::ConvT2x2 { .. } if c.gemm.is_none() => {
                v.push(f16_weight(c));
                for g in [GemmChoice::Tiled, GemmChoice::Subgroup] {
                    v.push(f16_weight(&forced(c, g)));
                }
            }
            _ => {}
        }
    }
    v
}

/// The dense-weight rows of a table: every conv2d whose weight the model stores packed
/// ([`crate::kernels::conv::stores_packed`]: a spatial kernel, or f16; automatic, forced and
/// f16-weight rows alike) once more with its weight uploaded dense, so conv2d runs the on-device
/// pack (`conv_pack`, f32 and f16) before the product.
pub fn dense_weight_cases(all: &[Case]) -> Vec<Case> {
    all.iter()
        .filter(|c| {
            matches!(c.op, Op::Conv2d { .. })
                && c.inputs
                    .get(1)
                    .is_some_and(|w| crate::kernels::conv::stores_packed(&w.shape, weight_dtype(c)))
        })
        .map(|c| {
            let mut d = c.clone();
            d.label = format!("[dense w] {}", c.label);
            d.dense_weight = true;
            d
        })
        .collect()
}

/// Whether variant `g` can serve `c`'s shape at all (on an adapter that has it): the subgroup
/// and SIMT kernels need K % 4 == 0 and, for B (K, N), N % 4 == 0; tiled and coop take any
/// shape.
fn variant_fits(c: &Case, g: GemmChoice) -> bool {
    let Some((_, n, k, tb)) = gemm_dims(&c.op, &c.inputs) else {
        return false;
    };
    match g {
        GemmChoice::Tiled | GemmChoice::Coop => true,
        GemmChoice::Subgroup => k % 4 == 0 && (tb || n % 4 == 0),
        GemmChoice::Simt => k % 4 == 0 && (tb || n % 4 == 0),
    }
}

/// Every GEMM case of `base` once per forced variant that fits its shape.
pub fn gemm_variants(base: &[Case]) -> Vec<Case> {
    let mut v = Vec::new();
    for (_, g) in GemmChoice::ALL {
        for c in base.iter().filter(|c| c.kernel == "gemm") {
            if variant_fits(c, g) {
                v.push(forced(c, g));
            }
        }
    }
    v
}

/// The validation table. `full` adds the official model's largest real shapes (memory heavy).
pub fn cases(full: bool) -> Vec<Case> {
    let mut v = base_cases(full);
    // Each GEMM variant on the GEMM rows (odd sizes and the model's real shapes), plus a
    // (K×N) matmul with N % 4 == 0 for the SIMT kernel's vec4 B loads.
    let mut g: Vec<Case> = v
        .iter()
        .filter(|c| c.kernel == "gemm" && !c.label.contains("65536"))
        .cloned()
        .collect();
    g.push(case(
        "gemm",
        "matmul 3x17x36·36x20",
        Op::Matmul {
            trans_b: false,
            alpha: 1.0,
        },
        vec![inp(&[3, 17, 36]), inp(&[3, 36, 20])],
        1e-5,
    ));
    v.extend(gemm_variants(&g));
    let a = attn_variants(&v);
    v.extend(a);
    let f = f16_weight_cases(&v);
    v.extend(f);
    let d = dense_weight_cases(&v);
    v.extend(d);
    let c = copy_variants(&v);
    v.extend(c);
    v
}

/// The inputs of a LayerNorm-prologue linear: x (rows × k, off-centre so the mean matters),
/// the weight at a trained layer's scale (variance 1/k: pre-activations O(1) on the normalised
/// rows), the optional bias and residual, γ and β.
fn ln_linear_inputs(rows: &[usize], k: usize, n: usize, bias: bool, residual: bool) -> Vec<Input> {
    let mut xs = rows.to_vec();
    xs.push(k);
    let a = (3.0 / k as f32).sqrt();
    let mut v = vec![
        inp_d(&xs, Dist::Uniform(-1.0, 3.0)),
        inp_d(&[n, k], Dist::Uniform(-a, a)),
    ];
    if bias {
        v.push(inp(&[n]));
    }
    if residual {
        let mut ys = rows.to_vec();
        ys.push(n);
        v.push(inp(&ys));
    }
    v.push(inp_d(&[k], Dist::Uniform(0.5, 1.5)));
    v.push(inp(&[k]));
    v
}

fn base_cases(full: bool) -> Vec<Case> {
    let mut v = Vec::new();
    // LayerNorm in the GEMM prologue (Hiera and fuser pre-norms), at the model's widths and
    // odd sizes (K = 53: the tiled kernel).
    v.push(case(
        "gemm",
        "ln+qkv 2x16x16x144·432 +b (Hiera-L stage 0)",
        Op::LayerNormLinear {
            eps: 1e-6,
            act: Act::None,
            bias: true,
            residual: false,
        },
        ln_linear_inputs(&[2, 16, 16], 144, 432, true, false),
        1e-5,
    ));
    v.push(case(
        "gemm",
        "ln+fc1 1000x256·1024 gelu +b (fuser)",
        Op::LayerNormLinear {
            eps: 1e-5,
            act: Act::Gelu,
            bias: true,
            residual: false,
        },
        ln_linear_inputs(&[1000], 256, 1024, true, false),
        1e-5,
    ));
    v.push(case(
        "gemm",
        "ln+linear 300x96·120 gelu +b (N within two SIMT / tiled blocks: fused there)",
        Op::LayerNormLinear {
            eps: 1e-6,
            act: Act::Gelu,
            bias: true,
            residual: false,
        },
        ln_linear_inputs(&[300], 96, 120, true, false),
        1e-5,
    ));
    v.push(case(
        "gemm",
        "ln+linear 45x64·60 +b +res (N ≤ 64: fused on every variant, coop too)",
        Op::LayerNormLinear {
            eps: 1e-6,
            act: Act::None,
            bias: true,
            residual: true,
        },
        ln_linear_inputs(&[45], 64, 60, true, true),
        1e-5,
    ));
    v.push(case(
        "gemm",
        "ln+fc1 37x1152·4608 gelu +b (Hiera-L stage 3: many subgroup strips)",
        Op::LayerNormLinear {
            eps: 1e-6,
            act: Act::Gelu,
            bias: true,
            residual: false,
        },
        ln_linear_inputs(&[37], 1152, 4608, true, false),
        1e-5,
    ));
    // The unfused pair of ln+fc1, for `bench --kernels` (fused vs layer_norm + linear).
    v.push(case(
        "norm",
        "layer_norm 1000x256 (ln+fc1 unfused)",
        Op::LayerNorm(1e-5),
        vec![
            inp_d(&[1000, 256], Dist::Uniform(-1.0, 3.0)),
            inp(&[256]),
            inp(&[256]),
        ],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "linear 1000x256·1024 gelu +b (ln+fc1 unfused)",
        Op::Linear {
            act: Act::Gelu,
            bias: true,
            residual: false,
        },
        vec![inp(&[1000, 256]), inp(&[1024, 256]), inp(&[1024])],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "ln+linear 37x53·19 relu +res nobias",
        Op::LayerNormLinear {
            eps: 1e-6,
            act: Act::Relu,
            bias: false,
            residual: true,
        },
        ln_linear_inputs(&[37], 53, 19, false, true),
        1e-5,
    ));
    // GEMM / linear
    v.push(case(
        "gemm",
        "linear 37x29·13 +b",
        Op::Linear {
            act: Act::None,
            bias: true,
            residual: false,
        },
        vec![inp(&[37, 29]), inp(&[13, 29]), inp(&[13])],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "linear 3x5x67·130 gelu +b +res",
        Op::Linear {
            act: Act::Gelu,
            bias: true,
            residual: true,
        },
        vec![
            inp(&[3, 5, 67]),
            inp(&[130, 67]),
            inp(&[130]),
            inp(&[3, 5, 130]),
        ],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "grouped linear 5x(2x256·256) relu +b (decoder MLPs)",
        Op::Linear {
            act: Act::Relu,
            bias: true,
            residual: false,
        },
        vec![inp(&[5, 2, 256]), inp(&[5, 256, 256]), inp(&[5, 256])],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "linear 2x256·4 sigmoid +b (decoder IoU / box head)",
        Op::Linear {
            act: Act::Sigmoid,
            bias: true,
            residual: false,
        },
        // Weights at a trained head's scale (≈ 1/√K): pre-activations O(1), the sigmoid's
        // working range (see `f16_weight` for what f16 weights do to it).
        vec![
            inp_d(&[2, 256], Dist::Uniform(-4.0, 4.0)),
            inp_d(&[4, 256], Dist::Uniform(-0.0625, 0.0625)),
            inp(&[4]),
        ],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "grouped linear 3x7x5x33·19 gelu +b +res",
        Op::Linear {
            act: Act::Gelu,
            bias: true,
            residual: true,
        },
        vec![
            inp(&[3, 7, 5, 33]),
            inp(&[3, 19, 33]),
            inp(&[3, 19]),
            inp(&[3, 7, 5, 19]),
        ],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "linear 100x256·2048 relu",
        Op::Linear {
            act: Act::Relu,
            bias: true,
            residual: false,
        },
        vec![inp(&[100, 256]), inp(&[2048, 256]), inp(&[2048])],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "hiera qkv 4096x576·1728",
        Op::Linear {
            act: Act::None,
            bias: true,
            residual: false,
        },
        vec![inp(&[4096, 576]), inp(&[1728, 576]), inp(&[1728])],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "hiera fc2 1024x4608·1152 +res",
        Op::Linear {
            act: Act::None,
            bias: true,
            residual: true,
        },
        vec![
            inp(&[1024, 4608]),
            inp(&[1152, 4608]),
            inp(&[1152]),
            inp(&[1024, 1152]),
        ],
        1e-4,
    ));
    v.push(case(
        "gemm",
        "matmul 3x17x33·33x21",
        Op::Matmul {
            trans_b: false,
            alpha: 1.0,
        },
        vec![inp(&[3, 17, 33]), inp(&[3, 33, 21])],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "matmul 2x5x32·(32x4096) shared-B ᵀ",
        Op::Matmul {
            trans_b: true,
            alpha: 0.5,
        },
        vec![inp(&[2, 5, 32]), inp(&[1, 4096, 32])],
        1e-5,
    ));
    v.push(case(
        "gemm",
        "hypernet 2x5x32·32x65536",
        Op::Matmul {
            trans_b: false,
            alpha: 1.0,
        },
        vec![inp(&[2, 5, 32]), inp(&[2, 32, 65536])],
        1e-5,
    ));
    // elementwise
    for (u, nm) in [
        (Unary::Gelu, "gelu"),
        (Unary::Relu, "relu"),
        (Unary::Sigmoid, "sigmoid"),
    ] {
        v.push(case(
            "elementwise",
            format!("{nm} 1000003"),
            Op::Unary(u),
            vec![inp_d(&[1000003], Dist::Uniform(-8.0, 8.0))],
            1e-5,
        ));
    }
    v.push(case(
        "binary",
        "add same 7x333",
        Op::Binary(BinOp::Add),
        vec![inp(&[7, 333]), inp(&[7, 333])],
        1e-5,
    ));
    v.push(case(
        "binary",
        "add dense_lemb 2x64x16x16 + 64x16x16",
        Op::Binary(BinOp::Add),
        vec![inp(&[2, 64, 16, 16]), inp(&[1, 64, 16, 16])],
        1e-5,
    ));
    v.push(case(
        "binary",
        "mul box 6x4 · 4",
        Op::Binary(BinOp::Mul),
        vec![inp(&[6, 4]), inp(&[4])],
        1e-5,
    ));
    v.push(case(
        "binary",
        "sub 5x7 - 7",
        Op::Binary(BinOp::Sub),
        vec![inp(&[5, 7]), inp(&[7])],
        1e-5,
    ));
    v.push(case(
        "elementwise",
        "affine 12345",
        Op::Affine(1.7, -0.3),
        vec![inp(&[12345])],
        1e-5,
    ));
    v.push(case(
        "elementwise",
        "softmax 37x1031",
        Op::Softmax,
        vec![inp_d(&[37, 1031], Dist::Uniform(-10.0, 10.0))],
        1e-5,
    ));
    // norms
    v.push(case(
        "norm",
        "layer_norm 333x144 eps1e-6",
        Op::LayerNorm(1e-6),
        vec![inp(&[333, 144]), inp(&[144]), inp(&[144])],
        1e-5,
    ));
    v.push(case(
        "norm",
        "layer_norm 65x1152 eps1e-5",
        Op::LayerNorm(1e-5),
        vec![
            inp_d(&[65, 1152], Dist::Uniform(2.0, 5.0)),
            inp(&[1152]),
            inp(&[1152]),
        ],
        1e-5,
    ));
    v.push(case(
        "norm",
        "layer_norm wide 9x2305",
        Op::LayerNorm(1e-5),
        vec![inp(&[9, 2305]), inp(&[2305]), inp(&[2305])],
        1e-5,
    ));
    v.push(case(
        "norm",
        "layer_norm 7x3",
        Op::LayerNorm(1e-5),
        vec![inp(&[7, 3]), inp(&[3]), inp(&[3])],
        1e-5,
    ));
    v.push(case(
        "norm",
        "layer_norm2d 2x64x33x17",
        Op::LayerNorm2d(1e-6, Act::None),
        vec![inp(&[2, 64, 33, 17]), inp(&[64]), inp(&[64])],
        1e-5,
    ));
    v.push(case(
        "norm",
        "layer_norm2d gelu 2x64x128x128 (decoder upscaling)",
        Op::LayerNorm2d(1e-6, Act::Gelu),
        vec![inp(&[2, 64, 128, 128]), inp(&[64]), inp(&[64])],
        1e-5,
    ));
    // conv
    v.push(case(
        "conv",
        "patch embed 1x3x67x61 k7 s4 p3",
        Op::Conv2d {
            stride: 4,
            pad: 3,
            bias: true,
            residual: false,
        },
        vec![inp(&[1, 3, 67, 61]), inp(&[24, 3, 7, 7]), inp(&[24])],
        1e-5,
    ));
    v.push(case(
        "conv",
        "3x3 p1 2x32x33x31→64",
        Op::Conv2d {
            stride: 1,
            pad: 1,
            bias: true,
            residual: false,
        },
        vec![inp(&[2, 32, 33, 31]), inp(&[64, 32, 3, 3]), inp(&[64])],
        1e-5,
    ));
    v.push(case(
        "conv",
        "1x1 1x144x40x24→256 nobias",
        Op::Conv2d {
            stride: 1,
            pad: 0,
            bias: false,
            residual: false,
        },
        vec![inp(&[1, 144, 40, 24]), inp(&[256, 144, 1, 1])],
        1e-5,
    ));
    v.push(case(
        "conv",
        "1x1 +res 1x12x5x7→9 (H·W odd: implicit-GEMM conv)",
        Op::Conv2d {
            stride: 1,
            pad: 0,
            bias: true,
            residual: true,
        },
        vec![
            inp(&[1, 12, 5, 7]),
            inp(&[9, 12, 1, 1]),
            inp(&[9]),
            inp(&[1, 9, 5, 7]),
        ],
        1e-5,
    ));
    v.push(case(
        "conv",
        "decoder conv_s0 1x1 1x256x128x128→32 (as GEMM)",
        Op::Conv2d {
            stride: 1,
            pad: 0,
            bias: true,
            residual: false,
        },
        vec![inp(&[1, 256, 128, 128]), inp(&[32, 256, 1, 1]), inp(&[32])],
        1e-5,
    ));
    v.push(case(
        "conv",
        "maskfeature 3x3 p1 1x32x64x64→16",
        Op::Conv2d {
            stride: 1,
            pad: 1,
            bias: true,
            residual: false,
        },
        vec![inp(&[1, 32, 64, 64]), inp(&[16, 32, 3, 3]), inp(&[16])],
        1e-5,
    ));
    v.push(case(
        "conv",
        "3x3 p1 +res 1x6x10x12→37 (4 | ow, 8 ∤ ow: 4 sliding columns per lane)",
        Op::Conv2d {
            stride: 1,
            pad: 1,
            bias: true,
            residual: true,
        },
        vec![
            inp(&[1, 6, 10, 12]),
            inp(&[37, 6, 3, 3]),
            inp(&[37]),
            inp(&[1, 37, 10, 12]),
        ],
        1e-5,
    ));
    v.push(case(
        "conv",
        "3x3 s2 p0 1x5x9x11→33 nobias",
        Op::Conv2d {
            stride: 2,
            pad: 0,
            bias: false,
            residual: false,
        },
        vec![inp(&[1, 5, 9, 11]), inp(&[33, 5, 3, 3])],
        1e-5,
    ));
    v.push(case(
        "conv",
        "convT2x2 2x256x16x16→64",
        Op::ConvT2x2 {
            bias: true,
            residual: false,
        },
        vec![inp(&[2, 256, 16, 16]), inp(&[256, 64, 2, 2]), inp(&[64])],
        1e-5,
    ));
    v.push(case(
        "conv",
        "convT2x2 1x5x3x7→3 nobias",
        Op::ConvT2x2 {
            bias: false,
            residual: false,
        },
        vec![inp(&[1, 5, 3, 7]), inp(&[5, 3, 2, 2])],
        1e-5,
    ));
    v.push(case(
        "conv",
        "neck lateral 1x1 +res 2x48x16x16→32 (FPN top-down sum)",
        Op::Conv2d {
            stride: 1,
            pad: 0,
            bias: true,
            residual: true,
        },
        vec![
            inp(&[2, 48, 16, 16]),
            inp(&[32, 48, 1, 1]),
            inp(&[32]),
            inp(&[2, 32, 16, 16]),
        ],
        1e-5,
    ));
    v.push(case(
        "conv",
        "3x3 s2 p1 +res nobias 1x7x9x11→5",
        Op::Conv2d {
            stride: 2,
            pad: 1,
            bias: false,
            residual: true,
        },
        vec![inp(&[1, 7, 9, 11]), inp(&[5, 7, 3, 3]), inp(&[1, 5, 5, 6])],
        1e-5,
    ));
    v.push(case(
        "conv",
        "convT2x2 +res 2x256x32x32→64 (decoder upscaling + feat_s1)",
        Op::ConvT2x2 {
            bias: true,
            residual: true,
        },
        vec![
            inp(&[2, 256, 32, 32]),
            inp(&[256, 64, 2, 2]),
            inp(&[64]),
            inp(&[2, 64, 64, 64]),
        ],
        1e-5,
    ));
    // resampling
    v.push(case(
        "resize",
        "bicubic pos-embed 1x24x7x7→64x64",
        Op::Resize {
            oh: 64,
            ow: 64,
            mode: Interp::Bicubic,
        },
        vec![inp(&[1, 24, 7, 7])],
        1e-5,
    ));
    v.push(case(
        "resize",
        "bicubic 2x3x13x9→5x31",
        Op::Resize {
            oh: 5,
            ow: 31,
            mode: Interp::Bicubic,
        },
        vec![inp(&[2, 3, 13, 9])],
        1e-5,
    ));
    v.push(case(
        "resize",
        "bilinear 3x17x23→64x41",
        Op::Resize {
            oh: 64,
            ow: 41,
            mode: Interp::Bilinear {
                align_corners: false,
            },
        },
        vec![inp(&[3, 17, 23])],
        1e-5,
    ));
    v.push(case(
        "resize",
        "bilinear shrink 2x50x40→13x7",
        Op::Resize {
            oh: 13,
            ow: 7,
            mode: Interp::Bilinear {
                align_corners: false,
            },
        },
        vec![inp(&[2, 50, 40])],
        1e-5,
    ));
    v.push(case(
        "resize",
        "bilinear ac 2x9x11→20x5",
        Op::Resize {
            oh: 20,
            ow: 5,
            mode: Interp::Bilinear {
                align_corners: true,
            },
        },
        vec![inp(&[2, 9, 11])],
        1e-5,
    ));
    v.push(case(
        "resize",
        "nearest x2 1x64x8x8→16x16",
        Op::Resize {
            oh: 16,
            ow: 16,
            mode: Interp::Nearest,
        },
        vec![inp(&[1, 64, 8, 8])],
        1e-5,
    ));
    v.push(case(
        "resize",
        "nearest 1x3x7x5→11x13",
        Op::Resize {
            oh: 11,
            ow: 13,
            mode: Interp::Nearest,
        },
        vec![inp(&[1, 3, 7, 5])],
        1e-5,
    ));
    v.push(case(
        "resize",
        "mask 2x64x64 →256 crop 256x171 →480x321 logits",
        Op::UpsampleMask {
            s: 256,
            ch: 256,
            cw: 171,
            oh: 480,
            ow: 321,
            post: MaskPost::None,
        },
        vec![inp_d(&[2, 64, 64], Dist::Uniform(-6.0, 6.0))],
        1e-5,
    ));
    v.push(case(
        "resize",
        "mask 1x64x64 →256 crop 97x256 →37x100 sigmoid",
        Op::UpsampleMask {
            s: 256,
            ch: 97,
            cw: 256,
            oh: 37,
            ow: 100,
            post: MaskPost::Sigmoid,
        },
        vec![inp_d(&[1, 64, 64], Dist::Uniform(-6.0, 6.0))],
        1e-5,
    ));
    // layout
    v.push(case(
        "layout",
        "maxpool 2x17x15x48",
        Op::MaxPool2x2,
        vec![inp(&[2, 17, 15, 48])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "window_partition pad 2x16x13x24 ws6",
        Op::WindowPartition { ws: 6, shift: 0 },
        vec![inp(&[2, 16, 13, 24])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "window_partition shift 1x16x32x64 ws8 s4",
        Op::WindowPartition { ws: 8, shift: 4 },
        vec![inp(&[1, 16, 32, 64])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "window_unpartition crop 2·9x9x24 → 8x8 ws3",
        Op::WindowUnpartition {
            b: 2,
            h: 8,
            w: 8,
            ws: 3,
            shift: 0,
        },
        vec![inp(&[18, 9, 24])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "window_unpartition shift 8x64x64 → 16x32 s4",
        Op::WindowUnpartition {
            b: 1,
            h: 16,
            w: 32,
            ws: 8,
            shift: 4,
        },
        vec![inp(&[8, 64, 64])],
        1e-5,
    ));
    // The small config's real permutes: patch embedding → channels-last, a stage output →
    // NCHW (tiled transpose), the decoder's view-major mask reorder (rows).
    v.push(case(
        "layout",
        "permute patch embed 1x24x128x128 →NHWC",
        Op::Permute(vec![0, 2, 3, 1]),
        vec![inp(&[1, 24, 128, 128])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "permute stage 1x32x32x96 →NCHW",
        Op::Permute(vec![0, 3, 1, 2]),
        vec![inp(&[1, 32, 32, 96])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "permute masks 2x1x128x128 [1,0,2,3]",
        Op::Permute(vec![1, 0, 2, 3]),
        vec![inp(&[2, 1, 128, 128])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "permute NCHW→NHWC 2x64x9x7",
        Op::Permute(vec![0, 2, 3, 1]),
        vec![inp(&[2, 64, 9, 7])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "permute 3x4x5x6x7 [4,2,0,3,1]",
        Op::Permute(vec![4, 2, 0, 3, 1]),
        vec![inp(&[3, 4, 5, 6, 7])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "narrow 5x9x11 axis1 2..7",
        Op::Narrow {
            axis: 1,
            start: 2,
            len: 5,
        },
        vec![inp(&[5, 9, 11])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "narrow 9x4 axis0 3..9",
        Op::Narrow {
            axis: 0,
            start: 3,
            len: 6,
        },
        vec![inp(&[9, 4])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "concat interleave 2x(1x4x8x1x16) axis3",
        Op::Concat { axis: 3 },
        vec![inp(&[1, 4, 8, 1, 16]), inp(&[1, 4, 8, 1, 16])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "concat 2 copies of decoder tokens 1x9x256 axis0",
        Op::Repeat { times: 2 },
        vec![inp(&[1, 9, 256])],
        1e-5,
    ));
    v.push(case(
        "layout",
        "concat 3 parts axis0",
        Op::Concat { axis: 0 },
        vec![inp(&[2, 5]), inp(&[1, 5]), inp(&[4, 5])],
        1e-5,
    ));
    // attention
    v.push(attn_case(
        "attention",
        5,
        64,
        2,
        24,
        false,
        false,
        None,
        1e-5,
    ));
    v.push(attn_case(
        "attention",
        3,
        37,
        3,
        8,
        false,
        false,
        None,
        1e-5,
    ));
    v.push(attn_case(
        "attention",
        8,
        64,
        2,
        32,
        true,
        true,
        Some(4),
        1e-5,
    ));
    v.push(attn_case("attention", 4, 64, 4, 16, true, true, None, 1e-5));
    v.push(attn_case(
        "attention",
        4,
        64,
        16,
        4,
        false,
        true,
        Some(2),
        1e-5,
    ));
    v.push(attn_case(
        "attention",
        2,
        36,
        1,
        24,
        false,
        false,
        None,
        1e-5,
    ));
    v.push(attn_case(
        "attention",
        1,
        256,
        2,
        24,
        false,
        false,
        None,
        1e-5,
    ));
    v.push(attn_case(
        "attention",
        1,
        1031,
        1,
        48,
        false,
        false,
        None,
        1e-4,
    ));
    v.push(attn_case(
        "attention",
        1,
        2048,
        1,
        72,
        true,
        true,
        None,
        1e-4,
    ));
    // Long key streams at the model's head dim 72 and at 128 (llvmpipe's loop limit for the
    // tile kernels' element loops).
    for (h, d) in [(2usize, 72usize), (1, 128)] {
        v.push(case(
            "attention",
            format!("cross 1x40 vs 4096 h{h} d{d}"),
            Op::CrossAttention {
                heads: h,
                dh: d,
                rope: false,
            },
            vec![inp(&[1, 40, h * d]), inp(&[1, 4096, 2 * h * d])],
            1e-4,
        ));
    }
    v.push(case(
        "attention",
        "token→image 2x9 vs 4096 h8 d16",
        Op::CrossAttention {
            heads: 8,
            dh: 16,
            rope: false,
        },
        vec![inp(&[2, 9, 128]), inp(&[2, 4096, 256])],
        1e-4,
    ));
    v.push(case(
        "attention",
        "image→token 2x4096 vs 9 h8 d16",
        Op::CrossAttention {
            heads: 8,
            dh: 16,
            rope: false,
        },
        vec![inp(&[2, 4096, 128]), inp(&[2, 9, 256])],
        1e-5,
    ));
    // Windowed attention on un-partitioned grids: the small config's real shapes (Hiera
    // stages at 512², the fuser's double grid with its shift), then padding and odd grids.
    v.push(win_case(
        1,
        (128, 128, 8),
        0,
        1,
        24,
        false,
        false,
        false,
        false,
        1e-5,
    ));
    v.push(win_case(
        1,
        (128, 128, 8),
        0,
        2,
        24,
        false,
        false,
        false,
        true,
        1e-5,
    ));
    v.push(win_case(
        1,
        (32, 32, 6),
        0,
        4,
        24,
        false,
        false,
        true,
        false,
        1e-5,
    ));
    v.push(win_case(
        1,
        (32, 64, 8),
        4,
        8,
        32,
        true,
        true,
        false,
        false,
        1e-5,
    ));
    v.push(win_case(
        2,
        (32, 32, 8),
        4,
        16,
        16,
        true,
        true,
        false,
        false,
        1e-5,
    ));
    v.push(win_case(
        2,
        (13, 10, 4),
        1,
        3,
        8,
        false,
        true,
        true,
        false,
        1e-5,
    ));
    v.push(win_case(
        3,
        (11, 9, 5),
        0,
        2,
        12,
        true,
        false,
        false,
        false,
        1e-5,
    ));
    v.push(win_case(
        1,
        (12, 20, 4),
        2,
        1,
        20,
        false,
        false,
        false,
        true,
        1e-5,
    ));
    v.push(case(
        "select",
        "select 4 samples 64x64",
        Op::Select(MaskSelect::Official),
        vec![inp_d(&[4, 4, 4096], Dist::Logits), inp(&[4, 4])],
        1e-7,
    ));
    v.push(case(
        "select",
        "select token0 3 samples",
        Op::Select(MaskSelect::Token0),
        vec![inp_d(&[3, 4, 999], Dist::Logits), inp(&[3, 4])],
        1e-7,
    ));
    if full {
        // The official model's real shapes (1024² input, B = 1).
        v.push(attn_case(
            "attention",
            64,
            64,
            2,
            72,
            false,
            false,
            None,
            1e-5,
        ));
        v.push(attn_case(
            "attention",
            16,
            256,
            8,
            72,
            false,
            false,
            None,
            1e-5,
        ));
        v.push(attn_case(
            "attention",
            1,
            4096,
            8,
            72,
            false,
            false,
            None,
            1e-4,
        ));
        v.push(attn_case(
            "attention",
            128,
            64,
            8,
            32,
            true,
            true,
            Some(128),
            1e-5,
        ));
        v.push(attn_case(
            "attention",
            64,
            64,
            64,
            4,
            false,
            true,
            Some(64),
            1e-5,
        ));
        // Hiera-L at 1024²: stage 0 (256², window 8, 2 heads of 72), the stage-1 q-pool block,
        // stage 2 (64², window 16); the fuser's double grid (64×128, shift 4, mask).
        v.push(win_case(
            1,
            (256, 256, 8),
            0,
            2,
            72,
            false,
            false,
            false,
            false,
            1e-5,
        ));
        v.push(win_case(
            1,
            (256, 256, 8),
            0,
            4,
            72,
            false,
            false,
            false,
            true,
            1e-5,
        ));
        v.push(win_case(
            1,
            (64, 64, 16),
            0,
            8,
            72,
            false,
            false,
            false,
            false,
            1e-5,
        ));
        v.push(win_case(
            1,
            (64, 128, 8),
            4,
            8,
            32,
            true,
            true,
            false,
            false,
            1e-5,
        ));
        v.push(case(
            "gemm",
            "hiera s1 fc1 65536x144·576 gelu (151 MB out, split)",
            Op::Linear {
                act: Act::Gelu,
                bias: true,
                residual: false,
            },
            vec![inp(&[65536, 144]), inp(&[576, 144]), inp(&[576])],
            1e-5,
        ));
        v.push(case(
            "gemm",
            "fuser fc1 8192x256·1024 gelu",
            Op::Linear {
                act: Act::Gelu,
                bias: true,
                residual: false,
            },
            vec![inp(&[8192, 256]), inp(&[1024, 256]), inp(&[1024])],
            1e-5,
        ));
        v.push(case(
            "conv",
            "patch embed 1x3x1024x1024 k7 s4 p3",
            Op::Conv2d {
                stride: 4,
                pad: 3,
                bias: true,
                residual: false,
            },
            vec![inp(&[1, 3, 1024, 1024]), inp(&[144, 3, 7, 7]), inp(&[144])],
            1e-5,
        ));
        v.push(case(
            "conv",
            "maskfeature 3x3 2x32x256x256→64",
            Op::Conv2d {
                stride: 1,
                pad: 1,
                bias: true,
                residual: false,
            },
            vec![inp(&[2, 32, 256, 256]), inp(&[64, 32, 3, 3]), inp(&[64])],
            1e-5,
        ));
        v.push(case(
            "resize",
            "bicubic pos-embed 1x144x7x7→256x256",
            Op::Resize {
                oh: 256,
                ow: 256,
                mode: Interp::Bicubic,
            },
            vec![inp(&[1, 144, 7, 7])],
            1e-5,
        ));
        v.push(case(
            "layout",
            "window_partition 1x256x256x144 ws8",
            Op::WindowPartition { ws: 8, shift: 0 },
            vec![inp(&[1, 256, 256, 144])],
            1e-5,
        ));
        v.push(case(
            "norm",
            "layer_norm 65536x144",
            Op::LayerNorm(1e-6),
            vec![inp(&[65536, 144]), inp(&[144]), inp(&[144])],
            1e-5,
        ));
        v.push(case(
            "resize",
            "mask 2x256x256 →1024 crop 1024x683 →1280x960 sigmoid",
            Op::UpsampleMask {
                s: 1024,
                ch: 683,
                cw: 1024,
                oh: 960,
                ow: 1280,
                post: MaskPost::Sigmoid,
            },
            vec![inp_d(&[2, 256, 256], Dist::Uniform(-6.0, 6.0))],
            1e-5,
        ));
    }
    v
}

/// Key streams at an attention kernel's loop-limit bound on CPU adapters at head dim `dh`:
/// for the subgroup kernel ([`crate::kernels::attention::sg_max_keys`]) keys read straight from
/// K and keys prepared (RoPE), for the scalar kernel
/// ([`crate::kernels::attention::scalar_max_keys`]) dot attention; per stream the longest it
/// takes (a loop budget that undercounts would stop it early and fail) and one tile more
/// (refused).
pub fn long_stream_cases(a: AttnChoice, dh: usize) -> Vec<Case> {
    use crate::kernels::attention::{keys_per_tile, scalar_max_keys, sg_max_keys};
    let streams = match a {
        AttnChoice::Subgroup => vec![
            (sg_max_keys(dh, false), 32, false),
            (sg_max_keys(dh, true), 32, true),
        ],
        AttnChoice::Scalar => vec![(scalar_max_keys(dh), keys_per_tile(dh), false)],
        _ => vec![],
    };
    let mut v = Vec::new();
    for (max, tile, rope) in streams {
        for nk in [max, max + tile] {
            v.push(case(
                "attention",
                format!(
                    "cross 1x8 vs {nk} h1 d{dh}{}",
                    if rope { " rope" } else { "" }
                ),
                Op::CrossAttention { heads: 1, dh, rope },
                vec![inp(&[1, 8, dh]), inp(&[1, nk, 2 * dh])],
                1e-4,
            ));
        }
    }
    v
}

/// Cases with random (odd, ragged) sizes drawn from `seed`, for the randomized tests; the GEMM
/// cases once more per forced variant that fits their shape.
pub fn random_cases(seed: u64) -> Vec<Case> {
    let mut v = random_base_cases(seed);
    let mut r = rand::rngs::StdRng::seed_from_u64(seed ^ 0x9e37_79b9);
    // A (K×N) matmul with N % 4 == 0 and a batched (N×K) one, for the SIMT kernel.
    let (b, m, n, k) = (
        r.gen_range(1..4),
        r.gen_range(1..300),
        4 * r.gen_range(1..60),
        4 * r.gen_range(1..120),
    );
    v.push(case(
        "gemm",
        format!("matmul {b}x{m}x{k}·{n} tb=false (N, K % 4 = 0)"),
        Op::Matmul {
            trans_b: false,
            alpha: 1.3,
        },
        vec![inp(&[b, m, k]), inp(&[b, k, n])],
        1e-5,
    ));
    v.push(case(
        "gemm",
        format!("matmul {b}x{m}x{k}·{n} tb=true (K % 4 = 0)"),
        Op::Matmul {
            trans_b: true,
            alpha: 0.6,
        },
        vec![inp(&[b, m, k]), inp(&[b, n, k])],
        1e-5,
    ));
    let g = gemm_variants(&v);
    v.extend(g);
    // Attention at the tile kernels' head dims (padding to 4, 8 and 16 lanes, the model's 72)
    // with query / key counts that are not multiples of the tiles.
    // (Head dims of the table's `DH4` classes: see `random_head_dim`.)
    let dh = [16usize, 24, 32, 72, 128][r.gen_range(0..5)];
    let (ng, nt) = (r.gen_range(1..4), r.gen_range(1..150));
    let (cosine, rope) = (r.gen_bool(0.5), r.gen_bool(0.5));
    let mask = r.gen_bool(0.5).then(|| r.gen_range(1..=ng));
    v.push(attn_case(
        "attention",
        ng,
        nt,
        r.gen_range(1..4),
        dh,
        cosine,
        rope,
        mask,
        1e-5,
    ));
    let a = attn_variants(&v);
    v.extend(a);
    let f = f16_weight_cases(&v);
    v.extend(f);
    let d = dense_weight_cases(&v);
    v.extend(d);
    let c = copy_variants(&v);
    v.extend(c);
    v
}

/// The padded head-dim classes (`DH4` = ⌈dh / 4⌉, the attention kernels' specialisation)
/// of the validation table's attention cases, ascending.
fn table_dh4_classes() -> Vec<usize> {
    let mut v: Vec<usize> = cases(false)
        .iter()
        .filter_map(|c| attn_head_dim(&c.op))
        .map(|d| d.div_ceil(4))
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// A random even head dim (RoPE rotates halves) of at most `max` (≥ 4): 4·d4 or 4·d4 − 2 for
/// a `d4` of the table's classes ([`table_dh4_classes`]). Every runtime size of a randomized
/// case stays random, but its head dim falls in a class the table compiles anyway: each new
/// class is a new pipeline per attention kernel (5–30 s of shader compilation on llvmpipe),
/// and the rounds drew new ones every time.
fn random_head_dim(r: &mut impl Rng, max: usize) -> usize {
    let classes: Vec<usize> = table_dh4_classes()
        .into_iter()
        .filter(|&d| 4 * d <= max)
        .collect();
    let d4 = classes[r.gen_range(0..classes.len())];
    4 * d4 - 2 * r.gen_range(0..2)
}

fn random_base_cases(seed: u64) -> Vec<Case> {
    let mut r = rand::rngs::StdRng::seed_from_u64(seed ^ 0x5eed_cafe);
    let mut v = Vec::new();
    {
        // LayerNorm-prologue linear: any act, bias and residual; K a multiple of 4 half the
        // time (the subgroup and SIMT kernels), else any (the tiled kernel).
        let (m, n) = (r.gen_range(1..300), r.gen_range(1..200));
        let k = if r.gen_bool(0.5) {
            4 * r.gen_range(1..100)
        } else {
            r.gen_range(2..300)
        };
        let act = [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid][r.gen_range(0..4)];
        let (bias, res) = (r.gen_bool(0.7), r.gen_bool(0.5));
        v.push(case(
            "gemm",
            format!("ln+linear {m}x{k}·{n} {act:?} bias={bias} res={res}"),
            Op::LayerNormLinear {
                eps: 1e-6,
                act,
                bias,
                residual: res,
            },
            ln_linear_inputs(&[m], k, n, bias, res),
            1e-5,
        ));
    }
    let (m, n, k) = (
        r.gen_range(1..300),
        r.gen_range(1..200),
        r.gen_range(1..400),
    );
    let act = [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid][r.gen_range(0..4)];
    v.push(case(
        "gemm",
        format!("linear {m}x{k}·{n} {act:?} +b +res"),
        Op::Linear {
            act,
            bias: true,
            residual: true,
        },
        vec![inp(&[m, k]), inp(&[n, k]), inp(&[n]), inp(&[m, n])],
        1e-5,
    ));
    let (g, mg, ng, kg) = (
        r.gen_range(2..7),
        r.gen_range(1..40),
        r.gen_range(1..90),
        4 * r.gen_range(1..70),
    );
    let act_g = [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid][r.gen_range(0..4)];
    v.push(case(
        "gemm",
        format!("grouped linear {g}x({mg}x{kg}·{ng}) {act_g:?} +b +res"),
        Op::Linear {
            act: act_g,
            bias: true,
            residual: true,
        },
        vec![
            inp(&[g, mg, kg]),
            inp(&[g, ng, kg]),
            inp(&[g, ng]),
            inp(&[g, mg, ng]),
        ],
        1e-5,
    ));
    let (m4, n4, k4) = (
        r.gen_range(1..200),
        r.gen_range(1..150),
        4 * r.gen_range(1..100),
    );
    v.push(case(
        "gemm",
        format!("linear {m4}x{k4}·{n4} gelu +b (K % 4 = 0)"),
        Op::Linear {
            act: Act::Gelu,
            bias: true,
            residual: false,
        },
        vec![inp(&[m4, k4]), inp(&[n4, k4]), inp(&[n4])],
        1e-5,
    ));
    let (b, m2, n2, k2) = (
        r.gen_range(1..5),
        r.gen_range(1..70),
        r.gen_range(1..90),
        r.gen_range(1..130),
    );
    let tb = r.gen_bool(0.5);
    let bshape = if tb { [b, n2, k2] } else { [b, k2, n2] };
    v.push(case(
        "gemm",
        format!("matmul {b}x{m2}x{k2}·{n2} tb={tb}"),
        Op::Matmul {
            trans_b: tb,
            alpha: 0.7,
        },
        vec![inp(&[b, m2, k2]), inp(&bshape)],
        1e-5,
    ));
    let (rows, c) = (r.gen_range(1..200), r.gen_range(1..700));
    v.push(case(
        "norm",
        format!("layer_norm {rows}x{c}"),
        Op::LayerNorm(1e-6),
        vec![inp(&[rows, c]), inp(&[c]), inp(&[c])],
        1e-5,
    ));
    let (nb, cc, h, w) = (
        r.gen_range(1..3),
        r.gen_range(1..40),
        r.gen_range(1..30),
        r.gen_range(1..30),
    );
    let ln_act = [Act::None, Act::Gelu, Act::Relu, Act::Sigmoid][r.gen_range(0..4)];
    v.push(case(
        "norm",
        format!("layer_norm2d {ln_act:?} {nb}x{cc}x{h}x{w}"),
        Op::LayerNorm2d(1e-6, ln_act),
        vec![inp(&[nb, cc, h, w]), inp(&[cc]), inp(&[cc])],
        1e-5,
    ));
    let (kk, st, pd) = (
        [1usize, 3, 5, 7][r.gen_range(0..4)],
        r.gen_range(1..4),
        r.gen_range(0..4),
    );
    let (hh, ww) = (r.gen_range(kk..40), r.gen_range(kk..40));
    let (ci, co) = (r.gen_range(1..9), r.gen_range(1..17));
    let with_res = r.gen_bool(0.5);
    let (coh, cow) = ((hh + 2 * pd - kk) / st + 1, (ww + 2 * pd - kk) / st + 1);
    let mut conv_in = vec![inp(&[nb, ci, hh, ww]), inp(&[co, ci, kk, kk]), inp(&[co])];
    if with_res {
        conv_in.push(inp(&[nb, co, coh, cow]));
    }
    v.push(case(
        "conv",
        format!("conv2d {nb}x{ci}x{hh}x{ww} k{kk} s{st} p{pd} →{co} res={with_res}"),
        Op::Conv2d {
            stride: st,
            pad: pd,
            bias: true,
            residual: with_res,
        },
        conv_in,
        1e-5,
    ));
    // A stride-1 conv with 4 | ow, the sliding-tap kernels' case (8 | ow: 8 columns per lane on
    // CPU adapters, else 4), at any kernel size, padding and output channels (over 32: two row
    // blocks).
    let (ks, ms) = ([1usize, 3, 5, 7][r.gen_range(0..4)], r.gen_range(1..12));
    let ps = r.gen_range(0..=ks / 2);
    let (hs, wsl) = (r.gen_range(ks..30), 4 * ms + ks - 1 - 2 * ps);
    let (cis, cos) = (r.gen_range(1..9), r.gen_range(1..45));
    v.push(case(
        "conv",
        format!(
            "conv2d sliding {nb}x{cis}x{hs}x{wsl} k{ks} p{ps} →{cos} (ow {})",
            4 * ms
        ),
        Op::Conv2d {
            stride: 1,
            pad: ps,
            bias: true,
            residual: false,
        },
        vec![
            inp(&[nb, cis, hs, wsl]),
            inp(&[cos, cis, ks, ks]),
            inp(&[cos]),
        ],
        1e-5,
    ));
    // A 1×1 convolution on the GEMM path (I and H·W multiples of 4; bias per output channel,
    // maybe a residual), at odd output channels.
    let (c1, o1, h1, w1) = (
        4 * r.gen_range(1..40),
        r.gen_range(1..70),
        r.gen_range(1..30),
        4 * r.gen_range(1..10),
    );
    let (bias1, res1) = (r.gen_bool(0.7), r.gen_bool(0.5));
    let mut c1_in = vec![inp(&[nb, c1, h1, w1]), inp(&[o1, c1, 1, 1])];
    if bias1 {
        c1_in.push(inp(&[o1]));
    }
    if res1 {
        c1_in.push(inp(&[nb, o1, h1, w1]));
    }
    v.push(case(
        "conv",
        format!("conv2d 1x1 as GEMM {nb}x{c1}x{h1}x{w1} →{o1} bias={bias1} res={res1}"),
        Op::Conv2d {
            stride: 1,
            pad: 0,
            bias: bias1,
            residual: res1,
        },
        c1_in,
        1e-5,
    ));
    let mut convt_in = vec![inp(&[nb, ci, h, w]), inp(&[ci, co, 2, 2]), inp(&[co])];
    if with_res {
        convt_in.push(inp(&[nb, co, 2 * h, 2 * w]));
    }
    v.push(case(
        "conv",
        format!("convT {nb}x{ci}x{h}x{w} →{co} res={with_res}"),
        Op::ConvT2x2 {
            bias: true,
            residual: with_res,
        },
        convt_in,
        1e-5,
    ));
    let (oh, ow) = (r.gen_range(1..70), r.gen_range(1..70));
    let mode = [
        Interp::Bilinear {
            align_corners: false,
        },
        Interp::Bilinear {
            align_corners: true,
        },
        Interp::Bicubic,
        Interp::Nearest,
    ][r.gen_range(0..4)];
    v.push(case(
        "resize",
        format!("resize {nb}x{cc}x{h}x{w}→{oh}x{ow} {mode:?}"),
        Op::Resize { oh, ow, mode },
        vec![inp(&[nb, cc, h, w])],
        1e-5,
    ));
    let s = r.gen_range(8..80);
    let (ch, cw) = (r.gen_range(1..=s), r.gen_range(1..=s));
    v.push(case(
        "resize",
        format!("upsample_mask {h}x{w}→{s} crop {ch}x{cw}→{oh}x{ow}"),
        Op::UpsampleMask {
            s,
            ch,
            cw,
            oh,
            ow,
            post: MaskPost::Sigmoid,
        },
        vec![inp_d(&[nb, h, w], Dist::Uniform(-5.0, 5.0))],
        1e-5,
    ));
    let ws = r.gen_range(1..9);
    let (gh, gw) = (r.gen_range(1..30), r.gen_range(1..30));
    v.push(case(
        "layout",
        format!("window_partition {nb}x{gh}x{gw}x{cc} ws{ws}"),
        Op::WindowPartition { ws, shift: 0 },
        vec![inp(&[nb, gh, gw, cc])],
        1e-5,
    ));
    let shift = r.gen_range(1..=ws);
    let (sh, sw) = (ws * r.gen_range(1..4), ws * r.gen_range(1..4));
    v.push(case(
        "layout",
        format!("window_partition {nb}x{sh}x{sw}x{cc} ws{ws} shift{shift}"),
        Op::WindowPartition { ws, shift },
        vec![inp(&[nb, sh, sw, cc])],
        1e-5,
    ));
    let nw = nb * gh.div_ceil(ws) * gw.div_ceil(ws);
    v.push(case(
        "layout",
        format!("window_unpartition {nw}x{}x{cc} → {gh}x{gw}", ws * ws),
        Op::WindowUnpartition {
            b: nb,
            h: gh,
            w: gw,
            ws,
            shift: 0,
        },
        vec![inp(&[nw, ws * ws, cc])],
        1e-5,
    ));
    let ph = 2 * r.gen_range(1..12) + r.gen_range(0..2);
    let pw = 2 * r.gen_range(1..12) + r.gen_range(0..2);
    v.push(case(
        "layout",
        format!("maxpool {nb}x{ph}x{pw}x{cc}"),
        Op::MaxPool2x2,
        vec![inp(&[nb, ph, pw, cc])],
        1e-5,
    ));
    let g = r.gen_range(1..7);
    let nt = r.gen_range(1..260);
    let heads = r.gen_range(1..5);
    let dh = random_head_dim(&mut r, 72);
    let cosine = r.gen_bool(0.5);
    let rope = r.gen_bool(0.5);
    let mask = if r.gen_bool(0.5) {
        Some(r.gen_range(1..=g))
    } else {
        None
    };
    v.push(attn_case(
        "attention",
        g,
        nt,
        heads,
        dh,
        cosine,
        rope,
        mask,
        1e-5,
    ));
    // Strided copies: a random permute of a random rank-2..5 shape (rows or tiled transpose,
    // edge tiles), a narrow and a concat along a random axis.
    let rank = r.gen_range(2..6);
    let pshape: Vec<usize> = (0..rank)
        .map(|_| r.gen_range(1..(if rank > 3 { 9 } else { 40 })))
        .collect();
    let mut perm: Vec<usize> = (0..rank).collect();
    for i in (1..rank).rev() {
        perm.swap(i, r.gen_range(0..=i));
    }
    v.push(case(
        "layout",
        format!("permute {pshape:?} {perm:?}"),
        Op::Permute(perm),
        vec![inp(&pshape)],
        1e-5,
    ));
    let ax = r.gen_range(0..rank);
    let start = r.gen_range(0..pshape[ax]);
    let len = r.gen_range(1..=pshape[ax] - start);
    v.push(case(
        "layout",
        format!("narrow {pshape:?} axis{ax} {start}+{len}"),
        Op::Narrow {
            axis: ax,
            start,
            len,
        },
        vec![inp(&pshape)],
        1e-5,
    ));
    let times = r.gen_range(2..6);
    v.push(case(
        "layout",
        format!("concat {times} copies of {pshape:?} axis0"),
        Op::Repeat { times },
        vec![inp(&pshape)],
        1e-5,
    ));
    let mut other = pshape.clone();
    other[ax] = r.gen_range(1..7);
    v.push(case(
        "layout",
        format!("concat {pshape:?} + {other:?} axis{ax}"),
        Op::Concat { axis: ax },
        vec![inp(&pshape), inp(&other)],
        1e-5,
    ));
    // Windowed attention on a random grid: odd sizes with padding (zeros or a pad row), a
    // shift, a mask; or a q-pool layout (q on the pooled grid, half the window).
    let (wb, wheads, wdh) = (
        r.gen_range(1..4),
        r.gen_range(1..4),
        random_head_dim(&mut r, 38),
    );
    let style = r.gen_bool(0.5);
    if r.gen_bool(0.3) {
        let ws = 2 * r.gen_range(1..5);
        let (h, w) = (ws * r.gen_range(1..5), ws * r.gen_range(1..5));
        v.push(win_case(
            wb,
            (h, w, ws),
            0,
            wheads,
            wdh,
            style,
            r.gen_bool(0.5),
            false,
            true,
            1e-5,
        ));
    } else {
        let ws = r.gen_range(1..9);
        let (h, w) = (r.gen_range(1..30), r.gen_range(1..30));
        v.push(win_case(
            wb,
            (h, w, ws),
            r.gen_range(0..ws),
            wheads,
            wdh,
            style,
            r.gen_bool(0.5),
            r.gen_bool(0.5),
            false,
            1e-5,
        ));
    }
    let nq = r.gen_range(1..80);
    let nk = r.gen_range(1..600);
    let hd = [4usize, 8, 16, 32][r.gen_range(0..4)];
    v.push(case(
        "attention",
        format!("cross {g}x{nq} vs {nk} h{heads} d{hd}"),
        Op::CrossAttention {
            heads,
            dh: hd,
            rope: false,
        },
        vec![inp(&[g, nq, heads * hd]), inp(&[g, nk, 2 * heads * hd])],
        1e-5,
    ));
    let n = r.gen_range(1..100_000);
    v.push(case(
        "elementwise",
        format!("gelu {n}"),
        Op::Unary(Unary::Gelu),
        vec![inp_d(&[n], Dist::Uniform(-6.0, 6.0))],
        1e-5,
    ));
    let (sr, sc) = (r.gen_range(1..50), r.gen_range(1..3000));
    v.push(case(
        "elementwise",
        format!("softmax {sr}x{sc}"),
        Op::Softmax,
        vec![inp_d(&[sr, sc], Dist::Uniform(-20.0, 20.0))],
        1e-5,
    ));
    v.push(case(
        "binary",
        format!("mul {nb}x{cc}x{h}x{w} · {cc}x{h}x{w}"),
        Op::Binary(BinOp::Mul),
        vec![inp(&[nb, cc, h, w]), inp(&[cc, h, w])],
        1e-5,
    ));
    v
}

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
    let prev = match c.gemm {
        Some(g) => Some(gpu.set_gemm_choice(Some(g))?),
        None => None,
    };
    let prev_copy = gpu.set_tiled_copy(c.tiled_copy)?;
    let prev_attn = match c.attn {
        Some(a) => Some(gpu.set_attn_choice(Some(a))?),
        None => None,
    };
    let r = bench_inner(gpu, c, iters, peak);
    if let Some(a) = prev_attn {
        gpu.set_attn_choice(a)?;
    }
    gpu.set_tiled_copy(prev_copy)?;
    if let Some(p) = prev {
        gpu.set_gemm_choice(p)?;
    }
    r
}

fn bench_inner(
    gpu: &Gpu,
    c: &Case,
    iters: usize,
    peak: Option<&crate::gpu::roofline::Peak>,
) -> Result<BenchRow> {
    let data = make_inputs(&c.inputs, 1);
    let gi: Vec<_> = c
        .inputs
        .iter()
        .zip(&data)
        .enumerate()
        .map(|(j, (i, d))| upload_input(gpu, c, j, &i.shape, d))
        .collect::<Result<_>>()?;
    let _ = gpu.take_work();
    drop(c.op.apply(gpu, &gi)?);
    gpu.wait()?;
    let work = gpu.take_work();
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let t0 = std::time::Instant::now();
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
        kernel: c.kernel.to_string(),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The randomized rounds compile no attention specialisation the table does not: their
    /// head dims (even, for RoPE) fall in the table's `DH4` classes.
    #[test]
    fn random_attention_head_dims_fall_in_the_tables_classes() {
        let classes = table_dh4_classes();
        assert!(classes.len() >= 8, "{classes:?}");
        let mut seen = std::collections::BTreeSet::new();
        for seed in 0..64 {
            for c in random_cases(seed) {
                if let Some(d) = attn_head_dim(&c.op) {
                    assert!(d > 0 && d % 2 == 0, "{}: head dim {d}", c.label);
                    assert!(classes.contains(&d.div_ceil(4)), "{}: dh {d}", c.label);
                    seen.insert(d);
                }
            }
        }
        // The draws spread over the classes, and dims with dh % 4 = 2 (padding inside a vec4)
        // occur, not only multiples of 4.
        assert!(
            seen.iter().any(|d| d % 4 == 2) && seen.len() >= 12,
            "{seen:?}"
        );
    }
}
