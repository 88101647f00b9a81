//! `shaders/conv.wgsl`: direct Conv2d and ConvTranspose2d 2×2 stride 2 (NCHW). Split over the
//! batch when a tensor exceeds the binding limit.

use super::{bytes_of, chunks, grid, key, params, range, whole, Kernel};
use crate::backend::TensorLike;
use crate::error::Result;
use crate::gpu::roofline::{read_params, Work};
use crate::gpu::{Gpu, GpuTensor, Shader};

params! { Params {
    n: u32,
    ci: u32,
    h: u32,
    w: u32,
    co: u32,
    oh: u32,
    ow: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    has_bias: u32,
} }

const CONV2D: Kernel = Kernel::new(
    Shader::Conv,
    "conv2d",
    &[true, true, true, false],
    Params::LAYOUT,
);
const CONV_TRANSPOSE2X2: Kernel = Kernel::new(
    Shader::Conv,
    "conv_transpose2x2",
    &[true, true, true, false],
    Params::LAYOUT,
);
pub(crate) const KERNELS: [Kernel; 2] = [CONV2D, CONV_TRANSPOSE2X2];

pub fn conv2d(
    gpu: &Gpu,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    stride: usize,
    pad: usize,
) -> Result<GpuTensor> {
    crate::shape::conv2d(x.shape(), w.shape(), b.map(|b| b.shape()), stride, pad)?;
    let (n, ci, h, wd) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
    let (co, kh, kw) = (w.shape()[0], w.shape()[2], w.shape()[3]);
    let oh = (h + 2 * pad - kh) / stride + 1;
    let ow = (wd + 2 * pad - kw) / stride + 1;
    if kh == 1 && kw == 1 && stride == 1 && pad == 0 {
        return conv1x1(gpu, x, w, b);
    }
    let y = gpu.empty(&[n, co, oh, ow])?;
    let k = key(&CONV2D);
    for (s, len) in chunks(gpu, n, &[ci * h * wd, co * oh * ow], "conv2d")? {
        let p = Params {
            n: len as u32,
            ci: ci as u32,
            h: h as u32,
            w: wd as u32,
            co: co as u32,
            oh: oh as u32,
            ow: ow as u32,
            kh: kh as u32,
            kw: kw as u32,
            stride: stride as u32,
            pad: pad as u32,
            has_bias: b.is_some() as u32,
        };
        let total = len * co * oh * ow;
        gpu.dispatch(
            &k,
            &[
                range(x, s * ci * h * wd, len * ci * h * wd, true),
                whole(w, true),
                whole(b.unwrap_or(w), true),
                range(&y, s * co * oh * ow, len * co * oh * ow, false),
            ],
            bytes_of(&p),
            grid(gpu, total.div_ceil(256))?,
        )?;
    }
    Ok(y)
}

pub fn conv_transpose2x2(
    gpu: &Gpu,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    crate::shape::conv_transpose2x2(x.shape(), w.shape(), b.map(|b| b.shape()))?;
    let (n, ci, h, wd) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
    let co = w.shape()[1];
    let y = gpu.empty(&[n, co, 2 * h, 2 * wd])?;
    let k = key(&CONV_TRANSPOSE2X2);
    for (s, len) in chunks(gpu, n, &[ci * h * wd, co * 4 * h * wd], "conv_transpose2x2")? {
        let p = Params {
            n: len as u32,
            ci: ci as u32,
            h: h as u32,
            w: wd as u32,
            co: co as u32,
            oh: 0,
            ow: 0,
            kh: 2,
            kw: 2,
            stride: 2,
            pad: 0,
            has_bias: b.is_some() as u32,
        };
        let total = len * co * 4 * h * wd;
        gpu.dispatch(
            &k,
            &[
                range(x, s * ci * h * wd, len * ci * h * wd, true),
                whole(w, true),
                whole(b.unwrap_or(w), true),
                range(&y, s * co * 4 * h * wd, len * co * 4 * h * wd, false),
            ],
            bytes_of(&p),
            grid(gpu, total.div_ceil(256))?,
        )?;
    }
    Ok(y)
}

/// 1×1 convolution as a GEMM over channels-last pixels: NCHW → NHWC, `linear`, → NCHW.
fn conv1x1(gpu: &Gpu, x: &GpuTensor, w: &GpuTensor, b: Option<&GpuTensor>) -> Result<GpuTensor> {
    use crate::backend::Act;
    let (n, ci, h, wd) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
    let co = w.shape()[0];
    let xl = super::layout::permute(gpu, x, &[0, 2, 3, 1])?;
    let w2 = w.with_shape(vec![co, ci]);
    let yl = super::gemm::linear(gpu, &xl, &w2, b, Act::None, None)?;
    drop(xl);
    let yl = yl.with_shape(vec![n, h, wd, co]);
    super::layout::permute(gpu, &yl, &[0, 3, 1, 2])
}

/// FLOPs of a conv dispatch (2 per multiply-add); bytes are the bound ranges.
pub(crate) fn cost(entry: &str, imm: &[u8], _groups: [u32; 3]) -> Work {
    let Some(p) = read_params::<Params>(imm) else {
        return Work::default();
    };
    let f = |v: u32| v as f64;
    Work::flops(match entry {
        "conv_transpose2x2" => 2.0 * f(p.n) * f(p.co) * 4.0 * f(p.h) * f(p.w) * f(p.ci),
        _ => 2.0 * f(p.n) * f(p.co) * f(p.oh) * f(p.ow) * f(p.ci) * f(p.kh) * f(p.kw),
    })
}
