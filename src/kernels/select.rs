//! `shaders/select.wgsl`: the decoder's dynamic-stability mask selection, on the GPU (no
//! readback of the decision).

use super::{key, params, whole, Binding, Kernel};
use crate::backend::{MaskSelect, MaskSelection, SelectOpts, TensorLike};
use crate::error::Result;
use crate::gpu::{Gpu, GpuTensor, Shader};

params! { Params {
    n: u32,
    hw: u32,
    mode: u32,
    _pad: u32,
    delta: f32,
    thresh: f32,
} }

const SELECT_MASKS: Kernel = Kernel::new(
    Shader::Select,
    "select_masks",
    &[
        Binding::read("masks"),
        Binding::read("iou"),
        Binding::write("sel"),
        Binding::write("stab"),
        Binding::write("index"),
    ],
    Params::LAYOUT,
);
pub(crate) const KERNELS: [Kernel; 1] = [SELECT_MASKS];

pub fn select_masks(
    gpu: &Gpu,
    masks: &GpuTensor,
    iou: &GpuTensor,
    opts: SelectOpts,
) -> Result<MaskSelection<GpuTensor>> {
    crate::shape::select_masks(masks.shape(), iou.shape())?;
    let SelectOpts {
        delta,
        thresh,
        mode,
    } = opts;
    let (n, hw) = (masks.shape()[0], masks.shape()[2]);
    let sel = gpu.empty(&[n, hw])?;
    let stab = gpu.empty(&[n])?;
    let idx = gpu.empty(&[n])?;
    let p = Params {
        n: n as u32,
        hw: hw as u32,
        mode: match mode {
            MaskSelect::Official => 0,
            MaskSelect::Token0 => 1,
        },
        _pad: 0,
        delta,
        thresh,
    };
    let k = key(&SELECT_MASKS);
    gpu.dispatch(
        &k,
        &[
            whole(masks, true),
            whole(iou, true),
            whole(&sel, false),
            whole(&stab, false),
            whole(&idx, false),
        ],
        bytemuck::bytes_of(&p),
        [n as u32, 1, 1],
    )?;
    Ok(MaskSelection {
        selected: sel,
        stability: stab,
        index: idx,
    })
}
