//! The per-pair output folder, in the format the `--masks DIR` region source reads
//! ([`crate::source`]): `mask0.png`, `mask1.png` (8-bit soft masks, P = v/255),
//! `result.json` (`bbox0`/`bbox1` = model boxes in original pixels, plus refined boxes, scores,
//! flags, sizes, timings, adapter, model SHA-256), `overlay.png`, and with `raw` a
//! `raw.safetensors` (`output.masks (1,2,h,w)` logits and `output.boxes0/1 (1,4)` as the golden
//! files lay them out; `orig.mask0/1 (H,W)` soft masks; `orig.bbox0/1`, `orig.refined_bbox0/1`).
//! Every file is written under a temporary name and renamed, `result.json` last.

use super::engine::{Covis, ModelInfo};
use super::overlay;
use crate::error::{Error, Result};
use crate::guide::image::Grid;
use image::RgbImage;
use serde_json::json;
use std::path::{Path, PathBuf};

/// Context recorded in `result.json`.
pub struct RunInfo<'a> {
    pub images: [String; 2],
    pub model: &'a ModelInfo,
    pub adapter: String,
    pub backend: &'static str,
    pub stride: usize,
    pub bgr: bool,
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
        "preprocess": { "stride": info.stride, "bgr": info.bgr },
        "version": env!("CARGO_PKG_VERSION"),
    })
}

fn tmp_name(p: &Path) -> PathBuf {
    let name = p
        .file_name()
        .map_or_else(|| "out".to_string(), |n| n.to_string_lossy().into_owned());
    p.with_file_name(format!(".{name}.tmp{}", std::process::id()))
}

/// Write `bytes` to `path` through a temporary name + rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let t = tmp_name(path);
    std::fs::write(&t, bytes).map_err(|e| Error::io(&t, e))?;
    std::fs::rename(&t, path).map_err(|e| Error::io(path, e))
}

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

/// Write the pair folder `dir` (created if missing). Files appear atomically, `result.json` last.
pub fn write_pair(
    dir: &Path,
    c: &Covis,
    imgs: [&RgbImage; 2],
    info: &RunInfo,
    raw: bool,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    for (v, r) in c.post.views.iter().enumerate() {
        let p = dir.join(format!("mask{v}.png"));
        let b = png_bytes(image::DynamicImage::ImageLuma8(mask_u8(&r.soft)?), &p)?;
        write_atomic(&p, &b)?;
    }
    let p = dir.join("overlay.png");
    let ov = overlay::render(imgs, &c.post.views);
    write_atomic(&p, &png_bytes(image::DynamicImage::ImageRgb8(ov), &p)?)?;
    if raw {
        write_atomic(&dir.join("raw.safetensors"), &raw_bytes(c)?)?;
    }
    let js = serde_json::to_string_pretty(&result_json(c, info))
        .map_err(|e| Error::Other(e.to_string()))?;
    write_atomic(&dir.join("result.json"), js.as_bytes())
}

/// Batch form: build the folder under a staging name inside `root`, then rename it to
/// `root/key` (an existing complete folder is never touched; a stale incomplete one is replaced).
pub fn write_pair_staged(
    root: &Path,
    key: &str,
    c: &Covis,
    imgs: [&RgbImage; 2],
    info: &RunInfo,
    raw: bool,
) -> Result<PathBuf> {
    let fin = root.join(key);
    let stage = root.join(format!(".partial-{key}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&stage);
    let r = write_pair(&stage, c, imgs, info, raw).and_then(|()| {
        if fin.exists() && !fin.join("result.json").exists() {
            std::fs::remove_dir_all(&fin).map_err(|e| Error::io(&fin, e))?;
        }
        std::fs::rename(&stage, &fin).map_err(|e| Error::io(&fin, e))
    });
    if r.is_err() {
        let _ = std::fs::remove_dir_all(&stage);
    }
    r.map(|()| fin)
}
