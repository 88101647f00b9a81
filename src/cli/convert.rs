//! The `convert` and `inspect` subcommands (clap argument structs and their entry points), part of the
//! command line ([`crate::cli`]).

use std::io::IsTerminal;
use std::path::PathBuf;

use clap::{Args, ValueEnum};

use crate::convert::{convert, inspect::inspect, ConvertOptions, FloatStorage};
use crate::error::Result;

/// Floating-point storage of the written model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum DtypeArg {
    /// 32-bit floats (bf16/f16 sources widened exactly).
    F32,
    /// 16-bit IEEE halves (rounded to nearest even).
    F16,
}

/// Convert the official PyTorch downloads into one safetensors model file (no Python needed).
#[derive(Debug, Clone, Args)]
pub struct ConvertArgs {
    /// The SAM 2.1-HQ checkpoint (sam2.1_hq_hiera_large.pt); only its image_encoder.* is used.
    #[arg(long, value_name = "SAM2.pt")]
    pub sam2: PathBuf,
    /// The SAMatcher checkpoint; every entry overlays the SAM 2.1-HQ ones.
    #[arg(long, value_name = "SAMATCHER.ckpt")]
    pub samatcher: PathBuf,
    /// Output model file.
    #[arg(short, long, value_name = "OUT.safetensors")]
    pub output: PathBuf,
    /// Model config JSON (default: the official config, built in).
    #[arg(long, value_name = "JSON")]
    pub config: Option<PathBuf>,
    /// Storage type of floating-point tensors.
    #[arg(long, value_enum, default_value_t = DtypeArg::F32)]
    pub dtype: DtypeArg,
    /// Write every merged tensor, not only those the forward uses.
    #[arg(long)]
    pub keep_all: bool,
}

impl ConvertArgs {
    pub fn run(&self) -> Result<()> {
        let opts = ConvertOptions {
            sam2: self.sam2.clone(),
            samatcher: self.samatcher.clone(),
            output: self.output.clone(),
            config: self.config.clone(),
            dtype: match self.dtype {
                DtypeArg::F32 => FloatStorage::F32,
                DtypeArg::F16 => FloatStorage::F16,
            },
            keep_all: self.keep_all,
            progress: std::io::stderr().is_terminal(),
        };
        let report = convert(&opts)?;
        for w in &report.warnings {
            eprintln!("warning: {w}");
        }
        print_stdout(&report)
    }
}

/// List the tensors (name, dtype, shape) and metadata of a checkpoint or model file.
#[derive(Debug, Clone, Args)]
pub struct InspectArgs {
    /// A PyTorch zip checkpoint (.pt/.ckpt) or a safetensors file.
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
}

impl InspectArgs {
    pub fn run(&self) -> Result<()> {
        print_stdout(&inspect(&self.file)?)
    }
}

/// Prints to stdout; a closed pipe (`samatcher inspect f | head`) is not an error.
fn print_stdout(v: &dyn std::fmt::Display) -> Result<()> {
    use std::io::Write;
    match write!(std::io::stdout().lock(), "{v}") {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(crate::error::Error::Other(
            format!("writing to stdout: {e}"),
        )),
        _ => Ok(()),
    }
}
