//! The co-visibility model as a [`RegionSource`] for `samatcher eval` / `samatcher match`
//! (`--model M`): the images the guided pipeline loaded go through the [`Engine`], the result is
//! the soft masks and model boxes at original resolution (refinement happens in the pipeline).

use super::RegionSource;
use crate::cpu::Cpu;
use crate::error::{Error, Result};
use crate::eval::dataset::PairGt;
use crate::gpu::{AdapterChoice, Gpu};
use crate::guide::image::Image;
use crate::guide::region::PairRegion;
use crate::model::Config;
use crate::pipeline::engine::{CovisOpts, Engine, EngineBackend, Model};
use image::RgbImage;
use std::path::PathBuf;
use std::sync::Mutex;

/// `--model` and friends, shared by `eval` and `match`.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct ModelArgs {
    /// Region source: run the co-visibility model (safetensors model file) on each pair. GPU by
    /// default (adapter from SAMATCHER_BACKEND / SAMATCHER_ADAPTER).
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
    pub fn source(&self) -> Result<Option<Box<dyn RegionSource>>> {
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
            let e: Engine<Gpu> = Engine::gpu(&AdapterChoice::from_env())?;
            let m = e.load_model(path, cfg)?;
            Box::new(ModelSource::new(e, m, opts)) as Box<dyn RegionSource>
        }))
    }
}

/// Runs the model through an [`Engine`]; calls are serialised (one forward at a time).
pub struct ModelSource<B: EngineBackend> {
    engine: Engine<B>,
    model: Model<B>,
    opts: CovisOpts,
    lock: Mutex<()>,
}

impl<B: EngineBackend> ModelSource<B> {
    pub fn new(engine: Engine<B>, model: Model<B>, opts: CovisOpts) -> Self {
        ModelSource {
            engine,
            model,
            opts,
            lock: Mutex::new(()),
        }
    }
}

/// Planar [0, 1] image (1 or 3 channels) → RGB8 (`round(v·255)`, exact for images read as u8).
pub fn image_to_rgb8(img: &Image) -> Result<RgbImage> {
    let (w, h) = (img.w(), img.h());
    if w == 0 || h == 0 || !(img.channels.len() == 1 || img.channels.len() == 3) {
        return Err(Error::Input(format!(
            "image {w}×{h} with {} channels: need 1 or 3 channels and a positive size",
            img.channels.len()
        )));
    }
    let q = |v: f32| (v * 255.0).round().clamp(0.0, 255.0) as u8;
    let n = img.channels.len();
    Ok(RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let i = y as usize * w + x as usize;
        image::Rgb([0, 1, 2].map(|c| q(img.channels[c.min(n - 1)].data[i])))
    }))
}

impl<B: EngineBackend> RegionSource for ModelSource<B>
where
    Model<B>: Send + Sync,
{
    fn name(&self) -> String {
        "model".into()
    }
    fn region(&self, _pair: &PairGt, img0: &Image, img1: &Image) -> Result<PairRegion> {
        let (a, b) = (image_to_rgb8(img0)?, image_to_rgb8(img1)?);
        let _g = self.lock.lock().unwrap_or_else(|e| e.into_inner());
        let c = self.engine.run(&self.model, &a, &b, &self.opts)?;
        let [v0, v1] = c.post.views;
        Ok(PairRegion {
            boxes: [v0.model_box, v1.model_box],
            soft: [v0.soft, v1.soft],
        })
    }
}

#[allow(dead_code)]
fn _assert_sync() {
    fn f<T: Send + Sync>() {}
    f::<ModelSource<Gpu>>();
    f::<ModelSource<Cpu>>();
}
