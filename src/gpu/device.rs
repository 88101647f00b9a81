//! Instance/adapter selection, device creation with the adapter's real limits, and error capture.

use std::sync::{Arc, Mutex};

pub use super::choice::{AttnChoice, GemmChoice, Precision};
pub use super::shaders::ParamsVia;
use super::IMMEDIATE_BYTES;
use crate::error::{Error, Result};

/// How to choose the adapter and configure the device, every value typed: [`AdapterChoice::from_env`]
/// parses the environment (`SAMATCHER_BACKEND`, `SAMATCHER_ADAPTER`, …: an unknown value is an
/// error naming it); `Default` asks for nothing.
#[derive(Clone, Debug, Default)]
pub struct AdapterChoice {
    /// The wgpu backends to enumerate (`SAMATCHER_BACKEND`: `vulkan`, `metal`, `dx12`, `gl`,
    /// `webgpu`, `all`); `None`: the primary ones first, GL only when they have nothing.
    pub backend: Option<wgpu::Backends>,
    /// The adapter (`SAMATCHER_ADAPTER`): an index into the enumeration or a name substring.
    pub adapter: Option<AdapterSel>,
    /// Force a smaller max storage-binding size (bytes), to exercise the splitting paths.
    pub max_binding_override: Option<u64>,
    /// Keep the driver-side bounds checks in every shader (slower; `SAMATCHER_CHECKED=1`).
    pub checked: bool,
    /// Force a GEMM kernel variant (`SAMATCHER_GEMM`).
    pub gemm: Option<GemmChoice>,
    /// Force an attention kernel variant (`SAMATCHER_ATTN`).
    pub attn: Option<AttnChoice>,
    /// The model's precision on this device (`None`: `SAMATCHER_PRECISION`, else f32); `f16`
    /// needs `SHADER_F16` (the device refuses to open without it).
    pub precision: Option<Precision>,
    /// How kernels receive their parameters (`SAMATCHER_PARAMS`; `None`: immediates where the
    /// adapter has them, else a uniform buffer).
    pub params: Option<ParamsVia>,
    /// What the browser says of its WebGPU adapter (`GPUAdapterInfo`), which wgpu's WebGPU
    /// backend does not pass on: it reports every adapter that is not a fallback one as
    /// `Other`, with the description as its only name. Given, it names the adapter and, where
    /// the backend reports `Other`, sets its kind ([`BrowserAdapterInfo::kind`]), so a software
    /// adapter (SwiftShader) gets the kernel choices it gets natively.
    pub browser_info: Option<BrowserAdapterInfo>,
}

/// A browser's `GPUAdapterInfo` (the strings as the browser gives them, possibly empty).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct BrowserAdapterInfo {
    pub vendor: String,
    pub architecture: String,
    pub device: String,
    pub description: String,
    /// `isFallbackAdapter`.
    pub fallback: bool,
}

impl BrowserAdapterInfo {
    /// `Cpu` for a software adapter (a fallback adapter, or SwiftShader, llvmpipe / lavapipe,
    /// softpipe or WARP by any of the strings), else `Other`: the kernels' CPU-adapter choices
    /// (`kernels::gemm::variant`, the attention variant, the copy kernel) measured 2.2× faster
    /// on SwiftShader than the GPU ones.
    pub fn kind(&self) -> DeviceKind {
        const SOFTWARE: [&str; 6] = [
            "swiftshader",
            "llvmpipe",
            "lavapipe",
            "softpipe",
            "warp",
            "basic render",
        ];
        let said = [
            &self.vendor,
            &self.architecture,
            &self.device,
            &self.description,
        ]
        .map(|s| s.to_ascii_lowercase());
        if self.fallback || said.iter().any(|s| SOFTWARE.iter().any(|w| s.contains(w))) {
            DeviceKind::Cpu
        } else {
            DeviceKind::Other
        }
    }

    /// The adapter's name: the description, else vendor, architecture and device.
    pub fn name(&self) -> String {
        if !self.description.trim().is_empty() {
            return self.description.trim().to_string();
        }
        [&self.vendor, &self.architecture, &self.device]
            .iter()
            .map(|s| s.trim())
            .filter(|s| !s.is_empty())
            .collect::<Vec<_>>()
            .join(" ")
    }
}

/// Which adapter of the enumeration: its index, or a case-insensitive substring of its name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum AdapterSel {
    Index(usize),
    Name(String),
}

impl AdapterSel {
    /// An index when `s` is a whole number, else a name substring.
    pub fn parse(s: &str) -> AdapterSel {
        match s.trim().parse::<usize>() {
            Ok(i) => AdapterSel::Index(i),
            Err(_) => AdapterSel::Name(s.trim().to_string()),
        }
    }
}

impl std::fmt::Display for AdapterSel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            AdapterSel::Index(i) => write!(f, "{i}"),
            AdapterSel::Name(n) => f.write_str(n),
        }
    }
}

/// A set, non-empty environment variable.
fn env_value(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|s| !s.trim().is_empty())
}

/// What kind of device an adapter is (wgpu's `DeviceType`, printable and serialisable).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum DeviceKind {
    DiscreteGpu,
    IntegratedGpu,
    VirtualGpu,
    Cpu,
    Other,
}

impl From<wgpu::DeviceType> for DeviceKind {
    fn from(t: wgpu::DeviceType) -> Self {
        match t {
            wgpu::DeviceType::DiscreteGpu => DeviceKind::DiscreteGpu,
            wgpu::DeviceType::IntegratedGpu => DeviceKind::IntegratedGpu,
            wgpu::DeviceType::VirtualGpu => DeviceKind::VirtualGpu,
            wgpu::DeviceType::Cpu => DeviceKind::Cpu,
            wgpu::DeviceType::Other => DeviceKind::Other,
        }
    }
}

impl std::fmt::Display for DeviceKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        std::fmt::Debug::fmt(self, f)
    }
}

impl AdapterChoice {
    /// The choice the environment asks for; a value that does not parse is an error naming the
    /// variable.
    pub fn from_env() -> Result<Self> {
        let named = |var: &str, e: Error| match e {
            Error::Device(m) => Error::Device(format!("{var}: {m}")),
            e => e,
        };
        let max_binding_override = match env_value("SAMATCHER_MAX_BINDING") {
            None => None,
            Some(s) => match s.trim().parse::<u64>() {
                Ok(v) if v >= 1024 => Some(v),
                _ => {
                    return Err(Error::Config(format!(
                        "SAMATCHER_MAX_BINDING must be a whole number of bytes ≥ 1024, got `{s}`"
                    )))
                }
            },
        };
        Ok(AdapterChoice {
            backend: env_value("SAMATCHER_BACKEND")
                .map(|s| parse_backends(&s))
                .transpose()
                .map_err(|e| named("SAMATCHER_BACKEND", e))?,
            adapter: env_value("SAMATCHER_ADAPTER").map(|s| AdapterSel::parse(&s)),
            max_binding_override,
            checked: crate::env::checked()?,
            gemm: env_value("SAMATCHER_GEMM")
                .map(|s| GemmChoice::parse(&s))
                .transpose()?,
            attn: env_value("SAMATCHER_ATTN")
                .map(|s| AttnChoice::parse(&s))
                .transpose()?,
            precision: None,
            params: env_value("SAMATCHER_PARAMS")
                .map(|s| ParamsVia::parse(&s))
                .transpose()?,
            browser_info: None,
        })
    }

    /// The environment's choice with the flags `--backend` / `--adapter` (where given) in
    /// place of `SAMATCHER_BACKEND` / `SAMATCHER_ADAPTER`.
    pub fn with_flags(backend: Option<&str>, adapter: Option<&str>) -> Result<Self> {
        let mut c = Self::from_env()?;
        if let Some(b) = backend {
            c.backend = Some(parse_backends(b)?);
        }
        if let Some(a) = adapter {
            c.adapter = Some(AdapterSel::parse(a));
        }
        Ok(c)
    }
}

/// A `--backend` / `SAMATCHER_BACKEND` value.
pub fn parse_backends(s: &str) -> Result<wgpu::Backends> {
    Ok(match s.trim().to_ascii_lowercase().as_str() {
        "all" => wgpu::Backends::all(),
        "vulkan" | "vk" => wgpu::Backends::VULKAN,
        "metal" => wgpu::Backends::METAL,
        "dx12" => wgpu::Backends::DX12,
        "gl" | "gles" | "opengl" => wgpu::Backends::GL,
        "webgpu" | "browser" => wgpu::Backends::BROWSER_WEBGPU,
        other => {
            return Err(Error::Device(format!(
                "unknown backend `{other}` (expected vulkan, metal, dx12, gl, webgpu or all)"
            )))
        }
    })
}

/// A summary of one adapter, for `samatcher info`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterSummary {
    pub index: usize,
    pub name: String,
    pub backend: String,
    pub device_type: DeviceKind,
    pub driver: String,
}

fn summary(i: usize, a: &wgpu::Adapter) -> AdapterSummary {
    let info = a.get_info();
    AdapterSummary {
        index: i,
        name: info.name.clone(),
        backend: format!("{:?}", info.backend),
        device_type: info.device_type.into(),
        driver: format!("{} {}", info.driver, info.driver_info)
            .trim()
            .to_string(),
    }
}

/// Mesa's implicit Vulkan layer `VK_LAYER_MESA_device_select` (installed with
/// `mesa-vulkan-drivers`) connects to a Wayland/X11 display to rank devices; on a headless
/// machine libwayland then prints `error: XDG_RUNTIME_DIR is invalid …` for every instance. The
/// engine ranks adapters itself (`--adapter`, [`AdapterChoice`]), so the layer is switched off
/// with its own variable `NODEVICE_SELECT=1`, unless the user has set that variable.
#[cfg(not(target_arch = "wasm32"))]
fn quiet_device_select_layer() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("NODEVICE_SELECT").is_none() {
            std::env::set_var("NODEVICE_SELECT", "1");
        }
    });
}

fn instance(backends: wgpu::Backends) -> wgpu::Instance {
    #[cfg(not(target_arch = "wasm32"))]
    quiet_device_select_layer();
    wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends,
        flags: wgpu::InstanceFlags::empty(),
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    })
}

/// The backend sets to enumerate, in order, until one yields adapters: without an explicit
/// backend Vulkan/Metal/DX12 first and GL only when they have nothing (GL enumeration probes a
/// display: on a headless machine it prints `error: XDG_RUNTIME_DIR …` and is slower).
pub fn probe_order(choice: &AdapterChoice) -> Result<Vec<wgpu::Backends>> {
    Ok(match choice.backend {
        None => vec![wgpu::Backends::PRIMARY, wgpu::Backends::all()],
        Some(b) => vec![b],
    })
}

/// The adapters of the first backend set in [`probe_order`] that has any.
fn candidates(choice: &AdapterChoice) -> Result<Vec<wgpu::Adapter>> {
    #[cfg(not(target_arch = "wasm32"))]
    return pollster::block_on(candidates_async(choice));
    #[cfg(target_arch = "wasm32")]
    {
        let _ = choice;
        Err(browser_is_async())
    }
}

/// The error of a blocking GPU call in the browser, where adapters, devices and readbacks
/// answer only asynchronously.
#[cfg(target_arch = "wasm32")]
pub fn browser_is_async() -> Error {
    Error::Device(
        "in the browser the GPU answers asynchronously: use the async calls (Gpu::new_async, Gpu::download_f32_async)".into(),
    )
}

/// [`candidates`], awaited (the browser answers asynchronously).
async fn candidates_async(choice: &AdapterChoice) -> Result<Vec<wgpu::Adapter>> {
    for b in probe_order(choice)? {
        let adapters = instance(b).enumerate_adapters(b).await;
        if !adapters.is_empty() {
            return Ok(adapters);
        }
    }
    Ok(Vec::new())
}

/// The adapters the choice selects from (see [`probe_order`]).
pub fn enumerate(choice: &AdapterChoice) -> Result<Vec<AdapterSummary>> {
    Ok(candidates(choice)?
        .iter()
        .enumerate()
        .map(|(i, a)| summary(i, a))
        .collect())
}

/// The preference order of the default choice: discrete > integrated > virtual > other (GL
/// reports many real GPUs as `Other`) > CPU adapters (software rasterisers: lavapipe/llvmpipe,
/// WARP, SwiftShader), Vulkan/Metal/DX12 before GL.
fn rank(a: &wgpu::Adapter) -> (u32, u32) {
    let info = a.get_info();
    let ty = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 5,
        wgpu::DeviceType::IntegratedGpu => 4,
        wgpu::DeviceType::VirtualGpu => 3,
        wgpu::DeviceType::Other => 2,
        wgpu::DeviceType::Cpu => 1,
    };
    // Prefer Vulkan/Metal/DX12 over GL (lavapipe enumerates on both Vulkan and GL).
    let be = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 2,
        wgpu::Backend::Gl => 1,
        _ => 0,
    };
    (ty, be)
}

/// The index of the adapter the default choice takes (see [`rank`]), if any enumerate.
fn best(adapters: &[wgpu::Adapter]) -> Option<usize> {
    let mut best = None;
    for (i, a) in adapters.iter().enumerate() {
        if best.is_none_or(|b: usize| rank(a) > rank(&adapters[b])) {
            best = Some(i);
        }
    }
    best
}

/// What `auto` runs on ([`auto_pick`]): the GPU path on `adapter`, or the CPU backend.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AutoPick {
    /// `"gpu"` or `"cpu"`.
    pub backend: &'static str,
    /// The adapter the GPU path opens (`None`: the CPU backend, or an adapter asked for by
    /// name, which the device resolves when it opens).
    pub adapter: Option<AdapterSummary>,
    /// Why, in words (printed by the commands and `samatcher info`).
    pub reason: String,
}

impl AutoPick {
    pub fn gpu(&self) -> bool {
        self.backend == "gpu"
    }
}

/// Where `choice` asks for an adapter or backend by name: `--backend` / `--adapter` or
/// `SAMATCHER_BACKEND` / `SAMATCHER_ADAPTER` (the flags were merged into `choice`).
pub fn named(choice: &AdapterChoice) -> Option<String> {
    let mut parts = Vec::new();
    if let Some(b) = &choice.backend {
        parts.push(format!("backend {b:?}"));
    }
    if let Some(a) = &choice.adapter {
        parts.push(format!("adapter `{a}`"));
    }
    (!parts.is_empty()).then(|| parts.join(", "))
}

/// The one rule of `auto` (the bindings' `Device::Auto`, the command line without `--cpu` /
/// `--gpu`): a real GPU adapter (any wgpu device type but `Cpu`), else the CPU backend, which
/// runs the model 10–60× faster than a software rasteriser (lavapipe/llvmpipe). A CPU adapter
/// runs only when asked for by name (`choice` names a backend or adapter: flags or
/// `SAMATCHER_BACKEND` / `SAMATCHER_ADAPTER`), or through the explicit GPU path (`--gpu`,
/// device `"gpu"`, which does not come here).
pub fn auto_pick(choice: &AdapterChoice) -> Result<AutoPick> {
    if let Some(n) = named(choice) {
        return Ok(AutoPick {
            backend: "gpu",
            adapter: None,
            reason: format!("asked for by name ({n})"),
        });
    }
    if Precision::resolve(choice.precision)? == Precision::Bf16 {
        return Ok(AutoPick {
            backend: "cpu",
            adapter: None,
            reason: "precision bf16 runs on the CPU backend".into(),
        });
    }
    let adapters = candidates(choice)?;
    let list: Vec<(wgpu::DeviceType, AdapterSummary)> = adapters
        .iter()
        .enumerate()
        .map(|(i, a)| (a.get_info().device_type, summary(i, a)))
        .collect();
    Ok(auto_from(&list, best(&adapters)))
}

/// [`auto_pick`] over enumerated adapters (`best`: the default choice's index).
fn auto_from(adapters: &[(wgpu::DeviceType, AdapterSummary)], best: Option<usize>) -> AutoPick {
    let Some(b) = best else {
        return AutoPick {
            backend: "cpu",
            adapter: None,
            reason: "no GPU adapter enumerates".into(),
        };
    };
    let (ty, s) = &adapters[b];
    let s = s.clone();
    if *ty == wgpu::DeviceType::Cpu {
        let names: Vec<String> = adapters
            .iter()
            .map(|(_, s)| format!("{}, {}", s.name, s.backend))
            .collect();
        return AutoPick {
            backend: "cpu",
            adapter: None,
            reason: format!(
                "only CPU adapters: {}; a software rasteriser runs the model 10-60x slower than \
                 the CPU backend (--gpu, --adapter/--backend, SAMATCHER_ADAPTER/_BACKEND or \
                 device \"gpu\" use it anyway)",
                names.join("; ")
            ),
        };
    }
    let reason = format!(
        "GPU adapter [{b}] {} ({}, {})",
        s.name, s.backend, s.device_type
    );
    AutoPick {
        backend: "gpu",
        adapter: Some(s),
        reason,
    }
}

/// Features we use when the adapter has them.
pub const WANTED_FEATURES: wgpu::Features = wgpu::Features::SHADER_F16
    .union(wgpu::Features::SUBGROUP)
    .union(wgpu::Features::TIMESTAMP_QUERY)
    .union(wgpu::Features::IMMEDIATES)
    .union(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX);

/// One cooperative-matrix configuration the adapter reports
/// (`Adapter::cooperative_matrix_properties()`): `C (m×n) += A (m×k) · B (k×n)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct CoopConfig {
    pub m: u32,
    pub n: u32,
    pub k: u32,
    /// Element type of A and B (`f16`, `f32`, `i32`, `u32`).
    pub ab: &'static str,
    /// Element type of C and the result.
    pub cr: &'static str,
    pub saturating: bool,
}

fn scalar_name(t: wgpu::CooperativeScalarType) -> &'static str {
    match t {
        wgpu::CooperativeScalarType::F32 => "f32",
        wgpu::CooperativeScalarType::F16 => "f16",
        wgpu::CooperativeScalarType::I32 => "i32",
        wgpu::CooperativeScalarType::U32 => "u32",
    }
}

impl std::fmt::Display for CoopConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}x{}x{} {}->{}{}",
            self.m,
            self.n,
            self.k,
            self.ab,
            self.cr,
            if self.saturating { " sat" } else { "" }
        )
    }
}

impl DeviceInfo {
    /// The square f16→f32 cooperative-matrix size the coop GEMM uses (16 preferred over 8),
    /// when the device has cooperative matrices, f16 shaders and such a configuration.
    pub fn coop_f16_size(&self) -> Option<u32> {
        if !self.cooperative_matrix || !self.shader_f16 {
            return None;
        }
        [16u32, 8].into_iter().find(|&s| {
            self.coop_configs
                .iter()
                .any(|c| c.m == s && c.n == s && c.k == s && c.ab == "f16" && c.cr == "f32")
        })
    }

    /// Why the coop GEMM cannot run here (`None` when it can).
    pub fn coop_unsupported(&self) -> Option<String> {
        if !self.cooperative_matrix {
            return Some("no EXPERIMENTAL_COOPERATIVE_MATRIX".into());
        }
        if !self.shader_f16 {
            return Some("no SHADER_F16".into());
        }
        if self.coop_f16_size().is_none() {
            return Some("no 8x8x8 or 16x16x16 f16->f32 configuration".into());
        }
        if !self.subgroups
            || self.subgroup_min_size != self.subgroup_max_size
            || self.subgroup_min_size == 0
        {
            return Some(format!(
                "subgroup size not fixed ({}..{})",
                self.subgroup_min_size, self.subgroup_max_size
            ));
        }
        None
    }
}

/// What the device was granted.
#[derive(Clone, Debug, serde::Serialize)]
pub struct DeviceInfo {
    pub adapter: AdapterSummary,
    pub shader_f16: bool,
    pub subgroups: bool,
    pub subgroup_min_size: u32,
    pub subgroup_max_size: u32,
    pub timestamps: bool,
    /// How kernels receive their parameters.
    pub params: ParamsVia,
    /// The adapter's uniform-buffer offset alignment (the parameter ring's stride unit).
    pub uniform_offset_alignment: u32,
    /// `EXPERIMENTAL_COOPERATIVE_MATRIX` granted.
    pub cooperative_matrix: bool,
    /// The adapter's cooperative-matrix configurations.
    pub coop_configs: Vec<CoopConfig>,
    pub max_storage_binding: u64,
    pub max_buffer_size: u64,
    pub max_workgroup_storage: u32,
    pub max_invocations_per_workgroup: u32,
    pub max_workgroups_per_dim: u32,
    pub max_immediate_size: u32,
    pub storage_offset_alignment: u32,
    pub max_storage_buffers_per_stage: u32,
    /// GEMM variant forced by the adapter choice, if any.
    pub gemm_override: Option<GemmChoice>,
    /// Attention variant forced by the adapter choice, if any.
    pub attn_override: Option<AttnChoice>,
    /// The model's precision on this device.
    pub precision: Precision,
}

pub(crate) struct Opened {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: DeviceInfo,
    pub lost: Arc<Mutex<Option<String>>>,
    pub uncaptured: Arc<Mutex<Option<String>>>,
}

pub(crate) fn open(choice: &AdapterChoice) -> Result<Opened> {
    #[cfg(not(target_arch = "wasm32"))]
    return pollster::block_on(open_async(choice));
    #[cfg(target_arch = "wasm32")]
    {
        let _ = choice;
        Err(browser_is_async())
    }
}

/// Opens the device (see [`open`]); the browser answers adapter and device requests
/// asynchronously, so this is the core and native blocks on it.
pub(crate) async fn open_async(choice: &AdapterChoice) -> Result<Opened> {
    let backends = choice.backend.unwrap_or(wgpu::Backends::all());
    let (gemm_override, attn_override, via) = (choice.gemm, choice.attn, choice.params);
    let precision = Precision::resolve(choice.precision)?;
    if precision == Precision::Bf16 {
        // Refused before any adapter is enumerated (see `check_device`).
        let what = choice
            .adapter
            .as_ref()
            .map_or("any".into(), |a| a.to_string());
        precision.check_device(&what, true)?;
    }
    let adapters = candidates_async(choice).await?;
    if adapters.is_empty() {
        return Err(Error::NoAdapter(format!(
            " for backends {backends:?} (on Debian: apt-get install mesa-vulkan-drivers libvulkan1 for the lavapipe CPU Vulkan driver)"
        )));
    }
    let idx = match &choice.adapter {
        Some(AdapterSel::Index(i)) => {
            if *i >= adapters.len() {
                return Err(Error::NoAdapter(format!(
                    ": adapter index {i} requested but only {} enumerate",
                    adapters.len()
                )));
            }
            *i
        }
        Some(AdapterSel::Name(sel)) => {
            let low = sel.to_ascii_lowercase();
            adapters
                .iter()
                .position(|a| a.get_info().name.to_ascii_lowercase().contains(&low))
                .ok_or_else(|| {
                    let names: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
                    Error::NoAdapter(format!(
                        " matching `{sel}` (available: {})",
                        names.join(", ")
                    ))
                })?
        }
        None => best(&adapters).unwrap_or(0),
    };
    let adapter = &adapters[idx];
    let mut feats = adapter.features() & WANTED_FEATURES;
    feats |= adapter.features() & super::pcache::FEATURE;
    let alim = adapter.limits();
    let has_immediates =
        feats.contains(wgpu::Features::IMMEDIATES) && alim.max_immediate_size >= IMMEDIATE_BYTES;
    let via = match via {
        Some(ParamsVia::Immediate) if !has_immediates => {
            return Err(Error::Device(format!(
                "SAMATCHER_PARAMS=immediate: adapter `{}` lacks immediate data (push constants) of at least {IMMEDIATE_BYTES} bytes",
                adapter.get_info().name
            )))
        }
        Some(v) => v,
        None if has_immediates => ParamsVia::Immediate,
        None => ParamsVia::Uniform,
    };
    if via == ParamsVia::Uniform {
        feats.remove(wgpu::Features::IMMEDIATES);
    }
    let coop = feats.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX);
    let coop_configs: Vec<CoopConfig> = if coop {
        adapter
            .cooperative_matrix_properties()
            .iter()
            .map(|c| CoopConfig {
                m: c.m_size,
                n: c.n_size,
                k: c.k_size,
                ab: scalar_name(c.ab_type),
                cr: scalar_name(c.cr_type),
                saturating: c.saturating_accumulation,
            })
            .collect()
    } else {
        Vec::new()
    };
    let mut limits = wgpu::Limits::downlevel_defaults();
    limits.max_storage_buffer_binding_size = alim.max_storage_buffer_binding_size;
    limits.max_buffer_size = alim.max_buffer_size;
    limits.max_compute_workgroup_storage_size = alim.max_compute_workgroup_storage_size;
    limits.max_compute_invocations_per_workgroup = alim.max_compute_invocations_per_workgroup;
    limits.max_compute_workgroup_size_x = alim.max_compute_workgroup_size_x;
    limits.max_compute_workgroup_size_y = alim.max_compute_workgroup_size_y;
    limits.max_compute_workgroup_size_z = alim.max_compute_workgroup_size_z;
    limits.max_compute_workgroups_per_dimension = alim.max_compute_workgroups_per_dimension;
    limits.max_storage_buffers_per_shader_stage = alim.max_storage_buffers_per_shader_stage.min(16);
    limits.max_bind_groups = alim.max_bind_groups.min(4);
    limits.min_storage_buffer_offset_alignment = alim.min_storage_buffer_offset_alignment;
    limits.min_uniform_buffer_offset_alignment = alim.min_uniform_buffer_offset_alignment;
    limits.max_uniform_buffer_binding_size = alim.max_uniform_buffer_binding_size;
    if via == ParamsVia::Immediate {
        limits.max_immediate_size = alim.max_immediate_size.min(256);
    } else {
        limits.max_immediate_size = 0;
    }
    let (device, queue) = adapter
        .request_device(&wgpu::DeviceDescriptor {
            label: Some("samatcher"),
            required_features: feats,
            required_limits: limits.clone(),
            // SAFETY: the only experimental feature requested is cooperative matrices, used by one
            // kernel (`gemm_coop`) that is validated against the CPU reference on every adapter
            // that has them (tests/kernels_gpu.rs on the mesa-coop lavapipe).
            experimental_features: if coop {
                unsafe { wgpu::ExperimentalFeatures::enabled() }
            } else {
                wgpu::ExperimentalFeatures::disabled()
            },
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        })
        .await
        .map_err(|e| {
            Error::Device(format!(
                "request_device on `{}`: {e}",
                adapter.get_info().name
            ))
        })?;

    let lost = Arc::new(Mutex::new(None));
    let uncaptured = Arc::new(Mutex::new(None));
    {
        let lost = lost.clone();
        device.set_device_lost_callback(move |reason, msg| {
            if let Ok(mut l) = lost.lock() {
                *l = Some(format!("{reason:?}: {msg}"));
            }
        });
        let unc = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut u) = unc.lock() {
                if u.is_none() {
                    *u = Some(e.to_string());
                }
            }
        }));
    }
    let mut max_binding = limits.max_storage_buffer_binding_size;
    if let Some(o) = choice.max_binding_override {
        max_binding = max_binding.min(o);
    }
    let mut described = summary(idx, adapter);
    if let Some(b) = &choice.browser_info {
        if described.name.trim().is_empty() {
            described.name = b.name();
        }
        if described.device_type == DeviceKind::Other {
            described.device_type = b.kind();
        }
    }
    let info = DeviceInfo {
        adapter: described,
        shader_f16: feats.contains(wgpu::Features::SHADER_F16),
        subgroups: feats.contains(wgpu::Features::SUBGROUP),
        subgroup_min_size: adapter.get_info().subgroup_min_size,
        subgroup_max_size: adapter.get_info().subgroup_max_size,
        timestamps: feats.contains(wgpu::Features::TIMESTAMP_QUERY),
        params: via,
        uniform_offset_alignment: limits.min_uniform_buffer_offset_alignment,
        cooperative_matrix: coop,
        coop_configs,
        max_storage_binding: max_binding,
        max_buffer_size: limits.max_buffer_size,
        max_workgroup_storage: limits.max_compute_workgroup_storage_size,
        max_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
        max_workgroups_per_dim: limits.max_compute_workgroups_per_dimension,
        max_immediate_size: limits.max_immediate_size,
        storage_offset_alignment: limits.min_storage_buffer_offset_alignment,
        max_storage_buffers_per_stage: limits.max_storage_buffers_per_shader_stage,
        gemm_override,
        attn_override,
        precision,
    };
    precision.check_device(&info.adapter.name, info.shader_f16)?;
    if gemm_override == Some(GemmChoice::Coop) {
        if let Some(why) = info.coop_unsupported() {
            return Err(Error::Device(format!(
                "SAMATCHER_GEMM=coop: adapter `{}` cannot run the cooperative-matrix GEMM ({why})",
                info.adapter.name
            )));
        }
    }
    if attn_override == Some(AttnChoice::Coop) {
        if let Some(why) = info.coop_unsupported() {
            return Err(Error::Device(format!(
                "SAMATCHER_ATTN=coop: adapter `{}` cannot run the cooperative-matrix attention ({why})",
                info.adapter.name
            )));
        }
    }
    Ok(Opened {
        device,
        queue,
        info,
        lost,
        uncaptured,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gl_is_probed_only_when_asked_or_last() {
        let auto = probe_order(&AdapterChoice::default()).unwrap();
        assert_eq!(auto[0], wgpu::Backends::PRIMARY);
        assert!(!auto[0].contains(wgpu::Backends::GL));
        let gl = AdapterChoice {
            backend: Some(wgpu::Backends::GL),
            ..Default::default()
        };
        assert_eq!(probe_order(&gl).unwrap(), vec![wgpu::Backends::GL]);
        let vk = AdapterChoice {
            backend: Some(wgpu::Backends::VULKAN),
            ..Default::default()
        };
        assert_eq!(probe_order(&vk).unwrap(), vec![wgpu::Backends::VULKAN]);
    }

    fn adapter(i: usize, ty: wgpu::DeviceType, name: &str) -> (wgpu::DeviceType, AdapterSummary) {
        (
            ty,
            AdapterSummary {
                index: i,
                name: name.into(),
                backend: "Vulkan".into(),
                device_type: ty.into(),
                driver: String::new(),
            },
        )
    }

    /// The browser's adapter strings: software adapters are CPU adapters (the kernel choices
    /// of SwiftShader natively), GPUs stay `Other`; the name falls back to the other strings.
    #[test]
    fn browser_adapters_are_classified_from_their_info() {
        let info = |vendor: &str, arch: &str, desc: &str, fallback| BrowserAdapterInfo {
            vendor: vendor.into(),
            architecture: arch.into(),
            device: String::new(),
            description: desc.into(),
            fallback,
        };
        let swiftshader = info("google", "swiftshader", "", false);
        assert_eq!(swiftshader.kind(), DeviceKind::Cpu);
        assert_eq!(swiftshader.name(), "google swiftshader");
        assert_eq!(info("", "", "", true).kind(), DeviceKind::Cpu);
        assert_eq!(
            info("microsoft", "", "Microsoft Basic Render Driver", false).kind(),
            DeviceKind::Cpu
        );
        assert_eq!(info("mesa", "LLVMpipe", "", false).kind(), DeviceKind::Cpu);
        let gpu = info("nvidia", "ampere", "NVIDIA GeForce RTX 3080", false);
        assert_eq!(gpu.kind(), DeviceKind::Other);
        assert_eq!(gpu.name(), "NVIDIA GeForce RTX 3080");
        for (v, a) in [
            ("apple", "metal-3"),
            ("intel", "gen-12lp"),
            ("amd", "rdna-3"),
            ("arm", "valhall"),
        ] {
            assert_eq!(info(v, a, "", false).kind(), DeviceKind::Other, "{v} {a}");
        }
    }

    /// `auto`: a real GPU adapter, else the CPU backend; a CPU adapter only when named.
    #[test]
    fn auto_takes_a_real_gpu_else_the_cpu_backend() {
        use wgpu::DeviceType as T;
        let none = auto_from(&[], None);
        assert!(
            !none.gpu() && none.reason.contains("no GPU adapter"),
            "{none:?}"
        );
        let lvp = [adapter(0, T::Cpu, "llvmpipe")];
        let p = auto_from(&lvp, Some(0));
        assert!(!p.gpu() && p.adapter.is_none(), "{p:?}");
        assert!(
            p.reason.contains("llvmpipe") && p.reason.contains("--gpu"),
            "{p:?}"
        );
        let both = [
            adapter(0, T::Cpu, "llvmpipe"),
            adapter(1, T::DiscreteGpu, "H100"),
        ];
        let p = auto_from(&both, Some(1));
        assert!(p.gpu() && p.adapter.as_ref().unwrap().index == 1, "{p:?}");
        assert!(p.reason.contains("H100"), "{p:?}");
        // GL reports many real GPUs as `Other`: a GPU, ranked above CPU adapters.
        let gl = [
            adapter(0, T::Other, "Mesa Intel"),
            adapter(1, T::Cpu, "llvmpipe"),
        ];
        assert!(auto_from(&gl, Some(0)).gpu());
        // Named (flags or environment): the GPU path, whatever the adapter is.
        let named = AdapterChoice {
            adapter: Some(AdapterSel::parse("llvmpipe")),
            ..Default::default()
        };
        let p = auto_pick(&named).unwrap();
        assert!(p.gpu() && p.reason.contains("adapter `llvmpipe`"), "{p:?}");
        let named = AdapterChoice {
            backend: Some(wgpu::Backends::VULKAN),
            ..Default::default()
        };
        assert!(auto_pick(&named).unwrap().gpu());
    }

    #[test]
    fn gemm_choice_is_typed_and_unknown_values_are_errors() {
        assert_eq!(GemmChoice::parse("tiled").unwrap(), GemmChoice::Tiled);
        assert_eq!(GemmChoice::parse("Subgroup").unwrap(), GemmChoice::Subgroup);
        let e = GemmChoice::parse("tilde").unwrap_err().to_string();
        assert!(
            e.contains("tilde") && e.contains("tiled, subgroup, simt, direct, coop"),
            "{e}"
        );
        assert_eq!(GemmChoice::parse("COOP").unwrap(), GemmChoice::Coop);
        assert_eq!(GemmChoice::parse("simt").unwrap(), GemmChoice::Simt);
        assert_eq!(GemmChoice::parse("Direct").unwrap(), GemmChoice::Direct);
        for (n, v) in GemmChoice::ALL {
            assert_eq!(v.name(), n);
        }
    }

    #[test]
    fn attn_choice_is_typed_and_unknown_values_are_errors() {
        assert_eq!(AttnChoice::parse("Scalar").unwrap(), AttnChoice::Scalar);
        assert_eq!(AttnChoice::parse("simt").unwrap(), AttnChoice::Simt);
        assert_eq!(AttnChoice::parse("COOP").unwrap(), AttnChoice::Coop);
        assert_eq!(AttnChoice::parse("subgroup").unwrap(), AttnChoice::Subgroup);
        let e = AttnChoice::parse("flash").unwrap_err().to_string();
        assert!(
            e.contains("flash")
                && e.contains("SAMATCHER_ATTN")
                && e.contains("scalar, subgroup, simt, coop"),
            "{e}"
        );
        for (n, v) in AttnChoice::ALL {
            assert_eq!(AttnChoice::parse(n).unwrap(), v);
            assert_eq!(v.name(), n);
        }
    }

    #[test]
    fn precision_parses_and_checks() {
        assert_eq!(Precision::parse("f16").unwrap(), Precision::F16);
        assert_eq!(Precision::parse("F32").unwrap(), Precision::F32);
        assert_eq!(Precision::default(), Precision::F32);
        let e = Precision::parse("fp8").unwrap_err().to_string();
        assert!(e.contains("fp8") && e.contains("f32, f16, bf16"), "{e}");
        let e = Precision::parse_for("half", "SAMATCHER_PRECISION")
            .unwrap_err()
            .to_string();
        assert!(e.contains("SAMATCHER_PRECISION"), "{e}");
        assert_eq!(
            Precision::resolve(Some(Precision::F16)).unwrap(),
            Precision::F16
        );
        // The CPU reference runs f32 only.
        assert!(Precision::F32.check_cpu().is_ok());
        let e = Precision::F16.check_cpu().unwrap_err().to_string();
        assert!(
            e.contains("CPU reference runs f32") && e.contains("bf16"),
            "{e}"
        );
        assert!(Precision::Bf16.check_cpu().is_ok());
        assert_eq!(Precision::parse("BF16").unwrap(), Precision::Bf16);
        // bf16 on a GPU is refused, naming the backend that runs it.
        let e = Precision::Bf16
            .check_device("gpu0", true)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("bf16") && e.contains("CPU backend") && e.contains("gpu0"),
            "{e}"
        );
        // f16 without SHADER_F16 names the missing feature.
        assert!(Precision::F16.check_device("x", true).is_ok());
        assert!(Precision::F32.check_device("x", false).is_ok());
        let e = Precision::F16
            .check_device("weak", false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("SHADER_F16") && e.contains("weak"), "{e}");
    }
}
