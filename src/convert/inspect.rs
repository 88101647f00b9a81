//! `samatcher inspect`: the tensors (name, dtype, shape) and metadata of a PyTorch zip
//! checkpoint or a safetensors file, format detected from the content.

use std::collections::HashSet;
use std::fmt;
use std::path::Path;

use super::merge::detect_variant;
use super::pickle::{Id, Pickle, Value};
use super::torchzip::{detect_format, legacy_error, Entry, FileFormat, TorchCheckpoint};
use crate::error::{Error, Result};
use crate::model::schema::{DENSE_PROMPT, PER_VIEW_PROMPTS, PE_MATRIX, SPARSE_PROMPT};
use crate::tensorio::stfile::SafetensorsFile;

/// Deepest nesting listed (deeper objects are summarised).
const MAX_DEPTH: usize = 32;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InspectTensor {
    pub name: String,
    pub dtype: String,
    pub shape: Vec<u64>,
    /// Storage location, for checkpoints.
    pub note: String,
}

#[derive(Debug, Clone, Default)]
pub struct InspectReport {
    pub path: String,
    pub format: String,
    pub tensors: Vec<InspectTensor>,
    /// Metadata (safetensors) or non-tensor leaves of the pickled object (checkpoints).
    pub metadata: Vec<(String, String)>,
    pub notes: Vec<String>,
}

impl fmt::Display for InspectReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{}: {}", self.path, self.format)?;
        if !self.metadata.is_empty() {
            writeln!(f, "metadata ({}):", self.metadata.len())?;
            for (k, v) in &self.metadata {
                writeln!(f, "  {k} = {v}")?;
            }
        }
        writeln!(f, "tensors ({}):", self.tensors.len())?;
        // Names as shown (long ones cut) and the name column's width in characters, bounded so
        // that no name, however long, reaches the formatter's width limit (it panics at 2^16).
        let names: Vec<String> = self.tensors.iter().map(|t| display_name(&t.name)).collect();
        let w = names
            .iter()
            .map(|n| n.chars().count())
            .max()
            .unwrap_or(0)
            .min(MAX_NAME_COLUMN);
        for (t, name) in self.tensors.iter().zip(&names) {
            let shape = t
                .shape
                .iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", ");
            writeln!(
                f,
                "  {name:w$}  {:4}  [{shape}]{}",
                t.dtype,
                if t.note.is_empty() {
                    String::new()
                } else {
                    format!("  {}", t.note)
                }
            )?;
        }
        for n in &self.notes {
            writeln!(f, "{n}")?;
        }
        Ok(())
    }
}

/// Most characters of a tensor name shown; a longer name is cut there and its length noted.
pub const MAX_NAME_CHARS: usize = 200;
/// Widest name column (a longer shown name just overflows it).
const MAX_NAME_COLUMN: usize = 120;

/// A tensor name as listed: whole up to [`MAX_NAME_CHARS`] characters, else its first
/// [`MAX_NAME_CHARS`] characters, `…` and its length in bytes.
fn display_name(name: &str) -> String {
    match name.char_indices().nth(MAX_NAME_CHARS) {
        None => name.to_string(),
        Some((cut, _)) => format!("{}… ({} bytes)", &name[..cut], name.len()),
    }
}

/// Inspects a checkpoint or model file.
pub fn inspect(path: &Path) -> Result<InspectReport> {
    match detect_format(path)? {
        FileFormat::Safetensors => inspect_safetensors(path),
        FileFormat::Zip => inspect_checkpoint(path),
        FileFormat::LegacyTorch => Err(legacy_error(path)),
        FileFormat::Unknown => Err(Error::Checkpoint {
            path: path.display().to_string(),
            msg: "neither a PyTorch zip checkpoint nor a safetensors file".into(),
        }),
    }
}

fn inspect_safetensors(path: &Path) -> Result<InspectReport> {
    let f = SafetensorsFile::open(path)?;
    let h = &f.header;
    let bytes: u64 = h.tensors.iter().map(|t| t.end - t.start).sum();
    Ok(InspectReport {
        path: path.display().to_string(),
        format: format!(
            "safetensors ({} tensors, {bytes} data bytes)",
            h.tensors.len()
        ),
        tensors: h
            .tensors
            .iter()
            .map(|t| InspectTensor {
                name: t.name.clone(),
                dtype: t.dtype.safetensors_name().to_string(),
                shape: t.shape.clone(),
                note: String::new(),
            })
            .collect(),
        metadata: h
            .metadata
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
        notes: Vec::new(),
    })
}

fn scalar(v: &Value) -> Option<String> {
    Some(match v {
        Value::None => "None".into(),
        Value::Bool(b) => (if *b { "True" } else { "False" }).into(),
        Value::Int(i) => i.to_string(),
        Value::BigInt => "<int beyond 64 bits>".into(),
        Value::Float(x) => format!("{x:?}"),
        Value::Str(s) if s.chars().count() > 200 => {
            format!("{:?}...", s.chars().take(200).collect::<String>())
        }
        Value::Str(s) => format!("{s:?}"),
        Value::Bytes(b) => format!("<{} bytes>", b.len()),
        Value::Global { module, name } => format!("<global {module}.{name}>"),
        Value::Storage(s) => format!(
            "<storage {} of {} {}>",
            s.key,
            s.numel,
            s.dtype.torch_name()
        ),
        Value::Unsupported(g) => format!("<{g} object, not read>"),
        Value::Invalid(m) => format!("<invalid: {m}>"),
        _ => return None,
    })
}

/// Most entries (tensors + metadata lines) [`walk`] lists; the rest is summarised.
pub const MAX_LISTED: usize = 100_000;

/// Every tensor and every non-tensor leaf of a pickled object graph, with `/`-joined paths,
/// in document order; each container is listed once (shared references and cycles are noted),
/// nesting is cut at a fixed depth and the listing at [`MAX_LISTED`] entries (a container's
/// children beyond that are counted, never materialised). Never recurses; memory is bounded by
/// the listing, whatever the graph's sharing.
pub fn walk(pk: &Pickle) -> (Vec<InspectTensor>, Vec<(String, String)>) {
    let mut tensors = Vec::new();
    let mut metadata = Vec::new();
    let mut seen: HashSet<Id> = HashSet::new();
    let mut stack: Vec<(Id, String, usize)> = vec![(pk.root, String::new(), 0)];
    let mut not_listed: u64 = 0;
    let join = |p: &str, k: &str| {
        if p.is_empty() {
            k.to_string()
        } else {
            format!("{p}/{k}")
        }
    };
    let root_or = |p: String| if p.is_empty() { "(root)".into() } else { p };
    while let Some((id, p, depth)) = stack.pop() {
        let v = pk.get(id);
        if let Value::Tensor(t) = v {
            let contiguous = t.is_contiguous();
            tensors.push(InspectTensor {
                name: root_or(p),
                dtype: t.dtype().safetensors_name().to_string(),
                shape: t.shape.clone(),
                note: format!(
                    "data/{}{}{}",
                    t.storage.key,
                    if t.offset > 0 {
                        format!(" +{}", t.offset)
                    } else {
                        String::new()
                    },
                    if contiguous {
                        String::new()
                    } else {
                        format!(" stride {:?}", t.stride)
                    }
                ),
            });
            continue;
        }
        if let Some(s) = scalar(v) {
            metadata.push((root_or(p), s));
            continue;
        }
        let len = match v {
            Value::Dict(items) => items.len(),
            Value::List(items) | Value::Tuple(items) | Value::Set(items) => items.len(),
            _ => 0,
        };
        if !seen.insert(id) {
            metadata.push((p, "<shared reference, listed above>".into()));
            continue;
        }
        if depth >= MAX_DEPTH {
            metadata.push((p, format!("<{len} nested items, deeper than {MAX_DEPTH}>")));
            continue;
        }
        if len == 0 {
            metadata.push((root_or(p), "<empty>".into()));
            continue;
        }
        // Room left in the listing (entries already listed and those waiting on the stack).
        let room = MAX_LISTED.saturating_sub(tensors.len() + metadata.len() + stack.len());
        let take = len.min(room);
        if take < len {
            not_listed += (len - take) as u64;
        }
        let key_of = |i: usize| -> (String, Id) {
            match v {
                Value::Dict(items) => {
                    let (k, c) = items[i];
                    let key = match pk.get(k) {
                        Value::Str(s) => s.to_string(),
                        other => scalar(other).unwrap_or_else(|| "?".into()),
                    };
                    (key, c)
                }
                Value::List(items) | Value::Tuple(items) | Value::Set(items) => {
                    (i.to_string(), items[i])
                }
                _ => unreachable!("only containers have children"),
            }
        };
        for i in (0..take).rev() {
            let (k, c) = key_of(i);
            stack.push((c, join(&p, &k), depth + 1));
        }
    }
    if not_listed > 0 {
        metadata.push((
            "(listing)".into(),
            format!("<{not_listed} more items not listed (at most {MAX_LISTED} entries)>"),
        ));
    }
    (tensors, metadata)
}

pub fn inspect_checkpoint(path: &Path) -> Result<InspectReport> {
    let mut ck = TorchCheckpoint::open(path)?;
    let mut rep = InspectReport {
        path: path.display().to_string(),
        format: format!(
            "PyTorch zip checkpoint (top folder `{}`, byteorder {}, version {}, pickle protocol {})",
            ck.prefix.trim_end_matches('/'),
            if ck.big_endian { "big" } else { "little" },
            ck.version.as_deref().unwrap_or("?"),
            ck.pickle.protocol
        ),
        ..Default::default()
    };
    let (tensors, metadata) = walk(&ck.pickle);
    rep.tensors = tensors;
    rep.metadata = metadata;
    match ck.state_dict() {
        Ok(sd) => {
            let names: Vec<&str> = sd.entries.iter().map(|(k, _)| k.as_str()).collect();
            let has = |k: &str| names.contains(&k);
            rep.notes.push(format!(
                "state_dict: {} entries ({} tensors) {}{}",
                sd.entries.len(),
                sd.tensor_count(),
                sd.wrapper
                    .as_deref()
                    .map(|w| format!("under `{w}`"))
                    .unwrap_or_else(|| "at the top level".into()),
                if sd.stripped.is_empty() {
                    String::new()
                } else {
                    format!(", prefix {} stripped", sd.stripped.join(" "))
                }
            ));
            let enc = names
                .iter()
                .filter(|n| n.starts_with("image_encoder."))
                .count();
            rep.notes.push(format!("  image_encoder.* tensors: {enc}"));
            let yn = |k: &str| if has(k) { "present" } else { "absent" };
            rep.notes.push(format!(
                "  SAMatcher-only tensors: {SPARSE_PROMPT} {}, {DENSE_PROMPT} {}, PE matrix {}; per-view prompts {}",
                yn(SPARSE_PROMPT),
                yn(DENSE_PROMPT),
                yn(PE_MATRIX),
                if PER_VIEW_PROMPTS.iter().any(|k| has(k)) { "present" } else { "absent" }
            ));
            if names.iter().any(|n| n.starts_with("fuser.single_layers.")) {
                match detect_variant(names.iter().copied()) {
                    Ok(v) => rep
                        .notes
                        .push(format!("  attention variant: {}", v.as_str())),
                    Err(e) => rep.notes.push(format!("  attention variant: {e}")),
                }
            }
            let mut bad = 0;
            for (k, e) in &sd.entries {
                if let Entry::Tensor(t) = e {
                    if let Err(err) = ck.check_tensor(k, t) {
                        if bad < 5 {
                            rep.notes.push(format!("  problem: {err}"));
                        }
                        bad += 1;
                    }
                }
            }
            if bad > 5 {
                rep.notes
                    .push(format!("  ... {} more tensors with problems", bad - 5));
            }
        }
        Err(e) => rep.notes.push(format!("no usable state_dict: {e}")),
    }
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tensor name of 2^16 bytes or more (the formatter's width limit) is listed cut, with its
    /// length, instead of panicking the listing; short names stay whole and aligned.
    #[test]
    fn huge_tensor_names_are_cut_not_a_panic() {
        use crate::tensorio::dtype::DType;
        use crate::tensorio::stfile::encode_header;
        let long = format!("{}é{}", "a".repeat(150), "b".repeat(70_000));
        let tensors = vec![
            (long.clone(), DType::F32, vec![1]),
            ("short".to_string(), DType::F32, vec![2]),
        ];
        let (mut bytes, len) = encode_header(&tensors, &Default::default()).unwrap();
        bytes.extend(std::iter::repeat_n(0u8, len as usize));
        let dir = std::env::temp_dir().join(format!("inspect-long-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("long.safetensors");
        std::fs::write(&path, &bytes).unwrap();
        let rep = inspect(&path).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(rep.tensors.len(), 2);
        let text = rep.to_string();
        let cut = format!(
            "{}é{}… ({} bytes)",
            "a".repeat(150),
            "b".repeat(49),
            long.len()
        );
        let line = text
            .lines()
            .find(|l| l.contains("… ("))
            .expect("a cut name");
        assert_eq!(line, format!("  {cut}  F32   [1]"));
        // The column is as wide as the widest shown name (capped), so `short` is padded to it.
        let w = cut.chars().count().min(MAX_NAME_COLUMN);
        let short = text.lines().find(|l| l.contains("short")).unwrap();
        assert_eq!(short, format!("  {:w$}  F32   [2]", "short"));
        assert!(text.len() < 1000, "{} bytes listed", text.len());
    }

    /// A list of a million references to one `None` (DUP) is listed up to
    /// [`MAX_LISTED`] entries and summarised, never expanded in memory.
    #[test]
    fn walk_is_bounded_by_the_listing() {
        let mut b = b"](N".to_vec();
        b.extend(std::iter::repeat_n(b'2', 1_000_000));
        b.extend_from_slice(b"e.");
        let pk = crate::convert::pickle::parse(&b).unwrap();
        let (t, m) = walk(&pk);
        assert!(t.is_empty());
        assert!(m.len() <= MAX_LISTED + 1, "{}", m.len());
        let last = &m.last().unwrap().1;
        assert!(last.contains("more items not listed"), "{last}");
        // A small graph is listed whole, shared containers once.
        let pk = crate::convert::pickle::parse(b"\x80\x02]q\x00(K\x01K\x02eh\x00\x86.").unwrap();
        let (_, m) = walk(&pk);
        assert_eq!(m.len(), 3, "{m:?}");
        assert!(m[2].1.contains("shared reference"));
    }
}
