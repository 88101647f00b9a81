//! `forward`: the raw model on preprocessed tensors, outputs (and intermediates) to safetensors.

use std::path::PathBuf;
use web_time::Instant;

use clap::Args;

use crate::backend::{Backend, TensorLike};
use crate::model::{Config, SamMatcher, WeightFile};
use crate::pipeline::engine::forward_host;
use crate::{Error, Result};

#[derive(Debug, Args)]
pub struct ForwardArgs {
    #[command(flatten)]
    pub run: super::RunArgs,
    /// Model weights (safetensors, official state_dict names).
    #[arg(long)]
    pub model: PathBuf,
    /// Model config JSON (default: the file's metadata, else the official config).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Inputs: a safetensors file with `input.img0` and `input.img1` of shape (B,3,S,S).
    #[arg(long)]
    pub inputs: PathBuf,
    /// Output safetensors file (`output.masks`, `output.boxes0`, `output.boxes1`).
    #[arg(short = 'o', long = "output")]
    pub output: PathBuf,
    /// CPU backend threads (default: `SAMATCHER_THREADS`, else every core).
    #[arg(long, requires = "cpu")]
    pub threads: Option<usize>,
    /// Also write every intermediate (`inter.*`, the golden files' names).
    #[arg(long)]
    pub intermediates: bool,
}

pub(super) fn load_config(path: &Option<PathBuf>) -> Result<Option<Config>> {
    path.as_ref().map(Config::from_json_file).transpose()
}

pub fn forward(a: &ForwardArgs) -> Result<()> {
    crate::fsutil::prepare_out_file(&a.output)?;
    let inputs: Vec<(&str, &std::path::Path)> =
        [("--model", a.model.as_path()), ("--inputs", &a.inputs)]
            .into_iter()
            .chain(a.config.as_deref().map(|c| ("--config", c)))
            .collect();
    crate::fsutil::write::refuse_input_as_output(&a.output, &inputs)?;
    let cpu = a.run.wants_cpu()?;
    if cpu {
        a.run.precision.check_cpu()?;
    }
    let file = WeightFile::open(&a.model)?;
    let cfg = load_config(&a.config)?;
    let inputs = WeightFile::open(&a.inputs)?;
    // Inputs are images as floats: integer or bool tensors are refused, not converted.
    for n in ["input.img0", "input.img1"] {
        if let Some(dt) = inputs.dtype(n).filter(|d| !d.is_float()) {
            return Err(Error::Input(format!(
                "`{}`: {n} is {}, not a float tensor (preprocessed images are f32/f16/bf16)",
                a.inputs.display(),
                dt.safetensors_name()
            )));
        }
    }
    let get = |n: &str| -> Result<crate::model::HostTensor> {
        inputs
            .get(n)?
            .ok_or_else(|| Error::Input(format!("`{}` holds no tensor `{n}`", a.inputs.display())))
    };
    let (i0, i1) = (get("input.img0")?, get("input.img1")?);
    if cpu {
        crate::cpu::init_threads(a.threads)?;
        run_forward(&a.run.precision.cpu()?, &file, cfg, &i0, &i1, a)
    } else {
        run_forward(
            &a.run.precision.open(&a.run.adapter)?,
            &file,
            cfg,
            &i0,
            &i1,
            a,
        )
    }
}

fn run_forward<B: Backend>(
    be: &B,
    file: &WeightFile,
    cfg: Option<Config>,
    i0: &crate::model::HostTensor,
    i1: &crate::model::HostTensor,
    a: &ForwardArgs,
) -> Result<()> {
    let model = SamMatcher::load(be, file, cfg)?;
    let mut inter: Vec<(String, B::Tensor)> = Vec::new();
    let t = Instant::now();
    let out = if a.intermediates {
        let mut hook = |n: &str, t: &B::Tensor| inter.push((n.to_string(), t.clone()));
        forward_host(be, &model, i0, i1, Some(&mut hook))?
    } else {
        forward_host(be, &model, i0, i1, None)?
    };
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    for (n, t) in [
        ("output.masks", out.masks),
        ("output.boxes0", out.boxes0),
        ("output.boxes1", out.boxes1),
    ] {
        tensors.push((n.to_string(), t.shape, t.data));
    }
    let ms = t.elapsed().as_secs_f64() * 1e3;
    for (n, t) in &inter {
        tensors.push((n.clone(), t.shape().to_vec(), be.download(t)?));
    }
    let mut meta = std::collections::HashMap::new();
    meta.insert("backend".to_string(), be.name());
    meta.insert(
        "samatcher.config".to_string(),
        serde_json::to_string(model.config()).unwrap_or_default(),
    );
    let bytes = crate::pipeline::output::f32_safetensors(&tensors, Some(meta))
        .map_err(|e| Error::Other(format!("writing {}: {e}", a.output.display())))?;
    crate::fsutil::write::write_atomic(&a.output, &bytes)?;
    println!(
        "{}: forward {:.1} ms, wrote {} tensors to {}",
        be.name(),
        ms,
        tensors.len(),
        a.output.display()
    );
    Ok(())
}
