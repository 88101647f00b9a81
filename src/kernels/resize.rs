//! `shaders/resize.wgsl`: PyTorch-semantics interpolation and the fused dloc mask upsampling.

use super::{bytes_of, chunks, grid, key, params, range, whole, Kernel, X_Y};
use crate::backend::{Interp, MaskPost, MaskUpsample, TensorLike};
use crate::ensure_shape;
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
    e0: u32,
    count: u32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
} }

const RESIZE: Kernel = Kernel::new(Shader::Resize, "resize", X_Y, Params::LAYOUT);
const UPSAMPLE_MASK: Kernel = Kernel::new(Shader::Resize, "upsample_mask", X_Y, Params::LAYOUT);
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
    let p = Params {
        mode: code,
        ..bytemuck::Zeroable::zeroed()
    };
    per_plane(gpu, &RESIZE, (x, &y), (planes, [ih, iw, oh, ow]), p)?;
    Ok(y)
}

/// Dispatches `kernel` over `planes` planes of x (`ih × iw`) into y (`oh × ow`), in chunks
/// of whole planes where a binding needs that; `p` holds the kernel's other parameters.
fn per_plane(
    gpu: &Gpu,
    kernel: &Kernel,
    (x, y): (&GpuTensor, &GpuTensor),
    (planes, [ih, iw, oh, ow]): (usize, [usize; 4]),
    p: Params,
) -> Result<()> {
    let k = key(kernel);
    let (pi, po) = (ih * iw, oh * ow);
    for (s, len) in chunks(gpu, planes, &[pi, po], kernel.entry)? {
        let p = Params {
            planes: len as u32,
            ih: ih as u32,
            iw: iw as u32,
            oh: oh as u32,
            ow: ow as u32,
            e0: 0,
            count: (len * po) as u32,
            ..p
        };
        gpu.dispatch(
            &k,
            &[
                range(x, s * pi, len * pi, true),
                range(y, s * po, len * po, false),
            ],
            bytes_of(&p),
            grid(gpu, (len * po).div_ceil(256))?,
        )?;
    }
    Ok(())
}

pub fn upsample_mask(gpu: &Gpu, x: &GpuTensor, m: &MaskUpsample) -> Result<GpuTensor> {
    crate::shape::upsample_mask(x.shape(), m)?;
    let (s, (ch, cw), (oh, ow), post) = (m.square, m.crop, m.out, m.post);
    let (n, ih, iw) = (x.shape()[0], x.shape()[1], x.shape()[2]);
    let (code, t) = match post {
        MaskPost::None => (0, 0.0),
        MaskPost::Sigmoid => (1, 0.0),
        MaskPost::Threshold(t) => (2, t),
    };
    let y = gpu.empty(&[n, oh, ow])?;
    let p = Params {
        s: s as u32,
        ch: ch as u32,
        cw: cw as u32,
        post: code,
        thresh: t,
        ..bytemuck::Zeroable::zeroed()
    };
    if (oh * ow) as u64 * 4 <= gpu.max_binding() {
        per_plane(gpu, &UPSAMPLE_MASK, (x, &y), (n, [ih, iw, oh, ow]), p)?;
        return Ok(y);
    }
    // One output plane exceeds a binding (a very large original image): the output in aligned
    // element bands, each reading the whole (small) logits.
    let total = n * oh * ow;
    ensure_shape!(
        total <= u32::MAX as usize && (x.numel() as u64) * 4 <= gpu.max_binding(),
        "upsample_mask",
        "{n} planes of {oh}×{ow}: beyond what one upsampling indexes (2³² elements, logits in one binding)"
    );
    let k = key(&UPSAMPLE_MASK);
    for (s, len) in chunks(gpu, total, &[1], "upsample_mask")? {
        let p = Params {
            planes: n as u32,
            ih: ih as u32,
            iw: iw as u32,
            oh: oh as u32,
            ow: ow as u32,
            e0: s as u32,
            count: len as u32,
            ..p
        };
        gpu.dispatch(
            &k,
            &[whole(x, true), range(&y, s, len, false)],
            bytes_of(&p),
            grid(gpu, len.div_ceil(256))?,
        )?;
    }
    Ok(y)
}
