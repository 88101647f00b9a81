//! Compute pipelines: their keys, layouts, the in-process and on-disk caches, and
//! [`Gpu::precompile`].

use std::sync::atomic::Ordering;
use std::sync::Arc;

use super::*;

/// Identifies one compute pipeline: shader family, entry point, text `defines` (substituted on
/// lines tagged `// @define NAME`) and the binding layout.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub(crate) struct PipelineKey {
    pub shader: Shader,
    pub entry: &'static str,
    /// Size of the parameter block the kernel reads (checked on every dispatch).
    pub params: usize,
    pub defines: Vec<(&'static str, shaders::Def)>,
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

impl Gpu {
    /// How many pipelines were compiled so far (for the "no pipeline creation in the hot path"
    /// checks).
    pub fn pipeline_count(&self) -> usize {
        self.counters.pipelines.load(Ordering::Relaxed)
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

    pub(super) fn layout(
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
        let ring = self.ring.lock().map_err(poison)?;
        let pl = Arc::new(match ring.as_ref() {
            None => self
                .device
                .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                    label: None,
                    bind_group_layouts: &[Some(&bgl)],
                    immediate_size: IMMEDIATE_BYTES,
                }),
            Some(r) => self
                .device
                .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                    label: None,
                    bind_group_layouts: &[Some(&bgl), Some(&r.bgl)],
                    immediate_size: 0,
                }),
        });
        drop(ring);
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
        let t0 = web_time::Instant::now();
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
        let src = shaders::source_via(key.shader, &key.defines, self.info.params)?;
        // The browser's WGSL compiler wants the extension enabled (naga rejects the line).
        #[cfg(target_arch = "wasm32")]
        let src = if src
            .lines()
            .any(|l| l.split("//").next().is_some_and(|c| c.contains("subgroup")))
        {
            format!("enable subgroups;\n{src}")
        } else {
            src
        };
        let (_, pl) = self.layout(&key.read_only)?;
        let disk = self.pcache.lock().map_err(poison)?.cache.clone();
        let (pipe, err) = scoped(&self.device, wgpu::ErrorFilter::Validation, || {
            let desc = wgpu::ShaderModuleDescriptor {
                label: Some(key.shader.name()),
                source: wgpu::ShaderSource::Wgsl(src.into()),
            };
            let module = if self.unchecked {
                // SAFETY: every launcher validates shapes and every kernel guards its indices
                // against the sizes it is given (the randomized tests run with checks on, and
                // poisoned outputs); `SAMATCHER_CHECKED=1` keeps wgpu's bounds checks.
                unsafe {
                    self.device
                        .create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked())
                }
            } else {
                self.device.create_shader_module(desc)
            };
            self.device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(key.entry),
                    layout: Some(&pl),
                    module: &module,
                    entry_point: Some(key.entry),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &[],
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: disk.as_ref(),
                })
        });
        if let Some(e) = err {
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
        self.counters.pipelines.fetch_add(1, Ordering::Relaxed);
        Ok(p)
    }
}
