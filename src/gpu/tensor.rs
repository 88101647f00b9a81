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

#[derive(Clone)]
pub struct GpuTensor {
    shape: Vec<usize>,
    dtype: DType,
    buf: Arc<PooledBuf>,
}

impl GpuTensor {
    pub(crate) fn new(shape: Vec<usize>, dtype: DType, buf: PooledBuf) -> Self {
        GpuTensor {
            shape,
            dtype,
            buf: Arc::new(buf),
        }
    }
    pub(crate) fn with_shape(&self, shape: Vec<usize>) -> Self {
        GpuTensor {
            shape,
            dtype: self.dtype,
            buf: self.buf.clone(),
        }
    }
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.buffer()
    }
    /// The element type.
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    /// Bytes of the elements (numel × element size).
    pub fn bytes(&self) -> u64 {
        (self.numel() * self.dtype.size()) as u64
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
        write!(f, "GpuTensor<{}>{:?}", self.dtype, self.shape)
    }
}
