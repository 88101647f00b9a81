//! The wgpu runtime: device, tensors, buffer pool, pipeline cache, command recording, profiler.
//!
//! Thread-safety: [`Gpu`] is `Send + Sync`; its internal state sits behind mutexes, so calls from
//! several threads are serialised (one command stream per device). For parallel work, open one
//! `Gpu` per thread.

pub mod device;
pub mod pcache;
pub mod pool;
pub mod profiler;
pub mod roofline;
pub mod shaders;
pub mod tensor;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

pub use device::{AdapterChoice, AdapterSummary, DeviceInfo, Precision};
pub use pool::PoolStats;
pub use shaders::{Def, Shader};
pub use tensor::{DType, GpuTensor};

use crate::backend::TensorLike;
use crate::error::{Error, Result};

/// Bytes of immediate data every pipeline layout reserves.
pub(crate) const IMMEDIATE_BYTES: u32 = 128;
/// Bind groups kept for reuse (cleared when full).
const BIND_GROUP_CACHE: usize = 16384;
type BindKey = (Vec<bool>, Vec<(wgpu::Buffer, u64, u64)>);
/// Recorded dispatches are submitted in batches of this many.
const FLUSH_EVERY: usize = 192;

/// Identifies one compute pipeline: shader family, entry point, text `defines` (substituted on
/// lines tagged `// @define NAME`), `override` constants and the binding layout.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub(crate) struct PipelineKey {
    pub shader: Shader,
    pub entry: &'static str,
    /// Size of the parameter block the kernel reads (checked on every dispatch).
    pub params: usize,
    pub defines: Vec<(&'static str, shaders::Def)>,
    pub overrides: Vec<(&'static str, u32)>,
    pub read_only: Vec<bool>,
    /// The element type each binding must hold (empty: all f32), resolved from the kernel's
    /// declaration and this specialisation's `WT` define; checked on every dispatch.
    pub dtypes: Vec<DType>,
    /// Per binding: it holds a pre-packed conv weight ([`tensor::Layout::ConvKMajor`]; every
    /// other binding a dense tensor); checked on every dispatch.
    pub packed: Vec<bool>,
    /// The family's FLOP/byte count of a dispatch (ignored by `Eq`/`Hash`).
    pub cost: roofline::CostModel,
}

/// What [`Gpu::precompile`] did: pipelines created, on how many threads, in how long (the
/// planning pass included).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Precompiled {
    pub pipelines: usize,
    pub threads: usize,
    pub seconds: f64,
}

/// One buffer range bound to a kernel.
pub(crate) struct Bind<'a> {
    pub buf: &'a wgpu::Buffer,
    pub offset: u64,
    pub size: u64,
    pub read_only: bool,
    /// The element type of the bound tensor.
    pub dtype: DType,
    /// How its elements lie.
    pub layout: tensor::Layout,
}

struct Recorded {
    pipeline: Arc<wgpu::ComputePipeline>,
    bind_group: wgpu::BindGroup,
    imm: Vec<u8>,
    groups: [u32; 3],
    label: u32,
}

#[derive(Default)]
struct Recorder {
    cmds: Vec<Recorded>,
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
    pipeline_creations: Mutex<usize>,
    /// Per thread inside [`Gpu::precompile`]: the pipeline keys it dispatched (nothing recorded;
    /// other threads' dispatches run as always).
    plan: Mutex<HashMap<std::thread::ThreadId, std::collections::HashSet<PipelineKey>>>,
    /// What the last [`Gpu::precompile`] did.
    precompiled: Mutex<Option<Precompiled>>,
    aux: Mutex<HashMap<String, GpuTensor>>,
    unchecked: bool,
    bind_groups: Mutex<HashMap<BindKey, wgpu::BindGroup>>,
    bind_group_creations: Mutex<usize>,
    work: Mutex<roofline::Tally>,
    pcache: Mutex<pcache::DiskCache>,
    /// The forced GEMM variant (from `SAMATCHER_GEMM`, changeable with `set_gemm_choice`).
    gemm: Mutex<Option<device::GemmChoice>>,
    /// The forced attention variant (from `SAMATCHER_ATTN`, changeable with `set_attn_choice`).
    attn: Mutex<Option<device::AttnChoice>>,
    /// Forced choice of the tiled-transpose copy (`None`: tiled on GPUs, rows on CPU adapters).
    tiled_copy: Mutex<Option<bool>>,
}

impl Gpu {
    /// Opens the adapter chosen by `choice` (see [`AdapterChoice`]).
    pub fn new(choice: &AdapterChoice) -> Result<Self> {
        let o = device::open(choice)?;
        let prof = profiler::Profiler::new(&o.device, &o.queue, o.info.timestamps);
        let pc = pcache::DiskCache::open(&o.device, &o.info, pcache::dir_from_env());
        let gemm = o.info.gemm_override;
        let attn = o.info.attn_override;
        Ok(Gpu {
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
            pipeline_creations: Mutex::new(0),
            plan: Mutex::new(HashMap::new()),
            precompiled: Mutex::new(None),
            aux: Mutex::new(HashMap::new()),
            unchecked: !choice.checked,
            bind_groups: Mutex::new(HashMap::new()),
            bind_group_creations: Mutex::new(0),
            work: Mutex::new(roofline::Tally::default()),
            pcache: Mutex::new(pc),
            gemm: Mutex::new(gemm),
            attn: Mutex::new(attn),
            tiled_copy: Mutex::new(None),
        })
    }

    /// The forced GEMM variant, if any (see `kernels::gemm::variant`).
    pub fn gemm_choice(&self) -> Option<device::GemmChoice> {
        *self.gemm.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The forced attention variant, if any (see `kernels::attention::variant`).
    pub fn attn_choice(&self) -> Option<device::AttnChoice> {
        *self.attn.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Forces an attention variant for the following ops (`None`: automatic choice); returns
    /// the previous setting. Forcing `coop` on an adapter that cannot run it is an error.
    pub fn set_attn_choice(
        &self,
        c: Option<device::AttnChoice>,
    ) -> Result<Option<device::AttnChoice>> {
        if c == Some(device::AttnChoice::Coop) {
            if let Some(why) = self.info.coop_unsupported() {
                return Err(Error::Device(format!(
                    "the cooperative-matrix attention is not supported on `{}` ({why})",
                    self.info.adapter.name
                )));
            }
        }
        Ok(std::mem::replace(
            &mut *self.attn.lock().map_err(poison)?,
            c,
        ))
    }

    /// Whether permutes that move the innermost axis run as the tiled transpose (`copy_transpose`,
    /// coalesced through workgroup memory: the choice on GPUs) or as 4-element rows
    /// (`copy_rows`: faster on CPU adapters, where a workgroup barrier is expensive).
    pub fn tiled_copy(&self) -> bool {
        let forced = *self.tiled_copy.lock().unwrap_or_else(|e| e.into_inner());
        forced.unwrap_or(self.info.adapter.device_type != device::DeviceKind::Cpu)
    }

    /// Forces the copy kernel choice of [`Gpu::tiled_copy`] (`None`: automatic); returns the
    /// previous setting.
    pub fn set_tiled_copy(&self, c: Option<bool>) -> Result<Option<bool>> {
        Ok(std::mem::replace(
            &mut *self.tiled_copy.lock().map_err(poison)?,
            c,
        ))
    }

    /// Forces a GEMM variant for the following ops (`None`: automatic choice); returns the
    /// previous setting. Forcing `coop` on an adapter that cannot run it is an error.
    pub fn set_gemm_choice(
        &self,
        c: Option<device::GemmChoice>,
    ) -> Result<Option<device::GemmChoice>> {
        if c == Some(device::GemmChoice::Coop) {
            if let Some(why) = self.info.coop_unsupported() {
                return Err(Error::Device(format!(
                    "the cooperative-matrix GEMM is not supported on `{}` ({why})",
                    self.info.adapter.name
                )));
            }
        }
        Ok(std::mem::replace(
            &mut *self.gemm.lock().map_err(poison)?,
            c,
        ))
    }

    /// The default adapter from the environment (`SAMATCHER_BACKEND`, `SAMATCHER_ADAPTER`).
    pub fn from_env() -> Result<Self> {
        Self::new(&AdapterChoice::from_env())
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

    /// How many pipelines were compiled so far (for the "no pipeline creation in the hot path"
    /// checks).
    pub fn pipeline_count(&self) -> usize {
        *self
            .pipeline_creations
            .lock()
            .unwrap_or_else(|e| e.into_inner())
    }

    pub fn pool_stats(&self) -> PoolStats {
        self.pool.lock().map(|p| p.stats()).unwrap_or_default()
    }

    /// The on-disk pipeline cache: its state when the device opened and its file.
    pub fn pipeline_cache(&self) -> (pcache::CacheState, Option<std::path::PathBuf>) {
        match self.pcache.lock() {
            Ok(c) => (c.state.clone(), c.file().map(|p| p.to_path_buf())),
            Err(_) => (pcache::CacheState::Disabled("lock poisoned".into()), None),
        }
    }

    /// Writes the pipeline cache file if pipelines were compiled since the last write; returns
    /// the payload bytes written (`None`: nothing to write, or the cache is off). Also done when
    /// the `Gpu` is dropped.
    pub fn save_pipeline_cache(&self) -> Result<Option<u64>> {
        let n = self.pipeline_count();
        let mut c = self.pcache.lock().map_err(poison)?;
        if n <= c.saved_at {
            return Ok(None);
        }
        let file = c
            .file()
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        c.save(n)
            .map_err(|e| Error::Device(format!("writing the pipeline cache {file}: {e}")))
    }

    /// Largest byte range one storage binding may cover.
    pub fn max_binding(&self) -> u64 {
        self.info.max_storage_binding
    }

    /// Storage-binding offset alignment in bytes.
    pub(crate) fn align(&self) -> u64 {
        self.info.storage_offset_alignment.max(4) as u64
    }

    fn layout(
        &self,
        read_only: &[bool],
    ) -> Result<(Arc<wgpu::BindGroupLayout>, Arc<wgpu::PipelineLayout>)> {
        let mut layouts = self.layouts.lock().map_err(poison)?;
        if let Some(l) = layouts.get(read_only) {
            return Ok(l.clone());
        }
        let entries: Vec<wgpu::BindGroupLayoutEntry> = read_only
            .iter()
            .enumerate()
            .map(|(i, &ro)| wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage { read_only: ro },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let bgl = Arc::new(self.device.create_bind_group_layout(
            &wgpu::BindGroupLayoutDescriptor {
                label: None,
                entries: &entries,
            },
        ));
        let pl = Arc::new(
            self.device
                .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                    label: None,
                    bind_group_layouts: &[Some(&bgl)],
                    immediate_size: IMMEDIATE_BYTES,
                }),
        );
        layouts.insert(read_only.to_vec(), (bgl.clone(), pl.clone()));
        Ok((bgl, pl))
    }

    /// Creates, in parallel on every core, the pipelines that `run` dispatches, without running
    /// anything: `run` goes through its launchers with this thread's dispatches only collected
    /// (buffers it allocates return to the pool, uploads are written, nothing is recorded or
    /// submitted; other threads using the device meanwhile dispatch as always).
    /// The model calls it at load with one forward, so the first forward creates no pipeline;
    /// creation (WGSL → SPIR-V → the driver's compiler) dominated a second process's first
    /// forward on lavapipe. Pipelines that exist already are skipped; a key `run` misses is
    /// still created on first use.
    pub fn precompile(&self, run: &mut dyn FnMut() -> Result<()>) -> Result<Precompiled> {
        let t0 = std::time::Instant::now();
        let me = std::thread::current().id();
        self.plan.lock().map_err(poison)?.entry(me).or_default();
        let r = run();
        let keys = self
            .plan
            .lock()
            .map_err(poison)?
            .remove(&me)
            .unwrap_or_default();
        r?;
        let have = self.pipelines.lock().map_err(poison)?;
        let mut todo: Vec<(usize, PipelineKey)> = keys
            .into_iter()
            .filter(|k| !have.contains_key(k))
            .map(|k| {
                let len = shaders::source(k.shader, &k.defines).map_or(0, |s| s.len());
                (len, k)
            })
            .collect();
        drop(have);
        // The largest shaders first, so the threads finish together.
        todo.sort_by(|a, b| b.0.cmp(&a.0).then_with(|| a.1.entry.cmp(b.1.entry)));
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(todo.len())
            .max(1);
        let next = std::sync::atomic::AtomicUsize::new(0);
        let work = || -> Result<()> {
            loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some((_, k)) = todo.get(i) else {
                    return Ok(());
                };
                self.pipeline(k)?;
            }
        };
        std::thread::scope(|s| -> Result<()> {
            let hs: Vec<_> = (1..threads).map(|_| s.spawn(work)).collect();
            let mut res = work();
            for h in hs {
                let r = h
                    .join()
                    .unwrap_or_else(|_| Err(Error::Device("a pipeline thread panicked".into())));
                if res.is_ok() {
                    res = r;
                }
            }
            res
        })?;
        let done = Precompiled {
            pipelines: todo.len(),
            threads,
            seconds: t0.elapsed().as_secs_f64(),
        };
        *self.precompiled.lock().map_err(poison)? = Some(done);
        Ok(done)
    }

    /// What the last [`Gpu::precompile`] created (none yet: `None`).
    pub fn precompiled(&self) -> Option<Precompiled> {
        self.precompiled.lock().ok().and_then(|p| *p)
    }

    /// Returns the cached pipeline for `key`, compiling it on first use.
    pub(crate) fn pipeline(&self, key: &PipelineKey) -> Result<Arc<wgpu::ComputePipeline>> {
        if let Some(p) = self.pipelines.lock().map_err(poison)?.get(key) {
            return Ok(p.clone());
        }
        let src = shaders::source(key.shader, &key.defines)?;
        let (_, pl) = self.layout(&key.read_only)?;
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let desc = wgpu::ShaderModuleDescriptor {
            label: Some(key.shader.name()),
            source: wgpu::ShaderSource::Wgsl(src.into()),
        };
        let module = if self.unchecked {
            // SAFETY: every launcher validates shapes and every kernel guards its indices against
            // the sizes it is given (the randomized tests run with checks on, and poisoned
            // outputs, and once more with the checks on); `SAMATCHER_CHECKED=1` keeps wgpu's bounds checks.
            unsafe {
                self.device
                    .create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked())
            }
        } else {
            self.device.create_shader_module(desc)
        };
        let consts: Vec<(&str, f64)> = key.overrides.iter().map(|(n, v)| (*n, *v as f64)).collect();
        let disk = self.pcache.lock().map_err(poison)?.cache.clone();
        let pipe = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(key.entry),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(key.entry),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: &consts,
                    zero_initialize_workgroup_memory: false,
                },
                cache: disk.as_ref(),
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Shader {
                shader: format!("{}::{}", key.shader.name(), key.entry),
                msg: e.to_string(),
            });
        }
        let p = Arc::new(pipe);
        self.pipelines
            .lock()
            .map_err(poison)?
            .insert(key.clone(), p.clone());
        *self.pipeline_creations.lock().map_err(poison)? += 1;
        Ok(p)
    }

    /// The bind group for these buffer ranges, from the cache (a warm forward binds the same
    /// pooled buffers again, so it creates none).
    fn bind_group(&self, read_only: &[bool], binds: &[Bind<'_>]) -> Result<wgpu::BindGroup> {
        let k: BindKey = (
            read_only.to_vec(),
            binds
                .iter()
                .map(|b| (b.buf.clone(), b.offset, b.size.max(4)))
                .collect(),
        );
        if let Some(bg) = self.bind_groups.lock().map_err(poison)?.get(&k) {
            return Ok(bg.clone());
        }
        let (bgl, _) = self.layout(read_only)?;
        let entries: Vec<wgpu::BindGroupEntry> = binds
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: b.buf,
                    offset: b.offset,
                    size: std::num::NonZeroU64::new(b.size.max(4)),
                }),
            })
            .collect();
        let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &bgl,
            entries: &entries,
        });
        let mut cache = self.bind_groups.lock().map_err(poison)?;
        if cache.len() >= BIND_GROUP_CACHE {
            cache.clear();
        }
        cache.insert(k, bg.clone());
        *self.bind_group_creations.lock().map_err(poison)? += 1;
        Ok(bg)
    }

    /// Bind groups created so far (a warm forward adds none).
    pub fn bind_group_count(&self) -> usize {
        *self
            .bind_group_creations
            .lock()
            .unwrap_or_else(|e| e.into_inner())
    }

    /// Records one dispatch. `imm` is the kernel's parameter block (≤ 128 bytes).
    pub(crate) fn dispatch(
        &self,
        key: &PipelineKey,
        binds: &[Bind<'_>],
        imm: &[u8],
        groups: [u32; 3],
    ) -> Result<()> {
        if key.read_only.len() != binds.len()
            || key
                .read_only
                .iter()
                .zip(binds)
                .any(|(r, b)| *r != b.read_only)
        {
            return Err(Error::Device(format!(
                "kernel {}: bindings do not match the pipeline layout",
                key.entry
            )));
        }
        for (i, b) in binds.iter().enumerate() {
            let want = key.dtypes.get(i).copied().unwrap_or(DType::F32);
            if b.dtype != want {
                return Err(Error::Device(format!(
                    "kernel {}: binding {i} holds {} data where this kernel reads {want} (an operand of the wrong dtype for this op)",
                    key.entry, b.dtype
                )));
            }
            let packed = key.packed.get(i).copied().unwrap_or(false);
            if packed != (b.layout == tensor::Layout::ConvKMajor) {
                return Err(Error::Device(format!(
                    "kernel {}: binding {i} holds a {:?} tensor where this kernel reads {} (a pre-packed conv weight passed to another op, or the reverse)",
                    key.entry,
                    b.layout,
                    if packed { "a packed conv weight" } else { "a dense one" }
                )));
            }
        }
        if imm.len() > IMMEDIATE_BYTES as usize || imm.len() % 4 != 0 || imm.len() != key.params {
            return Err(Error::Device(format!(
                "kernel {}: parameter block of {} bytes (its `Params` has {})",
                key.entry,
                imm.len(),
                key.params
            )));
        }
        let maxg = self.info.max_workgroups_per_dim;
        if groups.iter().any(|&g| g > maxg) {
            return Err(Error::Device(format!(
                "kernel {}: dispatch {:?} exceeds {} workgroups per dimension",
                key.entry, groups, maxg
            )));
        }
        if groups.contains(&0) {
            return Ok(());
        }
        for b in binds {
            if b.size > self.max_binding() {
                return Err(Error::Device(format!(
                    "kernel {}: binding of {} bytes exceeds the adapter's max storage binding of {} bytes (op not split)",
                    key.entry,
                    b.size,
                    self.max_binding()
                )));
            }
            if b.offset % self.align() != 0 {
                return Err(Error::Device(format!(
                    "kernel {}: binding offset {} not aligned to {}",
                    key.entry,
                    b.offset,
                    self.align()
                )));
            }
        }
        {
            let mut plans = self.plan.lock().map_err(poison)?;
            if let Some(plan) = plans.get_mut(&std::thread::current().id()) {
                plan.insert(key.clone());
                return Ok(());
            }
        }
        let pipeline = self.pipeline(key)?;
        let bind_group = self.bind_group(&key.read_only, binds)?;
        let mut imm_v = imm.to_vec();
        imm_v.resize(IMMEDIATE_BYTES as usize, 0);
        let (flops, bytes) = work_of(key, binds, imm, groups);
        self.work.lock().map_err(poison)?.add(flops, bytes);
        let label = {
            let mut prof = self.profiler.lock().map_err(poison)?;
            let l = prof.label_for(key.entry);
            prof.add_work(l, flops, bytes);
            l
        };
        let n = {
            let mut rec = self.rec.lock().map_err(poison)?;
            rec.cmds.push(Recorded {
                pipeline,
                bind_group,
                imm: imm_v,
                groups,
                label,
            });
            rec.cmds.len()
        };
        if n >= FLUSH_EVERY {
            self.flush()?;
        }
        Ok(())
    }

    /// The work (FLOPs, bytes, dispatches) recorded since the last call.
    pub fn take_work(&self) -> roofline::Tally {
        self.work
            .lock()
            .map(|mut w| std::mem::take(&mut *w))
            .unwrap_or_default()
    }

    /// Submits every recorded dispatch (one command encoder, one compute pass — or one pass per
    /// dispatch with timestamps while profiling).
    pub fn flush(&self) -> Result<()> {
        let cmds = std::mem::take(&mut self.rec.lock().map_err(poison)?.cmds);
        if cmds.is_empty() {
            return self.check();
        }
        let mut prof = self.profiler.lock().map_err(poison)?;
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        let timed = prof.gpu_timing_active();
        if timed {
            let qs = prof.query_set(&self.device, cmds.len())?;
            for (i, c) in cmds.iter().enumerate() {
                let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: None,
                    timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                        query_set: qs,
                        beginning_of_pass_write_index: Some(2 * i as u32),
                        end_of_pass_write_index: Some(2 * i as u32 + 1),
                    }),
                });
                pass.set_pipeline(&c.pipeline);
                pass.set_bind_group(0, &c.bind_group, &[]);
                pass.set_immediates(0, &c.imm);
                pass.dispatch_workgroups(c.groups[0], c.groups[1], c.groups[2]);
            }
            prof.resolve(&mut enc, cmds.len());
        } else {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: None,
                timestamp_writes: None,
            });
            for c in &cmds {
                pass.set_pipeline(&c.pipeline);
                pass.set_bind_group(0, &c.bind_group, &[]);
                pass.set_immediates(0, &c.imm);
                pass.dispatch_workgroups(c.groups[0], c.groups[1], c.groups[2]);
            }
        }
        self.queue.submit(Some(enc.finish()));
        if timed {
            let labels: Vec<u32> = cmds.iter().map(|c| c.label).collect();
            prof.collect(&self.device, &labels)?;
        }
        drop(cmds);
        self.check()
    }

    /// Blocks until the GPU is idle (no timeout: a hung device surfaces through device-lost).
    pub fn wait(&self) -> Result<()> {
        self.flush()?;
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Device(format!("poll: {e}")))?;
        self.check()
    }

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

    /// The model's precision on this device (see [`Precision`]).
    pub fn precision(&self) -> Precision {
        self.info.precision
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

    /// Reads a tensor back to the host (an f16 tensor converted to f32).
    pub fn download_f32(&self, t: &GpuTensor) -> Result<Vec<f32>> {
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
        let (tx, rx) = std::sync::mpsc::channel();
        staging.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Device(format!("poll: {e}")))?;
        self.check()?;
        match rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(Error::Device(format!("map readback buffer: {e}"))),
            Err(_) => return Err(Error::DeviceLost("readback callback never ran".into())),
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

/// FLOPs and bytes of one dispatch: the family's cost function, and for bytes (unless the
/// family counts them) the distinct buffer ranges bound.
fn work_of(key: &PipelineKey, binds: &[Bind<'_>], imm: &[u8], groups: [u32; 3]) -> (f64, f64) {
    let w = key
        .cost
        .0
        .map(|f| f(key.entry, imm, groups))
        .unwrap_or_default();
    // Distinct ranges, compared in place (no allocation per dispatch).
    let bytes = w.bytes.unwrap_or_else(|| {
        binds
            .iter()
            .enumerate()
            .filter(|(i, b)| {
                !binds[..*i]
                    .iter()
                    .any(|o| o.buf == b.buf && o.offset == b.offset && o.size == b.size)
            })
            .map(|(_, b)| b.size as f64)
            .sum()
    });
    (w.flops, bytes)
}

pub(crate) fn poison<T>(_: std::sync::PoisonError<T>) -> Error {
    Error::Device("internal lock poisoned by an earlier panic".into())
}
