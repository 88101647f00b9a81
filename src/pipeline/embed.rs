//! Per-image embeddings: an image's pair-independent features (the trunk + neck outputs, MODEL.md
//! §1: nothing before the fuser mixes the two views) with what the pair step needs of the image,
//! made once and paired many times. [`Engine::run`] is [`Engine::embed_many`] of the two images
//! followed by [`Engine::pair`], so every entry point runs one path.
//!
//! An [`Embedding`] records what it was computed with ([`EmbedKey`]: the model's and config's
//! SHA-256, preprocessing, precision, engine version, the image's content hash): two embeddings
//! pair only when all but the image match this engine's model and options, and a saved one
//! ([`save_embedding`]) loads only where all of them match ([`load_embedding`]).

use super::engine::{Covis, CovisOpts, Engine, Model, Timings};
use super::postprocess::{postprocess, PairPost};
use super::preprocess::{preprocess, PreOpts};
use crate::backend::{Backend, TensorLike};
use crate::error::{Error, Result};
use crate::guide::region::InputMeta;
use crate::model::Features;
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use web_time::Instant;

/// A pair's post-processed result checked for non-finite values, with its stage times
/// (`t0`: the pair step began, `t1`: its outputs were read back, now: post-processed).
fn finish_pair(post: PairPost, t0: Instant, t1: Instant) -> Result<Covis> {
    for (v, r) in post.views.iter().enumerate() {
        crate::finite::check_values(
            &format!("the model's mask logits of view {v}"),
            &r.logits.data,
        )?;
        crate::finite::check_values(&format!("the model's box of view {v}"), &r.box_input)?;
    }
    let t2 = Instant::now();
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    Ok(Covis {
        post,
        timings: Timings {
            pair_ms: ms(t0, t1),
            forward_ms: ms(t0, t1),
            postprocess_ms: ms(t1, t2),
            total_ms: ms(t0, t2),
            ..Default::default()
        },
        sources: None,
    })
}

impl Engine<crate::gpu::Gpu> {
    /// [`Engine::run`] with the read-back awaited: the browser's path, where readback is
    /// asynchronous only. The same embedding and pair step on the GPU; the outputs are read
    /// back and post-processed by the CPU reference (the same upsampling semantics as the
    /// backend's `upsample_mask`).
    pub async fn run_async(
        &self,
        model: &Model<crate::gpu::Gpu>,
        img0: &RgbImage,
        img1: &RgbImage,
        o: &CovisOpts,
    ) -> Result<Covis> {
        let (both, metas, mut t) = self.embed_stacked(model, &[img0, img1], o)?;
        // The browser does not block in `embed_stacked`: the embedding's GPU time ends here.
        let w = Instant::now();
        self.be.wait_async().await?;
        t.embed_ms += w.elapsed().as_secs_f64() * 1e3 / 2.0;
        let t0 = Instant::now();
        let out = model.net.pair(&self.be, &both, None)?;
        drop(both);
        let cpu = crate::cpu::Cpu::new();
        let gpu = &self.be;
        let fetch = async |t: &crate::gpu::GpuTensor| -> Result<crate::cpu::CpuTensor> {
            cpu.upload(t.shape(), &gpu.download_f32_async(t).await?)
        };
        let host = crate::model::Output::<crate::cpu::Cpu> {
            masks: fetch(&out.masks).await?,
            boxes0: fetch(&out.boxes0).await?,
            boxes1: fetch(&out.boxes1).await?,
            iou: fetch(&out.iou).await?,
            stability: fetch(&out.stability).await?,
            mask_index: fetch(&out.mask_index).await?,
            obj_score: match &out.obj_score {
                Some(t) => Some(fetch(t).await?),
                None => None,
            },
        };
        drop(out);
        let t1 = Instant::now();
        let post = postprocess(&cpu, &host, &[metas[0], metas[1]], &o.region)?;
        let mut c = finish_pair(post, t0, t1)?;
        c.timings.add_embedding(&t);
        c.timings.add_embedding(&t);
        Ok(c)
    }
}

/// What the embeddings of one engine, model and options have in common: two embeddings can be
/// paired only when these are equal.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunKey {
    pub model_sha256: Option<String>,
    pub model_label: String,
    pub config_sha256: String,
    pub image_size: usize,
    pub stride: usize,
    pub bgr: bool,
    pub precision: String,
    pub version: String,
}

/// What one embedding was computed with: the run and the image's content hash (SHA-256 of
/// the file's bytes; of the RGB8 pixels and size for in-memory images).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EmbedKey {
    pub run: RunKey,
    pub image_sha256: String,
}

/// Wall-clock milliseconds of making one embedding (a share of a batch's when several were made
/// together).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct EmbedTimings {
    pub preprocess_ms: f64,
    pub upload_ms: f64,
    /// Trunk + neck, until their outputs are complete.
    pub embed_ms: f64,
}

/// An image's pair-independent features (module docs). On the GPU it holds device memory
/// while alive.
pub struct Embedding<B: Backend> {
    /// The neck's outputs for this image, batch 1.
    pub feats: Features<B::Tensor>,
    /// The image's geometry (original and content size, canvas).
    pub meta: InputMeta,
    pub key: EmbedKey,
    pub timings: EmbedTimings,
}

impl<B: Backend> Embedding<B> {
    /// Bytes its tensors hold (f32).
    pub fn bytes(&self) -> u64 {
        let f = &self.feats;
        [&f.feat_s0, &f.feat_s1, &f.level2]
            .iter()
            .map(|t| t.shape().iter().product::<usize>() as u64 * 4)
            .sum()
    }
}

/// SHA-256 (hex) of an in-memory RGB8 image: its size and pixels.
pub fn rgb_sha256(img: &RgbImage) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(img.width().to_le_bytes());
    h.update(img.height().to_le_bytes());
    h.update(img.as_raw());
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

impl<B: Backend> Engine<B> {
    /// The run key of `model` with options `o` on this engine.
    pub fn run_key(&self, model: &Model<B>, o: &CovisOpts) -> RunKey {
        RunKey {
            model_sha256: model.info.sha256.clone(),
            model_label: model.info.label.clone(),
            config_sha256: super::output::sha256_hex(model.net.config().to_json().as_bytes()),
            image_size: model.net.config().image_size,
            stride: o.stride,
            bgr: o.bgr,
            precision: self.be.precision_name().to_string(),
            version: env!("CARGO_PKG_VERSION").to_string(),
        }
    }

    /// Embeds one decoded RGB8 image (original resolution, EXIF applied); `image_sha256` names
    /// its content (`None`: the hash of its pixels, [`rgb_sha256`]).
    pub fn embed(
        &self,
        model: &Model<B>,
        img: &RgbImage,
        image_sha256: Option<String>,
        o: &CovisOpts,
    ) -> Result<Embedding<B>> {
        let mut v = self.embed_many(model, &[img], o)?;
        let mut e = v.pop().expect("one image, one embedding");
        if let Some(h) = image_sha256 {
            e.key.image_sha256 = h;
        }
        Ok(e)
    }

    /// Embeds several images in one batch (one upload; on the GPU one trunk pass where the
    /// backend batches views). Their keys hash the pixels ([`rgb_sha256`]); callers that know
    /// the file's hash set `key.image_sha256`.
    pub fn embed_many(
        &self,
        model: &Model<B>,
        imgs: &[&RgbImage],
        o: &CovisOpts,
    ) -> Result<Vec<Embedding<B>>> {
        let n = imgs.len();
        if n == 0 {
            return Ok(Vec::new());
        }
        let (f, metas, timings) = self.embed_stacked(model, imgs, o)?;
        let run = self.run_key(model, o);
        let parts = if n == 1 {
            vec![f]
        } else {
            let take = |t: &B::Tensor, i: usize| self.be.narrow(t, 0, i, 1);
            (0..n)
                .map(|i| {
                    Ok(Features {
                        feat_s0: take(&f.feat_s0, i)?,
                        feat_s1: take(&f.feat_s1, i)?,
                        level2: take(&f.level2, i)?,
                    })
                })
                .collect::<Result<Vec<_>>>()?
        };
        Ok(parts
            .into_iter()
            .zip(metas)
            .zip(imgs)
            .map(|((feats, meta), img)| Embedding {
                feats,
                meta,
                key: EmbedKey {
                    run: run.clone(),
                    image_sha256: rgb_sha256(img),
                },
                timings,
            })
            .collect())
    }

    /// The features of `imgs` (at least one) stacked in one batch, their geometry, and each
    /// one's share of the stage times.
    pub(crate) fn embed_stacked(
        &self,
        model: &Model<B>,
        imgs: &[&RgbImage],
        o: &CovisOpts,
    ) -> Result<(Features<B::Tensor>, Vec<InputMeta>, EmbedTimings)> {
        let n = imgs.len();
        let t0 = Instant::now();
        let pre = PreOpts {
            image_size: model.net.config().image_size,
            stride: o.stride,
            bgr: o.bgr,
        };
        let prepared: Vec<Result<_>> = {
            use rayon::prelude::*;
            imgs.par_iter().map(|im| preprocess(im, &pre)).collect()
        };
        let s = pre.image_size;
        let mut data = Vec::new();
        data.try_reserve_exact(n * 3 * s * s)
            .map_err(|_| Error::Input(format!("{n} images of {s}²: out of memory")))?;
        let mut metas = Vec::with_capacity(n);
        for (i, p) in prepared.into_iter().enumerate() {
            let p = p.map_err(|e| Error::Input(format!("image {i}: {e}")))?;
            data.extend_from_slice(&p.data);
            metas.push(p.meta);
        }
        let t1 = Instant::now();
        let x = self.be.upload(&[n, 3, s, s], &data)?;
        drop(data);
        self.be.sync()?;
        let t2 = Instant::now();
        let f = model.net.embed(&self.be, &x, None)?;
        drop(x);
        self.be.sync()?;
        let t3 = Instant::now();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3 / n as f64;
        let timings = EmbedTimings {
            preprocess_ms: ms(t0, t1),
            upload_ms: ms(t1, t2),
            embed_ms: ms(t2, t3),
        };
        Ok((f, metas, timings))
    }

    /// The pair step on two embeddings: fuser + decoder + mask post-processing. Both must come
    /// from this model with these options ([`RunKey`]); the result is the one [`Engine::run`]
    /// gives for the two images. Its timings are the pair step's only (`forward_ms` =
    /// `pair_ms`); [`Timings::add_embedding`] adds an embedding's stages where the caller made
    /// it for this pair.
    pub fn pair(
        &self,
        model: &Model<B>,
        e0: &Embedding<B>,
        e1: &Embedding<B>,
        o: &CovisOpts,
    ) -> Result<Covis> {
        self.pair_many(model, &[(e0, e1)], o)?
            .pop()
            .expect("one pair, one result")
    }

    /// The pair step of several pairs as one batch (`[view 0 of each pair; view 1 of each
    /// pair]`): one fuser and decoder pass, then each pair post-processed as [`Engine::pair`]
    /// does (which is a batch of one). The outer error is the batch's (the backend failed); each
    /// inner result is its pair's, in order (an embedding from another run or options, a
    /// non-finite output), so one bad pair never costs the others. Every op treats the batch
    /// rows independently: a pair's outputs equal its own batch-of-one run up to the summation
    /// order inside a split GEMM (`tests/view_batch.rs`, `tests/collections.rs`). Each pair's
    /// `pair_ms` is its share of the batch's time.
    pub fn pair_many(
        &self,
        model: &Model<B>,
        pairs: &[(&Embedding<B>, &Embedding<B>)],
        o: &CovisOpts,
    ) -> Result<Vec<Result<Covis>>> {
        let want = self.run_key(model, o);
        let mut results: Vec<Option<Result<Covis>>> = Vec::with_capacity(pairs.len());
        let mut run = Vec::with_capacity(pairs.len());
        for (i, (e0, e1)) in pairs.iter().enumerate() {
            let bad = [e0, e1]
                .into_iter()
                .enumerate()
                .find(|(_, e)| e.key.run != want)
                .map(|(v, e)| {
                    Error::Input(format!(
                        "embedding {v} was made {} and cannot be paired here ({})",
                        describe(&e.key.run),
                        describe(&want)
                    ))
                });
            results.push(bad.map(Err));
            if results[i].is_none() {
                run.push(i);
            }
        }
        if !run.is_empty() {
            let cat = |f: fn(&Embedding<B>) -> &B::Tensor| -> Result<B::Tensor> {
                let mut parts: Vec<&B::Tensor> = run.iter().map(|&i| f(pairs[i].0)).collect();
                parts.extend(run.iter().map(|&i| f(pairs[i].1)));
                self.be.concat(&parts, 0)
            };
            let both = Features {
                feat_s0: cat(|e| &e.feats.feat_s0)?,
                feat_s1: cat(|e| &e.feats.feat_s1)?,
                level2: cat(|e| &e.feats.level2)?,
            };
            let t0 = Instant::now();
            let out = model.net.pair(&self.be, &both, None)?;
            drop(both);
            // Reading a small output flushes and waits for the whole pair step.
            let _ = self.be.download(&out.boxes1)?;
            let share = t0.elapsed() / run.len() as u32;
            for (b, &i) in run.iter().enumerate() {
                let one = if run.len() == 1 {
                    None
                } else {
                    Some(out.pair(&self.be, b)?)
                };
                let t1 = Instant::now();
                let metas = [pairs[i].0.meta, pairs[i].1.meta];
                let r = postprocess(&self.be, one.as_ref().unwrap_or(&out), &metas, &o.region)
                    .and_then(|post| finish_pair(post, t1 - share, t1));
                results[i] = Some(r);
            }
        }
        Ok(results
            .into_iter()
            .map(|r| r.expect("every pair has a result"))
            .collect())
    }

    /// The pair step on both views' features already stacked (`[view 0; view 1]`, as
    /// [`Engine::embed_stacked`] gives two images'): [`Engine::run`] takes this path, so a
    /// single pair pays no split and concatenation of its features.
    pub(crate) fn pair_stacked(
        &self,
        model: &Model<B>,
        both: Features<B::Tensor>,
        metas: [InputMeta; 2],
        o: &CovisOpts,
    ) -> Result<Covis> {
        let t0 = Instant::now();
        let out = model.net.pair(&self.be, &both, None)?;
        drop(both);
        // Reading a small output flushes and waits for the whole pair step.
        let _ = self.be.download(&out.boxes1)?;
        let t1 = Instant::now();
        let post = postprocess(&self.be, &out, &metas, &o.region)?;
        finish_pair(post, t0, t1)
    }

    /// An embedding's tensors on the host, with its facts, as one safetensors file's bytes.
    pub fn embedding_bytes(&self, e: &Embedding<B>) -> Result<Vec<u8>> {
        let mut tensors = Vec::with_capacity(3);
        for (n, t) in [
            ("feat_s0", &e.feats.feat_s0),
            ("feat_s1", &e.feats.feat_s1),
            ("level2", &e.feats.level2),
        ] {
            tensors.push((n.to_string(), t.shape().to_vec(), self.be.download(t)?));
        }
        let mut meta = HashMap::new();
        meta.insert(
            "samatcher.embedding".to_string(),
            serde_json::to_string(&FileFacts {
                key: e.key.clone(),
                meta: e.meta,
            })
            .map_err(|x| Error::Other(x.to_string()))?,
        );
        super::output::f32_safetensors(&tensors, Some(meta))
    }

    /// Writes an embedding to `path` atomically.
    pub fn save_embedding(&self, e: &Embedding<B>, path: &Path) -> Result<()> {
        crate::fsutil::write::write_atomic(path, &self.embedding_bytes(e)?)
    }

    /// Reads an embedding written by [`Engine::save_embedding`]. With `expect`, every fact of
    /// its key must match (else an error saying what differs); the tensors' shapes must be the
    /// model's for its config, and their values finite.
    pub fn load_embedding(
        &self,
        model: &Model<B>,
        path: &Path,
        expect: Option<&EmbedKey>,
    ) -> Result<Embedding<B>> {
        let bytes = crate::fsutil::read_bounded(path, MAX_EMBEDDING_BYTES, "embedding")?;
        let bad = |m: String| Error::Input(format!("{}: {m}", path.display()));
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(format!("not an embedding file ({e})")))?;
        let (_, md) = safetensors::SafeTensors::read_metadata(&bytes)
            .map_err(|e| bad(format!("not an embedding file ({e})")))?;
        let facts: FileFacts = md
            .metadata()
            .as_ref()
            .and_then(|m| m.get("samatcher.embedding"))
            .ok_or_else(|| bad("no `samatcher.embedding` metadata: not an embedding file".into()))
            .and_then(|t| {
                serde_json::from_str(t).map_err(|e| bad(format!("bad embedding metadata: {e}")))
            })?;
        if let Some(want) = expect {
            if &facts.key != want {
                return Err(bad(format!(
                    "made {} of image {}, not {} of image {}",
                    describe(&facts.key.run),
                    short(&facts.key.image_sha256),
                    describe(&want.run),
                    short(&want.image_sha256)
                )));
            }
        }
        let shapes = model.net.feature_shapes();
        let get = |name: &str, shape: &[usize]| -> Result<B::Tensor> {
            let t = st
                .tensor(name)
                .map_err(|e| bad(format!("tensor `{name}`: {e}")))?;
            if t.dtype() != safetensors::Dtype::F32 || t.shape() != shape {
                return Err(bad(format!(
                    "tensor `{name}` is {:?} {:?}, expected F32 {shape:?}",
                    t.dtype(),
                    t.shape()
                )));
            }
            let v: Vec<f32> = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            crate::finite::check_values(&format!("{}: `{name}`", path.display()), &v)?;
            self.be.upload(shape, &v)
        };
        let feats = Features {
            feat_s0: get("feat_s0", &shapes.feat_s0)?,
            feat_s1: get("feat_s1", &shapes.feat_s1)?,
            level2: get("level2", &shapes.level2)?,
        };
        Ok(Embedding {
            feats,
            meta: facts.meta,
            key: facts.key,
            timings: EmbedTimings::default(),
        })
    }
}

/// Largest embedding file read: 1 GiB (the official config's is 16 MiB).
pub const MAX_EMBEDDING_BYTES: u64 = 1 << 30;

/// The facts stored with an embedding file.
#[derive(Serialize, Deserialize)]
struct FileFacts {
    key: EmbedKey,
    meta: InputMeta,
}

fn short(h: &str) -> &str {
    &h[..h.len().min(12)]
}

/// A run key for messages.
fn describe(k: &RunKey) -> String {
    format!(
        "by model {} ({}), config {}, image size {}, stride {}, {}, {}, samatcher {}",
        k.model_label,
        k.model_sha256.as_deref().map_or("in memory", short),
        short(&k.config_sha256),
        k.image_size,
        k.stride,
        if k.bgr { "BGR" } else { "RGB" },
        k.precision,
        k.version
    )
}
