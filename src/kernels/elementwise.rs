//! `shaders/elementwise.wgsl`, `shaders/binary.wgsl`: activations, broadcasting binary ops,
//! affine, row softmax.

use super::{bytes_of, chunks, grid, key, params, range, Binding, Kernel, X_Y};
use crate::backend::{Act, BinOp, TensorLike};
use crate::error::Result;
use crate::gpu::{Gpu, GpuTensor, Shader};

params! { Params {
    n: u32,
    bn: u32,
    op: u32,
    b_off: u32,
    scale: f32,
    bias: f32,
    cols: u32,
    rows: u32,
} }

params! { BinaryParams {
    n: u32,
    bn: u32,
    op: u32,
    b_off: u32,
} }

const fn map(entry: &'static str) -> Kernel {
    Kernel::new(Shader::Elementwise, entry, X_Y, Params::LAYOUT)
}
const UNARY: Kernel = map("unary");
const AFFINE: Kernel = map("affine");
const SOFTMAX: Kernel = map("softmax");
const BINARY: Kernel = Kernel::new(
    Shader::Binary,
    "binary",
    &[Binding::read("a"), Binding::read("b"), Binding::write("y")],
    BinaryParams::LAYOUT,
);
pub(crate) const KERNELS: [Kernel; 4] = [UNARY, AFFINE, SOFTMAX, BINARY];

fn run_map(
    gpu: &Gpu,
    kernel: &Kernel,
    x: &GpuTensor,
    op: u32,
    scale: f32,
    bias: f32,
) -> Result<GpuTensor> {
    let y = gpu.empty(x.shape())?;
    let n = x.numel();
    let k = key(kernel);
    for (s, len) in chunks(gpu, n, &[1, 1], kernel.entry)? {
        let p = Params {
            n: len as u32,
            bn: 0,
            op,
            b_off: 0,
            scale,
            bias,
            cols: 0,
            rows: 0,
        };
        gpu.dispatch(
            &k,
            &[range(x, s, len, true), range(&y, s, len, false)],
            bytes_of(&p),
            grid(gpu, len.div_ceil(256))?,
        )?;
    }
    Ok(y)
}

/// The activation `op` of every element (`Act::None`: a copy), by its code
/// ([`act_code`](super::act_code)).
pub fn unary(gpu: &Gpu, x: &GpuTensor, op: Act) -> Result<GpuTensor> {
    run_map(gpu, &UNARY, x, super::act_code(op), 0.0, 0.0)
}

pub fn affine(gpu: &Gpu, x: &GpuTensor, scale: f32, bias: f32) -> Result<GpuTensor> {
    run_map(gpu, &AFFINE, x, 0, scale, bias)
}

pub fn binary(gpu: &Gpu, a: &GpuTensor, b: &GpuTensor, op: BinOp) -> Result<GpuTensor> {
    crate::shape::binary(a.shape(), b.shape())?;
    let n = a.numel();
    let bn = b.numel();
    let y = gpu.empty(a.shape())?;
    let code = match op {
        BinOp::Add => 0,
        BinOp::Sub => 1,
        BinOp::Mul => 2,
    };
    let k = key(&BINARY);
    let same = bn == n;
    for (s, len) in chunks(gpu, n, &[1, 1], "binary")? {
        let (bs, blen, bnn, boff) = if same {
            (s, len, len, 0)
        } else {
            (0, bn, bn, s % bn)
        };
        let p = BinaryParams {
            n: len as u32,
            bn: bnn as u32,
            op: code,
            b_off: boff as u32,
        };
        gpu.dispatch(
            &k,
            &[
                range(a, s, len, true),
                range(b, bs, blen, true),
                range(&y, s, len, false),
            ],
            bytes_of(&p),
            grid(gpu, len.div_ceil(256))?,
        )?;
    }
    Ok(y)
}

pub fn softmax(gpu: &Gpu, x: &GpuTensor) -> Result<GpuTensor> {
    crate::shape::softmax(x.shape())?;
    let cols = *x.shape().last().unwrap_or(&1);
    let rows = if cols == 0 { 0 } else { x.numel() / cols };
    let y = gpu.empty(x.shape())?;
    let k = key(&SOFTMAX);
    for (s, len) in chunks(gpu, rows, &[cols], "softmax")? {
        let p = Params {
            n: 0,
            bn: 0,
            op: 0,
            b_off: 0,
            scale: 0.0,
            bias: 0.0,
            cols: cols as u32,
            rows: len as u32,
        };
        gpu.dispatch(
            &k,
            &[
                range(x, s * cols, len * cols, true),
                range(&y, s * cols, len * cols, false),
            ],
            bytes_of(&p),
            grid(gpu, len)?,
        )?;
    }
    Ok(y)
}
