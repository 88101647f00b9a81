//! `shaders/conv_gemm.wgsl`: Conv2d and ConvTranspose2d 2×2 stride 2 (NCHW) as implicit GEMMs
//! (operands gathered on the fly, no im2col buffer), in a subgroup variant for CPU adapters (8
//! columns per lane where the width allows: `*_sg8w`) and a workgroup variant for GPUs. Split
//! over the batch when a tensor exceeds the binding limit or the grid limit. conv2d reads its
//! weight k-major ([`Layout::ConvKMajor`]): the model's weights are packed on the host at load
//! ([`upload_packed`] via `upload_param`), a dense weight is packed on the device
//! (`shaders/conv_pack.wgsl`) before the product.

use super::{
    bytes_of, chunks, grid, key_with, params, range, whole, wt_defines, Binding, Dt, Kernel,
};
use crate::backend::{ConvSpec, TensorLike};
use crate::error::{Error, Result};
use crate::gpu::roofline::{read_params, Work};
use crate::gpu::tensor::Layout;
use crate::gpu::{DType, Gpu, GpuTensor, Shader};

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
    flags: u32,
} }

params! { PackParams {
    co: u32,
    k: u32,
    n: u32,
    _pad: u32,
} }

/// Input, bias, residual and output f32; the weight is `WT` (f16 in f16 precision), packed
/// for conv2d ([`Layout::ConvKMajor`]), dense for conv_t2x2.
/// The conv kernels' bindings: input, weight (`wt`: the weight type `WT`, for conv2d packed
/// k-major), bias and residual read, output written.
const fn conv_bindings(wt: Dt) -> [Binding; 5] {
    [
        Binding::read("x"),
        Binding::read("wt").of(wt),
        Binding::read("bias"),
        Binding::read("R"),
        Binding::write("y"),
    ]
}
const BINDINGS: &[Binding] = &conv_bindings(Dt::WtPacked);
const BINDINGS_T: &[Binding] = &conv_bindings(Dt::Wt);

/// One entry point of `conv_gemm.wgsl` / `conv_gemm_sg.wgsl`.
const fn conv_entry(shader: Shader, entry: &'static str, bindings: &'static [Binding]) -> Kernel {
    Kernel::new(shader, entry, bindings, Params::LAYOUT)
}

const CONV2D_SG8: Kernel = conv_entry(Shader::ConvSg, "conv2d_sg8", BINDINGS);
const CONV2D_SG8W: Kernel = conv_entry(Shader::ConvSg, "conv2d_sg8w", BINDINGS);
const CONV_T2X2_SG8: Kernel = conv_entry(Shader::ConvSg, "conv_t2x2_sg8", BINDINGS_T);
const CONV_T2X2_SG8W: Kernel = conv_entry(Shader::ConvSg, "conv_t2x2_sg8w", BINDINGS_T);
const CONV2D_TILED: Kernel = conv_entry(Shader::Conv, "conv2d_tiled", BINDINGS);
const CONV_T2X2_TILED: Kernel = conv_entry(Shader::Conv, "conv_t2x2_tiled", BINDINGS_T);
/// Dense `(O, K)` weight (`WT`) → packed (`WT`).
const CONV_PACK: Kernel = Kernel::new(
    Shader::ConvPack,
    "conv_pack",
    &[
        Binding::read("src").of(Dt::Wt),
        Binding::write("dst").of(Dt::WtPacked),
    ],
    PackParams::LAYOUT,
);
pub(crate) const KERNELS: [Kernel; 7] = [
    CONV2D_SG8,
    CONV2D_SG8W,
    CONV_T2X2_SG8,
    CONV_T2X2_SG8W,
    CONV2D_TILED,
    CONV_T2X2_TILED,
    CONV_PACK,
];

/// The packed layout of a dense `(O, K)` row-major weight (the reference of `conv_pack`).
pub fn pack_host<T: Copy + Default>(data: &[T], co: usize, k: usize) -> Vec<T> {
    let opad = co.next_multiple_of(4);
    let mut out = vec![T::default(); k * opad];
    for o in 0..co {
        for kk in 0..k {
            out[kk * opad + o] = data[o * k + kk];
        }
    }
    out
}

/// Whether the model stores a conv2d weight of `shape` in `dtype` packed
/// ([`Layout::ConvKMajor`], via `upload_param`): every one that runs on the implicit-GEMM
/// kernels, i.e. one with a spatial kernel (kh·kw > 1), and in f16 a 1×1 one too (the GEMMs
/// take f16 only as their B operand, so an f16 1×1 conv is no plain GEMM over the input: see
/// [`super::gemm::conv1x1`]). An f32 1×1 weight stays dense: it runs as a plain GEMM over it.
/// Packed once at load, such a weight is never packed again per forward (`conv_pack`).
pub fn stores_packed(shape: &[usize], dtype: DType) -> bool {
    shape.len() == 4 && (shape[2] * shape[3] > 1 || dtype == DType::F16)
}

/// Uploads a conv2d weight `(O, I, kh, kw)` packed on the host ([`Layout::ConvKMajor`]), as
/// f32 or f16 (f16: rounded once, a value beyond its range an error).
pub fn upload_packed(gpu: &Gpu, shape: &[usize], data: &[f32], dtype: DType) -> Result<GpuTensor> {
    crate::shape::upload(shape, data.len())?;
    if shape.len() != 4 {
        return Err(Error::Shape {
            op: "conv2d weight",
            msg: format!("{shape:?} is not (O, I, kh, kw)"),
        });
    }
    let (co, k) = (shape[0], shape[1] * shape[2] * shape[3]);
    match dtype {
        DType::F32 => {
            let v = pack_host(data, co, k);
            gpu.upload_bytes(shape, dtype, Layout::ConvKMajor, bytemuck::cast_slice(&v))
        }
        DType::F16 => {
            let h = gpu.f16_values(shape, data)?;
            let v = pack_host(&h, co, k);
            gpu.upload_bytes(shape, dtype, Layout::ConvKMajor, bytemuck::cast_slice(&v))
        }
    }
}

/// `w` in [`Layout::ConvKMajor`]: itself, or packed on the device (a dense weight from a
/// caller's own upload; the model's weights come packed from `upload_param`).
fn packed(gpu: &Gpu, w: &GpuTensor) -> Result<GpuTensor> {
    if w.layout() == Layout::ConvKMajor {
        return Ok(w.clone());
    }
    let shape = w.shape();
    let (co, k) = (shape[0], shape[1] * shape[2] * shape[3]);
    let n = Layout::ConvKMajor.len(shape);
    let out = gpu.empty_layout(shape, w.dtype(), Layout::ConvKMajor)?;
    if n == 0 {
        return Ok(out);
    }
    let p = PackParams {
        co: co as u32,
        k: k as u32,
        n: (n / 4) as u32,
        _pad: 0,
    };
    gpu.dispatch(
        &key_with(&CONV_PACK, wt_defines(w.dtype())),
        &[whole(w, true), whole(&out, false)],
        bytes_of(&p),
        grid(gpu, (n / 4).div_ceil(64))?,
    )?;
    Ok(out)
}

/// Rows and columns of the output block one workgroup computes (the `*_sg8w` kernels: `WIDE`
/// columns).
const BLOCK: usize = 32;
const WIDE: usize = 64;

/// The implicit-GEMM variant for this adapter: the subgroup kernel wherever the GEMM picks its
/// subgroup kernel (CPU adapters with 8-lane subgroups; `SAMATCHER_GEMM` forces either), the
/// workgroup kernel otherwise.
fn kernels_for(gpu: &Gpu) -> (&'static Kernel, &'static Kernel) {
    match super::gemm::variant(gpu, 4, 4, 4, true) {
        super::gemm::Variant::Subgroup8 => (&CONV2D_SG8, &CONV_T2X2_SG8),
        _ => (&CONV2D_TILED, &CONV_T2X2_TILED),
    }
}

/// The kernel and columns per workgroup for a product whose columns run along rows `width`
/// wide: the subgroup kernel `sg`'s 8-column form `sg_wide` where `chosen` is `sg` and
/// 8 | width (conv2d: output width; conv_t2x2: input width), else `chosen` itself.
fn with_width(
    chosen: &'static Kernel,
    sg: &'static Kernel,
    sg_wide: &'static Kernel,
    width: usize,
) -> (&'static Kernel, usize) {
    if std::ptr::eq(chosen, sg) && width.is_multiple_of(8) {
        (sg_wide, WIDE)
    } else {
        (chosen, BLOCK)
    }
}

/// Splits the batch chunks of `chunks` further so that `cols_per_item` columns per item fit the
/// grid's x limit (`block` columns per workgroup).
fn grid_chunks(
    gpu: &Gpu,
    parts: Vec<(usize, usize)>,
    cols_per_item: usize,
    block: usize,
    op: &str,
) -> Result<Vec<(usize, usize)>> {
    let max_cols = gpu.info.max_workgroups_per_dim as usize * block;
    if cols_per_item > max_cols {
        return Err(Error::Device(format!(
            "{op}: {cols_per_item} output pixels per image exceed the dispatch limit of {max_cols}"
        )));
    }
    let per = (max_cols / cols_per_item.max(1)).max(1);
    let mut v = Vec::new();
    for (s, len) in parts {
        let mut o = s;
        while o < s + len {
            let l = per.min(s + len - o);
            v.push((o, l));
            o += l;
        }
    }
    Ok(v)
}

fn block_grid(gpu: &Gpu, cols: usize, block: usize, rows: usize, op: &str) -> Result<[u32; 3]> {
    let g = [cols.div_ceil(block), rows.div_ceil(BLOCK)];
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    if g.iter().any(|&v| v > maxd) {
        return Err(Error::Device(format!(
            "{op}: grid {g:?} exceeds {maxd} workgroups per dimension"
        )));
    }
    Ok([g[0] as u32, g[1] as u32, 1])
}

/// The `flags` word: the GEMM's bias and residual bits.
fn flags(b: Option<&GpuTensor>, residual: Option<&GpuTensor>) -> u32 {
    super::gemm::GemmFlags::epilogue(b.is_some(), residual.is_some()).bits()
}

/// The residual over the output chunk `[start, start + len)` (the dummy without one).
fn res_bind<'a>(
    residual: Option<&'a GpuTensor>,
    dummy: &'a GpuTensor,
    start: usize,
    len: usize,
) -> super::Bind<'a> {
    match residual {
        Some(r) => range(r, start, len, true),
        None => whole(dummy, true),
    }
}

/// Conv2d (NCHW, zero padding) as an implicit GEMM: rows = output channels, columns = output
/// pixels, k = (input channel, ky, kx) gathered from the input on the fly (no im2col buffer).
/// 1×1 convolutions (stride 1, no padding) run as a plain GEMM over the NCHW input in place
/// ([`super::gemm::conv1x1`]: no permute to channels-last and back), where its vec4 loads apply.
pub fn conv2d(
    gpu: &Gpu,
    x: &GpuTensor,
    c: &ConvSpec<'_, GpuTensor>,
    residual: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    crate::shape::conv2d(x, c, residual)?;
    let ConvSpec { w, b, stride, pad } = *c;
    let (n, h, wd) = (x.shape()[0], x.shape()[2], x.shape()[3]);
    let (co, kh, kw) = (w.shape()[0], w.shape()[2], w.shape()[3]);
    if kh == 1 && kw == 1 && stride == 1 && pad == 0 && w.layout() == Layout::Dense {
        if let Some(y) = super::gemm::conv1x1(gpu, x, w, b, residual)? {
            return Ok(y);
        }
    }
    let oh = (h + 2 * pad - kh) / stride + 1;
    let ow = (wd + 2 * pad - kw) / stride + 1;
    let w = &packed(gpu, w)?;
    let y = gpu.empty(&[n, co, oh, ow])?;
    let (kern, block) = with_width(kernels_for(gpu).0, &CONV2D_SG8, &CONV2D_SG8W, ow);
    let geometry = Params {
        oh: oh as u32,
        ow: ow as u32,
        kh: kh as u32,
        kw: kw as u32,
        stride: stride as u32,
        pad: pad as u32,
        ..bytemuck::Zeroable::zeroed()
    };
    let io = Io {
        x,
        w,
        b,
        residual,
        y: &y,
    };
    launch(gpu, (kern, block), io, geometry, (oh * ow, co), "conv2d")?;
    Ok(y)
}

/// ConvTranspose2d 2×2 stride 2 as one GEMM: rows = (output channel, tap), columns = input
/// pixels, k = input channel; the epilogue scatters each tap to its output pixel.
pub fn conv_transpose2x2(
    gpu: &Gpu,
    x: &GpuTensor,
    w: &GpuTensor,
    b: Option<&GpuTensor>,
    residual: Option<&GpuTensor>,
) -> Result<GpuTensor> {
    crate::shape::conv_transpose2x2(
        x.shape(),
        w.shape(),
        b.map(|b| b.shape()),
        residual.map(|r| r.shape()),
    )?;
    let (n, h, wd) = (x.shape()[0], x.shape()[2], x.shape()[3]);
    let co = w.shape()[1];
    let y = gpu.empty(&[n, co, 2 * h, 2 * wd])?;
    let (kern, block) = with_width(kernels_for(gpu).1, &CONV_T2X2_SG8, &CONV_T2X2_SG8W, wd);
    let geometry = Params {
        kh: 2,
        kw: 2,
        stride: 2,
        ..bytemuck::Zeroable::zeroed()
    };
    let io = Io {
        x,
        w,
        b,
        residual,
        y: &y,
    };
    launch(
        gpu,
        (kern, block),
        io,
        geometry,
        (h * wd, 4 * co),
        "conv_transpose2x2",
    )?;
    Ok(y)
}

/// The tensors of one conv launch (`w` as the kernel reads it).
#[derive(Clone, Copy)]
struct Io<'a> {
    x: &'a GpuTensor,
    w: &'a GpuTensor,
    b: Option<&'a GpuTensor>,
    residual: Option<&'a GpuTensor>,
    y: &'a GpuTensor,
}

/// Dispatches `kern` (`block` output pixels per workgroup column) over the batch of x (NCHW)
/// into y in chunks of whole images where a binding or the grid needs that: `geometry` holds
/// the output size, kernel, stride and padding; per image `pix` output pixels and `rows`
/// output rows (channels, or channel·tap).
fn launch(
    gpu: &Gpu,
    (kern, block): (&'static Kernel, usize),
    io: Io<'_>,
    geometry: Params,
    (pix, rows): (usize, usize),
    op: &'static str,
) -> Result<()> {
    let xs = io.x.shape();
    let (n, ci, h, wd) = (xs[0], xs[1], xs[2], xs[3]);
    let (pi, po) = (ci * h * wd, io.y.numel() / n.max(1));
    let k = key_with(kern, wt_defines(io.w.dtype()));
    let dummy = gpu.dummy()?;
    let parts = chunks(gpu, n, &[pi, po], op)?;
    for (s, len) in grid_chunks(gpu, parts, pix, block, op)? {
        let p = Params {
            n: len as u32,
            ci: ci as u32,
            h: h as u32,
            w: wd as u32,
            co: io.y.shape()[1] as u32,
            flags: flags(io.b, io.residual),
            ..geometry
        };
        gpu.dispatch(
            &k,
            &[
                range(io.x, s * pi, len * pi, true),
                whole(io.w, true),
                whole(io.b.unwrap_or(&dummy), true),
                res_bind(io.residual, &dummy, s * po, len * po),
                range(io.y, s * po, len * po, false),
            ],
            bytes_of(&p),
            block_grid(gpu, len * pix, block, rows, op)?,
        )?;
    }
    Ok(())
}

/// FLOPs of a conv dispatch (2 per multiply-add); bytes are the bound ranges.
pub(crate) fn cost(entry: &str, imm: &[u8], _groups: [u32; 3]) -> Work {
    let Some(p) = read_params::<Params>(imm) else {
        return Work::default();
    };
    let f = |v: u32| v as f64;
    Work::flops(match entry {
        "conv_t2x2_sg8" | "conv_t2x2_sg8w" | "conv_t2x2_tiled" => {
            2.0 * f(p.n) * f(p.co) * 4.0 * f(p.h) * f(p.w) * f(p.ci)
        }
        _ => 2.0 * f(p.n) * f(p.co) * f(p.oh) * f(p.ow) * f(p.ci) * f(p.kh) * f(p.kw),
    })
}
