//! Image decoding as OpenCV's `imread(path, IMREAD_COLOR)` delivers it to the official pipeline,
//! but in RGB order (the preprocessing swaps to BGR on request).
//!
//! * Formats: whatever the `image` crate decodes here (PNG, JPEG, TIFF, BMP, WebP, and the binary
//!   or ASCII PGM / PPM of maxval 255 or 65535: P2, P3, P5, P6), found from the content, not the
//!   file name. Other PNM (PBM, PAM, other maxvals, whose samples the crate does not scale as
//!   imread does) are refused ([`check_pnm`]).
//! * EXIF orientation is applied (imread does so unless `IMREAD_IGNORE_ORIENTATION`), for every
//!   format whose decoder reports one (JPEG, PNG `eXIf`, TIFF, WebP).
//! * Channels: grey is replicated to three channels; an alpha channel is dropped (no
//!   compositing), as imread's `IMREAD_COLOR` does.
//! * Depth: 16-bit samples become 8-bit as `value >> 8` (libpng's strip-16, what imread does for
//!   `IMREAD_COLOR` without `IMREAD_ANYDEPTH`); float samples are taken as `[0, 1]`, scaled by
//!   255, rounded and clamped.
//! * Size: both sides ≥ 1 and at most [`MAX_PIXELS`] pixels (checked from the header, before the
//!   pixels are decoded); anything else is an [`Error::Image`] naming the file and the problem.
//! * Memory: the decoded buffer (width × height × bytes per pixel of the stored colour type) plus
//!   its RGB8 conversion must fit the decode budget, [`DEFAULT_DECODE_BYTES`] (1 GiB) or `SAMATCHER_DECODE_BYTES=<bytes>`;
//!   the decoder's own allocations are capped at the same number.
//! * Files: only regular files (a FIFO or device is refused before it is opened), at most
//!   [`MAX_FILE_BYTES`]; a JPEG without its end-of-image marker (a truncated file) is refused
//!   instead of being decoded with grey filler, and so is one whose coded data is too short for
//!   the size its frame header claims ([`check_jpeg`]); so is a PGM / PPM too short for the
//!   pixels its header claims.

use crate::error::{Error, Result};
use image::{DynamicImage, ImageDecoder, ImageReader, RgbImage};
use serde::Serialize;
use std::io::Cursor;
use std::path::Path;

/// Largest accepted image: 100 megapixels (≈ 300 MB as RGB8, 1.2 GB as the f32 soft mask pair).
pub const MAX_PIXELS: u64 = 100_000_000;
/// Largest image (or depth map) file read: 1 GiB.
pub const MAX_FILE_BYTES: u64 = 1 << 30;
/// Default decode budget in bytes of the decoded buffer.
pub const DEFAULT_DECODE_BYTES: u64 = 1 << 30;

/// The decode budget: `SAMATCHER_DECODE_BYTES` (a positive integer) or [`DEFAULT_DECODE_BYTES`].
pub fn decode_budget() -> Result<u64> {
    match std::env::var("SAMATCHER_DECODE_BYTES") {
        Err(_) => Ok(DEFAULT_DECODE_BYTES),
        Ok(v) => match v.trim().parse::<u64>() {
            Ok(n) if n > 0 => Ok(n),
            _ => Err(Error::Config(format!(
                "SAMATCHER_DECODE_BYTES must be a positive number of bytes, got `{v}`"
            ))),
        },
    }
}

/// What the file held, for the record.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ImageSourceInfo {
    /// Stored size (before orientation).
    pub stored_width: u32,
    pub stored_height: u32,
    /// EXIF orientation code 1..8 (1 = none).
    pub exif_orientation: u8,
    /// The decoded colour type (`Rgb8`, `L16`, `Rgba8`, …).
    pub color: String,
}

/// A decoded image: RGB8 at the (oriented) original resolution.
#[derive(Clone, Debug)]
pub struct Decoded {
    pub rgb: RgbImage,
    pub info: ImageSourceInfo,
}

fn img_err(label: &str, msg: impl Into<String>) -> Error {
    Error::Image {
        path: label.to_string(),
        msg: msg.into(),
    }
}

/// Decode a file (see the module docs for the rules).
pub fn decode_file(path: &Path) -> Result<Decoded> {
    let bytes = crate::fsutil::read_bounded(path, MAX_FILE_BYTES, "image")?;
    decode_bytes(&bytes, &path.display().to_string())
}

/// The stored image (before orientation and the colour policy) under the same rules, for readers
/// that keep the stored channels (depth maps, masks).
pub fn decode_dynamic(bytes: &[u8], label: &str) -> Result<DynamicImage> {
    let (img, _, _) = decode_stored(bytes, label, MAX_PIXELS, decode_budget()?)?;
    Ok(img)
}

/// Decode an in-memory file (`label` names it in errors).
pub fn decode_bytes(bytes: &[u8], label: &str) -> Result<Decoded> {
    decode_reader(bytes, label, MAX_PIXELS, decode_budget()?)
}

/// [`decode_bytes`] with an explicit pixel limit.
pub fn decode_bytes_limited(bytes: &[u8], label: &str, max_pixels: u64) -> Result<Decoded> {
    decode_reader(bytes, label, max_pixels, decode_budget()?)
}

/// [`decode_bytes`] with an explicit pixel limit and decode budget (bytes).
pub fn decode_bytes_with(
    bytes: &[u8],
    label: &str,
    max_pixels: u64,
    budget: u64,
) -> Result<Decoded> {
    decode_reader(bytes, label, max_pixels, budget)
}

fn decode_reader(bytes: &[u8], label: &str, max_pixels: u64, budget: u64) -> Result<Decoded> {
    let (mut img, (w, h), orientation) = decode_stored(bytes, label, max_pixels, budget)?;
    let color = format!("{:?}", img.color());
    img.apply_orientation(orientation);
    Ok(Decoded {
        rgb: to_rgb8_imread(&img),
        info: ImageSourceInfo {
            stored_width: w,
            stored_height: h,
            exif_orientation: orientation.to_exif(),
            color,
        },
    })
}

/// A JPEG must end with its end-of-image marker `FF D9` (trailing padding of up to 4 KiB
/// allowed); entropy-coded data never contains it, so its absence means a truncated file.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let tail = &bytes[bytes.len().saturating_sub(4096)..];
    tail.windows(2).any(|w| w == [0xff, 0xd9])
}

/// A JPEG frame header: SOF marker, width, height, per component (H, V) sampling factors.
type JpegFrame = (u8, u64, u64, Vec<(u64, u64)>);

/// Refuses a JPEG whose entropy-coded data is too short for the image its frame header claims
/// (a tiny file claiming 9000×9000 would otherwise decode into an 81 MP buffer of filler).
/// Honest lower bounds, with `B` the number of 8×8 blocks of all components (each component
/// counted non-interleaved, the smallest count the format allows):
/// * baseline / extended sequential Huffman (SOF0, SOF1): every block of every component holds
///   a DC code and an end-of-block code (or AC codes), each at least 1 bit: `2·B` bits;
/// * progressive Huffman (SOF2): end-of-band runs can skip the AC bands of thousands of blocks
///   with one code, but the first DC scan codes each block's DC difference (≥ 1 bit): `B` bits.
///
/// Arithmetic-coded and lossless frames, and a height given later by a DNL marker, are left to
/// the decode budget. The count of entropy-coded bytes includes stuffing bytes (an upper bound).
fn check_jpeg(b: &[u8]) -> std::result::Result<(), String> {
    let u16_at = |o: usize| {
        b.get(o..o + 2)
            .map(|s| u16::from_be_bytes([s[0], s[1]]) as usize)
    };
    // (SOF marker, width, height, sampling factors) of the first frame header.
    let mut frame: Option<JpegFrame> = None;
    let (mut pos, mut entropy) = (2usize, 0u64);
    while pos + 1 < b.len() {
        if b[pos] != 0xff {
            return Ok(()); // not a marker where one must be: left to the decoder
        }
        let m = b[pos + 1];
        pos += 2;
        match m {
            0xff => pos -= 1, // fill byte
            0xd8 | 0x01 | 0xd0..=0xd7 => {}
            0xd9 => break,
            _ => {
                let Some(len) = u16_at(pos) else { break };
                let seg = b.get(pos + 2..pos + len.max(2)).unwrap_or(&[]);
                let is_sof = matches!(m, 0xc0..=0xcf) && !matches!(m, 0xc4 | 0xc8 | 0xcc);
                if frame.is_none() && is_sof && seg.len() >= 6 {
                    let (y, x, nf) = (
                        u16::from_be_bytes([seg[1], seg[2]]) as u64,
                        u16::from_be_bytes([seg[3], seg[4]]) as u64,
                        seg[5] as usize,
                    );
                    // Per component: (horizontal, vertical) sampling factor.
                    let comps: Vec<(u64, u64)> = seg
                        .get(6..6 + 3 * nf)
                        .unwrap_or(&[])
                        .chunks_exact(3)
                        .map(|c| ((c[1] >> 4) as u64, (c[1] & 15) as u64))
                        .collect();
                    frame = Some((m, x, y, comps));
                }
                pos += len;
                if m == 0xda {
                    // Entropy-coded data up to the next marker other than RSTn / stuffing.
                    let start = pos;
                    while pos + 1 < b.len()
                        && (b[pos] != 0xff || matches!(b[pos + 1], 0x00 | 0xd0..=0xd7))
                    {
                        pos += 1;
                    }
                    entropy += pos.saturating_sub(start) as u64;
                }
            }
        }
    }
    let Some((sof, x, y, comps)) = frame else {
        return Ok(());
    };
    let bits_per_block = match sof {
        0xc0 | 0xc1 => 2,
        0xc2 => 1,
        _ => return Ok(()),
    };
    let hmax = comps.iter().map(|c| c.0).max().unwrap_or(0);
    let vmax = comps.iter().map(|c| c.1).max().unwrap_or(0);
    if x == 0 || y == 0 || hmax == 0 || vmax == 0 || comps.iter().any(|c| c.0 == 0 || c.1 == 0) {
        return Ok(()); // DNL height or a malformed frame: left to the decoder
    }
    let blocks: u64 = comps
        .iter()
        .map(|&(h, v)| (x * h).div_ceil(hmax).div_ceil(8) * (y * v).div_ceil(vmax).div_ceil(8))
        .sum();
    let need = (blocks * bits_per_block).div_ceil(8);
    if entropy < need {
        return Err(format!(
            "JPEG claims {x}×{y} ({} components, {blocks} blocks of 8×8) but the file of {} bytes \
             holds only {entropy} bytes of coded data, fewer than the {need} such an image needs: \
             refusing to decode it",
            comps.len(),
            b.len()
        ));
    }
    Ok(())
}

/// The TIFF decoder reads the first IFD with its own default limits (up to 256 MiB buffers)
/// before ours apply (found by `tests/fuzz.rs`: a 483-byte file allocated 176 MB), so a TIFF's
/// first IFD is checked here first: every tag's values lie inside the file, and the image size
/// the tags claim fits the pixel limit and the decode budget.
fn check_tiff(b: &[u8], max_pixels: u64, budget: u64) -> std::result::Result<(), String> {
    let le = match b.get(..4) {
        Some(b"II*\0") => true,
        Some(b"MM\0*") => false,
        _ => return Ok(()), // BigTIFF and others: left to the decoder
    };
    let u16_at = |o: usize| -> Option<u64> {
        let s: [u8; 2] = b.get(o..o + 2)?.try_into().ok()?;
        Some(if le {
            u16::from_le_bytes(s)
        } else {
            u16::from_be_bytes(s)
        } as u64)
    };
    let u32_at = |o: usize| -> Option<u64> {
        let s: [u8; 4] = b.get(o..o + 4)?.try_into().ok()?;
        Some(if le {
            u32::from_le_bytes(s)
        } else {
            u32::from_be_bytes(s)
        } as u64)
    };
    let bad = || "malformed TIFF header".to_string();
    let ifd = u32_at(4).ok_or_else(bad)? as usize;
    let n = u16_at(ifd).ok_or_else(bad)? as usize;
    let (mut w, mut h, mut spp, mut bps) = (None, None, 1u64, 8u64);
    for i in 0..n {
        let e = ifd + 2 + 12 * i;
        let (Some(tag), Some(ty), Some(count)) = (u16_at(e), u16_at(e + 2), u32_at(e + 4)) else {
            return Err("truncated TIFF directory".into());
        };
        let size = match ty {
            1 | 2 | 6 | 7 => 1,
            3 | 8 => 2,
            4 | 9 | 11 | 13 => 4,
            5 | 10 | 12 | 16..=18 => 8,
            _ => 1,
        };
        let bytes = count.saturating_mul(size);
        if bytes > 4 {
            let off = u32_at(e + 8).ok_or_else(bad)?;
            if off.saturating_add(bytes) > b.len() as u64 {
                return Err(format!(
                    "TIFF tag {tag} claims {bytes} bytes of values beyond the end of the file"
                ));
            }
        }
        let val = || -> Option<u64> {
            match ty {
                3 => u16_at(e + 8),
                4 => u32_at(e + 8),
                _ => None,
            }
        };
        match tag {
            256 => w = val(),
            257 => h = val(),
            258 => bps = val().unwrap_or(8).max(1),
            277 => spp = val().unwrap_or(1).max(1),
            _ => {}
        }
    }
    if let (Some(w), Some(h)) = (w, h) {
        let px = w.saturating_mul(h);
        let need = px.saturating_mul(spp).saturating_mul(bps.div_ceil(8));
        if px > max_pixels || need.saturating_add(px.saturating_mul(3)) > budget {
            return Err(format!(
                "TIFF of {w}×{h} × {spp} samples of {bps} bits exceeds the pixel limit or the \
                 decode budget of {budget} bytes"
            ));
        }
    }
    Ok(())
}

/// Accepts only the PNM variants decoded as imread decodes them: PGM / PPM (`P2`, `P3` ASCII,
/// `P5`, `P6` binary) of maxval 255 (8-bit samples as stored) or 65535 (16-bit, `>> 8` as for
/// PNG); the crate leaves other maxvals unscaled and decodes binary PBM as 0/1. Also refuses a
/// file too short for the pixels its header claims (a tiny file claiming 10000×10000 would
/// otherwise allocate the whole buffer first): binary data needs every sample's bytes, ASCII
/// data at least a digit and a separator per sample.
fn check_pnm(b: &[u8]) -> std::result::Result<(), String> {
    let kind = match b.get(..2) {
        Some(b"P2") => "P2 (ASCII PGM)",
        Some(b"P3") => "P3 (ASCII PPM)",
        Some(b"P5") => "P5 (PGM)",
        Some(b"P6") => "P6 (PPM)",
        Some(m) => {
            return Err(format!(
                "PNM `{}` (PBM or PAM) is not supported: only PGM / PPM (P2, P3, P5, P6)",
                String::from_utf8_lossy(m)
            ))
        }
        None => return Err("truncated PNM header".into()),
    };
    // Width, height, maxval: decimal tokens separated by whitespace and `#` comments.
    let mut pos = 2;
    let mut fields = [0u64; 3];
    for f in &mut fields {
        loop {
            match b.get(pos) {
                Some(c) if c.is_ascii_whitespace() => pos += 1,
                Some(b'#') => {
                    while b.get(pos).is_some_and(|&c| c != b'\n' && c != b'\r') {
                        pos += 1;
                    }
                }
                _ => break,
            }
        }
        let start = pos;
        while let Some(c) = b.get(pos).filter(|c| c.is_ascii_digit()) {
            *f = f.saturating_mul(10).saturating_add((c - b'0') as u64);
            pos += 1;
        }
        if pos == start {
            return Err(format!("malformed {kind} header"));
        }
    }
    let [w, h, maxval] = fields;
    if maxval != 255 && maxval != 65535 {
        return Err(format!(
            "{kind} of maxval {maxval} is not supported: only 255 (8-bit) or 65535 (16-bit)"
        ));
    }
    let samples = w
        .saturating_mul(h)
        .saturating_mul(if matches!(b[1], b'3' | b'6') { 3 } else { 1 });
    // One whitespace byte ends the header.
    let data = b.len().saturating_sub(pos + 1) as u64;
    let need = if matches!(b[1], b'5' | b'6') {
        samples.saturating_mul(if maxval > 255 { 2 } else { 1 })
    } else {
        samples.saturating_mul(2).saturating_sub(1)
    };
    if data < need {
        return Err(format!(
            "{kind} claims {w}×{h} but holds only {data} bytes of pixel data, fewer than the \
             {need} such an image needs: refusing to decode it"
        ));
    }
    Ok(())
}

type Stored = (DynamicImage, (u32, u32), image::metadata::Orientation);

fn decode_stored(bytes: &[u8], label: &str, max_pixels: u64, budget: u64) -> Result<Stored> {
    let mut reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| img_err(label, e.to_string()))?;
    let Some(format) = reader.format() else {
        return Err(img_err(label, "unknown or unsupported image format"));
    };
    if format == image::ImageFormat::Tiff {
        check_tiff(bytes, max_pixels, budget).map_err(|m| img_err(label, m))?;
    }
    if format == image::ImageFormat::Jpeg && !jpeg_is_complete(bytes) {
        return Err(img_err(
            label,
            "truncated JPEG (no end-of-image marker): refusing to decode a partial image",
        ));
    }
    if format == image::ImageFormat::Jpeg {
        check_jpeg(bytes).map_err(|m| img_err(label, m))?;
    }
    if format == image::ImageFormat::Pnm {
        check_pnm(bytes).map_err(|m| img_err(label, m))?;
    }
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(budget);
    reader.limits(limits);
    let mut dec = reader
        .into_decoder()
        .map_err(|e| img_err(label, format!("cannot decode: {e}")))?;
    let (w, h) = dec.dimensions();
    if w == 0 || h == 0 {
        return Err(img_err(label, format!("image has zero size ({w}×{h})")));
    }
    let px = w as u64 * h as u64;
    if px > max_pixels {
        return Err(img_err(
            label,
            format!(
                "{w}×{h} = {:.1} MP exceeds the limit of {:.0} MP",
                px as f64 / 1e6,
                max_pixels as f64 / 1e6
            ),
        ));
    }
    // The stored buffer plus its RGB8 conversion.
    let need = dec.total_bytes().saturating_add(w as u64 * h as u64 * 3);
    if need > budget {
        return Err(img_err(
            label,
            format!(
                "decoding {w}×{h} {:?} needs {need} bytes, more than the decode budget of {budget} \
                 bytes (SAMATCHER_DECODE_BYTES)",
                dec.color_type()
            ),
        ));
    }
    let orientation = dec
        .orientation()
        .unwrap_or(image::metadata::Orientation::NoTransforms);
    let img =
        DynamicImage::from_decoder(dec).map_err(|e| img_err(label, format!("corrupt: {e}")))?;
    Ok((img, (w, h), orientation))
}

/// The channel / depth policy of `imread(IMREAD_COLOR)` (module docs), in RGB order.
pub fn to_rgb8_imread(img: &DynamicImage) -> RgbImage {
    use DynamicImage as D;
    let (w, h) = (img.width(), img.height());
    let from = |f: &dyn Fn(u32, u32) -> [u8; 3]| {
        let mut out = RgbImage::new(w, h);
        for (x, y, p) in out.enumerate_pixels_mut() {
            p.0 = f(x, y);
        }
        out
    };
    let f2u = |v: f32| (v * 255.0).round().clamp(0.0, 255.0) as u8;
    match img {
        D::ImageRgb8(i) => i.clone(),
        D::ImageLuma8(i) => from(&|x, y| [i.get_pixel(x, y).0[0]; 3]),
        D::ImageLumaA8(i) => from(&|x, y| [i.get_pixel(x, y).0[0]; 3]),
        D::ImageRgba8(i) => from(&|x, y| {
            let p = i.get_pixel(x, y).0;
            [p[0], p[1], p[2]]
        }),
        D::ImageLuma16(i) => from(&|x, y| [(i.get_pixel(x, y).0[0] >> 8) as u8; 3]),
        D::ImageLumaA16(i) => from(&|x, y| [(i.get_pixel(x, y).0[0] >> 8) as u8; 3]),
        D::ImageRgb16(i) => from(&|x, y| i.get_pixel(x, y).0.map(|v| (v >> 8) as u8)),
        D::ImageRgba16(i) => from(&|x, y| {
            let p = i.get_pixel(x, y).0;
            [p[0], p[1], p[2]].map(|v| (v >> 8) as u8)
        }),
        D::ImageRgb32F(i) => from(&|x, y| i.get_pixel(x, y).0.map(f2u)),
        D::ImageRgba32F(i) => from(&|x, y| {
            let p = i.get_pixel(x, y).0;
            [p[0], p[1], p[2]].map(f2u)
        }),
        other => other.to_rgb8(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{ImageEncoder, Luma, Rgb, Rgba};

    /// Big-endian TIFF-header EXIF block holding one Orientation entry.
    fn exif_orientation(code: u16) -> Vec<u8> {
        let mut e = b"MM\0\x2a\0\0\0\x08".to_vec();
        e.extend_from_slice(&1u16.to_be_bytes()); // one entry
        e.extend_from_slice(&0x0112u16.to_be_bytes()); // Orientation
        e.extend_from_slice(&3u16.to_be_bytes()); // SHORT
        e.extend_from_slice(&1u32.to_be_bytes()); // count
        e.extend_from_slice(&code.to_be_bytes());
        e.extend_from_slice(&[0, 0]);
        e.extend_from_slice(&0u32.to_be_bytes()); // next IFD
        e
    }

    /// A 3×2 image with distinct corner colours.
    fn sample() -> RgbImage {
        let mut i = RgbImage::new(3, 2);
        for (x, y, p) in i.enumerate_pixels_mut() {
            *p = Rgb([(x * 80) as u8, (y * 200) as u8, 7]);
        }
        i
    }

    fn png_with_exif(img: &RgbImage, code: Option<u16>) -> Vec<u8> {
        let mut buf = Vec::new();
        let mut enc = image::codecs::png::PngEncoder::new(&mut buf);
        if let Some(c) = code {
            enc.set_exif_metadata(exif_orientation(c)).unwrap();
        }
        enc.write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .unwrap();
        buf
    }

    #[test]
    fn png_exif_orientation_is_applied() {
        let img = sample();
        let plain = decode_bytes(&png_with_exif(&img, None), "plain").unwrap();
        assert_eq!(plain.rgb, img);
        assert_eq!(plain.info.exif_orientation, 1);
        // 6 = rotate 90° clockwise: new (x, y) = (H−1−y, x) of the stored image
        let rot = decode_bytes(&png_with_exif(&img, Some(6)), "rot").unwrap();
        assert_eq!(rot.info.exif_orientation, 6);
        assert_eq!((rot.rgb.width(), rot.rgb.height()), (2, 3));
        for y in 0..3u32 {
            for x in 0..2u32 {
                assert_eq!(
                    rot.rgb.get_pixel(x, y),
                    img.get_pixel(y, 1 - x),
                    "({x},{y})"
                );
            }
        }
        // 3 = rotate 180°
        let r180 = decode_bytes(&png_with_exif(&img, Some(3)), "r180").unwrap();
        assert_eq!(r180.rgb.get_pixel(0, 0), img.get_pixel(2, 1));
    }

    #[test]
    fn jpeg_exif_orientation_is_applied() {
        // a 16×8 JPEG, left half black, right half white; orientation 8 (rotate 270° cw)
        let mut img = RgbImage::new(16, 8);
        for (x, _, p) in img.enumerate_pixels_mut() {
            *p = if x < 8 { Rgb([0; 3]) } else { Rgb([255; 3]) };
        }
        let mut buf = Vec::new();
        let mut enc = image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, 95);
        enc.set_exif_metadata(exif_orientation(8)).unwrap();
        enc.write_image(img.as_raw(), 16, 8, image::ExtendedColorType::Rgb8)
            .unwrap();
        let d = decode_bytes(&buf, "jpeg").unwrap();
        assert_eq!(d.info.exif_orientation, 8);
        assert_eq!((d.rgb.width(), d.rgb.height()), (8, 16));
        // rotating 270° cw moves the right (white) half to the top
        assert!(
            d.rgb.get_pixel(4, 2).0[0] > 200,
            "{:?}",
            d.rgb.get_pixel(4, 2)
        );
        assert!(d.rgb.get_pixel(4, 13).0[0] < 50);
    }

    #[test]
    fn gray_rgba_and_16_bit_follow_imread_color() {
        let g = image::GrayImage::from_fn(2, 1, |x, _| Luma([if x == 0 { 10 } else { 250 }]));
        let r = to_rgb8_imread(&DynamicImage::ImageLuma8(g));
        assert_eq!(r.get_pixel(0, 0).0, [10, 10, 10]);
        assert_eq!(r.get_pixel(1, 0).0, [250, 250, 250]);
        let a = image::RgbaImage::from_pixel(1, 1, Rgba([1, 2, 3, 0]));
        assert_eq!(
            to_rgb8_imread(&DynamicImage::ImageRgba8(a))
                .get_pixel(0, 0)
                .0,
            [1, 2, 3]
        );
        // 16-bit: v >> 8 (0x12FF → 0x12, not the rounded 0x13)
        let l16 = image::ImageBuffer::<Luma<u16>, Vec<u16>>::from_pixel(1, 1, Luma([0x12FF]));
        assert_eq!(
            to_rgb8_imread(&DynamicImage::ImageLuma16(l16))
                .get_pixel(0, 0)
                .0,
            [0x12; 3]
        );
        let c16 =
            image::ImageBuffer::<Rgb<u16>, Vec<u16>>::from_pixel(1, 1, Rgb([65535, 256, 255]));
        assert_eq!(
            to_rgb8_imread(&DynamicImage::ImageRgb16(c16))
                .get_pixel(0, 0)
                .0,
            [255, 1, 0]
        );
        // through the PNG decoder: a 16-bit grey PNG
        let mut buf = Vec::new();
        let px: Vec<u8> = [0xABCDu16, 0x0100]
            .iter()
            .flat_map(|v| v.to_ne_bytes())
            .collect();
        image::codecs::png::PngEncoder::new(&mut buf)
            .write_image(&px, 2, 1, image::ExtendedColorType::L16)
            .unwrap();
        let d = decode_bytes(&buf, "l16").unwrap();
        assert_eq!(d.rgb.get_pixel(0, 0).0, [0xAB; 3]);
        assert_eq!(d.rgb.get_pixel(1, 0).0, [0x01; 3]);
        assert_eq!(d.info.color, "L16");
    }

    /// PGM and PPM (binary and ASCII, 8- and 16-bit) decode under the imread rules; the PNM
    /// variants the crate would decode differently, and a file too short for its header's
    /// size, are refused with the reason.
    #[test]
    fn pgm_and_ppm_decode() {
        // P5, 3×2, 8-bit, a comment in the header: grey replicated to RGB.
        let mut p5 = b"P5\n# a comment\n3 2\n255\n".to_vec();
        p5.extend_from_slice(&[0, 10, 20, 100, 200, 255]);
        let d = decode_bytes(&p5, "a.pgm").unwrap();
        assert_eq!((d.rgb.width(), d.rgb.height()), (3, 2));
        assert_eq!(d.rgb.get_pixel(1, 0).0, [10; 3]);
        assert_eq!(d.rgb.get_pixel(2, 1).0, [255; 3]);
        assert_eq!(d.info.color, "L8");
        // P6, 2×1, 8-bit.
        let mut p6 = b"P6 2 1 255\n".to_vec();
        p6.extend_from_slice(&[1, 2, 3, 250, 128, 0]);
        let d = decode_bytes(&p6, "a.ppm").unwrap();
        assert_eq!(d.rgb.get_pixel(0, 0).0, [1, 2, 3]);
        assert_eq!(d.rgb.get_pixel(1, 0).0, [250, 128, 0]);
        // P5 16-bit (big-endian samples): v >> 8.
        let mut p16 = b"P5 2 1 65535\n".to_vec();
        p16.extend_from_slice(&[0x12, 0xff, 0xab, 0x00]);
        let d = decode_bytes(&p16, "b.pgm").unwrap();
        assert_eq!(d.rgb.get_pixel(0, 0).0, [0x12; 3]);
        assert_eq!(d.rgb.get_pixel(1, 0).0, [0xab; 3]);
        // ASCII P3.
        let d = decode_bytes(b"P3\n1 1\n255\n7 8 9\n", "c.ppm").unwrap();
        assert_eq!(d.rgb.get_pixel(0, 0).0, [7, 8, 9]);
        for (bytes, needle) in [
            (&b"P4 8 1\n\x0f"[..], "PBM or PAM"),
            (
                &b"P7\nWIDTH 1\nHEIGHT 1\nDEPTH 1\nMAXVAL 255\nENDHDR\n\x00"[..],
                "PBM or PAM",
            ),
            (&b"P5 2 1 15\n\x01\x02"[..], "maxval 15"),
            (
                &b"P6 10000 10000 255\n\x01\x02\x03"[..],
                "holds only 3 bytes",
            ),
            (&b"P5 3 2 255\n\x01\x02\x03\x04\x05"[..], "fewer than the 6"),
            (&b"P2 x"[..], "malformed P2"),
        ] {
            let e = decode_bytes(bytes, "bad.pnm").unwrap_err().to_string();
            assert!(e.contains(needle) && e.contains("bad.pnm"), "{needle}: {e}");
        }
    }

    #[test]
    fn bad_inputs_are_clear_errors() {
        let e = decode_bytes(b"not an image at all", "junk").unwrap_err();
        assert!(e.to_string().contains("junk"), "{e}");
        // truncated PNG: header fine, data cut
        let full = png_with_exif(&sample(), None);
        let e = decode_bytes(&full[..full.len() / 2], "cut").unwrap_err();
        assert!(e.to_string().contains("cut"), "{e}");
        // the pixel limit is checked from the header
        let big = png_with_exif(&RgbImage::new(100, 50), None);
        let e = decode_bytes_limited(&big, "big", 4999).unwrap_err();
        assert!(e.to_string().contains("exceeds the limit"), "{e}");
        assert!(decode_bytes_limited(&big, "big", 5000).is_ok());
        // the default 100 MP limit, from a BMP header claiming 20000×10000 (no pixel data)
        let mut bmp = b"BM".to_vec();
        bmp.extend_from_slice(&(54u32 + 600_000_000).to_le_bytes());
        bmp.extend_from_slice(&[0; 4]);
        bmp.extend_from_slice(&54u32.to_le_bytes());
        for v in [40i32, 20000, 10000] {
            bmp.extend_from_slice(&v.to_le_bytes());
        }
        bmp.extend_from_slice(&1u16.to_le_bytes());
        bmp.extend_from_slice(&24u16.to_le_bytes());
        bmp.extend_from_slice(&[0; 24]);
        let e = decode_bytes(&bmp, "huge.bmp").unwrap_err();
        assert!(
            e.to_string()
                .contains("200.0 MP exceeds the limit of 100 MP"),
            "{e}"
        );
        let e = decode_file(Path::new("/nonexistent/x.png")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/x.png"), "{e}");
    }
}
