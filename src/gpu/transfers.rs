//! Tensors in and out: pooled allocation, uploads (f32, f16, raw bytes), downloads, cached
//! constant tensors and the test poisoning of free buffers.

use super::*;

impl Gpu {
    /// A small constant tensor built once per key (RoPE tables, placeholders).
    pub(crate) fn cached(
        &self,
        name: &str,
        make: impl FnOnce() -> (Vec<usize>, Vec<f32>),
    ) -> Result<GpuTensor> {
        if let Some(t) = self.aux.lock().map_err(poison)?.get(name) {
            return Ok(t.clone());
        }
        let (shape, data) = make();
        let t = self.upload_f32(&shape, &data)?;
        self.aux
            .lock()
            .map_err(poison)?
            .insert(name.to_string(), t.clone());
        Ok(t)
    }

    /// A 4-element tensor bound where a kernel's optional input is absent.
    pub(crate) fn dummy(&self) -> Result<GpuTensor> {
        self.cached("dummy", || (vec![4], vec![0.0; 4]))
    }

    /// Allocates an uninitialised f32 tensor from the pool.
    pub fn empty(&self, shape: &[usize]) -> Result<GpuTensor> {
        self.empty_dtype(shape, DType::F32)
    }

    /// Allocates an uninitialised tensor of `dtype` from the pool (sized by bytes).
    pub fn empty_dtype(&self, shape: &[usize], dtype: DType) -> Result<GpuTensor> {
        self.empty_layout(shape, dtype, tensor::Layout::Dense)
    }

    /// Allocates an uninitialised tensor of `dtype` laid out as `layout` from the pool.
    pub(crate) fn empty_layout(
        &self,
        shape: &[usize],
        dtype: DType,
        layout: tensor::Layout,
    ) -> Result<GpuTensor> {
        let bytes = (layout.len(shape).max(1) * dtype.size()).next_multiple_of(4) as u64;
        let buf = pool::Pool::take(&self.pool, &self.device, bytes, &self.info)?;
        Ok(GpuTensor::with_layout(shape.to_vec(), dtype, layout, buf))
    }

    /// Uploads host data as an f16 tensor (round to nearest even, once). Needs `SHADER_F16`;
    /// a value beyond f16's range (|x| > 65504, it would become ±inf) is an error, never
    /// an inf on the device.
    pub fn upload_f16(&self, shape: &[usize], data: &[f32]) -> Result<GpuTensor> {
        let h = self.f16_values(shape, data)?;
        self.upload_bytes(
            shape,
            DType::F16,
            tensor::Layout::Dense,
            bytemuck::cast_slice(&h),
        )
    }

    /// `data` rounded to f16 (nearest even) for an f16 tensor of `shape`: needs `SHADER_F16`;
    /// a value beyond f16's range is an error naming it.
    pub(crate) fn f16_values(&self, shape: &[usize], data: &[f32]) -> Result<Vec<half::f16>> {
        crate::shape::upload(shape, data.len())?;
        if !self.info.shader_f16 {
            return Err(Error::Device(format!(
                "an f16 tensor needs the SHADER_F16 feature, which adapter `{}` lacks",
                self.info.adapter.name
            )));
        }
        let mut h: Vec<half::f16> = Vec::with_capacity(data.len() + 1);
        for (i, &v) in data.iter().enumerate() {
            let x = half::f16::from_f32(v);
            if x.is_infinite() && v.is_finite() {
                return Err(Error::Input(format!(
                    "a {shape:?} parameter holds {v} at flat index {i}, beyond f16's range (±65504): run it in f32 precision"
                )));
            }
            h.push(x);
        }
        Ok(h)
    }

    /// A new tensor of `shape`, `dtype` and `layout` holding `bytes` (its elements in buffer
    /// order; [`GpuTensor::bytes`] of them, padded here to whole 4-byte words).
    pub(crate) fn upload_bytes(
        &self,
        shape: &[usize],
        dtype: DType,
        layout: tensor::Layout,
        bytes: &[u8],
    ) -> Result<GpuTensor> {
        // Recorded dispatches may still read a recycled buffer: submit them before the write.
        self.flush()?;
        let want = (layout.len(shape) * dtype.size()) as u64;
        if want != bytes.len() as u64 {
            return Err(Error::Device(format!(
                "upload: {} bytes for a {shape:?} {dtype} {layout:?} tensor of {want} bytes",
                bytes.len()
            )));
        }
        let t = self.empty_layout(shape, dtype, layout)?;
        if !bytes.is_empty() {
            let whole = bytes.len() / 4 * 4;
            if whole > 0 {
                self.queue.write_buffer(t.buffer(), 0, &bytes[..whole]);
            }
            if whole < bytes.len() {
                // The last partial word (an odd f16 count): writes are whole 4-byte words.
                let mut last = [0u8; 4];
                last[..bytes.len() - whole].copy_from_slice(&bytes[whole..]);
                self.queue.write_buffer(t.buffer(), whole as u64, &last);
            }
        }
        Ok(t)
    }

    /// Uploads host data into a new tensor.
    pub fn upload_f32(&self, shape: &[usize], data: &[f32]) -> Result<GpuTensor> {
        crate::shape::upload(shape, data.len())?;
        self.upload_bytes(
            shape,
            DType::F32,
            tensor::Layout::Dense,
            bytemuck::cast_slice(data),
        )
    }

    /// Reads a tensor back to the host (an f16 tensor converted to f32), blocking until the GPU
    /// has produced it ([`Gpu::download_f32_async`], waited on). In the browser readback is
    /// asynchronous only: there this is an error naming the async call.
    pub fn download_f32(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        #[cfg(not(target_arch = "wasm32"))]
        {
            pollster::block_on(self.download_f32_async(t))
        }
        #[cfg(target_arch = "wasm32")]
        {
            let _ = t;
            Err(device::browser_is_async())
        }
    }

    /// Reads a tensor back to the host (an f16 tensor converted to f32): the core of every
    /// readback. Native drives the map callback by polling the device; in the browser the
    /// callback runs from the event loop.
    pub async fn download_f32_async(&self, t: &GpuTensor) -> Result<Vec<f32>> {
        if t.layout() != tensor::Layout::Dense {
            return Err(Error::Device(format!(
                "download: {t:?} is a pre-packed conv weight (only conv2d reads it)"
            )));
        }
        let n = t.numel();
        if n == 0 {
            return Ok(Vec::new());
        }
        self.flush()?;
        let bytes = t.bytes().next_multiple_of(4);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        enc.copy_buffer_to_buffer(t.buffer(), 0, &staging, 0, bytes);
        self.queue.submit(Some(enc.finish()));
        let (mapped, set) = Signal::new();
        staging.slice(..).map_async(wgpu::MapMode::Read, set);
        self.poll_native()?;
        let r = mapped.await;
        self.check()?;
        if let Err(e) = r {
            return Err(Error::Device(format!("map readback buffer: {e}")));
        }
        let view = staging
            .slice(..)
            .get_mapped_range()
            .map_err(|e| Error::Device(format!("mapped range: {e}")))?;
        let out: Vec<f32> = match t.dtype() {
            DType::F32 => bytemuck::cast_slice(&view).to_vec(),
            DType::F16 => bytemuck::cast_slice::<u8, half::f16>(&view)[..n]
                .iter()
                .map(|v| v.to_f32())
                .collect(),
        };
        drop(view);
        staging.unmap();
        Ok(out)
    }

    /// Waits until the GPU has finished everything submitted so far (in the browser too: the
    /// async twin of [`Gpu::wait`], for timings).
    pub async fn wait_async(&self) -> Result<()> {
        self.flush()?;
        let (done, set) = Signal::new();
        self.queue.on_submitted_work_done(move || set(()));
        self.poll_native()?;
        done.await;
        self.check()
    }

    /// Native: drives callbacks until the queue is idle. The browser's WebGPU runs them from
    /// its event loop.
    fn poll_native(&self) -> Result<()> {
        #[cfg(not(target_arch = "wasm32"))]
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Device(format!("poll: {e}")))?;
        Ok(())
    }

    /// Overwrites every pooled free buffer with `v` (tests poison outputs this way: an op's
    /// output comes from the pool, so an element the kernel never writes stays `v`).
    pub fn poison_free_buffers(&self, v: f32) -> Result<()> {
        self.flush()?;
        let pool = self.pool.lock().map_err(poison)?;
        pool.for_each_free(|b| {
            let data = vec![v; (b.size() / 4) as usize];
            self.queue.write_buffer(b, 0, bytemuck::cast_slice(&data));
        });
        Ok(())
    }
}

/// A one-shot value set by a wgpu callback (buffer mapped, work done) and awaited.
struct Signal<T>(Arc<Mutex<(Option<T>, Option<std::task::Waker>)>>);

impl<T: Send + 'static> Signal<T> {
    /// The future and the setter to give the callback.
    fn new() -> (Signal<T>, impl FnOnce(T) + Send + 'static) {
        let slot = Arc::new(Mutex::new((None, None::<std::task::Waker>)));
        let s2 = slot.clone();
        let set = move |v: T| {
            let mut g = s2.lock().unwrap_or_else(|e| e.into_inner());
            g.0 = Some(v);
            if let Some(w) = g.1.take() {
                w.wake();
            }
        };
        (Signal(slot), set)
    }
}

impl<T> std::future::Future for Signal<T> {
    type Output = T;
    fn poll(self: std::pin::Pin<&mut Self>, cx: &mut std::task::Context<'_>) -> std::task::Poll<T> {
        let mut g = self.0.lock().unwrap_or_else(|e| e.into_inner());
        match g.0.take() {
            Some(v) => std::task::Poll::Ready(v),
            None => {
                g.1 = Some(cx.waker().clone());
                std::task::Poll::Pending
            }
        }
    }
}
