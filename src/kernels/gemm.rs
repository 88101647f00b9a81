//! `shaders/gemm.wgsl`: `linear` (x·Wᵀ + b with fused activation and residual) and batched
//! `matmul`. Rows (linear) or batches (matmul) are split so every binding fits the adapter's
//! storage-binding limit.

use super::{bytes_of, chunks, key, range, whole};
use crate::backend::{Act, TensorLike};
use crate::ensure_shape;
use crate::error::{Error, Result};
use crate::gpu::{Bind, Gpu, GpuTensor};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,
    a_bs: u32,
    b_bs: u32,
    c_bs: u32,
    alpha: f32,
}

const TILE: usize = 64;
const SG_TILE: usize = 32;

/// Which GEMM kernel serves a problem on this adapter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// 64×64 workgroup tile staged in workgroup memory (GPUs).
    Tiled,
    /// One 8-lane subgroup per 32×32 block, A shared by broadcast (CPU drivers such as llvmpipe).
    Subgroup8,
}

/// The variant for `k`/`trans_b` on `gpu`: the subgroup kernel where the adapter's subgroups
/// are exactly 8 lanes wide and it is a CPU device, K is a multiple of 4 and B is (N, K).
/// `AdapterChoice::gemm` (`SAMATCHER_GEMM=tiled|subgroup`) overrides it.
pub fn variant(gpu: &Gpu, k: usize, trans_b: bool) -> Variant {
    let possible = gpu.info.subgroups
        && gpu.info.subgroup_min_size == 8
        && gpu.info.subgroup_max_size == 8
        && k % 4 == 0
        && trans_b;
    use crate::gpu::device::{DeviceKind, GemmChoice};
    match gpu.info.gemm_override {
        Some(GemmChoice::Tiled) => return Variant::Tiled,
        Some(GemmChoice::Subgroup) if possible => return Variant::Subgroup8,
        _ => {}
    }
    if possible && gpu.info.adapter.device_type == DeviceKind::Cpu {
        Variant::Subgroup8
    } else {
        Variant::Tiled
    }
}

fn kernel_for(
    gpu: &Gpu,
    v: Variant,
    m: usize,
    n: usize,
    batch: usize,
) -> Result<(crate::gpu::PipelineKey, [u32; 3])> {
    match v {
        Variant::Tiled => Ok((
            key("gemm", "gemm", &[true, true, true, true, false]),
            groups(gpu, m, n, batch)?,
        )),
        Variant::Subgroup8 => {
            let g = [n.div_ceil(SG_TILE), m.div_ceil(SG_TILE), batch];
            let maxd = gpu.info.max_workgroups_per_dim as usize;
            if g.iter().any(|&v| v > maxd) {
                return Err(Error::Device(format!(
                    "gemm grid {g:?} exceeds {maxd} workgroups per dimension"
                )));
            }
            Ok((
                key("gemm_sg", "gemm_sg8", &[true, true, true, true, false]),
                [g[0] as u32, g[1] as u32, g[2] as u32],
            ))
        }
    }
}

fn act_bits(a: Act) -> u32 {
    match a {
        Act::None => 0,
        Act::Gelu => 1 << 4,
        Act::Relu => 2 << 4,
    }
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

pub fn linear(
    gpu: &Gpu,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    act: Act,
    residual: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    ensure_shape!(
        w.shape().len() == 2,
        "linear",
        "weight must be (N, K), got {:?}",
        w.shape()
    );
    let (n, k) = (w.shape()[0], w.shape()[1]);
    let xs = x.shape();
    ensure_shape!(
        !xs.is_empty() && xs[xs.len() - 1] == k,
        "linear",
        "input {:?} does not end in K = {k} (weight {:?})",
        xs,
        w.shape()
    );
    if let Some(b) = b {
        ensure_shape!(
            b.numel() == n,
            "linear",
            "bias {:?} does not match N = {n}",
            b.shape()
        );
    }
    let mut out_shape = xs.to_vec();
    *out_shape.last_mut().expect("non-empty") = n;
    if let Some(r) = residual {
        ensure_shape!(
            r.shape() == out_shape.as_slice(),
            "linear",
            "residual {:?} is not {:?}",
            r.shape(),
            out_shape
        );
    }
    let m = x.numel() / k.max(1);
    let y = gpu.empty(&out_shape)?;
    let flags = b.map_or(0, |_| 1) | residual.map_or(0, |_| 2) | 4 | act_bits(act);
    let var = variant(gpu, k, true);
    for (s, len) in chunks(gpu, m, &[k, n, n], "linear")? {
        let (kk, grid) = kernel_for(gpu, var, len, n, 1)?;
        let p = Params {
            m: len as u32,
            n: n as u32,
            k: k as u32,
            flags,
            a_bs: 0,
            b_bs: 0,
            c_bs: 0,
            alpha: 1.0,
        };
        let a_b = range(x, s * k, len * k, true);
        let bias_b = b.map(|b| whole(b, true)).unwrap_or_else(|| whole(w, true));
        let res_b: Bind = match residual {
            Some(r) => range(r, s * n, len * n, true),
            None => whole(w, true),
        };
        gpu.dispatch(
            &kk,
            &[
                a_b,
                whole(w, true),
                bias_b,
                res_b,
                range(&y, s * n, len * n, false),
            ],
            bytes_of(&p),
            grid,
        )?;
    }
    Ok(y)
}

pub fn matmul(
    gpu: &Gpu,
    a: &GpuTensor,
    b: &GpuTensor,
    trans_b: bool,
    alpha: f32,
) -> Result<GpuTensor> {
    ensure_shape!(
        a.shape().len() == 3 && b.shape().len() == 3,
        "matmul",
        "expects 3-D operands, got {:?} and {:?}",
        a.shape(),
        b.shape()
    );
    let (batch, m, k) = (a.shape()[0], a.shape()[1], a.shape()[2]);
    let (bb, b1, b2) = (b.shape()[0], b.shape()[1], b.shape()[2]);
    let (kb, n) = if trans_b { (b2, b1) } else { (b1, b2) };
    ensure_shape!(
        kb == k,
        "matmul",
        "inner dims differ: {:?} · {:?} (trans_b {trans_b})",
        a.shape(),
        b.shape()
    );
    ensure_shape!(
        bb == batch || bb == 1,
        "matmul",
        "batch {bb} of B neither 1 nor {batch}",
    );
    let y = gpu.empty(&[batch, m, n])?;
    let flags = if trans_b { 4 } else { 0 };
    let shared_b = bb == 1;
    let var = variant(gpu, k, trans_b);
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
            flags,
            a_bs: (m * k) as u32,
            b_bs: if shared_b { 0 } else { (k * n) as u32 },
            c_bs: (m * n) as u32,
            alpha,
        };
        let (kk, grid) = kernel_for(gpu, var, m, n, len)?;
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
                whole(b, true),
                whole(b, true),
                range(&y, s * m * n, len * m * n, false),
            ],
            bytes_of(&p),
            grid,
        )?;
    }
    Ok(y)
}
