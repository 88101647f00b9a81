//! GPU timing: timestamp queries around every dispatch while profiling (when the adapter has
//! `TIMESTAMP_QUERY`), attributed to the current stage label and the kernel; otherwise CPU-clock
//! stage times (the GPU is drained at every stage mark).

use std::collections::HashMap;
use std::time::Instant;

use crate::error::{Error, Result};

/// Times in milliseconds.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Profile {
    /// `"gpu-timestamps"` or `"cpu-clock"`.
    pub source: String,
    /// Per stage label, in first-seen order.
    pub stages: Vec<(String, f64)>,
    /// Per kernel entry point: (name, total ms, dispatches).
    pub kernels: Vec<(String, f64, usize)>,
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
        if self.has_timestamps {
            let mut stages: Vec<(String, f64)> = Vec::new();
            let mut kernels: Vec<(String, f64, usize)> = Vec::new();
            let mut ids: Vec<_> = self.ns.iter().map(|(k, v)| (*k, *v)).collect();
            ids.sort_by_key(|x| x.0);
            for (l, (ns, cnt)) in ids {
                let (stage, kernel) = &self.labels[l as usize];
                let ms = ns / 1e6;
                match stages.iter_mut().find(|(n, _)| n == stage) {
                    Some(e) => e.1 += ms,
                    None => stages.push((stage.clone(), ms)),
                }
                match kernels.iter_mut().find(|(n, _, _)| n == kernel) {
                    Some(e) => {
                        e.1 += ms;
                        e.2 += cnt
                    }
                    None => kernels.push((kernel.clone(), ms, cnt)),
                }
            }
            kernels.sort_by(|a, b| b.1.partial_cmp(&a.1).unwrap_or(std::cmp::Ordering::Equal));
            self.ns.clear();
            Profile {
                source: "gpu-timestamps".into(),
                stages,
                kernels,
            }
        } else {
            self.cpu_mark("other");
            self.cpu_last = None;
            Profile {
                source: "cpu-clock".into(),
                stages: std::mem::take(&mut self.cpu_stages),
                kernels: vec![],
            }
        }
    }
}
