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

/// Write a seeded random model file: every weight under its official name, the config in the
/// metadata. Its masks and boxes are NOT meaningful: it is for trying the commands, tests and
/// benchmarks (the same weights as `demo` without `--model` and `bench --model random`).
#[derive(Debug, Clone, Args)]
pub struct MakeTestModelArgs {
    /// Output model file.
    #[arg(short, long, value_name = "OUT.safetensors")]
    pub output: PathBuf,
    /// Model config JSON (default: the shipped tiny config, configs/tiny.json: 256² input).
    #[arg(long, value_name = "JSON")]
    pub config: Option<PathBuf>,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// The fuser's single blocks with cosine attention (`logit_scale` keys), as the official
    /// code runs without flash-attn; default: dot product.
    #[arg(long)]
    pub cosine_fuser: bool,
}

impl MakeTestModelArgs {
    pub fn run(&self) -> Result<()> {
        use crate::model::{random::random_weights, Config, SingleAttn};
        let (cfg, which) = match &self.config {
            Some(p) => (Config::from_json_file(p)?, p.display().to_string()),
            None => (Config::shipped("tiny")?, "configs/tiny.json".to_string()),
        };
        let single = if self.cosine_fuser {
            SingleAttn::Cosine
        } else {
            SingleAttn::Dot
        };
        let f = random_weights(&cfg, self.seed, single)?;
        let n = f.names().count();
        let bytes = super::bench::write_weights(&f, &self.output)?;
        println!(
            "wrote {}: {n} tensors, {:.1} MB, seeded random weights (seed {}), config {which} \
             (image {}, d_model {}; in the metadata)",
            self.output.display(),
            bytes as f64 / 1e6,
            self.seed,
            cfg.image_size,
            cfg.d_model
        );
        println!(
            "NOTE: random weights: its masks and boxes are NOT meaningful (for trying the \
             commands and tests; for real masks convert the official checkpoints: README, \
             \"Get a model\")"
        );
        Ok(())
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
