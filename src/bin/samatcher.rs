//! `samatcher` command-line tool.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use clap::{Args, Parser, Subcommand};

use samatcher::backend::{Backend, TensorLike};
use samatcher::cpu::Cpu;
use samatcher::model::{Config, SamMatcher, WeightFile};
use samatcher::{Error, Result};

#[derive(Parser)]
#[command(
    name = "samatcher",
    version,
    about = "SAMatcher co-visibility model (GPU via WGSL, CPU reference)"
)]
struct Cli {
    #[command(subcommand)]
    command: Commands,
}

#[derive(Subcommand)]
enum Commands {
    /// Run the model on preprocessed inputs (`input.img0`, `input.img1` of shape (B,3,S,S)
    /// in a safetensors file) and write `output.masks`, `output.boxes0`, `output.boxes1`.
    Forward(ForwardArgs),
}

#[derive(Args)]
struct ForwardArgs {
    /// Model weights (safetensors, official state_dict names).
    #[arg(long)]
    model: PathBuf,
    /// Model config JSON (default: the file's metadata, else the official config).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Inputs: a safetensors file holding `input.img0` and `input.img1` (or `img0`, `img1`).
    #[arg(long)]
    inputs: PathBuf,
    /// Output safetensors file.
    #[arg(short = 'o', long = "output")]
    output: PathBuf,
    /// Run on the CPU reference backend.
    #[arg(long)]
    cpu: bool,
    /// Also write every intermediate (`inter.*`, the golden files' names).
    #[arg(long)]
    intermediates: bool,
    /// Run the forward this many times and report the timings (the last result is written).
    #[arg(long, default_value_t = 1)]
    repeat: usize,
}

/// A named host tensor to write.
struct Named {
    name: String,
    shape: Vec<usize>,
    data: Vec<f32>,
}

fn input_tensor<B: Backend>(be: &B, file: &WeightFile, names: &[&str]) -> Result<B::Tensor> {
    for n in names {
        if let Some(t) = file.get(n)? {
            return be.upload(&t.shape, &t.data);
        }
    }
    Err(Error::Input(format!(
        "{}: none of {names:?} found",
        file.label()
    )))
}

/// The forward subcommand, generic over the backend.
fn run_forward<B: Backend>(be: &B, a: &ForwardArgs) -> Result<Vec<Named>> {
    let cfg = a.config.as_ref().map(Config::from_json_file).transpose()?;
    let t0 = Instant::now();
    let model = {
        let file = WeightFile::open(&a.model)?;
        SamMatcher::load(be, &file, cfg)?
    };
    log::info!(
        "loaded {} on {} in {:.2}s",
        a.model.display(),
        be.name(),
        t0.elapsed().as_secs_f64()
    );
    let inputs = WeightFile::open(&a.inputs)?;
    let img0 = input_tensor(be, &inputs, &["input.img0", "img0"])?;
    let img1 = input_tensor(be, &inputs, &["input.img1", "img1"])?;
    drop(inputs);
    let mut out_tensors = Vec::new();
    let mut last = None;
    for run in 0..a.repeat.max(1) {
        let keep = a.intermediates && run + 1 == a.repeat.max(1);
        let t = Instant::now();
        let mut inter: Vec<(String, B::Tensor)> = Vec::new();
        let out = if keep {
            let mut hook = |n: &str, t: &B::Tensor| inter.push((n.to_string(), t.clone()));
            model.forward_with(be, &img0, &img1, Some(&mut hook))?
        } else {
            model.forward(be, &img0, &img1)?
        };
        be.sync()?;
        log::info!("forward {}: {:.3}s", run + 1, t.elapsed().as_secs_f64());
        if keep {
            for (n, t) in inter {
                out_tensors.push(Named {
                    name: n,
                    shape: t.shape().to_vec(),
                    data: be.download(&t)?,
                });
            }
        }
        last = Some(out);
    }
    let out = last.ok_or_else(|| Error::Other("no forward was run".into()))?;
    for (n, t) in [
        ("output.masks", &out.masks),
        ("output.boxes0", &out.boxes0),
        ("output.boxes1", &out.boxes1),
    ] {
        out_tensors.push(Named {
            name: n.to_string(),
            shape: t.shape().to_vec(),
            data: be.download(t)?,
        });
    }
    let mut meta = HashMap::new();
    meta.insert("samatcher.config".to_string(), model.config().to_json());
    meta.insert("backend".to_string(), be.name());
    write_safetensors(&a.output, out_tensors.iter(), meta)?;
    Ok(out_tensors)
}

fn write_safetensors<'a>(
    path: &std::path::Path,
    tensors: impl Iterator<Item = &'a Named>,
    meta: HashMap<String, String>,
) -> Result<()> {
    let bytes: BTreeMap<&str, (Vec<u8>, &[usize])> = tensors
        .map(|t| {
            (
                t.name.as_str(),
                (
                    t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                    t.shape.as_slice(),
                ),
            )
        })
        .collect();
    let views = bytes
        .iter()
        .map(|(n, (b, s))| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.to_vec(), b)
                .map(|v| (*n, v))
                .map_err(|e| Error::Other(format!("tensor `{n}`: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    safetensors::serialize_to_file(views, Some(meta), path)
        .map_err(|e| Error::Other(format!("cannot write {}: {e}", path.display())))
}

fn forward(a: &ForwardArgs) -> Result<()> {
    if a.repeat == 0 {
        return Err(Error::Input("--repeat must be at least 1".into()));
    }
    if !a.cpu {
        return Err(Error::Other(
            "this build has no GPU backend; rerun with --cpu".into(),
        ));
    }
    let cpu = Cpu::new();
    let written = run_forward(&cpu, a)?;
    // Stage marks of every run, in order (the last one also covers writing the output).
    for (label, secs) in cpu.take_stage_times() {
        log::info!("  stage {label}: {secs:.3}s");
    }
    log::info!("wrote {} tensors to {}", written.len(), a.output.display());
    Ok(())
}

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    let cli = Cli::parse();
    let r = match &cli.command {
        Commands::Forward(a) => forward(a),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
