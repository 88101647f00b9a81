//! `shaders/resize.wgsl`: PyTorch-semantics interpolation and the fused dloc mask upsampling.

use super::{bytes_of, chunks, grid, key, params, range, Kernel};
use crate::backend::{Interp, MaskPost, TensorLike};
use crate::error::Result;
use crate::gpu::{Gpu, GpuTensor, Shader};

params! { Params {
    planes: u32,
    ih: u32,
    iw: u32,
    oh: u32,
    ow: u32,
    mode: u32,
    s: u32,
    ch: u32,
    cw: u32,
    post: u32,
    thresh: f32,
    _pad: u32,
} }

const RESIZE: Kernel = Kernel::new(Shader::Resize, "resize", &[true, false], Params::LAYOUT);
const UPSAMPLE_MASK: Kernel = Kernel::new(
    Shader::Resize,
    "upsample_mask",
    &[true, false],
    Params::LAYOUT,
);
pub(crate) const KERNELS: [Kernel; 2] = [RESIZE, UPSAMPLE_MASK];

pub fn resize(gpu: &Gpu, x: &GpuTensor, oh: usize, ow: usize, mode: Interp) -> Result<GpuTensor> {
    crate::shape::resize(x.shape(), oh, ow)?;
    let r = x.shape().len();
    let (ih, iw) = (x.shape()[r - 2], x.shape()[r - 1]);
    let planes = x.numel() / (ih * iw);
    let mut shape = x.shape().to_vec();
    shape[r - 2] = oh;
    shape[r - 1] = ow;
    let y = gpu.empty(&shape)?;
    let code = match mode {
        Interp::Bilinear {
            align_corners: false,
        } => 0,
        Interp::Bilinear {
            align_corners: true,
        } => 1,
        Interp::Bicubic => 2,
        Interp::Nearest => 3,
    };
    let k = key(&RESIZE);
    for (s, len) in chunks(gpu, planes, &[ih * iw, oh * ow], "resize")? {
        let p = Params {
            planes: len as u32,
            ih: ih as u32,
            iw: iw as u32,
            oh: oh as u32,
            ow: ow as u32,
            mode: code,
            s: 0,
            ch: 0,
            cw: 0,
            post: 0,
            thresh: 0.0,
            _pad: 0,
        };
        gpu.dispatch(
            &k,
            &[
                range(x, s * ih * iw, len * ih * iw, true),
                range(&y, s * oh * ow, len * oh * ow, false),
            ],
            bytes_of(&p),
            grid(gpu, (len * oh * ow).div_ceil(256))?,
        )?;
    }
    Ok(y)
}

#[allow(clippy::too_many_arguments)]
pub fn upsample_mask(
    gpu: &Gpu,
    x: &GpuTensor,
    s: usize,
    ch: usize,
    cw: usize,
    oh: usize,
    ow: usize,
    post: MaskPost,
) -> Result<GpuTensor> {
    crate::shape::upsample_mask(x.shape(), s, ch, cw, oh, ow)?;
    let (n, ih, iw) = (x.shape()[0], x.shape()[1], x.shape()[2]);
    let (code, t) = match post {
        MaskPost::None => (0, 0.0),
        MaskPost::Sigmoid => (1, 0.0),
        MaskPost::Threshold(t) => (2, t),
    };
    let y = gpu.empty(&[n, oh, ow])?;
    let k = key(&UPSAMPLE_MASK);
    for (st, len) in chunks(gpu, n, &[ih * iw, oh * ow], "upsample_mask")? {
        let p = Params {
            planes: len as u32,
            ih: ih as u32,
            iw: iw as u32,
            oh: oh as u32,
            ow: ow as u32,
            mode: 0,
            s: s as u32,
            ch: ch as u32,
            cw: cw as u32,
            post: code,
            thresh: t,
            _pad: 0,
        };
        gpu.dispatch(
            &k,
            &[
                range(x, st * ih * iw, len * ih * iw, true),
                range(&y, st * oh * ow, len * oh * ow, false),
            ],
            bytes_of(&p),
            grid(gpu, (len * oh * ow).div_ceil(256))?,
        )?;
    }
    Ok(y)
}
