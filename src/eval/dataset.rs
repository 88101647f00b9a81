//! Pair files (`name0 name1 K0(9) K1(9) T_0to1(16) [ignored…]`, MATCHING.md b.1), scene
//! grouping, and depth maps (16-bit PGM/PNG in millimetres or any scale).

use super::geom::{focal, mat3_from_rows, rigid_from_rows, DAffine3, DMat3};
use crate::error::{Error, Result};
use crate::guide::image::Grid;
use std::path::{Path, PathBuf};

/// Token layout of a pair line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum PairFormat {
    /// dloc / SAMatcher: names, K0, K1, T_0to1.
    #[default]
    Dloc,
    /// SuperGlue: names, rot0, rot1, K0, K1, T_0to1 (the rotations are dropped).
    SuperGlue,
}

/// One evaluation pair with its ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct PairGt {
    pub name0: String,
    pub name1: String,
    pub k0: DMat3,
    pub k1: DMat3,
    /// Camera-0 → camera-1: X1 = R·X0 + t.
    pub t_0to1: DAffine3,
    /// 0-based index of the pair in its file.
    pub index: usize,
    /// Another pair of the same file has the same stem key ([`PairGt::stem_key`]), so files
    /// named by it are never read for this pair.
    pub shared_stem_key: bool,
}

impl PairGt {
    /// dloc's scene: `Path(name0).parts[-3]` if there are ≥ 3 parts, else the first part.
    pub fn scene(&self) -> String {
        let parts: Vec<&str> = self.name0.split('/').filter(|s| !s.is_empty()).collect();
        if parts.len() >= 3 {
            parts[parts.len() - 3].to_string()
        } else {
            parts
                .first()
                .map_or_else(|| "default".into(), |s| s.to_string())
        }
    }
    /// dloc's `dataset_name`: the first path component of name1.
    pub fn dataset(&self) -> String {
        self.name1.split('/').next().unwrap_or("").to_string()
    }
    /// The unique pair key ([`crate::fsutil::pair_key`]): the name of every per-pair file or
    /// folder the engine writes.
    pub fn key(&self) -> String {
        crate::fsutil::pair_key(&self.name0, &self.name1)
    }
    /// `"<stem0>-<stem1>"`, the older key of per-pair files made elsewhere (dloc's mask folders).
    pub fn stem_key(&self) -> String {
        crate::fsutil::stem_key(&self.name0, &self.name1)
    }
    /// The names a per-pair file of this pair may have, in the order they are tried: the unique
    /// key, then the stem key unless another pair of the file shares it.
    pub fn file_keys(&self) -> Vec<String> {
        let mut k = vec![self.key()];
        if !self.shared_stem_key {
            k.push(self.stem_key());
        }
        k
    }
}

fn nums(tok: &[&str], what: &str) -> Result<Vec<f64>> {
    tok.iter()
        .map(|t| {
            let v: f64 = t
                .parse()
                .map_err(|_| Error::Input(format!("{what}: `{t}` is not a number")))?;
            if !v.is_finite() {
                return Err(Error::Input(format!("{what}: non-finite value `{t}`")));
            }
            Ok(v)
        })
        .collect()
}

/// Parse one pair line (`index` is stored in the result).
pub fn parse_pair_line(line: &str, fmt: PairFormat, index: usize) -> Result<PairGt> {
    let tok: Vec<&str> = line.split_whitespace().collect();
    let off = match fmt {
        PairFormat::Dloc => 2,
        PairFormat::SuperGlue => 4,
    };
    if tok.len() < off + 34 {
        return Err(Error::Input(format!(
            "pair line {}: {} tokens, need names + K0(9) + K1(9) + T_0to1(16) = {}",
            index + 1,
            tok.len(),
            off + 34
        )));
    }
    let v = nums(&tok[off..off + 34], &format!("pair line {}", index + 1))?;
    let k0 = mat3_from_rows(&std::array::from_fn(|i| v[i]));
    let k1 = mat3_from_rows(&std::array::from_fn(|i| v[9 + i]));
    let rows: [f64; 16] = std::array::from_fn(|i| v[18 + i]);
    let line_no = index + 1;
    for (k, n) in [(&k0, "K0"), (&k1, "K1")] {
        let f = focal(k);
        if f.x <= 0.0 || f.y <= 0.0 {
            // A SuperGlue line read as dloc puts rot0/rot1 and K's first entries off by two.
            let hint = if fmt == PairFormat::Dloc
                && tok.len() >= 38
                && tok[2].parse::<i64>().is_ok()
                && tok[3].parse::<i64>().is_ok()
            {
                " (this looks like a SuperGlue-format line with rot0 rot1: pass --superglue-format)"
            } else {
                ""
            };
            return Err(Error::Input(format!(
                "pair line {line_no}: {n} has a zero or negative focal length ({}, {}){hint}",
                f.x, f.y
            )));
        }
        if k.z_axis.z == 0.0 || k.determinant().abs() < 1e-12 {
            return Err(Error::Input(format!(
                "pair line {line_no}: {n} is singular (K[2,2] = {}, det {:e})",
                k.z_axis.z,
                k.determinant()
            )));
        }
    }
    // T_0to1 must be rigid: a rotation (RᵀR = I, det +1) and the last row (0 0 0 1).
    let last = [rows[12], rows[13], rows[14], rows[15]];
    let r = mat3_from_rows(&[
        rows[0], rows[1], rows[2], rows[4], rows[5], rows[6], rows[8], rows[9], rows[10],
    ]);
    let d = r.transpose() * r - DMat3::IDENTITY;
    let ortho = [d.x_axis, d.y_axis, d.z_axis]
        .iter()
        .map(|c| c.abs().max_element())
        .fold(0.0f64, f64::max);
    let t = match rigid_from_rows(&rows) {
        Some(t) if ortho <= 1e-3 && (r.determinant() - 1.0).abs() <= 1e-3 => t,
        _ => {
            return Err(Error::Input(format!(
                "pair line {line_no}: T_0to1 is not a rigid transform (|RᵀR − I| = {ortho:.2e}, \
                 det R = {:.4}, last row {last:?})",
                r.determinant()
            )))
        }
    };
    Ok(PairGt {
        name0: tok[0].to_string(),
        name1: tok[1].to_string(),
        k0,
        k1,
        t_0to1: t,
        index,
        shared_stem_key: false,
    })
}

/// Read a pair file; blank lines and lines starting with `#` are skipped.
pub fn read_pairs(path: &Path, fmt: PairFormat) -> Result<Vec<PairGt>> {
    let text = crate::fsutil::read_text(path, "pair file")?;
    let mut out: Vec<PairGt> = Vec::new();
    for (_, line) in crate::fsutil::text_lines(&text) {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let idx = out.len();
        out.push(parse_pair_line(l, fmt, idx)?);
    }
    if out.is_empty() {
        return Err(Error::Input(format!("no pairs in {}", path.display())));
    }
    let mut by_stem: std::collections::HashMap<String, Vec<usize>> = Default::default();
    for (i, p) in out.iter().enumerate() {
        by_stem.entry(p.stem_key()).or_default().push(i);
    }
    for ix in by_stem.values() {
        // The same pair repeated does not make its stem key ambiguous; other pairs do.
        let first = (&out[ix[0]].name0, &out[ix[0]].name1);
        if ix.iter().any(|&i| (&out[i].name0, &out[i].name1) != first) {
            for &i in ix {
                out[i].shared_stem_key = true;
            }
        }
    }
    Ok(out)
}

/// Read a depth map as metres (`scale` = units per metre, e.g. 1000 for millimetres); 0 = missing.
/// Binary PGM (P5, 8/16-bit big-endian) is read directly, anything else through `image`.
pub fn read_depth(path: &Path, scale: f32) -> Result<Grid> {
    let bytes = crate::fsutil::read_bounded(path, crate::decode::MAX_FILE_BYTES, "depth map")?;
    let bad = |m: &str| Error::Image {
        path: path.display().to_string(),
        msg: m.to_string(),
    };
    let raw = if bytes.starts_with(b"P5") {
        read_pgm(&bytes).map_err(|m| bad(&m))?
    } else {
        let img = crate::decode::decode_dynamic(&bytes, &path.display().to_string())?;
        let l = img.to_luma16();
        Grid::from_vec(
            l.width() as usize,
            l.height() as usize,
            l.pixels().map(|p| p.0[0] as f32).collect(),
        )?
    };
    if !(scale > 0.0) {
        return Err(Error::Config(format!(
            "depth scale must be positive, got {scale}"
        )));
    }
    Ok(raw.map(|v| v / scale))
}

/// A binary PGM (P5) from memory, sizes checked (overflow, image limit, truncation).
pub fn read_pgm(b: &[u8]) -> std::result::Result<Grid, String> {
    // header: P5 <ws> width <ws> height <ws> maxval <one ws> data; '#' comments allowed
    let mut pos = 2;
    let mut fields = Vec::new();
    while fields.len() < 3 {
        while pos < b.len() && (b[pos].is_ascii_whitespace() || b[pos] == b'#') {
            if b[pos] == b'#' {
                while pos < b.len() && b[pos] != b'\n' {
                    pos += 1;
                }
            } else {
                pos += 1;
            }
        }
        let start = pos;
        while pos < b.len() && b[pos].is_ascii_digit() {
            pos += 1;
        }
        if start == pos {
            return Err("truncated PGM header".into());
        }
        let v: usize = std::str::from_utf8(&b[start..pos])
            .unwrap_or("")
            .parse()
            .map_err(|_| "bad PGM header")?;
        fields.push(v);
    }
    pos += 1; // the single whitespace before the data
    let (w, h, maxval) = (fields[0], fields[1], fields[2]);
    if w == 0 || h == 0 || maxval == 0 || maxval > 65535 {
        return Err(format!("unsupported PGM {w}×{h} maxval {maxval}"));
    }
    let bpp = if maxval > 255 { 2 } else { 1 };
    let need = w
        .checked_mul(h)
        .and_then(|n| n.checked_mul(bpp))
        .filter(|&n| n as u64 <= crate::decode::MAX_PIXELS * 2)
        .ok_or_else(|| format!("PGM of {w}×{h} is larger than the image limit"))?;
    if b.len().saturating_sub(pos) < need {
        return Err(format!(
            "PGM data truncated: {} of {need} bytes",
            b.len().saturating_sub(pos)
        ));
    }
    let d = &b[pos..pos + need];
    let data = if bpp == 2 {
        d.chunks_exact(2)
            .map(|c| u16::from_be_bytes([c[0], c[1]]) as f32)
            .collect()
    } else {
        d.iter().map(|&v| v as f32).collect()
    };
    Grid::from_vec(w, h, data).map_err(|e| e.to_string())
}

/// Where the depth map of an image is: a path component `color`, `rgb`, `image` or `images` is
/// replaced by `depth`, and the extensions `pgm`, `png`, `tiff`, `tif` are tried in that order.
pub fn depth_path_for(root: &Path, name: &str) -> Result<PathBuf> {
    let comps: Vec<&str> = name.split('/').collect();
    for (i, c) in comps.iter().enumerate().rev() {
        if ["color", "rgb", "image", "images"].contains(c) {
            let mut parts: Vec<String> = comps.iter().map(|s| s.to_string()).collect();
            parts[i] = "depth".into();
            let rel = PathBuf::from(parts.join("/"));
            for ext in ["pgm", "png", "tiff", "tif"] {
                let p = root.join(rel.with_extension(ext));
                if p.exists() {
                    return Ok(p);
                }
            }
        }
    }
    Err(Error::Input(format!(
        "no depth map found for `{name}` under {} (expected a `color/`→`depth/` sibling with .pgm/.png/.tiff)",
        root.display()
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    const LINE: &str = "a/b/images/x.jpg a/b/images/y.jpg 500 0 320 0 510 240 0 0 1 600 0 300 0 610 200 0 0 1 1 0 0 0.5 0 1 0 0 0 0 1 0 0 0 0 1 10,20,30,40";

    #[test]
    fn parses_dloc_line_and_scene() {
        let p = parse_pair_line(LINE, PairFormat::Dloc, 0).unwrap();
        assert_eq!(p.k0.z_axis.x, 320.0);
        assert_eq!(p.k1.y_axis.y, 610.0);
        assert_eq!(p.t_0to1.translation.x, 0.5);
        assert_eq!(p.scene(), "b");
        assert_eq!(p.dataset(), "a");
        assert_eq!(p.stem_key(), "x-y");
        assert!(p.key().starts_with("x-y-") && p.key().len() == "x-y-".len() + 12);
        assert_eq!(p.file_keys(), [p.key(), p.stem_key()]);
        let q = parse_pair_line("color/1.png color/2.png 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1", PairFormat::Dloc, 0).unwrap();
        assert_eq!(q.scene(), "color");
    }

    #[test]
    fn superglue_format_drops_rotations() {
        let mut t: Vec<&str> = LINE.split_whitespace().collect();
        t.insert(2, "0");
        t.insert(3, "0");
        let p = parse_pair_line(&t.join(" "), PairFormat::SuperGlue, 3).unwrap();
        assert_eq!(p.k0.x_axis.x, 500.0);
        assert_eq!(p.index, 3);
    }

    #[test]
    fn bad_lines_error() {
        assert!(parse_pair_line("a b 1 2 3", PairFormat::Dloc, 0).is_err());
        let nan = LINE.replacen("500", "nan", 1);
        assert!(parse_pair_line(&nan, PairFormat::Dloc, 0).is_err());
        let zero = LINE.replacen("500", "0", 1);
        assert!(parse_pair_line(&zero, PairFormat::Dloc, 0).is_err());
        let txt = LINE.replacen("500", "abc", 1);
        assert!(parse_pair_line(&txt, PairFormat::Dloc, 0).is_err());
        let proj = LINE.replacen("0 0 0 1 10,20", "0 0 0.5 1 10,20", 1);
        assert!(parse_pair_line(&proj, PairFormat::Dloc, 0).is_err());
    }

    #[test]
    fn pair_files_with_cr_lines_a_bom_and_shared_stems() {
        let d = std::env::temp_dir().join(format!("samatcher-pairs-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let rest = LINE.split_once(' ').unwrap().1.split_once(' ').unwrap().1;
        let text = format!(
            "\u{feff}s0/color/1.jpg s0/color/2.jpg {rest}\rs1/color/1.jpg s1/color/2.jpg {rest}\r\
             s0/color/1.jpg s0/color/3.jpg {rest}\r"
        );
        let f = d.join("pairs.txt");
        std::fs::write(&f, text).unwrap();
        let p = read_pairs(&f, PairFormat::Dloc).unwrap();
        assert_eq!(p.len(), 3, "CR-only line endings are line endings");
        assert_eq!(
            p[0].name0, "s0/color/1.jpg",
            "the BOM is not part of the name"
        );
        assert!(p[0].shared_stem_key && p[1].shared_stem_key && !p[2].shared_stem_key);
        assert_ne!(p[0].key(), p[1].key());
        assert_eq!(p[0].file_keys(), [p[0].key()]);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn pgm_reader() {
        let mut b = b"P5\n# c\n2 1\n65535\n".to_vec();
        b.extend_from_slice(&[0x03, 0xE8, 0x00, 0x00]);
        let g = read_pgm(&b).unwrap();
        assert_eq!(g.data, vec![1000.0, 0.0]);
        assert!(read_pgm(b"P5\n2 1\n65535\n\x00").is_err());
        assert!(read_pgm(b"P5\n2").is_err());
    }
}
