//! The command line: one module per command group, shared flattened argument groups
//! ([`AdapterArgs`], [`ModelArgs`], [`RegionArgs`], [`OutDirArgs`]); `src/bin/samatcher.rs` only
//! parses and dispatches.

pub mod bench;
pub mod collection;
pub mod convert;
pub mod covis;
pub mod eval;
pub mod forward;
pub mod info;
pub mod matcher_args;
pub mod matching;
pub mod pairs;
pub mod validate;

use std::path::{Path, PathBuf};

use clap::{Args, Parser, Subcommand};

use crate::error::Result;
use crate::gpu::{AdapterChoice, Gpu, Precision};
use crate::model::Config;
use crate::pipeline::engine::{CovisOpts, Loaded};
use crate::source::model::ModelSource;
use crate::source::{GtCovis, RegionSource};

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
/// The commands that run the model choose their backend with [`wants_cpu`].
#[derive(Debug, Args, Clone, Default)]
pub struct AdapterArgs {
    /// Backend: vulkan, metal, dx12, gl or all (names the GPU path: a CPU adapter such as
    /// lavapipe runs only when asked for like this).
    #[arg(long, global = true)]
    pub backend: Option<String>,
    /// Adapter index (see `samatcher info`) or a substring of its name.
    #[arg(long, global = true)]
    pub adapter: Option<String>,
    /// Run the model on the GPU path on the best adapter of any kind, a CPU adapter (lavapipe,
    /// llvmpipe) included. Default (neither --gpu nor --cpu): a real GPU adapter, else the CPU
    /// backend (`samatcher info` says which and why).
    #[arg(long, global = true)]
    pub gpu: bool,
}

/// Whether a command that runs the model uses the CPU backend: `cpu_flag` (`--cpu`,
/// `--model-cpu`, `--cpu-only`) says so; `--gpu` or an adapter / backend named by flag or
/// environment asks for the GPU path; otherwise the `auto` rule of the bindings
/// ([`crate::gpu::device::auto_pick`]: a real GPU adapter, else the CPU backend). The choice
/// and its reason are printed on stderr.
pub fn wants_cpu(cpu_flag: bool, adapter: &AdapterArgs) -> Result<bool> {
    wants_cpu_for(cpu_flag, adapter, None)
}

/// [`wants_cpu`] for a command that runs the model in `precision` (`None`:
/// `SAMATCHER_PRECISION`): auto picks the CPU backend for bf16, which only it runs.
pub fn wants_cpu_for(
    cpu_flag: bool,
    adapter: &AdapterArgs,
    precision: Option<Precision>,
) -> Result<bool> {
    if cpu_flag && adapter.gpu {
        return Err(crate::Error::Input(
            "--gpu and --cpu contradict each other: pass one of them".into(),
        ));
    }
    let (cpu, why) = if cpu_flag {
        (true, "asked for".to_string())
    } else if adapter.gpu {
        (false, "--gpu".to_string())
    } else {
        let p = crate::gpu::device::auto_pick(&gpu_choice(adapter, precision)?)?;
        (!p.gpu(), format!("auto: {}", p.reason))
    };
    eprintln!(
        "backend: {} ({why})",
        if cpu { "CPU" } else { "GPU (wgpu)" }
    );
    Ok(cpu)
}

impl AdapterArgs {
    /// The adapter choice: these flags over the environment's.
    pub fn choice(&self) -> Result<AdapterChoice> {
        AdapterChoice::with_flags(self.backend.as_deref(), self.adapter.as_deref())
    }

    pub fn open(&self) -> Result<Gpu> {
        Gpu::new(&self.choice()?)
    }
}

/// Where a command runs the model: `--cpu`, `--precision` and the adapter flags.
#[derive(Debug, Args, Clone, Default)]
pub struct RunArgs {
    /// Run on the CPU reference backend (default: a real GPU adapter, else the CPU backend;
    /// `--gpu`: the GPU path on any adapter).
    #[arg(long)]
    pub cpu: bool,
    #[command(flatten)]
    pub precision: PrecisionArgs,
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

impl RunArgs {
    /// Whether the CPU backend runs the model ([`wants_cpu_for`]; the choice is printed).
    pub fn wants_cpu(&self) -> Result<bool> {
        wants_cpu_for(self.cpu, &self.adapter, self.precision.precision)
    }
    /// The adapter these flags select, in their precision.
    pub fn choice(&self) -> Result<AdapterChoice> {
        self.precision.choice(&self.adapter)
    }
    /// Opens the backend these flags pick and loads the model file on it.
    pub fn open(&self, model: &Path, config: Option<Config>) -> Result<Loaded> {
        let cpu = self.wants_cpu()?;
        let choice = backend_choice(cpu, &self.adapter, self.precision.precision)?;
        Loaded::open(model, config, cpu, &choice)
    }
}

/// `--precision` of the commands that run the model.
#[derive(Debug, Args, Clone, Default)]
pub struct PrecisionArgs {
    /// Model precision: f32 (exact official parity), f16 (GPU only, needs SHADER_F16: linear
    /// and conv weights stored as f16, activations and accumulation f32) or bf16 (CPU backend
    /// only: the trunk and neck's products on bf16 operands, f32 accumulation, half their weight
    /// memory; the fuser and decoder stay f32). Default: `SAMATCHER_PRECISION`, else f32.
    #[arg(long, value_parser = parse_precision)]
    pub precision: Option<Precision>,
}

fn parse_precision(s: &str) -> std::result::Result<Precision, String> {
    Precision::parse(s).map_err(|e| e.to_string())
}

impl PrecisionArgs {
    /// The adapter choice of `adapter` with this precision.
    pub fn choice(&self, adapter: &AdapterArgs) -> Result<AdapterChoice> {
        gpu_choice(adapter, self.precision)
    }

    /// Opens the adapter in this precision.
    pub fn open(&self, adapter: &AdapterArgs) -> Result<Gpu> {
        Gpu::new(&self.choice(adapter)?)
    }

    /// Checks that the CPU backend can run this precision (f32, bf16).
    pub fn check_cpu(&self) -> Result<()> {
        Precision::resolve(self.precision)?.check_cpu()
    }

    /// The CPU backend in this precision (an error for a GPU-only precision).
    pub fn cpu(&self) -> Result<crate::cpu::Cpu> {
        crate::cpu::Cpu::new().with_precision(Precision::resolve(self.precision)?)
    }
}

/// The adapter choice of `adapter` with `precision` (`None`: `SAMATCHER_PRECISION`).
/// What [`Loaded::open`] needs: on the CPU backend only the precision (the GPU's flags and
/// variables play no part there), else [`gpu_choice`].
fn backend_choice(
    cpu: bool,
    adapter: &AdapterArgs,
    precision: Option<Precision>,
) -> Result<AdapterChoice> {
    if cpu {
        return Ok(AdapterChoice {
            precision,
            ..Default::default()
        });
    }
    gpu_choice(adapter, precision)
}

pub fn gpu_choice(adapter: &AdapterArgs, precision: Option<Precision>) -> Result<AdapterChoice> {
    let mut c = adapter.choice()?;
    c.precision = precision;
    Ok(c)
}

/// `--model` and friends, shared by `eval` and `match`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ModelArgs {
    /// Region source: run the co-visibility model (safetensors model file) on each pair. A real
    /// GPU adapter by default, else the CPU backend (`--gpu`, `--backend` / `--adapter`: the GPU
    /// path on any adapter).
    #[arg(long = "model", conflicts_with_all = ["masks", "gt_covis"])]
    pub model: Option<PathBuf>,
    /// Model config JSON (default: the file's metadata, else the shipped config the weights'
    /// shapes match).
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
    /// The model's precision: f32, f16 (GPU only) or bf16 (CPU only; see `covis --precision`).
    #[arg(long = "precision", requires = "model", value_parser = parse_precision)]
    pub precision: Option<Precision>,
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
        let cpu = wants_cpu_for(self.model_cpu, adapter, self.precision)?;
        let loaded = Loaded::open(
            path,
            cfg,
            cpu,
            &backend_choice(cpu, adapter, self.precision)?,
        )?;
        Ok(Some(crate::with_loaded!(loaded, |e, m| {
            Box::new(ModelSource::new(e, m, opts)) as Box<dyn RegionSource>
        })))
    }
}

/// Where the co-visible region of guided matching comes from (`eval`, `match`): mask folders,
/// the ground truth from depth, or the model ([`ModelArgs`]); none of them = the baseline.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct RegionArgs {
    /// Region source: mask folders written by `covis` (`DIR/<pair key>/mask{0,1}.png +
    /// result.json`; `match` also takes one pair folder).
    #[arg(long, conflicts_with = "gt_covis")]
    pub masks: Option<PathBuf>,
    /// Region source: ground-truth co-visibility from depth + poses (an oracle; K and the pose
    /// come from the pair line).
    #[arg(long)]
    pub gt_covis: bool,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Depth units per metre for `--gt-covis` / IoU (1000 = millimetres).
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f32,
    /// GT patch size (the training loader's 32 px; 1 = per-pixel masks).
    #[arg(long, default_value_t = 32)]
    pub gt_cell: usize,
}

impl RegionArgs {
    /// The region source the flags ask for (`None` = baseline only). `masks` turns the
    /// `--masks` folder into a source; `images` is the root of the pair file's depth maps.
    pub fn source(
        &self,
        images: &Path,
        adapter: &AdapterArgs,
        masks: impl FnOnce(&Path) -> Box<dyn RegionSource>,
    ) -> Result<Option<Box<dyn RegionSource>>> {
        if let Some(d) = &self.masks {
            return Ok(Some(masks(d)));
        }
        if self.gt_covis {
            let mut g = GtCovis::new(images.to_path_buf());
            g.depth_scale = self.depth_scale;
            g.cell = self.gt_cell;
            return Ok(Some(Box::new(g)));
        }
        self.model.source(adapter)
    }
}

/// The progress bar of every command that walks a list (pairs, images): `label` in front, the
/// current item as its message.
pub(crate) fn progress(n: usize, label: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(n as u64);
    if let Ok(s) = indicatif::ProgressStyle::with_template(
        "{prefix:>10} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta} {msg}",
    ) {
        pb.set_style(s.progress_chars("=> "));
    }
    pb.set_prefix(label.to_string());
    pb
}

/// `-o/--out`: an output folder, created if missing and checked writable before any work.
#[derive(clap::Args, Debug, Clone)]
pub struct OutDirArgs {
    /// Output folder (created if missing; must be a writable folder, checked before any work).
    #[arg(short = 'o', long = "out")]
    pub out: PathBuf,
}

impl OutDirArgs {
    /// Creates the folder and checks that it is writable (before anything is computed).
    pub fn prepare(&self) -> Result<&Path> {
        crate::fsutil::prepare_out_dir(&self.out)?;
        Ok(&self.out)
    }
}

#[derive(Debug, Subcommand)]
pub enum Commands {
    /// Adapters, the chosen adapter, granted features and limits.
    Info(info::InfoArgs),
    /// Run every WGSL kernel against its CPU reference on this adapter; non-zero exit on failure.
    Validate(validate::ValidateArgs),
    /// Benchmarks: kernels (`--kernels`) and/or the whole model (`--model`).
    Bench(bench::BenchArgs),
    /// Run the raw model on preprocessed tensors (`input.img0`, `input.img1`).
    Forward(forward::ForwardArgs),
    /// Convert the PyTorch checkpoints (SAM 2.1-HQ + SAMatcher) into one safetensors model file.
    Convert(convert::ConvertArgs),
    /// List the tensors and metadata of a checkpoint or model file.
    Inspect(convert::InspectArgs),
    /// Write a seeded random model file (outputs NOT meaningful: for trying the commands).
    MakeTestModel(convert::MakeTestModelArgs),
    /// Baseline and/or co-visibility-guided matching over a pair file, with the pose metrics.
    Eval(eval::EvalArgs),
    /// Guided matching on one image pair (matches.json, matches.txt, matches.png).
    Match(matching::MatchArgs),
    /// Co-visible regions of an image pair (or a batch of pairs, or a sequence): masks, boxes,
    /// overlay, JSON.
    Covis(covis::CovisArgs),
    /// Per-image embeddings of a folder or list of images into an on-disk cache (read by
    /// `covis --pairs/--sequence --cache DIR`).
    Embed(collection::EmbedArgs),
    /// Pair selection for SfM: score candidate pairs (exhaustive or from retrieval) by their
    /// co-visibility and write an hloc pairs file with a scores TSV.
    Pairs(pairs::PairsArgs),
    /// The whole image-pair pipeline on two bundled images (random tiny model without --model).
    Demo(covis::DemoArgs),
}

/// Runs one parsed command line.
/// When this process started its command (the first call; `run` makes it right after
/// parsing the arguments), for the cold-start figures of `bench` and `covis`.
pub fn process_start() -> std::time::Instant {
    static START: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    *START.get_or_init(std::time::Instant::now)
}

/// A one-line description of the pipeline cache a GPU opened with.
pub fn pipeline_cache_line(gpu: &Gpu) -> String {
    use crate::gpu::pcache::CacheState;
    let (st, file) = gpu.pipeline_cache();
    let f = file
        .map(|p| format!(" {}", p.display()))
        .unwrap_or_default();
    match st {
        CacheState::Disabled(w) => format!("pipeline cache off ({w})"),
        CacheState::Empty => format!("pipeline cache empty (first run, written on exit){f}"),
        CacheState::Loaded(n) => format!("pipeline cache loaded ({n} bytes){f}"),
        CacheState::Ignored(w) => format!("pipeline cache ignored and rebuilt ({w}){f}"),
    }
}

pub fn run(cli: &Cli) -> Result<()> {
    process_start();
    match &cli.command {
        Commands::Info(a) => info::info(a),
        Commands::Validate(a) => validate::validate_cmd(a),
        Commands::Bench(a) => bench::bench(a),
        Commands::Forward(a) => forward::forward(a),
        Commands::Convert(a) => a.run(),
        Commands::Inspect(a) => a.run(),
        Commands::MakeTestModel(a) => a.run(),
        Commands::Eval(a) => eval::run(a),
        Commands::Match(a) => matching::run(a),
        Commands::Covis(a) => covis::run_covis(a),
        Commands::Embed(a) => collection::run_embed(a),
        Commands::Pairs(a) => pairs::run(a),
        Commands::Demo(a) => covis::run_demo(a),
    }
}
