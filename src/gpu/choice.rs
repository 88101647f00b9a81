//! The named choices of the model commands and the environment: the model precision
//! (`--precision`, `SAMATCHER_PRECISION`) and the forced GEMM / attention kernels
//! (`SAMATCHER_GEMM`, `SAMATCHER_ATTN`), each parsed from one table of names.

use crate::error::{Error, Result};

/// The precision the model runs in (`--precision`, `SAMATCHER_PRECISION`): one name through
/// every entry point (CLI, C ABI, Python). Each backend runs the precisions it implements and
/// refuses the others with a message naming the one that does; nothing falls back silently.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Everything f32: exact official parity (the default, both backends).
    #[default]
    F32,
    /// GPU: linear and conv weights stored as f16 (converted once at load), read by the GEMM
    /// and conv kernels with f32 accumulation; activations stay f32. Needs `SHADER_F16`; the
    /// coop GEMM serves the linear layers where the adapter has cooperative matrices.
    F16,
    /// CPU: the linear and convolution layers of the trunk and neck, and the trunk's attention
    /// products (`Q·Kᵀ`, `P·V`), take bfloat16 operands (weights rounded once at load and
    /// stored as bf16, half the memory; activations rounded to bf16 as each product reads them)
    /// with f32 accumulation; norms, softmax, RoPE, elementwise ops and the whole pair step
    /// (fuser, decoder) stay f32 (`docs/NUMERICS.md`).
    Bf16,
}

impl Precision {
    pub const ALL: [(&'static str, Precision); 3] = [
        ("f32", Precision::F32),
        ("f16", Precision::F16),
        ("bf16", Precision::Bf16),
    ];

    /// The name as `--precision` spells it.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
            Precision::Bf16 => "bf16",
        }
    }

    /// `f32`, `f16` or `bf16` (case-insensitive); anything else is an error naming `what`.
    pub fn parse_for(s: &str, what: &str) -> Result<Self> {
        Self::ALL
            .iter()
            .find(|(n, _)| n.eq_ignore_ascii_case(s.trim()))
            .map(|&(_, v)| v)
            .ok_or_else(|| {
                let valid: Vec<&str> = Self::ALL.iter().map(|(n, _)| *n).collect();
                Error::Config(format!(
                    "unknown precision `{s}` ({what}; valid: {})",
                    valid.join(", ")
                ))
            })
    }

    pub fn parse(s: &str) -> Result<Self> {
        Self::parse_for(s, "--precision")
    }

    /// `SAMATCHER_PRECISION` (unset or empty: `None`; an unknown value is an error).
    pub fn from_env() -> Result<Option<Self>> {
        match std::env::var("SAMATCHER_PRECISION") {
            Ok(v) if !v.trim().is_empty() => Self::parse_for(&v, "SAMATCHER_PRECISION").map(Some),
            _ => Ok(None),
        }
    }

    /// `flag`, else `SAMATCHER_PRECISION`, else f32.
    pub fn resolve(flag: Option<Self>) -> Result<Self> {
        match flag {
            Some(p) => Ok(p),
            None => Ok(Self::from_env()?.unwrap_or_default()),
        }
    }

    /// Whether the CPU backend runs this precision (f32, bf16).
    pub fn on_cpu(self) -> bool {
        matches!(self, Precision::F32 | Precision::Bf16)
    }

    /// The check of the CPU backend: f32 (the reference) and bf16; f16 is an error.
    pub fn check_cpu(self) -> Result<()> {
        match self {
            Precision::F32 | Precision::Bf16 => Ok(()),
            Precision::F16 => Err(Error::Config(
                "precision f16 is a GPU mode: the CPU reference runs f32, and the CPU backend also bf16 (use --precision f32 or bf16, or a GPU backend)"
                    .into(),
            )),
        }
    }

    /// The check of a device: f16 needs `SHADER_F16`; bf16 is a CPU mode.
    pub fn check_device(self, adapter: &str, shader_f16: bool) -> Result<()> {
        match self {
            Precision::F16 if !shader_f16 => Err(Error::Device(format!(
                "precision f16 needs the SHADER_F16 feature, which adapter `{adapter}` lacks (use --precision f32)"
            ))),
            Precision::Bf16 => Err(Error::Config(format!(
                "precision bf16 runs on the CPU backend only (--cpu); the GPU backend (adapter `{adapter}`) runs f32 or f16"
            ))),
            _ => Ok(()),
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A forced GEMM kernel variant (`SAMATCHER_GEMM`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum GemmChoice {
    /// The workgroup-tile kernel.
    Tiled,
    /// The 8-lane subgroup kernel where the adapter allows it.
    Subgroup,
    /// The GPU-class SIMT kernel (128×128 / 128×64 block tiles, 8×8 / 8×4 outputs per
    /// invocation, vec4 loads, double-buffered workgroup memory) where the shape allows it.
    Simt,
    /// The CPU-adapter kernel without workgroup memory or barriers (4×4 outputs per
    /// invocation from its own vec4 loads) where the shape allows it.
    Direct,
    /// The cooperative-matrix kernel (f16 operands, f32 accumulation): needs
    /// `EXPERIMENTAL_COOPERATIVE_MATRIX`, `SHADER_F16` and an f16→f32 configuration.
    Coop,
}

impl GemmChoice {
    pub const ALL: [(&'static str, GemmChoice); 5] = [
        ("tiled", GemmChoice::Tiled),
        ("subgroup", GemmChoice::Subgroup),
        ("simt", GemmChoice::Simt),
        ("direct", GemmChoice::Direct),
        ("coop", GemmChoice::Coop),
    ];

    /// The variant's name as `SAMATCHER_GEMM` spells it.
    pub fn name(self) -> &'static str {
        choice_name(&Self::ALL, self)
    }

    pub fn parse(s: &str) -> Result<Self> {
        parse_choice(&Self::ALL, s, "GEMM", "SAMATCHER_GEMM")
    }
}

/// The name of `v` in a variant table (`"?"` if absent).
fn choice_name<T: Copy + PartialEq>(all: &[(&'static str, T)], v: T) -> &'static str {
    all.iter()
        .find(|(_, x)| *x == v)
        .map(|(n, _)| *n)
        .unwrap_or("?")
}

/// The variant named `s` (any case, surrounding blanks ignored) in a table of `what` kernel
/// variants forced by the environment variable `var`; an unknown name is an error listing
/// the valid ones.
fn parse_choice<T: Copy>(all: &[(&'static str, T)], s: &str, what: &str, var: &str) -> Result<T> {
    all.iter()
        .find(|(n, _)| n.eq_ignore_ascii_case(s.trim()))
        .map(|&(_, v)| v)
        .ok_or_else(|| {
            let valid: Vec<_> = all.iter().map(|(n, _)| *n).collect();
            Error::Device(format!(
                "unknown {what} variant `{s}` ({var}; valid: {})",
                valid.join(", ")
            ))
        })
}

/// A forced attention kernel variant (`SAMATCHER_ATTN`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum AttnChoice {
    /// One query per invocation, 64 per workgroup (`shaders/attention.wgsl`).
    Scalar,
    /// One 8-lane subgroup per workgroup, scores and P·V shared by broadcast
    /// (`shaders/attention_sg8.wgsl`; CPU adapters with 8-lane subgroups).
    Subgroup,
    /// The flash-attention-2 tile kernel with register-tiled f32 products
    /// (`shaders/attention_simt.wgsl`; GPUs).
    Simt,
    /// The tile kernel with cooperative-matrix products (f16 Q/K/P/V, f32 accumulation and
    /// softmax; `shaders/attention_coop.wgsl`): needs what the coop GEMM needs.
    Coop,
}

impl AttnChoice {
    pub const ALL: [(&'static str, AttnChoice); 4] = [
        ("scalar", AttnChoice::Scalar),
        ("subgroup", AttnChoice::Subgroup),
        ("simt", AttnChoice::Simt),
        ("coop", AttnChoice::Coop),
    ];

    /// The variant's name as `SAMATCHER_ATTN` spells it.
    pub fn name(self) -> &'static str {
        choice_name(&Self::ALL, self)
    }

    pub fn parse(s: &str) -> Result<Self> {
        parse_choice(&Self::ALL, s, "attention", "SAMATCHER_ATTN")
    }
}
