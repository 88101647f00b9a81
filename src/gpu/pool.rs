//! Size-class buffer pool: a dropped tensor returns its buffer, the next request of the same size
//! class reuses it, so a warm forward allocates nothing.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::DeviceInfo;
use crate::error::{Error, Result};

#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct PoolStats {
    /// Buffers created on the device so far.
    pub allocations: usize,
    /// Bytes held by tensors now.
    pub live_bytes: u64,
    /// Peak of `live_bytes`.
    pub peak_live_bytes: u64,
    /// Bytes of all buffers the pool owns (live + free).
    pub reserved_bytes: u64,
}

#[derive(Default)]
pub struct Pool {
    /// Free buffers per size class, each with its creation index.
    free: HashMap<u64, Vec<(u64, wgpu::Buffer)>>,
    stats: PoolStats,
}

/// Rounds a request up to its size class: multiples of 256 B up to 4 KiB, then quarter steps
/// between powers of two (≤ 25 % waste).
pub fn size_class(bytes: u64) -> u64 {
    let b = bytes.max(256);
    if b <= 4096 {
        return b.div_ceil(256) * 256;
    }
    let p = b.next_power_of_two();
    let q = p / 8;
    for k in [5u64, 6, 7] {
        if q * k >= b {
            return q * k;
        }
    }
    p
}

/// A pooled buffer: goes back to its pool when the last tensor using it is dropped.
pub struct PooledBuf {
    buf: Option<wgpu::Buffer>,
    index: u64,
    class: u64,
    pool: Arc<Mutex<Pool>>,
}

impl PooledBuf {
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buf.as_ref().expect("buffer present until drop")
    }
    pub fn capacity(&self) -> u64 {
        self.class
    }
}

impl Drop for PooledBuf {
    fn drop(&mut self) {
        if let (Some(b), Ok(mut p)) = (self.buf.take(), self.pool.lock()) {
            p.stats.live_bytes -= self.class;
            p.free.entry(self.class).or_default().push((self.index, b));
        }
    }
}

impl Pool {
    pub fn stats(&self) -> PoolStats {
        self.stats
    }

    /// Takes a buffer of at least `bytes` bytes.
    pub fn take(
        pool: &Arc<Mutex<Pool>>,
        device: &wgpu::Device,
        bytes: u64,
        info: &DeviceInfo,
    ) -> Result<PooledBuf> {
        let class = size_class(bytes);
        if class > info.max_buffer_size {
            return Err(Error::OutOfMemory(format!(
                "allocating a {bytes}-byte tensor: the adapter's max buffer size is {} bytes",
                info.max_buffer_size
            )));
        }
        let mut p = pool.lock().map_err(super::poison)?;
        // The oldest free buffer of the class: the choice depends only on which buffers are free,
        // so every warm forward binds the same buffers in the same places (bind groups repeat).
        let reused = p.free.get_mut(&class).and_then(|v| {
            let i = (0..v.len()).min_by_key(|&i| v[i].0)?;
            Some(v.swap_remove(i))
        });
        let (index, buf) = match reused {
            Some(b) => b,
            None => {
                drop(p);
                let (b, err) = super::scoped(device, wgpu::ErrorFilter::OutOfMemory, || {
                    device.create_buffer(&wgpu::BufferDescriptor {
                        label: None,
                        size: class,
                        usage: wgpu::BufferUsages::STORAGE
                            | wgpu::BufferUsages::COPY_SRC
                            | wgpu::BufferUsages::COPY_DST,
                        mapped_at_creation: false,
                    })
                });
                if let Some(e) = err {
                    return Err(Error::OutOfMemory(format!("allocating {class} bytes: {e}")));
                }
                p = pool.lock().map_err(super::poison)?;
                p.stats.allocations += 1;
                p.stats.reserved_bytes += class;
                (p.stats.allocations as u64, b)
            }
        };
        p.stats.live_bytes += class;
        p.stats.peak_live_bytes = p.stats.peak_live_bytes.max(p.stats.live_bytes);
        Ok(PooledBuf {
            buf: Some(buf),
            index,
            class,
            pool: pool.clone(),
        })
    }

    pub fn for_each_free(&self, mut f: impl FnMut(&wgpu::Buffer)) {
        for v in self.free.values() {
            for (_, b) in v {
                f(b);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::size_class;
    #[test]
    fn classes_cover_and_bound_waste() {
        for b in [
            1u64,
            255,
            256,
            257,
            4095,
            4097,
            5000,
            1 << 20,
            (1 << 20) + 1,
            151_000_000,
        ] {
            let c = size_class(b);
            assert!(c >= b, "{b} -> {c}");
            assert!(c as f64 <= (b.max(256) as f64) * 1.25 + 256.0, "{b} -> {c}");
        }
    }
}
