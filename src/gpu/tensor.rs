//! GPU tensor: a shape over a pooled f32 storage buffer (contiguous, offset 0).

use std::sync::Arc;

use super::pool::PooledBuf;
use crate::backend::TensorLike;

#[derive(Clone)]
pub struct GpuTensor {
    shape: Vec<usize>,
    buf: Arc<PooledBuf>,
}

impl GpuTensor {
    pub(crate) fn new(shape: Vec<usize>, buf: PooledBuf) -> Self {
        GpuTensor {
            shape,
            buf: Arc::new(buf),
        }
    }
    pub(crate) fn with_shape(&self, shape: Vec<usize>) -> Self {
        GpuTensor {
            shape,
            buf: self.buf.clone(),
        }
    }
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.buffer()
    }
    pub fn bytes(&self) -> u64 {
        (self.numel() * 4) as u64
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
        write!(f, "GpuTensor{:?}", self.shape)
    }
}
