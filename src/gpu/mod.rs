//! The wgpu runtime: device, tensors, buffer pool, pipeline cache, command recording, profiler.
//!
//! Thread-safety: [`Gpu`] is `Send + Sync`; its internal state sits behind mutexes, so calls from
//! several threads are serialised (one command stream per device). For parallel work, open one
//! `Gpu` per thread.

pub mod choice;
pub mod device;
pub mod pcache;
pub mod pool;
pub mod profiler;
pub mod roofline;
pub mod shaders;
pub mod tensor;

mod pipelines;
mod recording;
mod transfers;

use std::collections::HashMap;
use std::sync::atomic::AtomicUsize;
use std::sync::{Arc, Mutex};

pub use device::{AdapterChoice, AdapterSummary, DeviceInfo, ParamsVia, Precision};
pub use pool::PoolStats;
pub use shaders::{CoopRole, Def, Shader};
pub use tensor::{DType, GpuTensor};

pub(crate) use pipelines::PipelineKey;
pub use pipelines::Precompiled;
pub(crate) use recording::Bind;
use recording::{BindKey, ParamsRing, Recorder};

use crate::backend::TensorLike;
use crate::error::{Error, Result};

/// Bytes of immediate data every pipeline layout reserves.
pub(crate) const IMMEDIATE_BYTES: u32 = 128;
/// The device's counters, in one place: what was created so far (the "no pipeline or bind
/// group creation in the hot path" checks read them).
#[derive(Default)]
struct Counters {
    /// Pipelines compiled.
    pipelines: AtomicUsize,
    /// Bind groups created.
    bind_groups: AtomicUsize,
}

/// The value of a forced-variant slot (a poisoned lock still holds a value).
fn forced<T: Copy>(slot: &Mutex<Option<T>>) -> Option<T> {
    *slot.lock().unwrap_or_else(|e| e.into_inner())
}

pub struct Gpu {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    pub info: DeviceInfo,
    lost: Arc<Mutex<Option<String>>>,
    uncaptured: Arc<Mutex<Option<String>>>,
    pipelines: Mutex<HashMap<PipelineKey, Arc<wgpu::ComputePipeline>>>,
    layouts: Mutex<HashMap<Vec<bool>, (Arc<wgpu::BindGroupLayout>, Arc<wgpu::PipelineLayout>)>>,
    pub(crate) pool: Arc<Mutex<pool::Pool>>,
    rec: Mutex<Recorder>,
    pub(crate) profiler: Mutex<profiler::Profiler>,
    /// Pipelines and bind groups created so far.
    counters: Counters,
    /// Per thread inside [`Gpu::precompile`]: the pipeline keys it dispatched (nothing recorded;
    /// other threads' dispatches run as always).
    plan: Mutex<HashMap<std::thread::ThreadId, std::collections::HashSet<PipelineKey>>>,
    /// What the last [`Gpu::precompile`] did.
    precompiled: Mutex<Option<Precompiled>>,
    aux: Mutex<HashMap<String, GpuTensor>>,
    unchecked: bool,
    bind_groups: Mutex<HashMap<BindKey, wgpu::BindGroup>>,
    work: Mutex<roofline::Tally>,
    pcache: Mutex<pcache::DiskCache>,
    /// The forced GEMM variant (from `SAMATCHER_GEMM`, changeable with `set_gemm_choice`).
    gemm: Mutex<Option<device::GemmChoice>>,
    /// The forced attention variant (from `SAMATCHER_ATTN`, changeable with `set_attn_choice`).
    attn: Mutex<Option<device::AttnChoice>>,
    /// Forced choice of the tiled-transpose copy (`None`: tiled on GPUs, rows on CPU adapters).
    tiled_copy: Mutex<Option<bool>>,
    /// The parameter buffer where kernels read `Params` from a uniform (no immediates).
    ring: Mutex<Option<ParamsRing>>,
}
impl Gpu {
    /// Opens the adapter chosen by `choice` (see [`AdapterChoice`]).
    pub fn new(choice: &AdapterChoice) -> Result<Self> {
        Ok(Self::from_opened(device::open(choice)?, choice))
    }

    /// Opens the adapter chosen by `choice`, awaiting the adapter and device requests (the
    /// browser's WebGPU answers them asynchronously; [`Gpu::new`] blocks on this).
    pub async fn new_async(choice: &AdapterChoice) -> Result<Self> {
        Ok(Self::from_opened(device::open_async(choice).await?, choice))
    }

    fn from_opened(o: device::Opened, choice: &AdapterChoice) -> Self {
        let ring = (o.info.params == device::ParamsVia::Uniform)
            .then(|| ParamsRing::new(&o.device, o.info.uniform_offset_alignment));
        let prof = profiler::Profiler::new(&o.device, &o.queue, o.info.timestamps);
        let pc = pcache::DiskCache::open(&o.device, &o.info, pcache::dir_from_env());
        let gemm = o.info.gemm_override;
        let attn = o.info.attn_override;
        Gpu {
            device: o.device,
            queue: o.queue,
            info: o.info,
            lost: o.lost,
            uncaptured: o.uncaptured,
            pipelines: Mutex::new(HashMap::new()),
            layouts: Mutex::new(HashMap::new()),
            pool: Arc::new(Mutex::new(pool::Pool::default())),
            rec: Mutex::new(Recorder::default()),
            profiler: Mutex::new(prof),
            counters: Counters::default(),
            plan: Mutex::new(HashMap::new()),
            precompiled: Mutex::new(None),
            aux: Mutex::new(HashMap::new()),
            unchecked: !choice.checked,
            bind_groups: Mutex::new(HashMap::new()),
            work: Mutex::new(roofline::Tally::default()),
            pcache: Mutex::new(pc),
            gemm: Mutex::new(gemm),
            attn: Mutex::new(attn),
            tiled_copy: Mutex::new(None),
            ring: Mutex::new(ring),
        }
    }

    /// The forced GEMM variant, if any (see `kernels::gemm::variant`).
    pub fn gemm_choice(&self) -> Option<device::GemmChoice> {
        forced(&self.gemm)
    }

    /// The forced attention variant, if any (see `kernels::attention::variant`).
    pub fn attn_choice(&self) -> Option<device::AttnChoice> {
        forced(&self.attn)
    }

    /// Forces an attention variant for the following ops (`None`: automatic choice); returns
    /// the previous setting. Forcing `coop` on an adapter that cannot run it is an error.
    pub fn set_attn_choice(
        &self,
        c: Option<device::AttnChoice>,
    ) -> Result<Option<device::AttnChoice>> {
        let coop = c == Some(device::AttnChoice::Coop);
        self.set_forced(&self.attn, c, coop.then_some("attention"))
    }

    /// Whether permutes that move the innermost axis run as the tiled transpose (`copy_transpose`,
    /// coalesced through workgroup memory: the choice on GPUs) or as 4-element rows
    /// (`copy_rows`: faster on CPU adapters, where a workgroup barrier is expensive).
    pub fn tiled_copy(&self) -> bool {
        forced(&self.tiled_copy).unwrap_or(self.info.adapter.device_type != device::DeviceKind::Cpu)
    }

    /// Forces the copy kernel choice of [`Gpu::tiled_copy`] (`None`: automatic); returns the
    /// previous setting.
    pub fn set_tiled_copy(&self, c: Option<bool>) -> Result<Option<bool>> {
        self.set_forced(&self.tiled_copy, c, None)
    }

    /// Forces a GEMM variant for the following ops (`None`: automatic choice); returns the
    /// previous setting. Forcing `coop` on an adapter that cannot run it is an error.
    pub fn set_gemm_choice(
        &self,
        c: Option<device::GemmChoice>,
    ) -> Result<Option<device::GemmChoice>> {
        let coop = c == Some(device::GemmChoice::Coop);
        self.set_forced(&self.gemm, c, coop.then_some("GEMM"))
    }

    /// The one setter of the forced-variant slots (GEMM, attention, copy kernel): stores `c`,
    /// returns the previous setting. `coop` names the cooperative-matrix kernel `c` forces,
    /// refused on an adapter that cannot run it.
    fn set_forced<T>(
        &self,
        slot: &Mutex<Option<T>>,
        c: Option<T>,
        coop: Option<&str>,
    ) -> Result<Option<T>> {
        if let Some(what) = coop {
            if let Some(why) = self.info.coop_unsupported() {
                return Err(Error::Device(format!(
                    "the cooperative-matrix {what} is not supported on `{}` ({why})",
                    self.info.adapter.name
                )));
            }
        }
        Ok(std::mem::replace(&mut *slot.lock().map_err(poison)?, c))
    }

    /// The default adapter from the environment (`SAMATCHER_BACKEND`, `SAMATCHER_ADAPTER`).
    pub fn from_env() -> Result<Self> {
        Self::new(&AdapterChoice::from_env()?)
    }

    /// The wgpu device (e.g. to destroy it: every later call then fails with
    /// [`Error::DeviceLost`]).
    pub fn device(&self) -> &wgpu::Device {
        &self.device
    }

    pub fn adapter_name(&self) -> String {
        format!("{} ({})", self.info.adapter.name, self.info.adapter.backend)
    }

    /// Checks for a lost device or an uncaptured wgpu error since the last check.
    pub(crate) fn check(&self) -> Result<()> {
        if let Some(l) = self.lost.lock().map_err(poison)?.clone() {
            return Err(Error::DeviceLost(l));
        }
        if let Some(e) = self.uncaptured.lock().map_err(poison)?.take() {
            return Err(Error::Device(e));
        }
        Ok(())
    }

    pub fn pool_stats(&self) -> PoolStats {
        self.pool.lock().map(|p| p.stats()).unwrap_or_default()
    }

    /// Largest byte range one storage binding may cover.
    pub fn max_binding(&self) -> u64 {
        self.info.max_storage_binding
    }

    /// Storage-binding offset alignment in bytes.
    pub(crate) fn align(&self) -> u64 {
        self.info.storage_offset_alignment.max(4) as u64
    }

    /// The model's precision on this device (see [`Precision`]).
    pub fn precision(&self) -> Precision {
        self.info.precision
    }

    /// Turns per-dispatch GPU timing on or off (timestamps when the adapter has them, else the
    /// CPU clock per stage).
    pub fn set_profiling(&self, on: bool) {
        if let Ok(mut p) = self.profiler.lock() {
            p.set_enabled(on);
        }
    }

    /// Per-stage and per-kernel times since the last call, milliseconds.
    pub fn take_profile(&self) -> Result<profiler::Profile> {
        self.wait()?;
        Ok(self.profiler.lock().map_err(poison)?.take())
    }
}

impl Drop for Gpu {
    fn drop(&mut self) {
        if let Err(e) = self.save_pipeline_cache() {
            log::warn!("{e}");
        }
    }
}

/// Runs `f` inside an error scope of `filter`; returns its value and the error it raised. In the
/// browser a scope's verdict arrives only asynchronously: there `f` runs without a scope, and
/// its errors reach the uncaptured-error handler, which the next [`Gpu::check`] reports.
pub(crate) fn scoped<T>(
    device: &wgpu::Device,
    filter: wgpu::ErrorFilter,
    f: impl FnOnce() -> T,
) -> (T, Option<wgpu::Error>) {
    #[cfg(not(target_arch = "wasm32"))]
    {
        let scope = device.push_error_scope(filter);
        let v = f();
        let e = pollster::block_on(scope.pop());
        (v, e)
    }
    #[cfg(target_arch = "wasm32")]
    {
        let _ = (device, filter);
        (f(), None)
    }
}

pub(crate) fn poison<T>(_: std::sync::PoisonError<T>) -> Error {
    Error::Device("internal lock poisoned by an earlier panic".into())
}
