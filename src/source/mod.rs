//! Where regions come from: the [`RegionSource`] trait and two sources, mask files on disk
//! ([`MasksDir`]) and ground-truth co-visibility from depth ([`GtCovis`]). The co-visibility model
//! plugs in as another `RegionSource` ([`model::ModelSource`]; its raw outputs go through
//! [`raw_to_region`](crate::guide::region::raw_to_region)).
//!
//! ## The masks directory format
//!
//! `DIR/<stem0>-<stem1>/` (or dloc's `DIR/<stem0>-<stem1>-<index:06>/`) holds
//! * `mask0.png`, `mask1.png`: the soft masks P (sigmoid probabilities) as grey PNGs, 16-bit
//!   (P = v / 65535) or 8-bit (P = v / 255). A mask whose size differs from its image is resized
//!   to it bilinearly (half-pixel centres).
//! * `result.json` (optional): `{"bbox0": [x0, y0, x1, y1], "bbox1": [...]}`, the model boxes in
//!   original-image pixels (after MATCHING.md a.1 step 4). Without it, or without a box, the box
//!   is the whole image `[0, 0, W−1, H−1]`, so the mask's own box decides.

pub mod model;

use crate::error::{Error, Result};
use crate::eval::covis::{covis_from_depth, grid_gt, gt_region};
use crate::eval::dataset::{depth_path_for, read_depth, PairGt};
use crate::guide::image::{Grid, Image};
use crate::guide::region::{BoxF, PairRegion};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Gives the co-visible region of a pair at original resolution.
pub trait RegionSource: Send + Sync {
    fn name(&self) -> String;
    /// `img0`/`img1` are the RGB images in [0, 1] at original resolution.
    fn region(&self, pair: &PairGt, img0: &Image, img1: &Image) -> Result<PairRegion>;
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct ResultJson {
    #[serde(default)]
    pub bbox0: Option<[f32; 4]>,
    #[serde(default)]
    pub bbox1: Option<[f32; 4]>,
}

/// Masks + boxes produced elsewhere (e.g. by the model), in the format above.
pub struct MasksDir {
    pub root: PathBuf,
}

impl MasksDir {
    /// The pair's folder: the unique pair key of `covis --pairs`
    /// ([`crate::fsutil::pair_key`]), else `<stem0>-<stem1>` where no other pair of the run
    /// shares that name ([`PairGt::file_keys`]).
    pub fn pair_dir(&self, pair: &PairGt) -> Result<PathBuf> {
        let keys = pair.file_keys();
        for k in &keys {
            let d = self.root.join(k);
            if d.is_dir() {
                return Ok(d);
            }
        }
        let tried: Vec<String> = keys
            .iter()
            .map(|k| self.root.join(k).display().to_string())
            .collect();
        Err(Error::Input(format!(
            "no mask folder {}{}",
            tried.join(" (or "),
            if tried.len() > 1 { ")" } else { "" }
        )))
    }
}

/// Read a soft mask PNG (16-bit → /65535, 8-bit → /255).
pub fn read_mask(path: &Path) -> Result<Grid> {
    let bytes = crate::fsutil::read_bounded(path, crate::decode::MAX_FILE_BYTES, "mask")?;
    let img = crate::decode::decode_dynamic(&bytes, &path.display().to_string())?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let data: Vec<f32> = match img {
        image::DynamicImage::ImageLuma16(l) => {
            l.pixels().map(|p| p.0[0] as f32 / 65535.0).collect()
        }
        other => other
            .to_luma8()
            .pixels()
            .map(|p| p.0[0] as f32 / 255.0)
            .collect(),
    };
    Grid::from_vec(w, h, data)
}

/// Write a mask in [0, 1] as a 16-bit PNG (atomically).
pub fn write_mask(path: &Path, m: &Grid) -> Result<()> {
    let buf: Vec<u16> = m
        .data
        .iter()
        .map(|&v| (v.clamp(0.0, 1.0) * 65535.0).round() as u16)
        .collect();
    let img =
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(m.w as u32, m.h as u32, buf)
            .ok_or_else(|| Error::Input("mask buffer size".into()))?;
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| Error::Image {
            path: path.display().to_string(),
            msg: e.to_string(),
        })?;
    crate::fsutil::write::write_atomic(path, buf.get_ref())
}

/// Save a region in the masks-directory format (`dir` is the pair folder).
pub fn save_region(dir: &Path, r: &PairRegion) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    write_mask(&dir.join("mask0.png"), &r.soft[0])?;
    write_mask(&dir.join("mask1.png"), &r.soft[1])?;
    let j = ResultJson {
        bbox0: Some(r.boxes[0].to_array()),
        bbox1: Some(r.boxes[1].to_array()),
    };
    let p = dir.join("result.json");
    let js = serde_json::to_string_pretty(&j).map_err(|e| Error::Other(e.to_string()))?;
    crate::fsutil::write::write_atomic(&p, js.as_bytes())
}

/// Refuses a pair folder that a `covis` run left incomplete (its mark, see
/// [`crate::pipeline::output`]), and one whose files are not those its `result.json` lists.
pub fn check_pair_dir(dir: &Path) -> Result<()> {
    use crate::pipeline::output::{sha256_hex, INCOMPLETE_MARK};
    if dir.join(INCOMPLETE_MARK).exists() {
        return Err(Error::Input(format!(
            "{}: incomplete (a covis run into it failed, was killed or is still running): run \
             covis again",
            dir.display()
        )));
    }
    let rj = dir.join("result.json");
    if !rj.is_file() {
        return Ok(());
    }
    let t = crate::fsutil::read_text(&rj, "result.json")?;
    let doc: serde_json::Value =
        serde_json::from_str(&t).map_err(|e| Error::Input(format!("{}: {e}", rj.display())))?;
    for (name, sha) in doc["files"].as_object().into_iter().flatten() {
        let p = dir.join(name);
        let b = crate::fsutil::read_bounded(&p, crate::decode::MAX_FILE_BYTES, "output file")?;
        if Some(sha256_hex(&b).as_str()) != sha.as_str() {
            return Err(Error::Input(format!(
                "{}: not the file {} lists (edited, or mixed with another result): run covis again",
                p.display(),
                rj.display()
            )));
        }
    }
    Ok(())
}

impl RegionSource for MasksDir {
    fn name(&self) -> String {
        "masks".into()
    }
    fn region(&self, pair: &PairGt, img0: &Image, img1: &Image) -> Result<PairRegion> {
        read_region_dir(&self.pair_dir(pair)?, img0, img1)
    }
}

/// Read one pair folder of the masks format.
pub fn read_region_dir(dir: &Path, img0: &Image, img1: &Image) -> Result<PairRegion> {
    check_pair_dir(dir)?;
    let rj = dir.join("result.json");
    let res: ResultJson = if rj.exists() {
        let t = crate::fsutil::read_text(&rj, "result.json")?;
        serde_json::from_str(&t).map_err(|e| Error::Input(format!("{}: {e}", rj.display())))?
    } else {
        ResultJson::default()
    };
    let mut soft = Vec::new();
    let mut boxes = Vec::new();
    for (v, img) in [img0, img1].into_iter().enumerate() {
        let mp = dir.join(format!("mask{v}.png"));
        let m = read_mask(&mp)?;
        if (m.w, m.h) != (img.w(), img.h()) {
            // Never resized silently: a size mismatch means the folder belongs to another image
            // or orientation.
            return Err(Error::Input(format!(
                "{}: the mask is {}×{} but image {v} is {}×{} (EXIF-oriented): the folder does \
                 not belong to this image",
                mp.display(),
                m.w,
                m.h,
                img.w(),
                img.h()
            )));
        }
        let b = if v == 0 { res.bbox0 } else { res.bbox1 };
        let b = match b {
            Some(b) => {
                if b.iter().any(|x| !x.is_finite()) {
                    return Err(Error::Input(format!(
                        "{}: non-finite bbox{v}",
                        rj.display()
                    )));
                }
                BoxF::new(b[0], b[1], b[2], b[3])
            }
            None => BoxF::new(0.0, 0.0, (img.w() - 1) as f32, (img.h() - 1) as f32),
        };
        soft.push(m);
        boxes.push(b);
    }
    Ok(PairRegion {
        soft: soft.try_into().expect("two"),
        boxes: boxes.try_into().expect("two"),
    })
}

/// Ground-truth co-visibility as an oracle region: depth-consistent reprojection (±`rel_tol`),
/// then the training loader's `cell`-px patch grid (valid if > `min_frac` of its pixels are).
#[derive(Clone, Debug)]
pub struct GtCovis {
    pub images_root: PathBuf,
    /// Depth units per metre (1000 for millimetre PGMs).
    pub depth_scale: f32,
    pub rel_tol: f32,
    /// Patch size; ≤ 1 keeps the per-pixel mask.
    pub cell: usize,
    pub min_frac: f32,
}

impl GtCovis {
    pub fn new(images_root: PathBuf) -> Self {
        GtCovis {
            images_root,
            depth_scale: 1000.0,
            rel_tol: 0.05,
            cell: 32,
            min_frac: 0.01,
        }
    }

    /// Per-pixel GT masks and co-visible fractions.
    pub fn masks(&self, pair: &PairGt) -> Result<([Grid; 2], [f64; 2])> {
        let d0 = read_depth(
            &depth_path_for(&self.images_root, &pair.name0)?,
            self.depth_scale,
        )?;
        let d1 = read_depth(
            &depth_path_for(&self.images_root, &pair.name1)?,
            self.depth_scale,
        )?;
        covis_from_depth(&d0, &pair.k0, &d1, &pair.k1, &pair.t_0to1, self.rel_tol)
    }
}

impl RegionSource for GtCovis {
    fn name(&self) -> String {
        "gt-covis".into()
    }
    fn region(&self, pair: &PairGt, img0: &Image, img1: &Image) -> Result<PairRegion> {
        let (m, _) = self.masks(pair)?;
        for (v, (mm, img)) in m.iter().zip([img0, img1]).enumerate() {
            if (mm.w, mm.h) != (img.w(), img.h()) {
                return Err(Error::Input(format!(
                    "view {v}: depth is {}×{} but the image is {}×{}",
                    mm.w,
                    mm.h,
                    img.w(),
                    img.h()
                )));
            }
        }
        let g = [
            grid_gt(&m[0], self.cell, self.min_frac),
            grid_gt(&m[1], self.cell, self.min_frac),
        ];
        Ok(gt_region(&g))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_dir_round_trip() {
        let dir = std::env::temp_dir().join(format!("samatcher-masks-{}", std::process::id()));
        let mut m = Grid::new(20, 10, 0.0);
        m.set(3, 4, 0.75);
        let r = PairRegion {
            soft: [m.clone(), m.clone()],
            boxes: [BoxF::new(1.0, 2.0, 15.5, 8.0); 2],
        };
        let pair = crate::eval::dataset::parse_pair_line(
            "c/a.png c/b.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
            Default::default(),
            0,
        )
        .unwrap();
        save_region(&dir.join(pair.key()), &r).unwrap();
        let src = MasksDir { root: dir.clone() };
        let img = Image::from_gray(Grid::new(20, 10, 0.0));
        let back = src.region(&pair, &img, &img).unwrap();
        assert!((back.soft[0].get(3, 4) - 0.75).abs() < 1e-4);
        assert_eq!(back.boxes[1], r.boxes[1]);
        // a differently sized image (e.g. one whose EXIF orientation was ignored) → an error,
        // never a silent resize
        let big = Image::from_gray(Grid::new(40, 20, 0.0));
        let e = src.region(&pair, &big, &big).unwrap_err().to_string();
        assert!(e.contains("20×10") && e.contains("40×20"), "{e}");
        // the batch key of `covis --pairs` is found too
        let dir2 = dir.join("batch");
        save_region(
            &dir2.join(crate::pipeline::batch::pair_key(&pair.name0, &pair.name1)),
            &r,
        )
        .unwrap();
        let src2 = MasksDir { root: dir2 };
        assert!(src2.region(&pair, &img, &img).is_ok());
        // missing folder → error
        let other = MasksDir {
            root: dir.join("nope"),
        };
        assert!(other.region(&pair, &img, &img).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
