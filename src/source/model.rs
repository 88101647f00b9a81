//! The co-visibility model as a [`RegionSource`] for `samatcher eval` / `samatcher match`
//! (`--model M`): the images the guided pipeline loaded go through the [`Engine`], the result is
//! the soft masks and model boxes at original resolution (refinement happens in the pipeline).

use super::RegionSource;
use crate::backend::Backend;
use crate::cpu::Cpu;
use crate::error::{Error, Result};
use crate::eval::dataset::PairGt;
use crate::gpu::Gpu;
use crate::guide::image::Image;
use crate::guide::region::PairRegion;
use crate::pipeline::engine::{CovisOpts, Engine, Model};
use image::RgbImage;
use std::sync::Mutex;

/// Runs the model through an [`Engine`]; calls are serialised (one forward at a time).
pub struct ModelSource<B: Backend> {
    engine: Engine<B>,
    model: Model<B>,
    opts: CovisOpts,
    lock: Mutex<()>,
}

impl<B: Backend> ModelSource<B> {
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

impl<B: Backend> RegionSource for ModelSource<B>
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
