//! `shaders/norm.wgsl`: LayerNorm over the last axis, LayerNorm2d over the channels of NCHW.

use super::{bytes_of, chunks, grid, key, params, range, whole, Binding, Kernel};
use crate::backend::{Act, Ln, TensorLike};
use crate::error::Result;
use crate::gpu::{Gpu, GpuTensor, Shader};

params! { Params {
    rows: u32,
    c: u32,
    hw: u32,
    act: u32,
    eps: f32,
} }

/// x, γ, β read, y written.
const NORM_BINDINGS: &[Binding] = &[
    Binding::read("x"),
    Binding::read("g"),
    Binding::read("bt"),
    Binding::write("y"),
];
const LAYER_NORM2D: Kernel =
    Kernel::new(Shader::Norm, "layer_norm2d", NORM_BINDINGS, Params::LAYOUT);
const LAYER_NORM: Kernel = Kernel::new(Shader::Norm, "layer_norm", NORM_BINDINGS, Params::LAYOUT);
const LAYER_NORM_ROWS: Kernel = Kernel::new(
    Shader::Norm,
    "layer_norm_rows",
    NORM_BINDINGS,
    Params::LAYOUT,
);
pub(crate) const KERNELS: [Kernel; 3] = [LAYER_NORM2D, LAYER_NORM, LAYER_NORM_ROWS];

pub fn layer_norm(gpu: &Gpu, x: &GpuTensor, ln: &Ln<'_, GpuTensor>) -> Result<GpuTensor> {
    let Ln { g, b, eps } = *ln;
    crate::shape::layer_norm(x.shape(), g.shape(), b.shape())?;
    let c = *x.shape().last().unwrap_or(&0);
    let rows = x.numel() / c;
    let y = gpu.empty(x.shape())?;
    // Short rows: a thread per row; long rows: a workgroup per row.
    let per_thread = c <= 256;
    let k = key(if per_thread {
        &LAYER_NORM_ROWS
    } else {
        &LAYER_NORM
    });
    for (s, len) in chunks(gpu, rows, &[c, c], "layer_norm")? {
        let p = Params {
            rows: len as u32,
            c: c as u32,
            hw: 0,
            act: 0,
            eps,
        };
        let groups = if per_thread {
            grid(gpu, len.div_ceil(64))?
        } else {
            grid(gpu, len)?
        };
        gpu.dispatch(
            &k,
            &[
                range(x, s * c, len * c, true),
                whole(g, true),
                whole(b, true),
                range(&y, s * c, len * c, false),
            ],
            bytes_of(&p),
            groups,
        )?;
    }
    Ok(y)
}

pub fn layer_norm2d(
    gpu: &Gpu,
    x: &GpuTensor,
    ln: &Ln<'_, GpuTensor>,
    act: Act,
) -> Result<GpuTensor> {
    let Ln { g, b, eps } = *ln;
    crate::shape::layer_norm2d(x.shape(), g.shape(), b.shape())?;
    let (n, c, hw) = (x.shape()[0], x.shape()[1], x.shape()[2] * x.shape()[3]);
    let y = gpu.empty(x.shape())?;
    let k = key(&LAYER_NORM2D);
    for (s, len) in chunks(gpu, n, &[c * hw, c * hw], "layer_norm2d")? {
        let px = len * hw;
        let p = Params {
            rows: px as u32,
            c: c as u32,
            hw: hw as u32,
            act: super::act_code(act),
            eps,
        };
        gpu.dispatch(
            &k,
            &[
                range(x, s * c * hw, len * c * hw, true),
                whole(g, true),
                whole(b, true),
                range(&y, s * c * hw, len * c * hw, false),
            ],
            bytes_of(&p),
            grid(gpu, px.div_ceil(128))?,
        )?;
    }
    Ok(y)
}
