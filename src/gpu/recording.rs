//! Command recording: dispatches checked against their pipeline, bound, recorded and submitted
//! in batches; the work each one does.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use super::*;

/// Bind groups kept for reuse (cleared when full).
const BIND_GROUP_CACHE: usize = 16384;
pub(super) type BindKey = (Vec<bool>, Vec<(wgpu::Buffer, u64, u64)>);
/// Recorded dispatches are submitted in batches of this many.
const FLUSH_EVERY: usize = 192;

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

pub(super) struct Recorded {
    pipeline: Arc<wgpu::ComputePipeline>,
    bind_group: wgpu::BindGroup,
    imm: Vec<u8>,
    groups: [u32; 3],
    label: u32,
}

#[derive(Default)]
pub(super) struct Recorder {
    pub(super) cmds: Vec<Recorded>,
}

/// Where the device has no immediates (the browser's WebGPU, or `SAMATCHER_PARAMS=uniform`):
/// the uniform buffer the kernels read their `Params` from, one [`IMMEDIATE_BYTES`] slot per
/// dispatch of a flush at a stride of the uniform offset alignment, bound at group 1 with a
/// dynamic offset. Written once per flush (`queue.write_buffer` is ordered after the
/// submissions before it, so the previous flush's dispatches read their own values).
pub(super) struct ParamsRing {
    pub(super) bgl: wgpu::BindGroupLayout,
    buf: wgpu::Buffer,
    bg: wgpu::BindGroup,
    slots: usize,
    stride: u64,
    /// The bytes of one flush, kept to avoid an allocation per flush.
    staging: Vec<u8>,
}

impl ParamsRing {
    pub(super) fn new(device: &wgpu::Device, align: u32) -> ParamsRing {
        let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("params"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: true,
                    min_binding_size: std::num::NonZeroU64::new(IMMEDIATE_BYTES as u64),
                },
                count: None,
            }],
        });
        let stride = (IMMEDIATE_BYTES as u64).next_multiple_of(align.max(4) as u64);
        let (buf, bg) = Self::buffer(device, &bgl, FLUSH_EVERY, stride);
        ParamsRing {
            bgl,
            buf,
            bg,
            slots: FLUSH_EVERY,
            stride,
            staging: Vec::with_capacity(FLUSH_EVERY * stride as usize),
        }
    }

    fn buffer(
        device: &wgpu::Device,
        bgl: &wgpu::BindGroupLayout,
        slots: usize,
        stride: u64,
    ) -> (wgpu::Buffer, wgpu::BindGroup) {
        let buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: slots as u64 * stride,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("params"),
            layout: bgl,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &buf,
                    offset: 0,
                    size: std::num::NonZeroU64::new(IMMEDIATE_BYTES as u64),
                }),
            }],
        });
        (buf, bg)
    }

    /// Writes the parameter blocks of `cmds` (growing the buffer if a flush holds more
    /// dispatches than it has slots).
    fn write(&mut self, device: &wgpu::Device, queue: &wgpu::Queue, cmds: &[Recorded]) {
        if cmds.len() > self.slots {
            self.slots = cmds.len().next_power_of_two();
            (self.buf, self.bg) = Self::buffer(device, &self.bgl, self.slots, self.stride);
        }
        self.staging.clear();
        self.staging.resize(cmds.len() * self.stride as usize, 0);
        for (i, c) in cmds.iter().enumerate() {
            let at = i * self.stride as usize;
            self.staging[at..at + c.imm.len()].copy_from_slice(&c.imm);
        }
        queue.write_buffer(&self.buf, 0, &self.staging);
    }

    /// Binds dispatch `i`'s parameter slot.
    fn bind(&self, pass: &mut wgpu::ComputePass<'_>, i: usize) {
        pass.set_bind_group(1, &self.bg, &[(i as u64 * self.stride) as u32]);
    }
}

impl Gpu {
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
        self.counters.bind_groups.fetch_add(1, Ordering::Relaxed);
        Ok(bg)
    }

    /// Bind groups created so far (a warm forward adds none).
    pub fn bind_group_count(&self) -> usize {
        self.counters.bind_groups.load(Ordering::Relaxed)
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
        if imm.len() > IMMEDIATE_BYTES as usize
            || !imm.len().is_multiple_of(4)
            || imm.len() != key.params
        {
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
        let mut ring = self.ring.lock().map_err(poison)?;
        if let Some(r) = ring.as_mut() {
            r.write(&self.device, &self.queue, &cmds);
        }
        let ring = ring.as_ref();
        let set_params = |pass: &mut wgpu::ComputePass<'_>, i: usize, c: &Recorded| match ring {
            Some(r) => r.bind(pass, i),
            None => pass.set_immediates(0, &c.imm),
        };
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
                set_params(&mut pass, i, c);
                pass.dispatch_workgroups(c.groups[0], c.groups[1], c.groups[2]);
            }
            prof.resolve(&mut enc, cmds.len());
        } else {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: None,
                timestamp_writes: None,
            });
            for (i, c) in cmds.iter().enumerate() {
                pass.set_pipeline(&c.pipeline);
                pass.set_bind_group(0, &c.bind_group, &[]);
                set_params(&mut pass, i, c);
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
