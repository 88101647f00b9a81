//! The command line: one module per command group, shared flattened argument groups
//! ([`AdapterArgs`], [`ModelArgs`]); `src/bin/samatcher.rs` only parses and dispatches.

pub mod convert;
pub mod covis;
pub mod device;
pub mod eval;
pub mod matching;

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use crate::error::Result;
use crate::gpu::{AdapterChoice, Gpu};
use crate::model::Config;
use crate::pipeline::engine::{CovisOpts, Engine};
use crate::source::model::ModelSource;
use crate::source::RegionSource;

#[derive(Debug, Parser)]
#[command(
    name = "samatcher",
    version,
    about = "SAMatcher co-visibility model on the GPU (WGSL via wgpu) with a CPU reference backend"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Commands,
}

/// Adapter selection (defaults: env `SAMATCHER_BACKEND`, `SAMATCHER_ADAPTER`; best adapter).
#[derive(Debug, Args, Clone, Default)]
pub struct AdapterArgs {
    /// Backend: vulkan, metal, dx12, gl or all.
    #[arg(long, global = true)]
    pub backend: Option<String>,
    /// Adapter index (see `samatcher info`) or a substring of its name.
    #[arg(long, global = true)]
    pub adapter: Option<String>,
}

impl AdapterArgs {
    /// The adapter choice: these flags over the environment's.
    pub fn choice(&self) -> AdapterChoice {
        AdapterChoice::with_flags(self.backend.clone(), self.adapter.clone())
    }

    pub fn open(&self) -> Result<Gpu> {
        Gpu::new(&self.choice())
    }
}

/// `--model` and friends, shared by `eval` and `match`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ModelArgs {
    /// Region source: run the co-visibility model (safetensors model file) on each pair. GPU by
    /// default (adapter: `--backend` / `--adapter`).
    #[arg(long = "model", conflicts_with_all = ["masks", "gt_covis"])]
    pub model: Option<PathBuf>,
    /// Model config JSON (default: the file's metadata, else the official config).
    #[arg(long = "model-config", requires = "model")]
    pub model_config: Option<PathBuf>,
    /// Run the model on the CPU reference backend.
    #[arg(long = "model-cpu", requires = "model")]
    pub model_cpu: bool,
    /// Model input stride alignment (1, 8 = dloc LoFTR, 16 = dloc DISK).
    #[arg(long = "model-stride", default_value_t = 1)]
    pub model_stride: usize,
    /// Feed the model BGR (what the official DISK / LoFTR pipelines do).
    #[arg(long = "model-bgr")]
    pub model_bgr: bool,
}

impl ModelArgs {
    /// The model source these flags ask for, if any.
    pub fn source(&self, adapter: &AdapterArgs) -> Result<Option<Box<dyn RegionSource>>> {
        let Some(path) = &self.model else {
            return Ok(None);
        };
        let cfg = self
            .model_config
            .as_ref()
            .map(Config::from_json_file)
            .transpose()?;
        let opts = CovisOpts {
            stride: self.model_stride,
            bgr: self.model_bgr,
            ..Default::default()
        };
        Ok(Some(if self.model_cpu {
            let e = Engine::cpu();
            let m = e.load_model(path, cfg)?;
            Box::new(ModelSource::new(e, m, opts))
        } else {
            let e: Engine<Gpu> = Engine::gpu(&adapter.choice())?;
            let m = e.load_model(path, cfg)?;
            Box::new(ModelSource::new(e, m, opts)) as Box<dyn RegionSource>
        }))
    }
}

#[derive(Debug, Subcommand)]
pub enum Commands {
    /// Adapters, the chosen adapter, granted features and limits.
    Info(device::InfoArgs),
    /// Run every WGSL kernel against its CPU reference on this adapter; non-zero exit on failure.
    Validate(device::ValidateArgs),
    /// Benchmarks: kernels (`--kernels`) and/or the whole model (`--model`).
    Bench(device::BenchArgs),
    /// Run the raw model on preprocessed tensors (`input.img0`, `input.img1`).
    Forward(device::ForwardArgs),
    /// Convert the PyTorch checkpoints (SAM 2.1-HQ + SAMatcher) into one safetensors model file.
    Convert(convert::ConvertArgs),
    /// List the tensors and metadata of a checkpoint or model file.
    Inspect(convert::InspectArgs),
    /// Baseline and/or co-visibility-guided matching over a pair file, with the pose metrics.
    Eval(eval::EvalArgs),
    /// Guided matching on one image pair (matches.json, matches.txt, matches.png).
    Match(matching::MatchArgs),
    /// Co-visible regions of an image pair (or a batch of pairs): masks, boxes, overlay, JSON.
    Covis(covis::CovisArgs),
    /// The whole image-pair pipeline on two bundled images (random tiny model without --model).
    Demo(covis::DemoArgs),
}

/// Runs one parsed command line.
pub fn run(cli: &Cli) -> Result<()> {
    match &cli.command {
        Commands::Info(a) => device::info(a),
        Commands::Validate(a) => device::validate_cmd(a),
        Commands::Bench(a) => device::bench(a),
        Commands::Forward(a) => device::forward(a),
        Commands::Convert(a) => a.run(),
        Commands::Inspect(a) => a.run(),
        Commands::Eval(a) => eval::run(a),
        Commands::Match(a) => matching::run(a),
        Commands::Covis(a) => covis::run_covis(a),
        Commands::Demo(a) => covis::run_demo(a),
    }
}
