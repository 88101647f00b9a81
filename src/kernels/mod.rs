//! Typed launchers, one module per kernel family (next to `shaders/<family>.wgsl`), and the
//! [`Backend`] implementation of [`Gpu`]. Each launcher checks shapes, picks the cached
//! pipeline by key, binds buffer ranges (split into chunks when a tensor exceeds the adapter's
//! storage-binding limit) and records the dispatch; nothing is read back.

pub mod attention;
pub mod conv;
pub mod elementwise;
pub mod gemm;
mod gemm_cost;
pub mod layout;
pub mod norm;
pub mod resize;
pub mod select;

use crate::backend::*;
use crate::error::{Error, Result};
use crate::gpu::tensor::Layout;
use crate::gpu::{Bind, DType, Def, Gpu, GpuTensor, PipelineKey, Precision, Shader};

/// One kernel entry point, declared once next to its launcher: the shader, its bindings in
/// binding order and the layout of its immediate `Params` block. The pipeline layout is built
/// from it, every dispatch checks the dtypes of its operands against it, and
/// `tests/params_layout.rs` checks it (names, access, element types) against the WGSL through
/// naga reflection.
#[derive(Clone, Copy, Debug)]
pub struct Kernel {
    pub shader: Shader,
    pub entry: &'static str,
    pub bindings: &'static [Binding],
    pub params: ParamsLayout,
}

/// One binding of a kernel: the WGSL variable's name, whether the kernel only reads it
/// (`var<storage, read>`; else `read_write`), and the element type it holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Binding {
    pub name: &'static str,
    pub read_only: bool,
    pub dtype: Dt,
}

impl Binding {
    /// An f32 binding the kernel reads.
    pub const fn read(name: &'static str) -> Binding {
        Binding {
            name,
            read_only: true,
            dtype: Dt::F32,
        }
    }
    /// An f32 binding the kernel writes.
    pub const fn write(name: &'static str) -> Binding {
        Binding {
            name,
            read_only: false,
            dtype: Dt::F32,
        }
    }
    /// The same binding holding `dtype`.
    pub const fn of(self, dtype: Dt) -> Binding {
        Binding {
            name: self.name,
            read_only: self.read_only,
            dtype,
        }
    }
}

/// The bindings `x` (read) and `y` (written) of the one-input kernels.
pub(crate) const X_Y: &[Binding] = &[Binding::read("x"), Binding::write("y")];

/// The element type a kernel binding holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dt {
    F32,
    /// The weight type `WT` of the specialisation (`// @define WT`: f32, or f16 in f16
    /// precision).
    Wt,
    /// `WT` in the packed conv-weight layout ([`crate::gpu::tensor::Layout::ConvKMajor`]).
    WtPacked,
}

impl Kernel {
    pub(crate) const fn new(
        shader: Shader,
        entry: &'static str,
        bindings: &'static [Binding],
        params: ParamsLayout,
    ) -> Kernel {
        Kernel {
            shader,
            entry,
            bindings,
            params,
        }
    }
}

/// The `// @define WT` of a weight dtype: none for f32 (the shader's default text), `f16`
/// otherwise (the source builder then adds `enable f16;`).
pub(crate) fn wt_defines(w: DType) -> Vec<(&'static str, Def)> {
    match w {
        DType::F32 => vec![],
        DType::F16 => vec![("WT", Def::Elem(DType::F16))],
    }
}

/// The layout of a Rust `Params` struct (from `size_of` / `offset_of!`).
#[derive(Clone, Copy, Debug)]
pub struct ParamsLayout {
    pub size: usize,
    pub fields: &'static [ParamField],
}

/// One field of a `Params` struct: `count` consecutive 4-byte `scalar`s at `offset`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParamField {
    pub name: &'static str,
    pub offset: usize,
    pub scalar: Scalar,
    pub count: usize,
}

/// The 4-byte scalar types a parameter block holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scalar {
    U32,
    F32,
}

/// A type a `Params` field may have.
pub(crate) trait ParamType {
    const SCALAR: Scalar;
    const COUNT: usize;
}
impl ParamType for u32 {
    const SCALAR: Scalar = Scalar::U32;
    const COUNT: usize = 1;
}
impl ParamType for f32 {
    const SCALAR: Scalar = Scalar::F32;
    const COUNT: usize = 1;
}
impl<T: ParamType, const N: usize> ParamType for [T; N] {
    const SCALAR: Scalar = T::SCALAR;
    const COUNT: usize = N * T::COUNT;
}

/// Declares a `#[repr(C)]` parameter struct and its [`ParamsLayout`] (`Name::LAYOUT`).
macro_rules! params {
    ($(#[$m:meta])* $name:ident { $($f:ident: $ft:ty),* $(,)? }) => {
        $(#[$m])*
        #[repr(C)]
        #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
        pub(crate) struct $name {
            $(pub $f: $ft),*
        }
        impl $name {
            pub(crate) const LAYOUT: $crate::kernels::ParamsLayout = $crate::kernels::ParamsLayout {
                size: std::mem::size_of::<$name>(),
                fields: &[$($crate::kernels::ParamField {
                    name: stringify!($f),
                    offset: std::mem::offset_of!($name, $f),
                    scalar: <$ft as $crate::kernels::ParamType>::SCALAR,
                    count: <$ft as $crate::kernels::ParamType>::COUNT,
                }),*],
            };
        }
    };
}
pub(crate) use params;

/// Every kernel of every launcher.
pub fn all_kernels() -> Vec<Kernel> {
    [
        &attention::KERNELS[..],
        &conv::KERNELS[..],
        &elementwise::KERNELS[..],
        &gemm::KERNELS[..],
        &layout::KERNELS[..],
        &norm::KERNELS[..],
        &resize::KERNELS[..],
        &select::KERNELS[..],
    ]
    .concat()
}

/// The pipeline key of `k` without specialisation.
pub(crate) fn key(k: &Kernel) -> PipelineKey {
    key_with(k, vec![])
}

/// The pipeline key of `k` with `// @define` values.
pub(crate) fn key_with(k: &Kernel, defines: Vec<(&'static str, crate::gpu::Def)>) -> PipelineKey {
    let wt = match defines.iter().find(|(n, _)| *n == "WT") {
        Some((_, Def::Elem(d))) => *d,
        _ => DType::F32,
    };
    let dtypes = k
        .bindings
        .iter()
        .map(|b| match b.dtype {
            Dt::F32 => DType::F32,
            Dt::Wt | Dt::WtPacked => wt,
        })
        .collect();
    let packed = k.bindings.iter().map(|b| b.dtype == Dt::WtPacked).collect();
    PipelineKey {
        dtypes,
        packed,
        shader: k.shader,
        entry: k.entry,
        params: k.params.size,
        defines,
        read_only: k.bindings.iter().map(|b| b.read_only).collect(),
        cost: crate::gpu::roofline::CostModel(cost_fn(k.shader)),
    }
}

/// Each family's FLOP count (next to its kernel table); families without one move data only
/// and are charged the bytes they bind (or count).
fn cost_fn(s: Shader) -> Option<crate::gpu::roofline::CostFn> {
    match s {
        Shader::Gemm
        | Shader::GemmSg
        | Shader::GemmSimt
        | Shader::GemmDirect
        | Shader::GemmCoop => Some(gemm_cost::cost),
        Shader::Conv | Shader::ConvSg => Some(conv::cost),
        Shader::Attention | Shader::AttentionSg | Shader::AttentionSimt | Shader::AttentionCoop => {
            Some(attention::cost)
        }
        Shader::Layout => Some(layout::cost),
        _ => None,
    }
}

/// Binds a whole tensor.
pub(crate) fn whole(t: &GpuTensor, read_only: bool) -> Bind<'_> {
    Bind {
        buf: t.buffer(),
        offset: 0,
        size: t.bytes().next_multiple_of(4).max(4),
        read_only,
        dtype: t.dtype(),
        layout: t.layout(),
    }
}

/// Binds elements `[start, start+len)` of a tensor.
pub(crate) fn range(t: &GpuTensor, start: usize, len: usize, read_only: bool) -> Bind<'_> {
    let es = t.dtype().size();
    Bind {
        buf: t.buffer(),
        offset: (start * es) as u64,
        size: (len.max(1) * es).next_multiple_of(4) as u64,
        read_only,
        dtype: t.dtype(),
        layout: t.layout(),
    }
}

/// Workgroup grid for `n` workgroups, folded into (x, y) under the per-dimension limit.
pub(crate) fn grid(gpu: &Gpu, n: usize) -> Result<[u32; 3]> {
    let maxd = gpu.info.max_workgroups_per_dim as usize;
    if n == 0 {
        return Ok([0, 1, 1]);
    }
    let x = n.min(maxd);
    let y = n.div_ceil(x);
    if y > maxd {
        return Err(Error::Device(format!(
            "{n} workgroups exceed the adapter's dispatch limit"
        )));
    }
    Ok([x as u32, y as u32, 1])
}

/// Splits `outer` items, each spanning `per_item[i]` f32 elements in binding `i`, into chunks
/// whose every binding fits the storage-binding limit and starts at an aligned offset. (What
/// is bound in chunks is always an f32 activation; weights, f16 ones included, are bound whole.)
pub(crate) fn chunks(
    gpu: &Gpu,
    outer: usize,
    per_item: &[usize],
    op: &'static str,
) -> Result<Vec<(usize, usize)>> {
    let elem = crate::gpu::DType::F32.size();
    let limit = gpu.max_binding() as usize;
    let align = gpu.align() as usize;
    let max_item = per_item.iter().copied().max().unwrap_or(1).max(1);
    if max_item * elem * outer.max(1) <= limit {
        return Ok(vec![(0, outer)]);
    }
    if max_item * elem > limit {
        return Err(Error::Device(format!(
            "{op}: one item of {} bytes exceeds the adapter's storage-binding limit of {limit} bytes",
            max_item * elem
        )));
    }
    // Items per chunk must keep each binding's byte offset a multiple of `align`.
    let mut step = 1usize;
    for &e in per_item {
        let bytes = (e * elem).max(1);
        let need = align / gcd(align, bytes);
        step = lcm(step, need);
    }
    let per = (limit / (max_item * elem)) / step * step;
    if per == 0 {
        return Err(Error::Device(format!(
            "{op}: cannot split under the storage-binding limit of {limit} bytes"
        )));
    }
    let mut v = Vec::new();
    let mut s = 0;
    while s < outer {
        let n = per.min(outer - s);
        v.push((s, n));
        s += n;
    }
    Ok(v)
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}
fn lcm(a: usize, b: usize) -> usize {
    a / gcd(a, b) * b
}

/// The code of activation `a`, named `ACT_*` in `shaders/erf.wgsl` (its `activation`; checked
/// by `tests/shaders_naga.rs`): the GEMM epilogue's [`gemm::GemmFlags::ACT`] field, the
/// LayerNorm2d `act` field and the elementwise `unary` op.
pub fn act_code(a: Act) -> u32 {
    match a {
        Act::None => 0,
        Act::Gelu => 1,
        Act::Relu => 2,
        Act::Sigmoid => 3,
    }
}

pub(crate) fn bytes_of<T: bytemuck::Pod>(p: &T) -> &[u8] {
    bytemuck::bytes_of(p)
}

impl Gpu {
    /// A parameter for `role` as [`Backend::upload_param`] stores it, the weights (linear,
    /// conv, conv-transpose) as `weight_dtype`: a conv weight pre-packed where the conv kernel
    /// reads it so ([`conv::stores_packed`]), anything else dense. The model's parameters and
    /// the validation cases' weights both come through here.
    pub fn upload_weight(
        &self,
        shape: &[usize],
        data: &[f32],
        role: ParamRole,
        weight_dtype: DType,
    ) -> Result<GpuTensor> {
        match role {
            ParamRole::ConvWeight if conv::stores_packed(shape, weight_dtype) => {
                conv::upload_packed(self, shape, data, weight_dtype)
            }
            ParamRole::LinearWeight | ParamRole::ConvWeight | ParamRole::ConvTransposeWeight
                if weight_dtype == DType::F16 =>
            {
                self.upload_f16(shape, data)
            }
            _ => self.upload_f32(shape, data),
        }
    }
}

impl Backend for Gpu {
    type Tensor = GpuTensor;

    fn name(&self) -> String {
        format!("gpu: {}", self.adapter_name())
    }

    fn upload(&self, shape: &[usize], data: &[f32]) -> Result<GpuTensor> {
        self.upload_f32(shape, data)
    }

    /// In f16 precision linear and conv weights are stored as f16 (converted once, here);
    /// everything else as f32. A conv2d weight that runs on the implicit-GEMM kernels is stored
    /// pre-packed for them ([`conv::stores_packed`], [`conv::upload_packed`]).
    fn upload_param(&self, shape: &[usize], data: &[f32], role: ParamRole) -> Result<GpuTensor> {
        let weight_dtype = match self.precision() {
            Precision::F16 => DType::F16,
            // bf16 is a CPU mode: a device never opens in it (`Precision::check_device`).
            Precision::F32 | Precision::Bf16 => DType::F32,
        };
        self.upload_weight(shape, data, role, weight_dtype)
    }

    fn download(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        self.download_f32(t)
    }

    fn reshape(&self, t: &GpuTensor, shape: &[usize]) -> Result<GpuTensor> {
        if t.layout() != Layout::Dense {
            return Err(Error::Shape {
                op: "reshape",
                msg: format!(
                    "a {:?} tensor (a pre-packed conv weight) has no other shape",
                    t.layout()
                ),
            });
        }
        Ok(t.with_shape(crate::shape::reshape(t.shape(), shape)?))
    }

    fn permute(&self, x: &GpuTensor, perm: &[usize]) -> Result<GpuTensor> {
        layout::permute(self, x, perm)
    }

    fn narrow(&self, x: &GpuTensor, axis: usize, start: usize, len: usize) -> Result<GpuTensor> {
        layout::narrow(self, x, axis, start, len)
    }

    fn concat(&self, xs: &[&GpuTensor], axis: usize) -> Result<GpuTensor> {
        layout::concat(self, xs, axis)
    }

    fn linear(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
        act: Act,
        residual: Option<&GpuTensor>,
    ) -> Result<GpuTensor> {
        gemm::linear(self, x, None, w, b, act, residual)
    }

    fn matmul(&self, a: &GpuTensor, b: &GpuTensor, trans_b: bool, alpha: f32) -> Result<GpuTensor> {
        gemm::matmul(self, a, b, trans_b, alpha)
    }

    fn unary(&self, x: &GpuTensor, op: Act) -> Result<GpuTensor> {
        elementwise::unary(self, x, op)
    }

    fn binary(&self, a: &GpuTensor, b: &GpuTensor, op: BinOp) -> Result<GpuTensor> {
        elementwise::binary(self, a, b, op)
    }

    fn affine(&self, x: &GpuTensor, scale: f32, bias: f32) -> Result<GpuTensor> {
        elementwise::affine(self, x, scale, bias)
    }

    fn softmax(&self, x: &GpuTensor) -> Result<GpuTensor> {
        elementwise::softmax(self, x)
    }

    fn layer_norm(&self, x: &GpuTensor, ln: &Ln<'_, GpuTensor>) -> Result<GpuTensor> {
        norm::layer_norm(self, x, ln)
    }

    fn layer_norm_linear(
        &self,
        x: &GpuTensor,
        ln: &Ln<'_, GpuTensor>,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
        act: Act,
        residual: Option<&GpuTensor>,
    ) -> Result<GpuTensor> {
        gemm::linear(self, x, Some(ln), w, b, act, residual)
    }

    fn layer_norm2d(&self, x: &GpuTensor, ln: &Ln<'_, GpuTensor>, act: Act) -> Result<GpuTensor> {
        norm::layer_norm2d(self, x, ln, act)
    }

    fn conv2d(
        &self,
        x: &GpuTensor,
        c: &ConvSpec<'_, GpuTensor>,
        residual: Option<&GpuTensor>,
    ) -> Result<GpuTensor> {
        conv::conv2d(self, x, c, residual)
    }

    fn conv_transpose2x2(
        &self,
        x: &GpuTensor,
        w: &GpuTensor,
        b: Option<&GpuTensor>,
        residual: Option<&GpuTensor>,
    ) -> Result<GpuTensor> {
        conv::conv_transpose2x2(self, x, w, b, residual)
    }

    fn resize(&self, x: &GpuTensor, oh: usize, ow: usize, mode: Interp) -> Result<GpuTensor> {
        resize::resize(self, x, oh, ow, mode)
    }

    fn upsample_mask(&self, x: &GpuTensor, m: &MaskUpsample) -> Result<GpuTensor> {
        resize::upsample_mask(self, x, m)
    }

    fn maxpool2x2(&self, x: &GpuTensor) -> Result<GpuTensor> {
        layout::maxpool2x2(self, x)
    }

    fn window_partition(&self, x: &GpuTensor, ws: usize, shift: usize) -> Result<GpuTensor> {
        layout::window_partition(self, x, ws, shift)
    }

    fn window_unpartition(&self, x: &GpuTensor, win: Windows) -> Result<GpuTensor> {
        layout::window_unpartition(self, x, win)
    }

    fn attention(
        &self,
        qkv: Qkv<'_, GpuTensor>,
        spec: &AttnSpec<'_, GpuTensor>,
    ) -> Result<GpuTensor> {
        attention::attention(self, qkv, spec)
    }

    fn window_attention(
        &self,
        qkv: Qkv<'_, GpuTensor>,
        spec: &AttnSpec<'_, GpuTensor>,
        win: &WindowAttn<'_, GpuTensor>,
    ) -> Result<GpuTensor> {
        attention::window_attention(self, qkv, spec, win)
    }

    fn select_masks(
        &self,
        masks: &GpuTensor,
        iou: &GpuTensor,
        opts: SelectOpts,
    ) -> Result<MaskSelection<GpuTensor>> {
        select::select_masks(self, masks, iou, opts)
    }

    fn mark(&self, label: &str) {
        let cpu_clock = self
            .profiler
            .lock()
            .map(|p| p.uses_cpu_clock())
            .unwrap_or(false);
        if cpu_clock {
            let _ = self.wait();
        }
        if let Ok(mut p) = self.profiler.lock() {
            p.set_stage(label);
            if cpu_clock {
                p.cpu_mark(label);
            }
        }
    }

    fn sync(&self) -> Result<()> {
        self.wait()
    }

    fn kind(&self) -> &'static str {
        "gpu"
    }

    fn precision_name(&self) -> &'static str {
        self.precision().name()
    }

    fn precompile(&self, run: &mut dyn FnMut() -> Result<()>) -> Result<()> {
        let p = Gpu::precompile(self, run)?;
        log::info!(
            "{} pipelines created at load in {:.2} s on {} threads",
            p.pipelines,
            p.seconds,
            p.threads
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every kernel that multiplies (each GEMM variant, the convolutions, each attention
    /// variant) carries its family's FLOP model, so `bench` reports GFLOP/s for whichever
    /// variant an adapter picks; a SIMT or coop GEMM once reported 0 GFLOP/s for lack of one.
    #[test]
    fn every_arithmetic_kernel_has_a_flop_model() {
        for k in all_kernels() {
            let arithmetic = matches!(
                k.shader,
                Shader::Gemm
                    | Shader::GemmSg
                    | Shader::GemmSimt
                    | Shader::GemmDirect
                    | Shader::GemmCoop
                    | Shader::Conv
                    | Shader::ConvSg
                    | Shader::Attention
                    | Shader::AttentionSimt
                    | Shader::AttentionCoop
            );
            if arithmetic {
                assert!(key(&k).cost.0.is_some(), "{} has no FLOP model", k.entry);
            }
        }
        // And the GEMM's model counts 2·M·N·K per batch for every variant's parameter block.
        let p = gemm::Params {
            m: 3,
            n: 5,
            k: 8,
            flags: gemm::GemmFlags::TRANS_B.bits(),
            a_bs: 0,
            b_bs: 0,
            c_bs: 0,
            alpha: 1.0,
            g0: 0,
            eps: 0.0,
        };
        for k in gemm::KERNELS {
            let cost = key(&k).cost.0.unwrap();
            assert_eq!(
                cost(k.entry, bytes_of(&p), [1, 1, 2]).flops,
                2.0 * 3.0 * 5.0 * 8.0 * 2.0
            );
        }
    }
}
