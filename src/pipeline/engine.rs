//! [`Engine`] (a backend: device, pipelines, buffer pool) and [`Model`] (weights resident on it),
//! both loaded once and serving many calls: two images in, per view the soft mask at original
//! resolution, the logits at model resolution, model and refined boxes, scores and timings.
//!
//! ## Thread-safety
//! `Engine<Gpu>`, `Engine<Cpu>` and their `Model`s are `Send + Sync`. On the GPU every call is
//! serialised by the device (one command stream): concurrent [`Engine::run`] calls are correct
//! but do not overlap, and each one holds its own intermediates, so peak memory grows with the
//! number of callers. For throughput, use one `Engine` + `Model` per thread (or per device); on
//! the CPU backend the ops themselves are parallel (rayon).

use super::postprocess::PairPost;
use crate::backend::{Backend, TensorLike};
use crate::cpu::Cpu;
use crate::decode::{decode_file, Decoded, ImageSourceInfo};
use crate::error::{Error, Result};
use crate::gpu::{AdapterChoice, Gpu, Precision};
use crate::guide::region::RegionOpts;
use crate::model::{Config, Hook, HostTensor, SamMatcher, WeightFile};
use image::RgbImage;
use serde::Serialize;
use std::path::Path;
use web_time::Instant;

/// Per-call options.
#[derive(Clone, Debug)]
pub struct CovisOpts {
    /// Stride alignment of the model input content (1, 8, 16).
    pub stride: usize,
    /// Feed BGR (the official DISK / LoFTR pipelines do).
    pub bgr: bool,
    /// Refinement / degenerate-test constants (MATCHING.md a.1 steps 6–7).
    pub region: RegionOpts,
}

impl Default for CovisOpts {
    fn default() -> Self {
        CovisOpts {
            stride: 1,
            bgr: false,
            region: RegionOpts::default(),
        }
    }
}

/// Wall-clock milliseconds per stage of one call.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Timings {
    /// File decode (0 when decoded images were passed in).
    pub decode_ms: f64,
    pub preprocess_ms: f64,
    pub upload_ms: f64,
    /// The forward pass, until its small outputs are read back (GPU work included):
    /// `embed_ms + pair_ms`.
    pub forward_ms: f64,
    /// Trunk + neck of the two views ([`Engine::embed_many`]; 0 for embeddings reused).
    pub embed_ms: f64,
    /// The pair step: fuser + decoder ([`Engine::pair`]).
    pub pair_ms: f64,
    /// Mask upsampling to the original size + read-back, box mapping, refinement.
    pub postprocess_ms: f64,
    pub total_ms: f64,
}

impl Timings {
    /// Adds the stages of making one embedding ([`Engine::embed_many`]) to this pair's.
    pub fn add_embedding(&mut self, t: &super::embed::EmbedTimings) {
        self.preprocess_ms += t.preprocess_ms;
        self.upload_ms += t.upload_ms;
        self.embed_ms += t.embed_ms;
        self.forward_ms += t.embed_ms;
        self.total_ms += t.preprocess_ms + t.upload_ms + t.embed_ms;
    }
}

/// The result of one pair.
#[derive(Clone, Debug)]
pub struct Covis {
    pub post: PairPost,
    pub timings: Timings,
    /// Source facts per view (only for [`Engine::run_paths`]).
    pub sources: Option<[ImageSourceInfo; 2]>,
}

/// Model metadata for reports.
#[derive(Clone, Debug, Serialize)]
pub struct ModelInfo {
    /// The file (or `random(seed)`).
    pub label: String,
    /// SHA-256 of the model file (hex), `None` for in-memory weights.
    pub sha256: Option<String>,
    pub image_size: usize,
    pub d_model: usize,
}

/// A SAMatcher model with its weights resident on the engine's backend.
pub struct Model<B: Backend> {
    pub net: SamMatcher<B>,
    pub info: ModelInfo,
}

/// A backend plus the calls of the image-pair pipeline.
pub struct Engine<B: Backend> {
    pub be: B,
}

impl Engine<Gpu> {
    /// Opens the adapter `choice` selects (see [`AdapterChoice`]), in `choice.precision`
    /// (`None`: `SAMATCHER_PRECISION`, else f32; f16 needs `SHADER_F16`).
    pub fn gpu(choice: &AdapterChoice) -> Result<Self> {
        Ok(Engine {
            be: Gpu::new(choice)?,
        })
    }
}

impl Engine<Cpu> {
    /// The CPU reference backend.
    pub fn cpu() -> Self {
        Engine { be: Cpu::new() }
    }

    /// The CPU backend for `precision` (`None`: `SAMATCHER_PRECISION`, else f32): f32 (the
    /// reference) or bf16; f16 is an error. The thread pool is sized by `SAMATCHER_THREADS`
    /// if it is set ([`crate::cpu::init_threads`]).
    pub fn cpu_with(precision: Option<Precision>) -> Result<Self> {
        let be = Cpu::new().with_precision(Precision::resolve(precision)?)?;
        crate::cpu::init_threads(None)?;
        Ok(Engine { be })
    }
}

/// An engine with a model loaded on it, on the backend the caller picked: how `embed`,
/// `pairs`, the `--model` region source of `eval`/`match` and [`super::Session`] open a model
/// file ([`crate::with_loaded`] runs generic code on either). `covis`, `demo` and `forward`
/// open the engine first and load (or make) the model after their own checks.
pub enum Loaded {
    Gpu(Engine<Gpu>, Model<Gpu>),
    Cpu(Engine<Cpu>, Model<Cpu>),
}

impl Loaded {
    /// Opens the CPU backend (`cpu`) or the adapter `choice` selects, in `choice.precision`,
    /// and loads the model file `model` (config: `config`, else the file's).
    pub fn open(
        model: &Path,
        config: Option<Config>,
        cpu: bool,
        choice: &AdapterChoice,
    ) -> Result<Loaded> {
        Ok(if cpu {
            let e = Engine::cpu_with(choice.precision)?;
            let m = e.load_model(model, config)?;
            Loaded::Cpu(e, m)
        } else {
            let e = Engine::gpu(choice)?;
            let m = e.load_model(model, config)?;
            Loaded::Gpu(e, m)
        })
    }
}

/// `with_loaded!(loaded, |e, m| body)`: `body` with `e` and `m` bound to the engine and the
/// model of a [`Loaded`] (by value, or by reference for `&loaded`), whichever backend it is.
#[macro_export]
macro_rules! with_loaded {
    ($loaded:expr, |$e:pat_param, $m:pat_param| $body:expr) => {
        match $loaded {
            $crate::pipeline::engine::Loaded::Gpu($e, $m) => $body,
            $crate::pipeline::engine::Loaded::Cpu($e, $m) => $body,
        }
    };
}

impl<B: Backend> Engine<B> {
    pub fn new(be: B) -> Self {
        Engine { be }
    }

    /// Adapter / backend name.
    pub fn adapter(&self) -> String {
        self.be.name()
    }

    /// Loads a model file (config: `config`, else the file's metadata, else the official one).
    pub fn load_model(&self, path: &Path, config: Option<Config>) -> Result<Model<B>> {
        let sha = crate::fsutil::sha256_file(path)?;
        let file = WeightFile::open(path)?;
        let mut m = self.load_weights(&file, config, &path.display().to_string())?;
        m.info.sha256 = Some(sha);
        Ok(m)
    }

    /// Loads opened (or in-memory, e.g. random) weights.
    pub fn load_weights(
        &self,
        file: &WeightFile,
        config: Option<Config>,
        label: &str,
    ) -> Result<Model<B>> {
        let net = SamMatcher::load(&self.be, file, config)?;
        self.be.sync()?;
        let info = ModelInfo {
            label: label.to_string(),
            sha256: None,
            image_size: net.config().image_size,
            d_model: net.config().d_model,
        };
        Ok(Model { net, info })
    }

    /// Runs the pipeline on two decoded RGB8 images (original resolution, EXIF already applied):
    /// both embedded in one batch ([`Engine::embed_stacked`]), then the pair step
    /// ([`Engine::pair_stacked`]) — the path [`Engine::embed`] + [`Engine::pair`] take too,
    /// without splitting and re-stacking the two images' features.
    pub fn run(
        &self,
        model: &Model<B>,
        img0: &RgbImage,
        img1: &RgbImage,
        o: &CovisOpts,
    ) -> Result<Covis> {
        let (both, metas, t) = self.embed_stacked(model, &[img0, img1], o)?;
        let mut c = self.pair_stacked(model, both, [metas[0], metas[1]], o)?;
        c.timings.add_embedding(&t);
        c.timings.add_embedding(&t);
        Ok(c)
    }

    /// Decodes two image files (see [`crate::decode`]) and runs [`Engine::run`].
    pub fn run_paths(
        &self,
        model: &Model<B>,
        path0: &Path,
        path1: &Path,
        o: &CovisOpts,
    ) -> Result<(Covis, [Decoded; 2])> {
        let t = Instant::now();
        let (d0, d1) = rayon::join(|| decode_file(path0), || decode_file(path1));
        let (d0, d1) = (d0?, d1?);
        let dec_ms = t.elapsed().as_secs_f64() * 1e3;
        let mut c = self.run(model, &d0.rgb, &d1.rgb, o)?;
        c.timings.decode_ms = dec_ms;
        c.timings.total_ms += dec_ms;
        c.sources = Some([d0.info.clone(), d1.info.clone()]);
        Ok((c, [d0, d1]))
    }
}

/// The raw model's three outputs on the host, exactly what `samatcher forward` writes:
/// `output.masks (B,2,S/4,S/4)` logits, `output.boxes0/1 (B,4)`.
#[derive(Clone, Debug)]
pub struct RawOutput {
    pub masks: HostTensor,
    pub boxes0: HostTensor,
    pub boxes1: HostTensor,
}

/// The raw model on preprocessed host images `(B,3,S,S)`: NaN/±inf in an input or an output is
/// an error; `hook` receives every intermediate (see [`SamMatcher::forward_with`]). The one
/// path of `samatcher forward`, the C ABI's `samatcher_forward` and Python's `Model.forward`.
pub fn forward_host<B: Backend>(
    be: &B,
    net: &SamMatcher<B>,
    img0: &HostTensor,
    img1: &HostTensor,
    hook: Option<Hook<'_, B::Tensor>>,
) -> Result<RawOutput> {
    if img0.shape != img1.shape {
        return Err(Error::Input(format!(
            "img0 has shape {:?} and img1 {:?}: the two inputs must have the same shape",
            img0.shape, img1.shape
        )));
    }
    crate::finite::check_values("input.img0", &img0.data)?;
    crate::finite::check_values("input.img1", &img1.data)?;
    for (n, t) in [("img0", img0), ("img1", img1)] {
        net.check_image_shape(n, &t.shape)?;
        if t.data.len() != t.shape.iter().product::<usize>() {
            return Err(Error::Input(format!(
                "{n} holds {} values for shape {:?}",
                t.data.len(),
                t.shape
            )));
        }
    }
    // Both views as one upload `(2B, 3, S, S)`, view 0 first: the model runs them as one batch.
    let mut shape = img0.shape.clone();
    shape[0] *= 2;
    let mut both = Vec::with_capacity(img0.data.len() + img1.data.len());
    both.extend_from_slice(&img0.data);
    both.extend_from_slice(&img1.data);
    let x = be.upload(&shape, &both)?;
    drop(both);
    let out = net.forward_stacked(be, &x, hook)?;
    let get = |n: &str, t: &B::Tensor| -> Result<HostTensor> {
        let d = be.download(t)?;
        crate::finite::check_values(&format!("the model's {n}"), &d)?;
        Ok(HostTensor::new(t.shape().to_vec(), d))
    };
    Ok(RawOutput {
        masks: get("output.masks", &out.masks)?,
        boxes0: get("output.boxes0", &out.boxes0)?,
        boxes1: get("output.boxes1", &out.boxes1)?,
    })
}
