//! The CPU reference backend: plain loops over contiguous row-major `f32` storage.
//!
//! This is the reference every WGSL kernel is tested against, so it favours obvious correctness:
//! * reductions accumulate in `f64` (softmax sums, k×k convolution sums via an `f64` GEMM,
//!   resampling taps; LayerNorm statistics combine f32 lane sums in f64); attention runs in
//!   `f32` (GEMMs for `QKᵀ` and `PV`, a vectorised `exp`, online softmax over key blocks), its
//!   error bounded against an `f64` evaluation by a test;
//! * `linear`, `matmul` and 1×1 convolutions run in `f32` (the op contract says f32
//!   accumulation there) on the AVX-512 GEMM of [`sgemm`] where the CPU has AVX-512F (linear
//!   weights pre-packed at load, bias/activation/residual fused into the tile epilogue), else on
//!   the `gemm` crate; parallelised with rayon;
//! * GELU and LayerNorm run in f32 AVX-512 ([`vmath`], a few ulp; tested against f64) where
//!   the CPU has it, else in f64; the other elementwise ops evaluate in `f64` and round once.
//!
//! Every op validates its shapes and returns [`Error::Shape`] instead of panicking.

use std::sync::{Arc, Mutex, OnceLock};
use web_time::Instant;

use crate::backend::{
    Act, AttnSpec, Backend, BinOp, ConvSpec, Interp, Ln, MaskSelection, MaskUpsample, Mlp,
    ParamRole, Qkv, SelectOpts, TensorLike, WindowAttn, Windows,
};
use crate::ensure_shape;
use crate::error::Result;
use crate::gpu::Precision;
pub(crate) use scalar::{activation, gelu, numel, par_rows, relu, sigmoid};
use scalar::{softmax_row, split_axis, CHUNK};

pub(crate) mod attention;
pub(crate) mod bf16;
mod dense;
pub(crate) mod gemm;
mod mlp;
mod resample;
mod scalar;
mod select;
#[cfg(target_arch = "x86_64")]
pub(crate) mod sgemm;
#[cfg(target_arch = "x86_64")]
mod small_attn;
#[cfg(test)]
mod tests;
#[cfg(target_arch = "x86_64")]
pub(crate) mod vmath;
mod window;

/// A dense, contiguous, row-major `f32` tensor in host memory. Cloning is cheap (shared storage).
///
/// A linear weight uploaded with [`ParamRole::LinearWeight`] on a CPU with AVX-512 is stored
/// only as the GEMM's packed panels ([`sgemm::PackedB`], no second copy of the weights);
/// [`CpuTensor::data`] still returns the plain row-major values, unpacked once on first use.
#[derive(Clone, Debug)]
pub struct CpuTensor {
    shape: Vec<usize>,
    data: Arc<Store>,
}

#[derive(Debug)]
struct Store {
    plain: OnceLock<Vec<f32>>,
    #[cfg(target_arch = "x86_64")]
    packed: Option<sgemm::PackedB>,
    /// A linear or convolution weight stored in bfloat16 (`--precision bf16`, [`bf16`]).
    bf16: Option<Vec<u16>>,
    /// A linear weight stored in bfloat16 on a CPU with AVX512_BF16: only as the bf16 GEMM's
    /// packed pairs.
    #[cfg(target_arch = "x86_64")]
    packed_bf16: Option<sgemm::PackedB<sgemm::Bf16x2>>,
}

/// Large freed output buffers, kept for the next op's output: a fresh multi-MiB allocation is a
/// fresh `mmap`, and touching it costs a page fault (plus the kernel zeroing the page) every
/// 4 KiB — measured at ~40 % of a stage-1 linear on this machine. Buffers of at least
/// [`POOL_MIN`] floats go back here when their last tensor handle drops; the pool holds at most
/// [`POOL_CAP`] floats (oldest dropped first), so the peak RSS grows by at most that much.
static POOL: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());
pub(crate) const POOL_MIN: usize = 1 << 20;
const POOL_CAP: usize = 96 << 20;

pub(crate) fn pool_put(v: Vec<f32>) {
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    pool.push(v);
    let mut total: usize = pool.iter().map(|v| v.capacity()).sum();
    while total > POOL_CAP && !pool.is_empty() {
        total -= pool.remove(0).capacity();
    }
}

/// A buffer of `len` floats for an op output that the op overwrites completely: a pooled
/// buffer (stale values) when one fits (capacity in `[len, 1.25·len]`), else a new zeroed one.
pub(crate) fn out_buf(len: usize) -> Vec<f32> {
    if len >= POOL_MIN {
        let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
        let best = pool
            .iter()
            .enumerate()
            .filter(|(_, v)| v.capacity() >= len && v.capacity() <= len + len / 4)
            .min_by_key(|(_, v)| v.capacity())
            .map(|(i, _)| i);
        if let Some(i) = best {
            let mut v = pool.swap_remove(i);
            drop(pool);
            if v.len() >= len {
                v.truncate(len);
            } else {
                v.resize(len, 0.0);
            }
            return v;
        }
    }
    vec![0f32; len]
}

/// Whether this CPU runs the AVX-512 paths (false off x86-64).
fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return vmath::avx512();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// One row of LayerNorm (biased variance, statistics in f64): `dst = (row − μ)/√(σ² + eps)·g + b`
/// on f32 lanes with the statistics combined in f64 where `avx` (AVX-512, see
/// `vmath::row_stats`), else in f64 throughout. `layer_norm` and the fused MLP's pre-norm.
pub(crate) fn ln_row(row: &[f32], (g, b, eps): (&[f32], &[f32], f32), dst: &mut [f32], avx: bool) {
    let c = row.len();
    #[cfg(target_arch = "x86_64")]
    if avx {
        // SAFETY: the caller checked AVX-512F (`avx`); `row`, `g`, `b`, `dst` hold c values.
        unsafe {
            let (mean, var) = vmath::row_stats(row);
            let inv = 1.0 / (var + eps as f64).sqrt();
            vmath::norm_row(row, g, b, mean as f32, inv as f32, dst);
        }
        return;
    }
    let _ = avx;
    let mut mean = 0f64;
    for &v in row {
        mean += v as f64;
    }
    mean /= c as f64;
    let mut var = 0f64;
    for &v in row {
        let d = v as f64 - mean;
        var += d * d;
    }
    var /= c as f64;
    let inv = 1.0 / (var + eps as f64).sqrt();
    for i in 0..c {
        dst[i] = ((row[i] as f64 - mean) * inv * g[i] as f64 + b[i] as f64) as f32;
    }
}

impl Drop for Store {
    fn drop(&mut self) {
        if let Some(v) = self.plain.take() {
            if v.capacity() >= POOL_MIN {
                pool_put(v);
            }
        }
    }
}

impl Store {
    fn plain(data: Vec<f32>) -> Self {
        Store {
            plain: OnceLock::from(data),
            #[cfg(target_arch = "x86_64")]
            packed: None,
            bf16: None,
            #[cfg(target_arch = "x86_64")]
            packed_bf16: None,
        }
    }
    fn get(&self) -> &[f32] {
        self.plain.get_or_init(|| self.unpack().unwrap_or_default())
    }
    /// The plain values of a packed or bf16 store.
    fn unpack(&self) -> Option<Vec<f32>> {
        #[cfg(target_arch = "x86_64")]
        if let Some(p) = &self.packed {
            return Some(p.unpack_weight());
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(p) = &self.packed_bf16 {
            return Some(bf16::widened(bf16::Bf16Weight::Packed(p)));
        }
        self.bf16
            .as_ref()
            .map(|h| bf16::widened(bf16::Bf16Weight::Bits(h)))
    }
}

impl CpuTensor {
    /// A tensor from owned data; `data.len()` must equal the product of `shape`.
    pub fn from_vec(shape: &[usize], data: Vec<f32>) -> Result<Self> {
        let n: usize = shape.iter().product();
        ensure_shape!(
            n == data.len(),
            "CpuTensor::from_vec",
            "shape {shape:?} holds {n} elements but {} values were given",
            data.len()
        );
        Ok(CpuTensor {
            shape: shape.to_vec(),
            data: Arc::new(Store::plain(data)),
        })
    }

    /// Internal constructor for op outputs (the length is correct by construction).
    fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        CpuTensor {
            shape,
            data: Arc::new(Store::plain(data)),
        }
    }

    /// The values, row-major.
    pub fn data(&self) -> &[f32] {
        self.data.get()
    }

    /// The values as an owned vector (no copy when this is the only handle).
    pub fn into_vec(self) -> Vec<f32> {
        match Arc::try_unwrap(self.data) {
            #[allow(unused_mut)]
            Ok(mut s) => match s.plain.take() {
                Some(v) => v,
                None => s.unpack().unwrap_or_default(),
            },
            Err(a) => a.get().to_vec(),
        }
    }

    /// The packed GEMM panels of a linear weight `(n, k)`, when it was uploaded as one and the
    /// shape still matches (a reshaped handle falls back to the plain values).
    #[cfg(target_arch = "x86_64")]
    pub(crate) fn packed_weight(&self) -> Option<&sgemm::PackedB> {
        let p = self.data.packed.as_ref()?;
        (self.shape.len() == 2 && self.shape[0] == p.n && self.shape[1] == p.k).then_some(p)
    }

    /// The bf16 values of a weight stored in bf16, when the shape still matches (a reshaped
    /// handle has other dimensions: it reads the widened plain values).
    pub(crate) fn bf16_weight(&self) -> Option<bf16::Bf16Weight<'_>> {
        #[cfg(target_arch = "x86_64")]
        if let Some(p) = &self.data.packed_bf16 {
            let fits = self.shape.len() == 2 && self.shape[0] == p.n && self.shape[1] == p.k;
            return fits.then_some(bf16::Bf16Weight::Packed(p));
        }
        let h = self.data.bf16.as_deref()?;
        (h.len() == numel(&self.shape) && matches!(self.shape.len(), 2 | 4))
            .then_some(bf16::Bf16Weight::Bits(h))
    }

    /// Whether the plain values have been materialised (tests: a packed weight is not
    /// unpacked by `linear`).
    #[cfg(test)]
    pub(crate) fn has_plain(&self) -> bool {
        self.data.plain.get().is_some()
    }
}

impl TensorLike for CpuTensor {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
}

/// The CPU backend. Uses rayon's global thread pool.
#[derive(Debug, Default)]
pub struct Cpu {
    marks: Mutex<Vec<(String, Instant)>>,
    /// [`Backend::batch_views`]: `false` unless [`Cpu::with_view_batching`] sets it.
    batch_views: bool,
    /// f32 (the reference) or bf16 ([`bf16`]); set by [`Cpu::with_precision`].
    precision: Precision,
}

impl Cpu {
    pub fn new() -> Self {
        Cpu::default()
    }

    /// The backend in `precision`: f32 (the reference, the default) or bf16 (linear and
    /// convolution weights uploaded with [`Backend::upload_param`] are stored in bf16 and
    /// their products take bf16 operands; see [`bf16`]). f16 is a GPU mode: an error.
    pub fn with_precision(mut self, precision: Precision) -> Result<Self> {
        precision.check_cpu()?;
        self.precision = precision;
        Ok(self)
    }

    /// The precision in force.
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Whether an attention runs its products on bf16 operands: one that allows it
    /// ([`AttnSpec::reduced`]: the trunk's) in bf16 precision.
    fn reduced_attention(&self, spec: &AttnSpec<'_, CpuTensor>) -> bool {
        spec.reduced && self.precision == Precision::Bf16
    }

    /// Which instructions run the bf16 products on this CPU (`info`, `bench`).
    pub fn bf16_path() -> &'static str {
        #[cfg(target_arch = "x86_64")]
        if sgemm::available_bf16() {
            return "AVX512_BF16 GEMM (vdpbf16ps, f32 accumulation; weights packed at load)";
        }
        #[cfg(target_arch = "x86_64")]
        if sgemm::available() {
            return "bf16 operands widened to f32 for the AVX-512 f32 GEMM (this CPU has no AVX512_BF16)";
        }
        "bf16 operands widened to f32 for the portable f32 GEMM (gemm crate)"
    }

    /// `y + residual` as the unfused composition computes it (the convolutions' residual).
    fn plus(&self, y: CpuTensor, residual: Option<&CpuTensor>) -> Result<CpuTensor> {
        match residual {
            Some(r) => self.binary(&y, r, BinOp::Add),
            None => Ok(y),
        }
    }

    /// Runs both views as one batch through trunk and neck ([`Backend::batch_views`]) instead of
    /// view by view (the default: half the trunk's activation peak). The results are the same;
    /// the tests compare the two schedules.
    pub fn with_view_batching(mut self, on: bool) -> Self {
        self.batch_views = on;
        self
    }

    /// The stage marks recorded by [`Backend::mark`] since the last call, as
    /// `(label, seconds until the next mark or until now)`; clears the record.
    pub fn take_stage_times(&self) -> Vec<(String, f64)> {
        let now = Instant::now();
        let mut marks = self.marks.lock().unwrap_or_else(|e| e.into_inner());
        let out = marks
            .iter()
            .enumerate()
            .map(|(i, (l, t))| {
                let end = marks.get(i + 1).map(|m| m.1).unwrap_or(now);
                (l.clone(), end.duration_since(*t).as_secs_f64())
            })
            .collect();
        marks.clear();
        out
    }
}

/// Sizes the CPU backend's thread pool (rayon's global pool, which the GEMM calls share):
/// `threads` if given, else `SAMATCHER_THREADS`, else every core; counts are bounded by
/// [`crate::env::check_threads`]. Every front end calls it before its first CPU op (the CLI,
/// [`crate::pipeline::Engine::cpu_with`], so also the C ABI and Python); returns the count in
/// force. A later call asking for another count is refused (rayon's global pool cannot be
/// resized); one asking for nothing keeps the pool as it is.
pub fn init_threads(threads: Option<usize>) -> Result<usize> {
    let want = match threads {
        Some(n) => Some(crate::env::check_threads(n, "--threads")?),
        None => crate::env::threads()?,
    };
    let Some(n) = want else {
        return Ok(rayon::current_num_threads());
    };
    match rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
    {
        Ok(()) => Ok(n),
        Err(_) if rayon::current_num_threads() == n => Ok(n),
        Err(e) => Err(crate::Error::Other(format!(
            "cannot size the CPU thread pool to {n} threads (it already runs {}): {e}",
            rayon::current_num_threads()
        ))),
    }
}

/// Peak resident set size of this process in bytes (`VmHWM` of `/proc/self/status`; `None`
/// where the system has no such file).
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

impl Backend for Cpu {
    type Tensor = CpuTensor;

    fn name(&self) -> String {
        match self.precision {
            Precision::Bf16 => format!("cpu (bf16, {} threads)", rayon::current_num_threads()),
            _ => format!("cpu (reference, {} threads)", rayon::current_num_threads()),
        }
    }

    // ---- data movement ------------------------------------------------------------------------

    fn upload(&self, shape: &[usize], data: &[f32]) -> Result<CpuTensor> {
        crate::shape::upload(shape, data.len())?;
        Ok(CpuTensor::new(shape.to_vec(), data.to_vec()))
    }

    fn upload_param(&self, shape: &[usize], data: &[f32], role: ParamRole) -> Result<CpuTensor> {
        let reduced = matches!(
            (role, shape.len()),
            (ParamRole::LinearWeight, 2) | (ParamRole::ConvWeight, 4)
        );
        if self.precision == Precision::Bf16 && reduced {
            crate::shape::upload(shape, data.len())?;
            let h = bf16::pack(shape, data)?;
            #[cfg(target_arch = "x86_64")]
            let (h, packed_bf16) = if role == ParamRole::LinearWeight && sgemm::available_bf16() {
                let p = sgemm::PackedB::pack_weight_bits(&h, shape[0], shape[1])?;
                (None, Some(p))
            } else {
                (Some(h), None)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let h = Some(h);
            return Ok(CpuTensor {
                shape: shape.to_vec(),
                data: Arc::new(Store {
                    plain: OnceLock::new(),
                    #[cfg(target_arch = "x86_64")]
                    packed: None,
                    bf16: h,
                    #[cfg(target_arch = "x86_64")]
                    packed_bf16,
                }),
            });
        }
        self.upload_param_full(shape, data, role)
    }

    /// The f32 storage whatever the precision (bf16 keeps these parameters f32).
    fn upload_param_full(
        &self,
        shape: &[usize],
        data: &[f32],
        role: ParamRole,
    ) -> Result<CpuTensor> {
        crate::shape::upload(shape, data.len())?;
        #[cfg(target_arch = "x86_64")]
        if role == ParamRole::LinearWeight && shape.len() == 2 && sgemm::available() {
            let packed = sgemm::PackedB::pack_weight(data, shape[0], shape[1])?;
            return Ok(CpuTensor {
                shape: shape.to_vec(),
                data: Arc::new(Store {
                    plain: OnceLock::new(),
                    packed: Some(packed),
                    bf16: None,
                    packed_bf16: None,
                }),
            });
        }
        let _ = role;
        Ok(CpuTensor::new(shape.to_vec(), data.to_vec()))
    }

    /// View by view unless [`Cpu::with_view_batching`]: the reference keeps the trunk's
    /// activation peak of one view (batching both views measured 2.97 GB peak RSS vs 2.20 GB
    /// at the full config, 2 threads; PyTorch: 2.5 GB), and it gains nothing from fewer launches.
    fn batch_views(&self) -> bool {
        self.batch_views
    }

    fn download(&self, t: &CpuTensor) -> Result<Vec<f32>> {
        Ok(t.data().to_vec())
    }

    fn reshape(&self, t: &CpuTensor, shape: &[usize]) -> Result<CpuTensor> {
        crate::shape::reshape(&t.shape, shape)?;
        Ok(CpuTensor {
            shape: shape.to_vec(),
            data: t.data.clone(),
        })
    }

    fn permute(&self, x: &CpuTensor, perm: &[usize]) -> Result<CpuTensor> {
        let out_shape = crate::shape::permute(&x.shape, perm)?;
        let rank = x.shape.len();
        let mut in_strides = vec![1usize; rank];
        for i in (0..rank.saturating_sub(1)).rev() {
            in_strides[i] = in_strides[i + 1] * x.shape[i + 1];
        }
        let src_strides: Vec<usize> = perm.iter().map(|&p| in_strides[p]).collect();
        let inner = out_shape[rank - 1];
        let inner_stride = src_strides[rank - 1];
        let src = x.data();
        let mut out = out_buf(x.numel());
        par_rows(&mut out, inner, |row, chunk| {
            let mut rem = row;
            let mut off = 0;
            for ax in (0..rank - 1).rev() {
                let i = rem % out_shape[ax];
                rem /= out_shape[ax];
                off += i * src_strides[ax];
            }
            for (j, o) in chunk.iter_mut().enumerate() {
                *o = src[off + j * inner_stride];
            }
        });
        Ok(CpuTensor::new(out_shape, out))
    }

    fn narrow(&self, x: &CpuTensor, axis: usize, start: usize, len: usize) -> Result<CpuTensor> {
        crate::shape::narrow(&x.shape, axis, start, len)?;
        let (outer, n, inner) = split_axis(&x.shape, axis);
        let mut shape = x.shape.clone();
        shape[axis] = len;
        let block = len * inner;
        let src = x.data();
        let mut out = out_buf(outer * block);
        par_rows(&mut out, block, |o, dst| {
            let s = o * n * inner + start * inner;
            dst.copy_from_slice(&src[s..s + block]);
        });
        Ok(CpuTensor::new(shape, out))
    }

    fn concat(&self, xs: &[&CpuTensor], axis: usize) -> Result<CpuTensor> {
        crate::shape::concat(
            &xs.iter().map(|t| t.shape.as_slice()).collect::<Vec<_>>(),
            axis,
        )?;
        let first = &xs[0].shape;
        let mut total = 0;
        for t in xs {
            total += t.shape[axis];
        }
        let outer = numel(&first[..axis]);
        let inner = numel(&first[axis + 1..]);
        let mut shape = first.clone();
        shape[axis] = total;
        let row = total * inner;
        let mut out = out_buf(outer * row);
        par_rows(&mut out, row, |o, dst| {
            let mut at = 0;
            for t in xs {
                let b = t.shape[axis] * inner;
                dst[at..at + b].copy_from_slice(&t.data()[o * b..(o + 1) * b]);
                at += b;
            }
        });
        Ok(CpuTensor::new(shape, out))
    }

    // ---- dense algebra ------------------------------------------------------------------------

    fn linear(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
        act: Act,
        residual: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        dense::linear(x, w, b, act, residual, dense::fast())
    }

    fn matmul(&self, a: &CpuTensor, b: &CpuTensor, trans_b: bool, alpha: f32) -> Result<CpuTensor> {
        dense::matmul(a, b, trans_b, alpha)
    }

    // ---- elementwise / normalisation -----------------------------------------------------------

    fn unary(&self, x: &CpuTensor, op: Act) -> Result<CpuTensor> {
        let src = x.data();
        let mut out = out_buf(src.len());
        par_rows(&mut out, CHUNK, |c, dst| {
            let s = &src[c * CHUNK..c * CHUNK + dst.len()];
            match op {
                Act::None => dst.copy_from_slice(s),
                Act::Gelu => {
                    #[cfg(target_arch = "x86_64")]
                    if vmath::avx512() {
                        // SAFETY: the CPU has AVX-512F (checked just above).
                        unsafe { vmath::gelu_into(s, dst) };
                        return;
                    }
                    for i in 0..dst.len() {
                        dst[i] = gelu(s[i]);
                    }
                }
                Act::Relu => {
                    for i in 0..dst.len() {
                        dst[i] = relu(s[i]);
                    }
                }
                Act::Sigmoid => {
                    for i in 0..dst.len() {
                        dst[i] = sigmoid(s[i] as f64) as f32;
                    }
                }
            }
        });
        Ok(CpuTensor::new(x.shape.clone(), out))
    }

    fn binary(&self, a: &CpuTensor, b: &CpuTensor, op: BinOp) -> Result<CpuTensor> {
        crate::shape::binary(&a.shape, &b.shape)?;
        let nb = b.numel();
        let f: fn(f32, f32) -> f32 = match op {
            BinOp::Add => |x, y| x + y,
            BinOp::Sub => |x, y| x - y,
            BinOp::Mul => |x, y| x * y,
        };
        let (ad, bd) = (a.data(), b.data());
        let mut out = out_buf(a.numel());
        par_rows(&mut out, nb.max(1), |r, dst| {
            let s = r * nb;
            for (j, o) in dst.iter_mut().enumerate() {
                *o = f(ad[s + j], bd[j]);
            }
        });
        Ok(CpuTensor::new(a.shape.clone(), out))
    }

    fn affine(&self, x: &CpuTensor, scale: f32, bias: f32) -> Result<CpuTensor> {
        let src = x.data();
        let mut out = out_buf(src.len());
        par_rows(&mut out, CHUNK, |c, dst| {
            let s = &src[c * CHUNK..c * CHUNK + dst.len()];
            for i in 0..dst.len() {
                dst[i] = s[i] * scale + bias;
            }
        });
        Ok(CpuTensor::new(x.shape.clone(), out))
    }

    fn softmax(&self, x: &CpuTensor) -> Result<CpuTensor> {
        crate::shape::softmax(&x.shape)?;
        let c = x.shape[x.shape.len() - 1];
        let src = x.data();
        let mut out = out_buf(x.numel());
        par_rows(&mut out, c, |r, dst| {
            let row = &src[r * c..(r + 1) * c];
            softmax_row(row, dst);
        });
        Ok(CpuTensor::new(x.shape.clone(), out))
    }

    fn layer_norm(&self, x: &CpuTensor, ln: &Ln<'_, CpuTensor>) -> Result<CpuTensor> {
        let Ln { g, b, eps } = *ln;
        crate::shape::layer_norm(&x.shape, &g.shape, &b.shape)?;
        let c = x.shape[x.shape.len() - 1];
        let (src, gd, bd) = (x.data(), g.data(), b.data());
        let mut out = out_buf(x.numel());
        let avx = avx512();
        par_rows(&mut out, c, |r, dst| {
            ln_row(&src[r * c..(r + 1) * c], (gd, bd, eps), dst, avx)
        });
        Ok(CpuTensor::new(x.shape.clone(), out))
    }

    fn mlp(
        &self,
        x: &CpuTensor,
        m: &Mlp<'_, CpuTensor>,
        residual: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        mlp::mlp(self, x, m, residual, dense::fast())
    }

    fn layer_norm2d(&self, x: &CpuTensor, ln: &Ln<'_, CpuTensor>, act: Act) -> Result<CpuTensor> {
        let Ln { g, b, eps } = *ln;
        crate::shape::layer_norm2d(&x.shape, &g.shape, &b.shape)?;
        let (c, hw) = (x.shape[1], x.shape[2] * x.shape[3]);
        let (src, gd, bd) = (x.data(), g.data(), b.data());
        let mut out = out_buf(x.numel());
        // One task per sample; inside, positions are processed in place column by column.
        par_rows(&mut out, c * hw, |s, dst| {
            let base = s * c * hw;
            let mut mean = vec![0f64; hw];
            let mut var = vec![0f64; hw];
            for ch in 0..c {
                let row = &src[base + ch * hw..base + (ch + 1) * hw];
                for (m, &v) in mean.iter_mut().zip(row) {
                    *m += v as f64;
                }
            }
            mean.iter_mut().for_each(|m| *m /= c as f64);
            for ch in 0..c {
                let row = &src[base + ch * hw..base + (ch + 1) * hw];
                for ((q, &v), m) in var.iter_mut().zip(row).zip(&mean) {
                    *q += (v as f64 - m).powi(2);
                }
            }
            let inv: Vec<f64> = var
                .iter()
                .map(|q| 1.0 / (q / c as f64 + eps as f64).sqrt())
                .collect();
            for ch in 0..c {
                let row = &src[base + ch * hw..base + (ch + 1) * hw];
                let o = &mut dst[ch * hw..(ch + 1) * hw];
                let (gg, bb) = (gd[ch] as f64, bd[ch] as f64);
                for p in 0..hw {
                    o[p] = ((row[p] as f64 - mean[p]) * inv[p] * gg + bb) as f32;
                }
            }
        });
        let y = CpuTensor::new(x.shape.clone(), out);
        // The activation exactly as the unfused op computes it.
        match act {
            Act::None => Ok(y),
            _ => self.unary(&y, act),
        }
    }

    // ---- convolution / resampling --------------------------------------------------------------

    fn conv2d(
        &self,
        x: &CpuTensor,
        c: &ConvSpec<'_, CpuTensor>,
        residual: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        crate::shape::conv2d(x, c, residual)?;
        let y = dense::conv2d(x, c)?;
        self.plus(y, residual)
    }

    fn conv_transpose2x2(
        &self,
        x: &CpuTensor,
        w: &CpuTensor,
        b: Option<&CpuTensor>,
        residual: Option<&CpuTensor>,
    ) -> Result<CpuTensor> {
        let (bs, rs) = (
            b.map(|b| b.shape.as_slice()),
            residual.map(|r| r.shape.as_slice()),
        );
        crate::shape::conv_transpose2x2(&x.shape, &w.shape, bs, rs)?;
        let y = dense::conv_transpose2x2(x, w, b)?;
        self.plus(y, residual)
    }

    fn resize(&self, x: &CpuTensor, oh: usize, ow: usize, mode: Interp) -> Result<CpuTensor> {
        resample::resize(x, oh, ow, mode)
    }

    fn upsample_mask(&self, x: &CpuTensor, m: &MaskUpsample) -> Result<CpuTensor> {
        resample::upsample_mask(x, m)
    }

    fn maxpool2x2(&self, x: &CpuTensor) -> Result<CpuTensor> {
        resample::maxpool2x2(x)
    }

    // ---- windows ---------------------------------------------------------------------------------

    fn window_partition(&self, x: &CpuTensor, ws: usize, shift: usize) -> Result<CpuTensor> {
        window::partition(x, ws, shift)
    }

    fn window_unpartition(&self, x: &CpuTensor, win: Windows) -> Result<CpuTensor> {
        window::unpartition(x, win)
    }

    // ---- attention -------------------------------------------------------------------------------

    fn attention(
        &self,
        qkv: Qkv<'_, CpuTensor>,
        spec: &AttnSpec<'_, CpuTensor>,
    ) -> Result<CpuTensor> {
        attention::attention(qkv, spec, self.reduced_attention(spec))
    }

    fn window_attention(
        &self,
        qkv: Qkv<'_, CpuTensor>,
        spec: &AttnSpec<'_, CpuTensor>,
        win: &WindowAttn<'_, CpuTensor>,
    ) -> Result<CpuTensor> {
        window::window_attention(qkv, spec, win, self.reduced_attention(spec))
    }

    // ---- decoder helpers -------------------------------------------------------------------------

    fn select_masks(
        &self,
        masks: &CpuTensor,
        iou: &CpuTensor,
        opts: SelectOpts,
    ) -> Result<MaskSelection<CpuTensor>> {
        select::select_masks(masks, iou, opts)
    }

    fn kind(&self) -> &'static str {
        "cpu"
    }

    fn precision_name(&self) -> &'static str {
        self.precision().name()
    }

    fn mark(&self, label: &str) {
        log::debug!("cpu: stage `{label}`");
        self.marks
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push((label.to_string(), Instant::now()));
    }
}
