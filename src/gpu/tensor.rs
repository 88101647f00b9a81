//! GPU tensor: a shape and an element type over a pooled storage buffer (contiguous, offset 0).

use std::sync::Arc;

use super::pool::PooledBuf;
use crate::backend::TensorLike;

/// The element type of a [`GpuTensor`]'s storage.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F32,
    /// IEEE binary16 (WGSL `f16`, needs `SHADER_F16`): f16 weights in f16 precision.
    F16,
}

impl DType {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 => 2,
        }
    }
    /// The WGSL scalar type name.
    pub const fn wgsl(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
        }
    }
}

impl std::fmt::Display for DType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.wgsl())
    }
}

/// How a [`GpuTensor`]'s elements lie in its buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Layout {
    /// Contiguous row-major over the shape.
    Dense,
    /// A conv2d weight `(O, I, kh, kw)` stored k-major for the conv kernels' vector loads:
    /// element `(o, k)` (k = (c, ky, kx)) at `k · opad + o`, `opad` = O rounded up to a multiple
    /// of 4, the pad rows zero ([`Layout::len`] elements). Only conv2d reads it.
    ConvKMajor,
}

impl Layout {
    /// Elements a tensor of `shape` occupies in this layout (ConvKMajor: K = I·kh·kw rows of
    /// opad = O rounded up to 4).
    pub fn len(self, shape: &[usize]) -> usize {
        match self {
            Layout::Dense => shape.iter().product(),
            Layout::ConvKMajor => {
                let k: usize = shape.iter().skip(1).product();
                k * shape.first().copied().unwrap_or(0).next_multiple_of(4)
            }
        }
    }
}

#[derive(Clone)]
pub struct GpuTensor {
    shape: Vec<usize>,
    dtype: DType,
    layout: Layout,
    buf: Arc<PooledBuf>,
}

impl GpuTensor {
    /// A tensor whose elements lie in `buf` as `layout` says (`buf` holds [`Self::bytes`]).
    pub(crate) fn with_layout(
        shape: Vec<usize>,
        dtype: DType,
        layout: Layout,
        buf: PooledBuf,
    ) -> Self {
        GpuTensor {
            shape,
            dtype,
            layout,
            buf: Arc::new(buf),
        }
    }
    /// Same storage, another shape (dense tensors only: callers check [`Self::layout`]).
    pub(crate) fn with_shape(&self, shape: Vec<usize>) -> Self {
        GpuTensor {
            shape,
            dtype: self.dtype,
            layout: self.layout,
            buf: self.buf.clone(),
        }
    }
    /// How the elements lie in the buffer.
    pub fn layout(&self) -> Layout {
        self.layout
    }
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.buffer()
    }
    /// The element type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    /// Bytes of the elements (numel × element size; a packed conv weight's pad rows included).
    pub fn bytes(&self) -> u64 {
        (self.layout.len(&self.shape) * self.dtype.size()) as u64
    }
    /// Whether two tensors share storage.
    pub fn same_storage(&self, o: &GpuTensor) -> bool {
        Arc::ptr_eq(&self.buf, &o.buf)
    }
}

impl TensorLike for GpuTensor {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
}

impl std::fmt::Debug for GpuTensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GpuTensor<{}>{:?}", self.dtype, self.shape)?;
        if self.layout != Layout::Dense {
            write!(f, " {:?}", self.layout)?;
        }
        Ok(())
    }
}
