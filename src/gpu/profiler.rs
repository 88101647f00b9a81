//! GPU timing: timestamp queries around every dispatch while profiling (when the adapter has
//! `TIMESTAMP_QUERY`), attributed to the current stage label and the kernel; otherwise CPU-clock
//! stage times (the GPU is drained at every stage mark).

use std::collections::HashMap;
use web_time::Instant;

use super::roofline::Tally;
use crate::error::{Error, Result};

/// One row of a profile: a stage or a kernel entry point, its time and its work.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Row {
    pub name: String,
    /// Milliseconds.
    pub ms: f64,
    pub dispatches: usize,
    /// FLOPs and bytes of its dispatches (see [`super::roofline`]).
    pub flops: f64,
    pub bytes: f64,
    /// Achieved rates over `ms` (0 when `ms` is 0).
    pub gflops: f64,
    pub gbps: f64,
}

impl Row {
    fn new(name: String, ms: f64, t: Tally) -> Row {
        let mut r = Row {
            name,
            ms,
            dispatches: t.dispatches,
            flops: t.flops,
            bytes: t.bytes,
            gflops: 0.0,
            gbps: 0.0,
        };
        r.rates();
        r
    }
    fn rates(&mut self) {
        if self.ms > 0.0 {
            self.gflops = self.flops / (self.ms * 1e-3) / 1e9;
            self.gbps = self.bytes / (self.ms * 1e-3) / 1e9;
        }
    }
    fn merge(&mut self, ms: f64, t: Tally) {
        self.ms += ms;
        self.dispatches += t.dispatches;
        self.flops += t.flops;
        self.bytes += t.bytes;
        self.rates();
    }
}

/// Times in milliseconds, with the work done in each stage and kernel.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Profile {
    /// `"gpu-timestamps"` or `"cpu-clock"`.
    pub source: String,
    /// Per stage label, in first-seen order.
    pub stages: Vec<Row>,
    /// Per kernel entry point, slowest first (empty with the CPU clock).
    pub kernels: Vec<Row>,
}

impl Profile {
    /// The sum over stages.
    pub fn total(&self) -> Row {
        let mut t = Row::new("total".into(), 0.0, Tally::default());
        for s in &self.stages {
            t.merge(
                s.ms,
                Tally {
                    flops: s.flops,
                    bytes: s.bytes,
                    dispatches: s.dispatches,
                },
            );
        }
        t
    }
}

pub struct Profiler {
    enabled: bool,
    has_timestamps: bool,
    period_ns: f64,
    stage: String,
    labels: Vec<(String, String)>,
    index: HashMap<(String, String), u32>,
    qs: Option<(wgpu::QuerySet, wgpu::Buffer, wgpu::Buffer, usize)>,
    ns: HashMap<u32, (f64, usize)>,
    /// Work recorded per label while profiling.
    work: HashMap<u32, Tally>,
    cpu_last: Option<(String, Instant)>,
    cpu_stages: Vec<(String, f64)>,
}

impl Profiler {
    pub fn new(_device: &wgpu::Device, queue: &wgpu::Queue, has_timestamps: bool) -> Self {
        Profiler {
            enabled: false,
            has_timestamps,
            period_ns: queue.get_timestamp_period() as f64,
            stage: "other".into(),
            labels: Vec::new(),
            index: HashMap::new(),
            qs: None,
            ns: HashMap::new(),
            work: HashMap::new(),
            cpu_last: None,
            cpu_stages: Vec::new(),
        }
    }

    pub fn set_enabled(&mut self, on: bool) {
        self.enabled = on;
        self.cpu_last = None;
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    pub fn gpu_timing_active(&self) -> bool {
        self.enabled && self.has_timestamps
    }

    pub fn uses_cpu_clock(&self) -> bool {
        self.enabled && !self.has_timestamps
    }

    pub fn set_stage(&mut self, s: &str) {
        self.stage = s.to_string();
    }

    /// CPU-clock stage boundary (the caller drained the GPU first).
    pub fn cpu_mark(&mut self, next: &str) {
        let now = Instant::now();
        if let Some((s, t)) = self.cpu_last.take() {
            let ms = now.duration_since(t).as_secs_f64() * 1e3;
            match self.cpu_stages.iter_mut().find(|(n, _)| *n == s) {
                Some(e) => e.1 += ms,
                None => self.cpu_stages.push((s, ms)),
            }
        }
        self.cpu_last = Some((next.to_string(), now));
    }

    pub fn label_for(&mut self, kernel: &str) -> u32 {
        let k = (self.stage.clone(), kernel.to_string());
        if let Some(&i) = self.index.get(&k) {
            return i;
        }
        let i = self.labels.len() as u32;
        self.labels.push(k.clone());
        self.index.insert(k, i);
        i
    }

    /// Records the work of one dispatch under `label` (while profiling).
    pub fn add_work(&mut self, label: u32, flops: f64, bytes: f64) {
        if self.enabled {
            self.work.entry(label).or_default().add(flops, bytes);
        }
    }

    pub fn query_set(&mut self, device: &wgpu::Device, n: usize) -> Result<&wgpu::QuerySet> {
        let need = 2 * n;
        if self.qs.as_ref().map(|q| q.3 < need).unwrap_or(true) {
            let cap = need.max(512);
            let qs = device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: cap as u32,
            });
            let resolve = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("ts-resolve"),
                size: (cap * 8) as u64,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            });
            let read = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("ts-read"),
                size: (cap * 8) as u64,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.qs = Some((qs, resolve, read, cap));
        }
        Ok(&self.qs.as_ref().expect("just created").0)
    }

    pub fn resolve(&self, enc: &mut wgpu::CommandEncoder, n: usize) {
        if let Some((qs, resolve, read, _)) = &self.qs {
            enc.resolve_query_set(qs, 0..(2 * n) as u32, resolve, 0);
            enc.copy_buffer_to_buffer(resolve, 0, read, 0, (2 * n * 8) as u64);
        }
    }

    pub fn collect(&mut self, device: &wgpu::Device, labels: &[u32]) -> Result<()> {
        let Some((_, _, read, _)) = &self.qs else {
            return Ok(());
        };
        let n = labels.len();
        let slice = read.slice(0..(2 * n * 8) as u64);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Device(format!("poll: {e}")))?;
        match rx.recv() {
            Ok(Ok(())) => {}
            _ => return Err(Error::Device("timestamp readback failed".into())),
        }
        {
            let view = slice
                .get_mapped_range()
                .map_err(|e| Error::Device(e.to_string()))?;
            let ts: &[u64] = bytemuck::cast_slice(&view);
            for (i, &l) in labels.iter().enumerate() {
                let d = ts[2 * i + 1].saturating_sub(ts[2 * i]) as f64 * self.period_ns;
                let e = self.ns.entry(l).or_insert((0.0, 0));
                e.0 += d;
                e.1 += 1;
            }
        }
        read.unmap();
        Ok(())
    }

    pub fn take(&mut self) -> Profile {
        let work = std::mem::take(&mut self.work);
        let mut stage_work: Vec<(String, Tally)> = Vec::new();
        let mut ids: Vec<u32> = work.keys().copied().collect();
        ids.sort();
        for l in &ids {
            let stage = &self.labels[*l as usize].0;
            let w = work[l];
            match stage_work.iter_mut().find(|(n, _)| n == stage) {
                Some(e) => {
                    e.1.flops += w.flops;
                    e.1.bytes += w.bytes;
                    e.1.dispatches += w.dispatches;
                }
                None => stage_work.push((stage.clone(), w)),
            }
        }
        if self.has_timestamps {
            let mut stages: Vec<Row> = Vec::new();
            let mut kernels: Vec<Row> = Vec::new();
            let mut ids: Vec<_> = self.ns.iter().map(|(k, v)| (*k, *v)).collect();
            ids.sort_by_key(|x| x.0);
            for (l, (ns, cnt)) in ids {
                let (stage, kernel) = &self.labels[l as usize];
                let ms = ns / 1e6;
                let w = work.get(&l).copied().unwrap_or(Tally {
                    dispatches: cnt,
                    ..Default::default()
                });
                let w = Tally {
                    dispatches: cnt,
                    ..w
                };
                match stages.iter_mut().find(|r| &r.name == stage) {
                    Some(e) => e.merge(ms, w),
                    None => stages.push(Row::new(stage.clone(), ms, w)),
                }
                match kernels.iter_mut().find(|r| &r.name == kernel) {
                    Some(e) => e.merge(ms, w),
                    None => kernels.push(Row::new(kernel.clone(), ms, w)),
                }
            }
            kernels.sort_by(|a, b| b.ms.partial_cmp(&a.ms).unwrap_or(std::cmp::Ordering::Equal));
            self.ns.clear();
            Profile {
                source: "gpu-timestamps".into(),
                stages,
                kernels,
            }
        } else {
            self.cpu_mark("other");
            self.cpu_last = None;
            let stages = std::mem::take(&mut self.cpu_stages)
                .into_iter()
                .map(|(n, ms)| {
                    let w = stage_work
                        .iter()
                        .find(|(s, _)| *s == n)
                        .map(|x| x.1)
                        .unwrap_or_default();
                    Row::new(n, ms, w)
                })
                .collect();
            Profile {
                source: "cpu-clock".into(),
                stages,
                kernels: vec![],
            }
        }
    }
}
