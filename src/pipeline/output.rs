//! The per-pair output folder, in the format the `--masks DIR` region source reads
//! ([`crate::source`]): `mask0.png`, `mask1.png` (8-bit soft masks, P = v/255),
//! `result.json` (`bbox0`/`bbox1` = model boxes in original pixels, plus refined boxes, scores,
//! flags, sizes, timings, adapter, model SHA-256), `overlay.png`, and with `raw` a
//! `raw.safetensors` (`output.masks (1,2,h,w)` logits and `output.boxes0/1 (1,4)` as the golden
//! files lay them out; `orig.mask0/1 (H,W)` soft masks; `orig.bbox0/1`, `orig.refined_bbox0/1`).
//!
//! ## The staging rule (single pair and batch alike)
//! Every file of the new result is first written whole into a staging folder
//! (`.samatcher-stage-<pid>`, see [`crate::fsutil::write`]): a full disk, an error or a kill
//! there leaves any previous result untouched.
//! * A **new** folder is that stage, renamed into place: it appears whole or not at all.
//! * An **existing** folder (single-pair mode's `-o`, a batch folder computed again) is written
//!   by one process at a time ([`PairDir::lock`], an advisory lock on `DIR/.samatcher.lock`;
//!   `covis` holds it from before the forward, a second writer is refused with the holder's
//!   pid). The stage is made inside it; the folder is marked incomplete
//!   (`DIR/.samatcher-incomplete`), the old `result.json` removed, the staged files renamed into
//!   place, every other file of an earlier result that this one does not have (a
//!   `raw.safetensors` of an earlier `--raw` run) removed, `result.json` renamed last and the
//!   mark removed.
//!
//! Readers ([`crate::source`], resume) refuse a marked folder, and `result.json` lists the
//! SHA-256 of every file of its result (`files`), so a folder whose files do not belong together
//! is detected. Files that are not the engine's are never touched.
//!
//! `result.json` also records every option that changes the result (`run`: image names and
//! content hashes, image root, model and config hashes, preprocessing, precision, whether raw
//! outputs were written, engine version): batch resume counts a folder as done only where all of
//! them match ([`crate::pipeline::batch::done_state`]).

use super::engine::{Covis, ModelInfo};
use super::overlay;
use crate::error::{Error, Result};
use crate::fsutil::write::{FileLock, Lock, Stage};
use crate::guide::image::Grid;
use image::RgbImage;
use serde_json::json;
use std::path::{Path, PathBuf};

/// Context recorded in `result.json`.
pub struct RunInfo<'a> {
    /// The two image names as given (batch: relative to the image root).
    pub images: [String; 2],
    /// Batch mode: the image root, absolute; single mode: `None` (the names are the paths).
    pub image_root: Option<String>,
    /// SHA-256 of the two image files (hex).
    pub image_sha256: [String; 2],
    pub model: &'a ModelInfo,
    /// SHA-256 of the model config in force (its JSON).
    pub config_sha256: String,
    pub adapter: String,
    pub backend: &'static str,
    /// The model precision (`f32`, `f16`).
    pub precision: &'static str,
    pub stride: usize,
    pub bgr: bool,
    /// Whether `raw.safetensors` is written.
    pub raw: bool,
}

impl RunInfo<'_> {
    /// The options that change a result (`result.json`'s `run`), compared on resume.
    pub fn record(&self) -> serde_json::Value {
        json!({
            "images": self.images,
            "image_root": self.image_root,
            "image_sha256": self.image_sha256,
            "model_sha256": self.model.sha256,
            "model_label": self.model.label,
            "config_sha256": self.config_sha256,
            "precision": self.precision,
            "stride": self.stride,
            "bgr": self.bgr,
            "raw": self.raw,
            "version": env!("CARGO_PKG_VERSION"),
        })
    }
}

/// SHA-256 of bytes, hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The `result.json` document.
pub fn result_json(c: &Covis, info: &RunInfo) -> serde_json::Value {
    let views: Vec<serde_json::Value> = c
        .post
        .views
        .iter()
        .enumerate()
        .map(|(v, r)| {
            json!({
                "image": info.images[v],
                "width": r.meta.orig_w,
                "height": r.meta.orig_h,
                "content_width": r.meta.content_w,
                "content_height": r.meta.content_h,
                "canvas": r.meta.canvas,
                "mask_resolution": [r.logits.w, r.logits.h],
                "box_input": r.box_input,
                "model_box": r.model_box.to_array(),
                "mask_box": r.mask_box,
                "refined_box": r.refined_box.to_array(),
                "scores": r.scores,
                "mask_sum": r.soft.sum(),
                "mask_max": r.soft.max(),
                "source": c.sources.as_ref().map(|s| &s[v]),
            })
        })
        .collect();
    let v = &c.post.views;
    json!({
        "bbox0": v[0].model_box.to_array(),
        "bbox1": v[1].model_box.to_array(),
        "refined_bbox0": v[0].refined_box.to_array(),
        "refined_bbox1": v[1].refined_box.to_array(),
        "degenerate": c.post.degenerate,
        "degenerate_reason": c.post.degenerate_reason,
        "views": views,
        "timings_ms": c.timings,
        "adapter": info.adapter,
        "backend": info.backend,
        "model": info.model,
        "precision": info.precision,
        "preprocess": { "stride": info.stride, "bgr": info.bgr },
        "run": info.record(),
        "version": env!("CARGO_PKG_VERSION"),
    })
}

pub use crate::fsutil::write::write_atomic;

fn png_bytes(img: image::DynamicImage, what: &Path) -> Result<Vec<u8>> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| Error::Image {
            path: what.display().to_string(),
            msg: e.to_string(),
        })?;
    Ok(buf.into_inner())
}

/// A soft mask as 8-bit grey (`round(P·255)`).
pub fn mask_u8(m: &Grid) -> Result<image::GrayImage> {
    let buf: Vec<u8> = m
        .data
        .iter()
        .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    image::GrayImage::from_raw(m.w as u32, m.h as u32, buf)
        .ok_or_else(|| Error::Input("mask buffer size".into()))
}

fn raw_bytes(c: &Covis) -> Result<Vec<u8>> {
    let v = &c.post.views;
    let (h, w) = (v[0].logits.h, v[0].logits.w);
    let mut logits = v[0].logits.data.clone();
    logits.extend_from_slice(&v[1].logits.data);
    let mut t: Vec<(String, Vec<usize>, Vec<f32>)> = vec![
        ("output.masks".into(), vec![1, 2, h, w], logits),
        ("output.boxes0".into(), vec![1, 4], v[0].box_input.to_vec()),
        ("output.boxes1".into(), vec![1, 4], v[1].box_input.to_vec()),
    ];
    for (i, r) in v.iter().enumerate() {
        t.push((
            format!("orig.mask{i}"),
            vec![r.soft.h, r.soft.w],
            r.soft.data.clone(),
        ));
        t.push((
            format!("orig.bbox{i}"),
            vec![4],
            r.model_box.to_array().to_vec(),
        ));
        t.push((
            format!("orig.refined_bbox{i}"),
            vec![4],
            r.refined_box.to_array().to_vec(),
        ));
    }
    f32_safetensors(&t, None).map_err(|e| Error::Other(format!("raw.safetensors: {e}")))
}

/// A safetensors file of named f32 tensors `(name, shape, values)` with optional metadata.
pub fn f32_safetensors(
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    meta: Option<std::collections::HashMap<String, String>>,
) -> Result<Vec<u8>> {
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(n, s, d)| {
            safetensors::tensor::TensorView::new(
                safetensors::Dtype::F32,
                s.clone(),
                bytemuck::cast_slice(d),
            )
            .map(|x| (n.clone(), x))
            .map_err(|e| Error::Other(format!("{n}: {e}")))
        })
        .collect::<Result<_>>()?;
    safetensors::serialize(views, meta).map_err(|e| Error::Other(e.to_string()))
}

/// The files the engine writes into a pair folder (anything else there is left alone).
pub const PAIR_FILES: [&str; 5] = [
    "mask0.png",
    "mask1.png",
    "overlay.png",
    "raw.safetensors",
    "result.json",
];
/// The mark of a pair folder being replaced (module docs).
pub const INCOMPLETE_MARK: &str = ".samatcher-incomplete";
/// The lock file of a pair folder.
pub const PAIR_LOCK: &str = ".samatcher.lock";

/// The files a pair folder gets (`mask0.png`, `mask1.png`, `overlay.png`, `raw.safetensors`
/// with `info.raw`, `result.json`), as bytes: what [`write_pair`] writes, for callers with no
/// file system (the browser page).
pub fn pair_files(
    c: &Covis,
    imgs: [&RgbImage; 2],
    info: &RunInfo,
) -> Result<Vec<(&'static str, Vec<u8>)>> {
    encode_pair(Path::new(""), c, imgs, info)
}

/// The files of one result, `result.json` (listing the others' SHA-256) last.
fn encode_pair(
    dir: &Path,
    c: &Covis,
    imgs: [&RgbImage; 2],
    info: &RunInfo,
) -> Result<Vec<(&'static str, Vec<u8>)>> {
    let mut files: Vec<(&'static str, Vec<u8>)> = Vec::new();
    for (v, r) in c.post.views.iter().enumerate() {
        let name = PAIR_FILES[v];
        let img = image::DynamicImage::ImageLuma8(mask_u8(&r.soft)?);
        files.push((name, png_bytes(img, &dir.join(name))?));
    }
    let ov = image::DynamicImage::ImageRgb8(overlay::render(imgs, &c.post.views));
    files.push(("overlay.png", png_bytes(ov, &dir.join("overlay.png"))?));
    if info.raw {
        files.push(("raw.safetensors", raw_bytes(c)?));
    }
    let mut doc = result_json(c, info);
    doc["files"] = files
        .iter()
        .map(|(n, b)| (n.to_string(), serde_json::Value::String(sha256_hex(b))))
        .collect::<serde_json::Map<_, _>>()
        .into();
    let js = serde_json::to_string_pretty(&doc).map_err(|e| Error::Other(e.to_string()))?;
    files.push(("result.json", js.into_bytes()));
    Ok(files)
}

/// A staging folder in `parent` holding every file of the result, written and synced.
fn stage_pair(parent: &Path, files: &[(&str, Vec<u8>)]) -> Result<Stage> {
    let stage = Stage::create(parent)?;
    for (n, b) in files {
        write_synced(&stage.dir.join(n), b)?;
    }
    Ok(stage)
}

/// A pair folder locked for writing by this process (module docs).
pub struct PairDir {
    pub dir: PathBuf,
    _lock: FileLock,
}

impl PairDir {
    /// Creates `dir` if missing and takes its lock, or says who holds it.
    pub fn lock(dir: &Path) -> Result<PairDir> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        match FileLock::try_take(&dir.join(PAIR_LOCK))? {
            Lock::Taken(l) => Ok(PairDir {
                dir: dir.to_path_buf(),
                _lock: l,
            }),
            Lock::Busy(pid) => Err(Error::Input(format!(
                "{}: another samatcher process ({}) is writing this pair folder: wait for it, \
                 or write to another folder",
                dir.display(),
                pid.map_or_else(|| "pid unknown".to_string(), |p| format!("pid {p}"))
            ))),
        }
    }

    /// Writes the result into this folder (module docs: staged inside it, swapped in with
    /// `result.json` last under the incomplete mark).
    pub fn write(&self, c: &Covis, imgs: [&RgbImage; 2], info: &RunInfo) -> Result<()> {
        let files = encode_pair(&self.dir, c, imgs, info)?;
        self.swap_in(&files)
    }

    fn swap_in(&self, files: &[(&str, Vec<u8>)]) -> Result<()> {
        let dir = &self.dir;
        // 1. Everything written whole into the stage; the old result is untouched until here.
        let stage = stage_pair(dir, files)?;
        // 2. Swap: mark, old result.json out, files in, leftovers out, result.json, unmark.
        let mark = dir.join(INCOMPLETE_MARK);
        write_synced(&mark, std::process::id().to_string().as_bytes())?;
        let rj = dir.join("result.json");
        if rj.exists() {
            std::fs::remove_file(&rj).map_err(|e| Error::io(&rj, e))?;
        }
        for (n, _) in files.iter().filter(|(n, _)| *n != "result.json") {
            let to = dir.join(n);
            std::fs::rename(stage.dir.join(n), &to).map_err(|e| Error::io(&to, e))?;
        }
        for n in PAIR_FILES {
            if !files.iter().any(|(f, _)| *f == n) {
                let p = dir.join(n);
                if p.exists() {
                    std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
                }
            }
        }
        std::fs::rename(stage.dir.join("result.json"), &rj).map_err(|e| Error::io(&rj, e))?;
        std::fs::remove_file(&mark).map_err(|e| Error::io(&mark, e))?;
        sync_dir(dir);
        Ok(())
    }
}

fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Writes and syncs a file (inside a stage: the name is private until renamed).
fn write_synced(p: &Path, b: &[u8]) -> Result<()> {
    use std::io::Write;
    let mut f = std::fs::File::create(p).map_err(|e| Error::io(p, e))?;
    f.write_all(b)
        .and_then(|()| f.sync_all())
        .map_err(|e| Error::io(p, e))
}

/// Writes the pair folder `dir` (module docs). A folder that does not exist yet appears whole:
/// it is built as a stage next to it and renamed into place. An existing one is locked and
/// swapped in place ([`PairDir::write`]); so is one that appeared meanwhile.
pub fn write_pair(dir: &Path, c: &Covis, imgs: [&RgbImage; 2], info: &RunInfo) -> Result<()> {
    let files = encode_pair(dir, c, imgs, info)?;
    if !dir.exists() {
        let parent = match dir.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let stage = stage_pair(parent, &files)?;
        match std::fs::rename(&stage.dir, dir) {
            Ok(()) => {
                // The stage's marker came along; the stage path no longer exists.
                let _ = std::fs::remove_file(dir.join(crate::fsutil::write::STAGE_MARKER));
                sync_dir(parent);
                return Ok(());
            }
            Err(_) if dir.exists() => {}
            Err(e) => return Err(Error::io(dir, e)),
        }
    }
    PairDir::lock(dir)?.swap_in(&files)
}
