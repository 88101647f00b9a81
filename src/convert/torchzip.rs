//! PyTorch's zip checkpoint format (`torch.save` since 1.6): `<top>/data.pkl` (the pickled object
//! graph, read with the restricted reader of [`super::pickle`]), `<top>/data/<key>` (one raw
//! storage per entry), `<top>/byteorder`, `<top>/version`. The top folder name varies.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::Path;

use zip::result::ZipError;
use zip::ZipArchive;

use super::pickle::{self, Id, Pickle, TensorRef, Value};
use crate::error::{Error, Result};
use crate::tensorio::dtype::{convert_elements, ConvStats, DType};

/// Largest `data.pkl` accepted (a full SAMatcher state_dict pickle is about 150 kB).
pub const MAX_PICKLE_BYTES: u64 = 64 << 20;
/// Largest element count of a tensor that reads more elements than its storage holds
/// (zero-stride broadcast views); everything else is bounded by the archive's own size.
pub const MAX_BROADCAST_ELEMS: u64 = 1 << 28;
/// Bytes converted per step when streaming a tensor.
const CHUNK: usize = 1 << 20;

/// What a file is, judged from its first bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileFormat {
    /// A zip archive (PyTorch's checkpoint format if it holds a `data.pkl`).
    Zip,
    Safetensors,
    /// A legacy (pre-1.6, non-zip) `torch.save` file: a bare pickle stream, or a tar archive.
    LegacyTorch,
    Unknown,
}

/// Detects the format of `path` from its first bytes.
pub fn detect_format(path: &Path) -> Result<FileFormat> {
    let (mut f, len) = crate::fsutil::open_regular(path)?;
    let mut head = vec![0u8; 512.min(len as usize)];
    f.read_exact(&mut head).map_err(|e| Error::io(path, e))?;
    Ok(detect_format_bytes(&head))
}

/// [`detect_format`] on the first (up to 512) bytes of a file.
pub fn detect_format_bytes(head: &[u8]) -> FileFormat {
    if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        return FileFormat::Zip;
    }
    // safetensors: u64 LE header length, then a JSON object. Recognised by the `{` alone, so
    // that a corrupt length is reported by the safetensors parser (one message everywhere).
    if head.len() >= 9 && head[8] == b'{' {
        return FileFormat::Safetensors;
    }
    // Legacy torch.save: a pickle (PROTO 2..5) whose first object is the magic number
    // 0x1950a86a20f9469cfc6c (LONG1), or the old tar format.
    if head.len() >= 2 && head[0] == 0x80 && (2..=5).contains(&head[1]) {
        return FileFormat::LegacyTorch;
    }
    if head.len() >= 262 && &head[257..262] == b"ustar" {
        return FileFormat::LegacyTorch;
    }
    FileFormat::Unknown
}

/// The error for a legacy `torch.save` file.
pub fn legacy_error(path: &Path) -> Error {
    Error::Checkpoint {
        path: path.display().to_string(),
        msg: "this is a legacy (non-zip) torch.save file, which cannot be read without \
              executing Python; re-save it with a recent PyTorch (zip format), e.g. \
              `torch.save(torch.load(f), g)` with torch >= 1.6"
            .into(),
    }
}

/// A value of a state_dict: a tensor, or something else (described).
#[derive(Debug, Clone, PartialEq)]
pub enum Entry {
    Tensor(TensorRef),
    Other(String),
}

/// The tensors of one checkpoint after unwrapping and prefix stripping.
#[derive(Debug, Clone)]
pub struct StateDict {
    /// The top-level key the state_dict was found under (`None`: the file is a bare state_dict).
    pub wrapper: Option<String>,
    /// Prefixes stripped from the names (`module.`, `model.`).
    pub stripped: Vec<String>,
    pub entries: Vec<(String, Entry)>,
    pub warnings: Vec<String>,
}

impl StateDict {
    pub fn tensor_count(&self) -> usize {
        self.entries
            .iter()
            .filter(|(_, e)| matches!(e, Entry::Tensor(_)))
            .count()
    }
}

/// An opened PyTorch zip checkpoint.
pub struct TorchCheckpoint<R: Read + Seek = BufReader<File>> {
    /// For messages.
    pub name: String,
    archive: ZipArchive<R>,
    /// The archive's top folder (`<top>/data.pkl`).
    pub prefix: String,
    pub big_endian: bool,
    /// Contents of `<top>/version`, if any.
    pub version: Option<String>,
    pub pickle: Pickle,
    /// Cache of storage entry sizes: key → (zip index, uncompressed size).
    storages: HashMap<String, (usize, u64)>,
}

impl TorchCheckpoint<BufReader<File>> {
    /// Opens a file, with a clear error when it is not a PyTorch zip checkpoint.
    pub fn open(path: &Path) -> Result<Self> {
        match detect_format(path)? {
            FileFormat::Zip => {}
            FileFormat::LegacyTorch => return Err(legacy_error(path)),
            FileFormat::Safetensors => {
                return Err(Error::Checkpoint {
                    path: path.display().to_string(),
                    msg: "this is a safetensors file, not a PyTorch checkpoint".into(),
                })
            }
            FileFormat::Unknown => {
                return Err(Error::Checkpoint {
                    path: path.display().to_string(),
                    msg: "neither a PyTorch zip checkpoint nor a safetensors file".into(),
                })
            }
        }
        let (f, _) = crate::fsutil::open_regular(path)?;
        Self::from_reader(
            BufReader::with_capacity(1 << 16, f),
            &path.display().to_string(),
        )
    }
}

fn zip_msg(e: ZipError) -> String {
    match e {
        ZipError::Io(e) => format!("I/O error reading the archive: {e}"),
        ZipError::InvalidArchive(m) => format!("corrupt zip archive: {m}"),
        ZipError::UnsupportedArchive(m) => format!("unsupported zip archive: {m}"),
        ZipError::FileNotFound => "entry not found".into(),
        other => format!("zip error: {other}"),
    }
}

impl<R: Read + Seek> TorchCheckpoint<R> {
    fn err(&self, msg: impl Into<String>) -> Error {
        Error::Checkpoint {
            path: self.name.clone(),
            msg: msg.into(),
        }
    }

    /// Reads the archive directory and decodes `data.pkl`. Storages are read later, on demand.
    pub fn from_reader(reader: R, name: &str) -> Result<Self> {
        let cerr = |msg: String| Error::Checkpoint {
            path: name.to_string(),
            msg,
        };
        let mut archive = ZipArchive::new(reader)
            .map_err(|e| cerr(format!("{} (truncated or not a zip file?)", zip_msg(e))))?;
        let pkls: Vec<String> = archive
            .file_names()
            .filter(|n| {
                n.strip_suffix("data.pkl").is_some_and(|p| {
                    p.is_empty() || (p.ends_with('/') && p.matches('/').count() == 1)
                })
            })
            .map(str::to_string)
            .collect();
        let pkl = match pkls.as_slice() {
            [one] => one.clone(),
            [] => {
                return Err(cerr(
                    "zip archive without a `<top>/data.pkl`: not a PyTorch checkpoint".into(),
                ))
            }
            many => {
                return Err(cerr(format!(
                    "ambiguous archive: several pickles {}",
                    many.join(", ")
                )))
            }
        };
        let prefix = pkl.strip_suffix("data.pkl").unwrap().to_string();
        let read_small =
            |archive: &mut ZipArchive<R>, entry: &str, limit: u64| -> Result<Option<Vec<u8>>> {
                let mut f = match archive.by_name(entry) {
                    Ok(f) => f,
                    Err(ZipError::FileNotFound) => return Ok(None),
                    Err(e) => return Err(cerr(format!("`{entry}`: {}", zip_msg(e)))),
                };
                if f.size() > limit {
                    return Err(cerr(format!(
                        "`{entry}` declares {} bytes, more than the {limit} accepted",
                        f.size()
                    )));
                }
                let mut buf = Vec::new();
                (&mut f)
                    .take(limit + 1)
                    .read_to_end(&mut buf)
                    .map_err(|e| cerr(format!("reading `{entry}`: {e} (corrupt entry?)")))?;
                if buf.len() as u64 > limit {
                    return Err(cerr(format!(
                        "`{entry}` is larger than the {limit} bytes accepted"
                    )));
                }
                Ok(Some(buf))
            };
        let data = read_small(&mut archive, &pkl, MAX_PICKLE_BYTES)?
            .ok_or_else(|| cerr(format!("`{pkl}` is listed but cannot be found")))?;
        let big_endian = match read_small(&mut archive, &format!("{prefix}byteorder"), 64)? {
            None => false,
            Some(b) => match String::from_utf8_lossy(&b).trim() {
                "little" => false,
                "big" => true,
                other => return Err(cerr(format!("unknown byteorder {other:?}"))),
            },
        };
        let version = read_small(&mut archive, &format!("{prefix}version"), 64)?
            .map(|b| String::from_utf8_lossy(&b).trim().to_string());
        let pickle = pickle::parse(&data).map_err(|e| cerr(format!("`{pkl}`: {e}")))?;
        Ok(TorchCheckpoint {
            name: name.to_string(),
            archive,
            prefix,
            big_endian,
            version,
            pickle,
            storages: HashMap::new(),
        })
    }

    /// The state_dict (see [`state_dict_of`]).
    pub fn state_dict(&self) -> Result<StateDict> {
        state_dict_of(&self.pickle, &self.name)
    }

    /// Size of the archive entry of storage `key`.
    pub fn storage_size(&mut self, key: &str) -> Result<u64> {
        Ok(self.storage_entry(key)?.1)
    }

    fn storage_entry(&mut self, key: &str) -> Result<(usize, u64)> {
        if let Some(&e) = self.storages.get(key) {
            return Ok(e);
        }
        let name = format!("{}data/{key}", self.prefix);
        let Some(index) = self.archive.index_for_name(&name) else {
            return Err(self.err(format!("storage `{name}` is missing from the archive")));
        };
        let size = match self.archive.by_index(index) {
            Ok(f) => Ok(f.size()),
            Err(e) => Err(zip_msg(e)),
        };
        let size = size.map_err(|m| self.err(format!("storage `{name}`: {m}")))?;
        self.storages.insert(key.to_string(), (index, size));
        Ok((index, size))
    }

    /// Checks that tensor `t` (named `name`) lies inside its storage and that the storage lies
    /// inside its archive entry, without reading data. Returns the element count.
    pub fn check_tensor(&mut self, name: &str, t: &TensorRef) -> Result<u64> {
        let s = &t.storage;
        let es = s.dtype.size() as u64;
        let numel = t
            .numel()
            .ok_or_else(|| self.err(format!("`{name}`: shape {:?} overflows", t.shape)))?;
        let end = t
            .storage_end()
            .ok_or_else(|| self.err(format!("`{name}`: strides {:?} overflow", t.stride)))?;
        if end > s.numel {
            return Err(self.err(format!(
                "`{name}` (shape {:?}, stride {:?}, offset {}) needs {end} elements of storage `{}`, \
                 which declares only {}",
                t.shape, t.stride, t.offset, s.key, s.numel
            )));
        }
        if numel > s.numel && numel > MAX_BROADCAST_ELEMS {
            return Err(self.err(format!(
                "`{name}` claims {numel} elements from a storage of {}",
                s.numel
            )));
        }
        let need = s
            .numel
            .checked_mul(es)
            .ok_or_else(|| self.err(format!("storage `{}` size overflows", s.key)))?;
        let have = self.storage_size(&s.key)?;
        if need > have {
            return Err(self.err(format!(
                "storage `{}data/{}` of `{name}` declares {} {} elements ({need} bytes) but the \
                 archive entry has {have} bytes",
                self.prefix,
                s.key,
                s.numel,
                s.dtype.torch_name()
            )));
        }
        Ok(numel)
    }

    /// Streams the elements of several tensors of one storage, converted to their output dtypes,
    /// into `sink` in the given order (which should be by increasing offset; a tensor starting
    /// before the read position reopens the entry). The entry is read to its end afterwards so
    /// that its CRC is verified. `progress` receives output byte counts.
    pub fn stream_storage<W: std::io::Write>(
        &mut self,
        key: &str,
        tensors: &[(&str, &TensorRef, DType)],
        sink: &mut W,
        stats: &mut ConvStats,
        progress: &mut dyn FnMut(u64),
    ) -> Result<()> {
        let (index, _) = self.storage_entry(key)?;
        let entry = format!("{}data/{key}", self.prefix);
        let name = self.name.clone();
        let big_endian = self.big_endian;
        let rerr = move |what: &str, e: std::io::Error| Error::Checkpoint {
            path: name.clone(),
            msg: format!(
                "reading storage `{entry}` for `{what}`: {e} (truncated or corrupt entry?)"
            ),
        };
        let mut numels = Vec::with_capacity(tensors.len());
        for &(tname, t, out_dtype) in tensors {
            if t.storage.key != key {
                return Err(self.err(format!("internal: `{tname}` is not in storage `{key}`")));
            }
            let ok = out_dtype == t.dtype()
                || (t.dtype().is_float() && matches!(out_dtype, DType::F32 | DType::F16));
            if !ok {
                return Err(self.err(format!(
                    "internal: `{tname}` cannot be converted from {} to {out_dtype}",
                    t.dtype()
                )));
            }
            numels.push(self.check_tensor(tname, t)?);
        }
        let mut reader = self.open_index(index)?;
        let mut pos = 0u64;
        let mut buf = Vec::new();
        let mut out = Vec::new();
        for (&(tname, t, out_dtype), &numel) in tensors.iter().zip(&numels) {
            let es = t.dtype().size() as u64;
            if numel == 0 {
                continue;
            }
            let start = t.offset * es;
            if start < pos {
                drop(reader);
                reader = self.open_index(index)?;
                pos = 0;
            }
            skip(&mut reader, start - pos).map_err(|e| rerr(tname, e))?;
            pos = start;
            if t.is_contiguous() {
                let mut left = numel * es;
                while left > 0 {
                    let n = left.min(CHUNK as u64) as usize;
                    buf.resize(n, 0);
                    reader.read_exact(&mut buf).map_err(|e| rerr(tname, e))?;
                    out.clear();
                    convert_elements(&buf, t.dtype(), big_endian, out_dtype, &mut out, stats);
                    sink.write_all(&out)
                        .map_err(|e| Error::Other(format!("writing output: {e}")))?;
                    progress(out.len() as u64);
                    left -= n as u64;
                }
                pos += numel * es;
            } else {
                // A strided view: hold the span it touches, gather in row-major order.
                let end = t.storage_end().unwrap_or(t.offset); // checked above
                let span = (end - t.offset) * es;
                let mut region = Vec::new();
                (&mut reader)
                    .take(span)
                    .read_to_end(&mut region)
                    .map_err(|e| rerr(tname, e))?;
                if (region.len() as u64) < span {
                    return Err(rerr(
                        tname,
                        std::io::Error::new(
                            std::io::ErrorKind::UnexpectedEof,
                            "storage ends early",
                        ),
                    ));
                }
                pos += span;
                let es = es as usize;
                let mut idx = vec![0u64; t.shape.len()];
                let mut off = 0u64; // element offset relative to t.offset
                let mut done = 0u64;
                while done < numel {
                    buf.clear();
                    while done < numel && buf.len() < CHUNK {
                        let o = off as usize * es;
                        buf.extend_from_slice(&region[o..o + es]);
                        done += 1;
                        // odometer over the shape, last dimension fastest
                        for d in (0..idx.len()).rev() {
                            idx[d] += 1;
                            off += t.stride[d];
                            if idx[d] < t.shape[d] {
                                break;
                            }
                            off -= t.stride[d] * t.shape[d];
                            idx[d] = 0;
                        }
                    }
                    out.clear();
                    convert_elements(&buf, t.dtype(), big_endian, out_dtype, &mut out, stats);
                    sink.write_all(&out)
                        .map_err(|e| Error::Other(format!("writing output: {e}")))?;
                    progress(out.len() as u64);
                }
            }
        }
        // Drain (verifies the CRC of the entry).
        std::io::copy(&mut reader, &mut std::io::sink()).map_err(|e| rerr("(rest)", e))?;
        Ok(())
    }

    /// Reads one tensor converted to `out_dtype` into memory (for inspection and tests).
    pub fn read_tensor(&mut self, name: &str, t: &TensorRef, out_dtype: DType) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        let mut stats = ConvStats::default();
        self.stream_storage(
            &t.storage.key.clone(),
            &[(name, t, out_dtype)],
            &mut out,
            &mut stats,
            &mut |_| {},
        )?;
        Ok(out)
    }

    fn open_index(&mut self, index: usize) -> Result<zip::read::ZipFile<'_, R>> {
        let name = self.name.clone();
        self.archive.by_index(index).map_err(|e| Error::Checkpoint {
            path: name,
            msg: format!("opening storage entry {index}: {}", zip_msg(e)),
        })
    }

    /// Names of the archive's entries.
    pub fn entry_names(&self) -> Vec<String> {
        self.archive.file_names().map(str::to_string).collect()
    }
}

/// The state_dict: the root object, or the dict under `state_dict`, `model_state_dict` or
/// `model`; a `module.` prefix is stripped where present, a uniform `model.` prefix with a
/// warning. Tensor values are checked against their storages later ([`Self::check_tensor`]).
pub fn state_dict_of(pk: &Pickle, name: &str) -> Result<StateDict> {
    let err = |msg: String| Error::Checkpoint {
        path: name.to_string(),
        msg,
    };
    let Some((top, non_str)) = pk.dict_items(pk.root) else {
        return Err(err(format!(
            "the checkpoint holds {}, not a dict or state_dict",
            pk.get(pk.root).kind()
        )));
    };
    let mut warnings = Vec::new();
    let mut wrapper = None;
    let mut sd_id = pk.root;
    let candidates: Vec<&str> = ["state_dict", "model_state_dict", "model"]
        .into_iter()
        .filter(|k| top.iter().any(|(n, _)| n == k))
        .collect();
    if let Some(&key) = candidates.first() {
        let id = pk.dict_get(pk.root, key).unwrap();
        match pk.get(id) {
            Value::Dict(_) => {
                if candidates.len() > 1 {
                    warnings.push(format!(
                        "{}: several state_dict keys ({}); using `{key}`",
                        name,
                        candidates.join(", ")
                    ));
                }
                wrapper = Some(key.to_string());
                sd_id = id;
            }
            Value::Unsupported(g) => {
                return Err(err(format!(
                    "`{key}` holds a pickled Python object (global `{g}`) instead of a \
                     state_dict; re-save `model.state_dict()`"
                )))
            }
            Value::Tensor(_) => {} // a bare state_dict with a tensor called `model`...
            other => {
                return Err(err(format!(
                    "`{key}` holds {}, not a state_dict",
                    other.kind()
                )))
            }
        }
    }
    let (items, non_str) = if wrapper.is_some() {
        pk.dict_items(sd_id).unwrap()
    } else {
        (top, non_str)
    };
    if non_str > 0 {
        warnings.push(format!(
            "{}: {non_str} state_dict entries with non-string keys ignored",
            name
        ));
    }
    let mut entries: Vec<(String, Entry)> = items
        .into_iter()
        .map(|(k, id)| (k, entry_of(pk, id)))
        .collect();
    if wrapper.is_none() && !entries.iter().any(|(_, e)| matches!(e, Entry::Tensor(_))) {
        return Err(err(format!(
            "no tensors found: the top-level dict (keys {}) is neither a state_dict nor holds \
             one under `state_dict`, `model_state_dict` or `model`",
            preview(entries.iter().map(|(k, _)| k.as_str()), 8)
        )));
    }
    let mut stripped = Vec::new();
    if entries.iter().any(|(k, _)| k.starts_with("module.")) {
        for (k, _) in entries.iter_mut() {
            if let Some(s) = k.strip_prefix("module.") {
                *k = s.to_string();
            }
        }
        stripped.push("module.".to_string());
    }
    if !entries.is_empty() && entries.iter().all(|(k, _)| k.starts_with("model.")) {
        for (k, _) in entries.iter_mut() {
            *k = k["model.".len()..].to_string();
        }
        stripped.push("model.".to_string());
        warnings.push(format!(
            "{}: every name had a `model.` prefix; stripped it (the official loader would not)",
            name
        ));
    }
    let mut seen = std::collections::HashSet::new();
    for (k, _) in &entries {
        if !seen.insert(k.as_str()) {
            return Err(err(format!(
                "`{k}` appears twice after stripping the `{}` prefix",
                stripped.join("`/`")
            )));
        }
    }
    Ok(StateDict {
        wrapper,
        stripped,
        entries,
        warnings,
    })
}

fn entry_of(pk: &Pickle, id: Id) -> Entry {
    match pk.get(id) {
        Value::Tensor(t) => Entry::Tensor((**t).clone()),
        other => Entry::Other(other.kind()),
    }
}

fn skip<R: Read>(r: &mut R, n: u64) -> std::io::Result<()> {
    let copied = std::io::copy(&mut (&mut *r).take(n), &mut std::io::sink())?;
    if copied < n {
        return Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            "storage ends early",
        ));
    }
    Ok(())
}

/// `a, b, c, ... (N more)` for messages.
pub fn preview<'a>(names: impl Iterator<Item = &'a str>, max: usize) -> String {
    let all: Vec<&str> = names.collect();
    let mut s = all
        .iter()
        .take(max)
        .map(|n| format!("`{n}`"))
        .collect::<Vec<_>>()
        .join(", ");
    if all.len() > max {
        s.push_str(&format!(" and {} more", all.len() - max));
    }
    if all.is_empty() {
        s.push_str("(none)");
    }
    s
}

/// The path of a file for metadata and reports: its file name.
pub fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string())
}
