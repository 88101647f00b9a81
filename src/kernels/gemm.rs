//! `shaders/gemm*.wgsl`: `linear` (x·Wᵀ + b with fused activation and residual) and batched
//! `matmul`, in four variants sharing one parameter block and epilogue (tiled, 8-lane
//! subgroup, GPU-class SIMT, cooperative matrix). Rows (linear) or batches (matmul) are split
//! so every binding fits the adapter's storage-binding limit.

use super::{bytes_of, chunks, key_with, params, range, whole, wt_defines, Binding, Dt, Kernel};
use crate::backend::{Act, Ln, TensorLike};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, GpuTensor, Precision, Shader};

bitflags::bitflags! {
    /// The `flags` word of the GEMM `Params`, named once for the launchers and the cost
    /// model; the shaders name the same bits `FLAG_*` (`shaders/flags.wgsl`, checked against
    /// these by `tests/shaders_naga.rs`). The convolutions' `flags` use [`BIAS`](Self::BIAS)
    /// and [`RESIDUAL`](Self::RESIDUAL).
    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub struct GemmFlags: u32 {
        /// Add the bias.
        const BIAS = 1;
        /// Add the residual R (after the activation).
        const RESIDUAL = 1 << 1;
        /// B is (N, K) (a Linear weight), else (K, N).
        const TRANS_B = 1 << 2;
        /// The bias is row `g0 + z` of a (G, N) bias (grouped linear).
        const BIAS_PER_GROUP = 1 << 3;
        /// Bits 4..5: the activation's code ([`act_code`](super::act_code));
        /// [`GemmFlags::activation`] sets it.
        const ACT = 0b11 << 4;
        /// The bias is per row, `bias[m]` (a 1×1 convolution's output channel), not per
        /// column.
        const BIAS_PER_ROW = 1 << 6;
        /// The LN prologue is on (for the cost model: the kernels follow the `LN` define).
        const LN = 1 << 7;
    }
}

impl GemmFlags {
    /// [`BIAS`](Self::BIAS) and [`RESIDUAL`](Self::RESIDUAL) as the operands are given.
    pub fn epilogue(bias: bool, residual: bool) -> GemmFlags {
        let mut f = GemmFlags::empty();
        f.set(GemmFlags::BIAS, bias);
        f.set(GemmFlags::RESIDUAL, residual);
        f
    }

    /// The [`ACT`](Self::ACT) field holding activation `a`.
    pub fn activation(a: Act) -> GemmFlags {
        let shift = GemmFlags::ACT.bits().trailing_zeros();
        GemmFlags::from_bits_retain(super::act_code(a) << shift)
    }
}

params! { Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,
    a_bs: u32,
    b_bs: u32,
    c_bs: u32,
    alpha: f32,
    g0: u32,
    eps: f32,
} }

/// A, B, bias, R, C (written), LN γ, LN β: all f32 but B, the weight type `WT` (f16 weights in
/// f16 precision).
const BINDINGS: &[Binding] = &[
    Binding::read("a_in"),
    Binding::read("b_in").of(Dt::Wt),
    Binding::read("bias"),
    Binding::read("R"),
    Binding::write("c_out"),
    Binding::read("lng"),
    Binding::read("lnb"),
];

const GEMM: Kernel = Kernel::new(Shader::Gemm, "gemm", BINDINGS, Params::LAYOUT);
const GEMM_SG8: Kernel = Kernel::new(Shader::GemmSg, "gemm_sg8", BINDINGS, Params::LAYOUT);
const GEMM_SIMT: Kernel = Kernel::new(Shader::GemmSimt, "gemm_simt", BINDINGS, Params::LAYOUT);
const GEMM_COOP: Kernel = Kernel::new(Shader::GemmCoop, "gemm_coop", BINDINGS, Params::LAYOUT);
const GEMM_DIRECT: Kernel =
    Kernel::new(Shader::GemmDirect, "gemm_direct", BINDINGS, Params::LAYOUT);
pub(crate) const KERNELS: [Kernel; 5] = [GEMM, GEMM_SG8, GEMM_SIMT, GEMM_COOP, GEMM_DIRECT];

const TILE: usize = 64;
const SG_TILE: usize = 32;
const SIMT_TM: usize = 128;
/// The direct kernel's block (rows and columns per workgroup).
const DIRECT_TILE: usize = 32;

/// Which GEMM kernel serves a problem on this adapter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// 64×64 workgroup tile staged in workgroup memory (any shape; the fallback).
    Tiled,
    /// One 8-lane subgroup per 32×32 block, A shared by broadcast (CPU drivers such as llvmpipe).
    Subgroup8,
    /// 128×`tn` block tile (`tn` 128 or 64), 8×(`tn`/16) outputs per invocation (GPUs, f32).
    Simt { tn: u32 },
    /// 32×32 block per 64 invocations, 4×4 outputs each from their own loads: no workgroup
    /// memory, no barrier (CPU adapters without 8-lane subgroups).
    Direct,
    /// Cooperative matrices `cm`×`cm` (8 or 16), f16 operands, f32 accumulation, subgroups of
    /// `sg` lanes.
    Coop { cm: u32, sg: u32 },
}

impl Variant {
    /// The `SAMATCHER_GEMM` name of this variant.
    pub fn choice(self) -> crate::gpu::device::GemmChoice {
        use crate::gpu::device::GemmChoice;
        match self {
            Variant::Tiled => GemmChoice::Tiled,
            Variant::Subgroup8 => GemmChoice::Subgroup,
            Variant::Simt { .. } => GemmChoice::Simt,
            Variant::Direct => GemmChoice::Direct,
            Variant::Coop { .. } => GemmChoice::Coop,
        }
    }
}

/// The SIMT kernel's block width for an M×N problem: 128 when N fills it and the 128×128 grid
/// still has at least 64 workgroups (enough to occupy a GPU), else 64.
pub fn simt_tn(m: usize, n: usize) -> u32 {
    if n > 64 && m.div_ceil(SIMT_TM) * n.div_ceil(128) >= 64 {
        128
    } else {
        64
    }
}

/// The variant for an `m`×`n`×`k` problem (`trans_b`: B is (N, K)) on `gpu`.
///
/// Automatic choice: on CPU adapters the subgroup kernel where subgroups have exactly 8 lanes,
/// else the direct kernel (no workgroup memory: SwiftShader natively and in a browser); the
/// SIMT kernel on every other adapter. Each needs its vec4 loads to apply (K % 4 == 0, and
/// N % 4 == 0 when B is (K, N)); the tiled kernel takes the other shapes. The coop kernel
/// rounds its operands to f16, so it runs only when forced (f32 precision keeps exact parity).
/// `SAMATCHER_GEMM=tiled|subgroup|simt|direct|coop` ([`Gpu::gemm_choice`]) forces one: `coop`
/// runs every shape (the device refuses to open without it), the others fall back to the
/// tiled kernel for shapes they cannot serve.
pub fn variant(gpu: &Gpu, m: usize, n: usize, k: usize, trans_b: bool) -> Variant {
    use crate::gpu::device::{DeviceKind, GemmChoice};
    let info = &gpu.info;
    let sg_possible = info.subgroups
        && info.subgroup_min_size == 8
        && info.subgroup_max_size == 8
        && k.is_multiple_of(4)
        && (trans_b || n.is_multiple_of(4));
    let simt_possible =
        k.is_multiple_of(4) && (trans_b || n.is_multiple_of(4)) && gpu.align().is_multiple_of(16);
    let simt = Variant::Simt { tn: simt_tn(m, n) };
    match gpu.gemm_choice() {
        Some(GemmChoice::Tiled) => return Variant::Tiled,
        Some(GemmChoice::Subgroup) if sg_possible => return Variant::Subgroup8,
        Some(GemmChoice::Simt) if simt_possible => return simt,
        Some(GemmChoice::Direct) if simt_possible => return Variant::Direct,
        Some(GemmChoice::Coop) => {
            if let (Some(cm), None) = (info.coop_f16_size(), info.coop_unsupported()) {
                return Variant::Coop {
                    cm,
                    sg: info.subgroup_min_size,
                };
            }
        }
        _ => {}
    }
    if info.adapter.device_type == DeviceKind::Cpu {
        if sg_possible {
            Variant::Subgroup8
        } else if simt_possible {
            Variant::Direct
        } else {
            Variant::Tiled
        }
    } else if simt_possible {
        simt
    } else {
        Variant::Tiled
    }
}

/// The variant of a `linear` (weights (N, K)): in f16 precision the coop kernel where a GPU
/// has it and nothing is forced (f16 weights, f32 accumulation), else [`variant`]. CPU adapters
/// (llvmpipe) keep their subgroup kernel: they emulate the matrix ops per lane, and the coop
/// kernel measured 3.5–4× slower there (`SAMATCHER_GEMM=coop` still forces it).
/// (`matmul`, whose operands are activations such as the mask logits' factors, never switches
/// to f16 operands by itself.)
pub fn linear_variant(gpu: &Gpu, m: usize, n: usize, k: usize) -> Variant {
    let info = &gpu.info;
    if gpu.precision() == Precision::F16
        && gpu.gemm_choice().is_none()
        && info.adapter.device_type != crate::gpu::device::DeviceKind::Cpu
    {
        if let (Some(cm), None) = (info.coop_f16_size(), info.coop_unsupported()) {
            return Variant::Coop {
                cm,
                sg: info.subgroup_min_size,
            };
        }
    }
    variant(gpu, m, n, k, true)
}

/// The `// @define`s of the coop kernel for matrix tiles of `cm` and subgroups of `sg` lanes.
pub fn coop_defines(cm: u32, sg: u32) -> Vec<(&'static str, crate::gpu::Def)> {
    use crate::gpu::{CoopRole, DType, Def};
    let coop = |elem, role| Def::Coop { n: cm, elem, role };
    vec![
        ("CM", cm.into()),
        ("SG", sg.into()),
        ("CoopA", coop(DType::F16, CoopRole::A)),
        ("CoopB", coop(DType::F16, CoopRole::B)),
        ("CoopC", coop(DType::F32, CoopRole::C)),
    ]
}

fn grid3(gpu: &Gpu, g: [usize; 3]) -> Result<[u32; 3]> {
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    if g.iter().any(|&v| v > maxd) {
        return Err(Error::Device(format!(
            "gemm grid {g:?} exceeds {maxd} workgroups per dimension"
        )));
    }
    Ok([g[0] as u32, g[1] as u32, g[2] as u32])
}

/// The pipeline key and grid of variant `v` for B elements of type `b_dtype` (the `WT`
/// specialisation).
#[allow(clippy::too_many_arguments)]
fn kernel_for(
    gpu: &Gpu,
    v: Variant,
    m: usize,
    n: usize,
    k: usize,
    batch: usize,
    b_dtype: crate::gpu::DType,
    ln: bool,
) -> Result<(crate::gpu::PipelineKey, [u32; 3])> {
    let wt = wt_defines(b_dtype);
    let with = |mut d: Vec<(&'static str, crate::gpu::Def)>| {
        d.extend(wt.iter().copied());
        if ln {
            d.push(("LN", 1u32.into()));
        }
        d
    };
    match v {
        Variant::Tiled => Ok((key_with(&GEMM, with(vec![])), groups(gpu, m, n, batch)?)),
        Variant::Subgroup8 => {
            let blocks = n.div_ceil(SG_TILE);
            let x = if ln {
                blocks.div_ceil(sg_ln_strip(k))
            } else {
                blocks
            };
            Ok((
                key_with(&GEMM_SG8, with(vec![])),
                grid3(gpu, [x, m.div_ceil(SG_TILE), batch])?,
            ))
        }
        Variant::Direct => Ok((
            key_with(&GEMM_DIRECT, with(vec![])),
            grid3(
                gpu,
                [n.div_ceil(DIRECT_TILE), m.div_ceil(DIRECT_TILE), batch],
            )?,
        )),
        Variant::Simt { tn } => Ok((
            key_with(&GEMM_SIMT, with(vec![("TN", tn.into())])),
            grid3(gpu, [n.div_ceil(tn as usize), m.div_ceil(SIMT_TM), batch])?,
        )),
        Variant::Coop { cm, sg } => {
            let t = 4 * cm as usize;
            Ok((
                key_with(&GEMM_COOP, with(coop_defines(cm, sg))),
                grid3(gpu, [n.div_ceil(t), m.div_ceil(t), batch])?,
            ))
        }
    }
}

/// One invocation's loop iterations in the subgroup kernel's LN build, counted as if no loop
/// were unrolled: the statistics (4 rows × 2 passes of K/4) and per column block 13·K/4 + 192
/// (the k loop with its 4-trip inner loops, the accumulator reset, the epilogue).
fn sg_ln_iters(k: usize, blocks: usize) -> usize {
    let k4 = k / 4;
    8 * k4 + 4 + blocks * (13 * k4 + 192)
}

/// llvmpipe stops a shader invocation silently after 65535 loop iterations in total (gallivm's
/// loop limiter); the LN build keeps to half of that.
const SG_LOOP_BUDGET: usize = 32768;

/// Column blocks per workgroup of the subgroup kernel's LN build (its rows' statistics are
/// computed once per strip): as many as [`SG_LOOP_BUDGET`] allows.
fn sg_ln_strip(k: usize) -> usize {
    let k4 = k / 4;
    (SG_LOOP_BUDGET.saturating_sub(8 * k4 + 4) / (13 * k4 + 192)).max(1)
}

/// Whether variant `v` runs an LN-prologue GEMM with N columns fused: on the subgroup kernel
/// always (statistics once per strip of column blocks) short of a huge K; on the GPU kernels, whose every column
/// block recomputes its rows' statistics (two more passes over its A rows), only where N spans
/// at most two blocks. Measured on llvmpipe, per-block statistics made a 1000×256·1024 product
/// 1.55× slower than LayerNorm + GEMM (40.3 vs 1.2 + 24.8 ms); wide-N GPU GEMMs are expected
/// to pay the same way. Elsewhere the launcher runs the LayerNorm kernel, then the GEMM.
fn ln_fused(v: Variant, n: usize, k: usize) -> bool {
    let block = match v {
        // Unless even a one-block strip would pass the loop budget (K beyond ~6000).
        Variant::Subgroup8 => return sg_ln_iters(k, 1) <= SG_LOOP_BUDGET,
        Variant::Tiled => TILE,
        Variant::Simt { tn } => tn as usize,
        Variant::Direct => DIRECT_TILE,
        Variant::Coop { cm, .. } => 4 * cm as usize,
    };
    n.div_ceil(block) <= 2
}

fn groups(gpu: &Gpu, m: usize, n: usize, batch: usize) -> Result<[u32; 3]> {
    let g = [n.div_ceil(TILE), m.div_ceil(TILE), batch];
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    if g.iter().any(|&v| v > maxd) {
        return Err(Error::Device(format!(
            "gemm grid {g:?} exceeds {maxd} workgroups per dimension"
        )));
    }
    Ok([g[0] as u32, g[1] as u32, g[2] as u32])
}

/// `linear(layer_norm(x, ln), w, b, act, residual)` with `ln`, else `linear(x, …)`. The LN
/// runs in one launch with the GEMM: its prologue normalises each row of x as it is loaded
/// (`LN` define; see gemm_common.wgsl), so the normalised tensor is never written, where
/// `ln_fused` says it pays; elsewhere, and for grouped weights (G, N, K), LayerNorm then the
/// GEMM.
pub fn linear(
    gpu: &Gpu,
    x: &GpuTensor,
    ln: Option<&Ln<'_, GpuTensor>>,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    act: Act,
    residual: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    if let Some(l) = ln {
        crate::shape::layer_norm(x.shape(), l.g.shape(), l.b.shape())?;
    }
    let out_shape = crate::shape::linear(
        x.shape(),
        w.shape(),
        b.map(|b| b.shape()),
        residual.map(|r| r.shape()),
    )?;
    let (g, m, n, k) = crate::shape::linear_dims(x.shape(), w.shape());
    if let Some(l) = ln {
        if w.shape().len() != 2 || !ln_fused(linear_variant(gpu, m, n, k), n, k) {
            let u = super::norm::layer_norm(gpu, x, l)?;
            return linear(gpu, &u, None, w, b, act, residual);
        }
    }
    let y = gpu.empty(&out_shape)?;
    let mut flags = GemmFlags::epilogue(b.is_some(), residual.is_some())
        | GemmFlags::TRANS_B
        | GemmFlags::activation(act);
    let dummy = gpu.dummy()?;
    let res_bind = |s: usize, len: usize| match residual {
        Some(r) => range(r, s, len, true),
        None => whole(&dummy, true),
    };
    let (ln_g, ln_b) = match ln {
        Some(l) => (l.g, l.b),
        None => (&dummy, &dummy),
    };
    let eps = ln.map_or(0.0, |l| l.eps);
    // LN marks the LN prologue for the cost model (the kernels take it from the `LN` define).
    flags.set(GemmFlags::LN, ln.is_some());
    if g > 1 {
        // Grouped: one launch for all groups (grid z = group), each reading its own weight and
        // bias row; groups are split only where x, residual or y would exceed a binding.
        let var = linear_variant(gpu, m, n, k);
        let bias_rows = b.map_or(GemmFlags::empty(), |_| GemmFlags::BIAS_PER_GROUP);
        for (s, len) in chunks(gpu, g, &[m * k, m * n], "linear")? {
            let (kk, grid) = kernel_for(gpu, var, m, n, k, len, w.dtype(), ln.is_some())?;
            let p = Params {
                m: m as u32,
                n: n as u32,
                k: k as u32,
                flags: (flags | bias_rows).bits(),
                a_bs: (m * k) as u32,
                b_bs: (n * k) as u32,
                c_bs: (m * n) as u32,
                alpha: 1.0,
                g0: s as u32,
                eps,
            };
            gpu.dispatch(
                &kk,
                &[
                    range(x, s * m * k, len * m * k, true),
                    whole(w, true),
                    whole(b.unwrap_or(&dummy), true),
                    res_bind(s * m * n, len * m * n),
                    range(&y, s * m * n, len * m * n, false),
                    whole(ln_g, true),
                    whole(ln_b, true),
                ],
                bytes_of(&p),
                grid,
            )?;
        }
        return Ok(y);
    }
    for (s, len) in chunks(gpu, m, &[k, n, n], "linear")? {
        let var = linear_variant(gpu, len, n, k);
        let (kk, grid) = kernel_for(gpu, var, len, n, k, 1, w.dtype(), ln.is_some())?;
        let p = Params {
            m: len as u32,
            n: n as u32,
            k: k as u32,
            flags: flags.bits(),
            a_bs: 0,
            b_bs: 0,
            c_bs: 0,
            alpha: 1.0,
            g0: 0,
            eps,
        };
        gpu.dispatch(
            &kk,
            &[
                range(x, s * k, len * k, true),
                whole(w, true),
                whole(b.unwrap_or(&dummy), true),
                res_bind(s * n, len * n),
                range(&y, s * n, len * n, false),
                whole(ln_g, true),
                whole(ln_b, true),
            ],
            bytes_of(&p),
            grid,
        )?;
    }
    Ok(y)
}

/// A 1×1 convolution, stride 1, no padding (NCHW, f32 weight (O, I, 1, 1)) as the batched GEMM
/// `y[b] = W · x[b] (+ bias per output channel) (+ residual[b])`: M = O, K = I, N = H·W, with
/// the weight shared over the batch and x[b] the (K, N) operand read in place, so neither side
/// is permuted. `None` where the GEMM's vec4 loads do not apply (I or H·W not a multiple of 4,
/// or f16 weights, which the GEMMs take only as the B operand, or a forced coop GEMM): the
/// caller then runs the implicit-GEMM convolution. Shapes are the caller's (`shape::conv2d` checked them).
pub(crate) fn conv1x1(
    gpu: &Gpu,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    residual: Option<&GpuTensor>,
) -> Result<Option<GpuTensor>> {
    let (nb, ci, h, wd) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
    let co = w.shape()[0];
    let hw = h * wd;
    if w.dtype() != crate::gpu::DType::F32 || ci % 4 != 0 || hw % 4 != 0 {
        return Ok(None);
    }
    let var = variant(gpu, co, hw, ci, false);
    if matches!(var, Variant::Coop { .. }) {
        // A forced coop GEMM would round the convolution's operands to f16: the implicit-GEMM
        // convolution (no coop variant) keeps it f32, as before.
        return Ok(None);
    }
    let y = gpu.empty(&[nb, co, h, wd])?;
    let mut flags = GemmFlags::epilogue(b.is_some(), residual.is_some());
    flags.set(GemmFlags::BIAS_PER_ROW, b.is_some());
    let dummy = gpu.dummy()?;
    for (s, len) in chunks(gpu, nb, &[ci * hw, co * hw], "conv2d 1x1")? {
        let p = Params {
            m: co as u32,
            n: hw as u32,
            k: ci as u32,
            flags: flags.bits(),
            a_bs: 0,
            b_bs: (ci * hw) as u32,
            c_bs: (co * hw) as u32,
            alpha: 1.0,
            g0: 0,
            eps: 0.0,
        };
        let (kk, grid) = kernel_for(gpu, var, co, hw, ci, len, x.dtype(), false)?;
        gpu.dispatch(
            &kk,
            &[
                whole(w, true),
                range(x, s * ci * hw, len * ci * hw, true),
                whole(b.unwrap_or(&dummy), true),
                match residual {
                    Some(r) => range(r, s * co * hw, len * co * hw, true),
                    None => whole(&dummy, true),
                },
                range(&y, s * co * hw, len * co * hw, false),
                whole(&dummy, true),
                whole(&dummy, true),
            ],
            bytes_of(&p),
            grid,
        )?;
    }
    Ok(Some(y))
}

pub fn matmul(
    gpu: &Gpu,
    a: &GpuTensor,
    b: &GpuTensor,
    trans_b: bool,
    alpha: f32,
) -> Result<GpuTensor> {
    crate::shape::matmul(a.shape(), b.shape(), trans_b)?;
    let (batch, m, k) = (a.shape()[0], a.shape()[1], a.shape()[2]);
    let (bb, b1, b2) = (b.shape()[0], b.shape()[1], b.shape()[2]);
    let n = if trans_b { b1 } else { b2 };
    let y = gpu.empty(&[batch, m, n])?;
    let mut flags = GemmFlags::empty();
    flags.set(GemmFlags::TRANS_B, trans_b);
    let shared_b = bb == 1;
    let var = variant(gpu, m, n, k, trans_b);
    let dummy = gpu.dummy()?;
    for (s, len) in chunks(
        gpu,
        batch,
        &[m * k, if shared_b { 0 } else { k * n }, m * n],
        "matmul",
    )? {
        let p = Params {
            m: m as u32,
            n: n as u32,
            k: k as u32,
            flags: flags.bits(),
            a_bs: (m * k) as u32,
            b_bs: if shared_b { 0 } else { (k * n) as u32 },
            c_bs: (m * n) as u32,
            alpha,
            g0: 0,
            eps: 0.0,
        };
        let (kk, grid) = kernel_for(gpu, var, m, n, k, len, b.dtype(), false)?;
        let b_bind = if shared_b {
            whole(b, true)
        } else {
            range(b, s * k * n, len * k * n, true)
        };
        gpu.dispatch(
            &kk,
            &[
                range(a, s * m * k, len * m * k, true),
                b_bind,
                whole(&dummy, true),
                whole(&dummy, true),
                range(&y, s * m * n, len * m * n, false),
                whole(&dummy, true),
                whole(&dummy, true),
            ],
            bytes_of(&p),
            grid,
        )?;
    }
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every fused subgroup LN launch keeps each invocation within the loop budget, and the
    /// model's widths get more than one block per strip (the point of strips).
    #[test]
    fn subgroup_ln_strips_fit_the_loop_budget() {
        for k in (4..=8192).step_by(4) {
            if ln_fused(Variant::Subgroup8, 4096, k) {
                let s = sg_ln_strip(k);
                assert!(sg_ln_iters(k, s) <= SG_LOOP_BUDGET, "K = {k}, strip {s}");
            }
        }
        assert!(!ln_fused(Variant::Subgroup8, 64, 8192));
        assert!(sg_ln_strip(256) >= 16 && sg_ln_strip(1152) >= 4);
        // The GPU kernels fuse only narrow N.
        assert!(ln_fused(Variant::Simt { tn: 128 }, 256, 1152));
        assert!(!ln_fused(Variant::Simt { tn: 128 }, 257, 1152));
        assert!(!ln_fused(Variant::Coop { cm: 8, sg: 8 }, 65, 64));
    }
}
