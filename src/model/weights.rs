//! Loading official state_dict tensors from safetensors files, checked against the model's
//! weight schema ([`super::schema`]).
//!
//! A file may hold a full official state_dict (including modules the forward never runs, and
//! for the golden files also `input.*`/`output.*`/`inter.*` tensors): whatever the model does
//! not need is ignored and listed at debug level. Missing or mis-shaped keys are reported as
//! ONE short [`Error::Weights`]: how many, the first [`SHOWN_PROBLEMS`], the config in force and
//! how to pass the right one.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use safetensors::Dtype;

use super::config::Config;
use super::schema::{
    self, KeySpec, DENSE_PROMPT, LOGIT_SCALE, PER_VIEW_PROMPTS, PE_MATRIX, SPARSE_PROMPT,
};
use crate::error::{Error, Result};
use crate::tensorio::dtype::{to_f32_vec, DType};
use crate::tensorio::stfile;

/// A host tensor converted to f32.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl HostTensor {
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        HostTensor { shape, data }
    }
}

#[derive(Clone, Debug)]
struct Entry {
    dtype: DType,
    shape: Vec<usize>,
    start: usize,
    end: usize,
}

/// An opened safetensors file: an index (the header parsed by the product's one safetensors
/// parser, [`crate::tensorio::stfile`]) over the tensor data, which stays where it is (in the
/// file, read tensor by tensor on access, or in memory for [`WeightFile::from_bytes`]):
/// loading a model never holds the file's bytes beside the model's own copy. Tensors are
/// converted to f32 on access. Model parameters and buffers must be float ([`check`]); other
/// tensors of any dtype are read.
pub struct WeightFile {
    label: String,
    source: Source,
    entries: BTreeMap<String, Entry>,
    metadata: HashMap<String, String>,
}

/// Where a [`WeightFile`]'s tensor data lives.
enum Source {
    Bytes(Vec<u8>),
    File(std::fs::File),
}

impl WeightFile {
    /// Opens a safetensors file: reads and checks its header; tensor data is read on access.
    pub fn open(path: impl AsRef<Path>) -> Result<WeightFile> {
        let p = path.as_ref();
        let (header, file) = stfile::SafetensorsFile::open(p)?.into_parts();
        Ok(Self::index(
            header,
            Source::File(file),
            &p.display().to_string(),
        ))
    }

    /// Parses safetensors bytes (`label` names the source in error messages).
    pub fn from_bytes(bytes: Vec<u8>, label: &str) -> Result<WeightFile> {
        let header = stfile::parse_bytes(&bytes).map_err(|msg| Error::Checkpoint {
            path: label.to_string(),
            msg: format!("not a valid safetensors file: {msg}"),
        })?;
        Ok(Self::index(header, Source::Bytes(bytes), label))
    }

    fn index(header: stfile::StHeader, source: Source, label: &str) -> WeightFile {
        let base = header.data_start as usize;
        let mut entries = BTreeMap::new();
        for t in header.tensors {
            entries.insert(
                t.name,
                Entry {
                    dtype: t.dtype,
                    shape: t.shape.iter().map(|&d| d as usize).collect(),
                    start: base + t.start as usize,
                    end: base + t.end as usize,
                },
            );
        }
        let metadata: HashMap<String, String> = header.metadata.into_iter().collect();
        let mut strip = None;
        if !entries.keys().any(|k| k.starts_with("image_encoder.")) {
            for p in ["module.", "model."] {
                if entries
                    .keys()
                    .any(|k| k.starts_with(&format!("{p}image_encoder.")))
                {
                    strip = Some(p);
                }
            }
        }
        if let Some(p) = strip {
            log::warn!("{label}: every model key carries the prefix `{p}`; stripping it (the official dloc loader would not)");
            entries = entries
                .into_iter()
                .map(|(k, v)| (k.strip_prefix(p).map(str::to_string).unwrap_or(k), v))
                .collect();
        }
        WeightFile {
            label: label.to_string(),
            source,
            entries,
            metadata,
        }
    }

    /// Builds an in-memory file from f32 tensors (tests, tools).
    pub fn from_tensors(
        tensors: BTreeMap<String, HostTensor>,
        metadata: HashMap<String, String>,
    ) -> Result<Self> {
        let views: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
            .into_iter()
            .map(|(k, t)| {
                (
                    k,
                    t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                    t.shape,
                )
            })
            .collect();
        let tv: Vec<(String, safetensors::tensor::TensorView<'_>)> = views
            .iter()
            .map(|(k, b, s)| {
                safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b)
                    .map(|v| (k.clone(), v))
                    .map_err(|e| Error::Weights(format!("tensor `{k}`: {e}")))
            })
            .collect::<Result<_>>()?;
        let bytes = safetensors::serialize(tv, Some(metadata))
            .map_err(|e| Error::Weights(e.to_string()))?;
        WeightFile::from_bytes(bytes, "<memory>")
    }

    pub fn label(&self) -> &str {
        &self.label
    }

    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(String::as_str)
    }

    pub fn contains(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }

    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.entries.get(name).map(|e| e.shape.as_slice())
    }

    /// The stored element type of `name`.
    pub fn dtype(&self, name: &str) -> Option<DType> {
        self.entries.get(name).map(|e| e.dtype)
    }

    /// The tensor converted to f32 (integers and bools by value); `Ok(None)` if absent.
    pub fn get(&self, name: &str) -> Result<Option<HostTensor>> {
        let Some(e) = self.entries.get(name) else {
            return Ok(None);
        };
        let data = match &self.source {
            Source::Bytes(b) => to_f32_vec(&b[e.start..e.end], e.dtype),
            Source::File(f) => {
                let mut raw = vec![0u8; e.end - e.start];
                crate::fsutil::read_exact_at(f, &mut raw, e.start as u64).map_err(|err| {
                    Error::Checkpoint {
                        path: self.label.clone(),
                        msg: format!("tensor `{name}`: cannot read its bytes: {err}"),
                    }
                })?;
                to_f32_vec(&raw, e.dtype)
            }
        };
        Ok(Some(HostTensor::new(e.shape.clone(), data)))
    }

    /// The model config stored in the metadata: key `samatcher.config` (a [`Config`] JSON), or
    /// the golden files' `config` JSON whose field `preset_values` is a [`Config`].
    pub fn config(&self) -> Result<Option<Config>> {
        let cfg = |m: String| Error::Config(format!("{}: {m}", self.label));
        if let Some(text) = self.metadata.get("samatcher.config") {
            return Config::from_json(text)
                .map(Some)
                .map_err(|e| cfg(format!("metadata `samatcher.config`: {e}")));
        }
        if let Some(text) = self.metadata.get("config") {
            let v: serde_json::Value = serde_json::from_str(text)
                .map_err(|e| cfg(format!("metadata `config` is not JSON: {e}")))?;
            if let Some(pv) = v.get("preset_values") {
                // The official code's presets carry settings of its own (training, data):
                // only the fields of our config schema are read from them.
                let known: serde_json::Value =
                    serde_json::from_str(&Config::official().to_json()).unwrap_or_default();
                let mut pv = pv.clone();
                if let (Some(m), Some(k)) = (pv.as_object_mut(), known.as_object()) {
                    m.retain(|name, _| k.contains_key(name));
                }
                let c: Config = serde_json::from_value(pv)
                    .map_err(|e| cfg(format!("metadata `config` → `preset_values`: {e}")))?;
                c.validate()
                    .map_err(|e| cfg(format!("metadata `config` → `preset_values`: {e}")))?;
                return Ok(Some(c));
            }
        }
        Ok(None)
    }
}

pub use super::schema::SingleAttn;

/// Decides the single-block attention variant per block from the file.
pub(crate) fn single_variants(cfg: &Config, file: &WeightFile) -> Vec<Vec<SingleAttn>> {
    cfg.single_blocks()
        .iter()
        .enumerate()
        .map(|(i, st)| {
            (0..st.len())
                .map(|j| {
                    if file.contains(&format!("{}.{LOGIT_SCALE}", schema::single_block(i, j))) {
                        SingleAttn::Cosine
                    } else {
                        SingleAttn::Dot
                    }
                })
                .collect()
        })
        .collect()
}

/// How many key problems an error lists (the rest are counted: "… and N more").
pub const SHOWN_PROBLEMS: usize = 6;

/// What a file lacks against a schema ([`problems`]).
pub(crate) struct Problems {
    /// One line per missing, mis-shaped or non-float key, in schema order.
    pub list: Vec<String>,
    /// An explanation that heads the list (per-view prompts), or empty.
    pub head: String,
    /// The usable keys.
    pub ok: BTreeSet<String>,
}

/// The error text of a file that does not fit its schema ([`problems`]), with `context` (the
/// config in force, the fix) after the list: short whatever the count (a wrong config gives
/// ~900 problems).
pub(crate) fn report(file: &WeightFile, p: &Problems, context: &str) -> String {
    let mut msg = format!("{}: ", file.label());
    if !p.head.is_empty() {
        msg.push_str(&p.head);
        msg.push(' ');
    }
    let shown: Vec<&str> = p
        .list
        .iter()
        .take(SHOWN_PROBLEMS)
        .map(String::as_str)
        .collect();
    msg.push_str(&format!(
        "{} key problem(s): {}",
        p.list.len(),
        shown.join("; ")
    ));
    if p.list.len() > shown.len() {
        msg.push_str(&format!(" … and {} more", p.list.len() - shown.len()));
    }
    if !context.is_empty() {
        msg.push_str(". ");
        msg.push_str(context);
    }
    msg
}

/// How many keys of the schema `file` lacks or holds in another shape (0: the shapes fit);
/// silent, for recognising a config ([`recognise`]).
pub(crate) fn misfits(file: &WeightFile, keys: &[KeySpec]) -> usize {
    keys.iter()
        .filter(|k| match file.shape(&k.name) {
            None => k.required(),
            Some(s) => s != k.shape.as_slice(),
        })
        .count()
}

/// The shipped configs ([`super::config::SHIPPED_CONFIGS`]) with the number of keys `file`
/// lacks or holds in another shape against each (0: the weights fit it), in shipping order.
pub(crate) fn shipped_fits(file: &WeightFile) -> Vec<(&'static str, Config, usize)> {
    super::config::SHIPPED_CONFIGS
        .iter()
        .filter_map(|(name, json)| {
            let c = Config::from_json(json).ok()?;
            let n = misfits(file, &schema::keys(&c, &single_variants(&c, file)));
            Some((*name, c, n))
        })
        .collect()
}

/// The shipped config whose every key `file` holds in the expected shape, when exactly one
/// does (a file without config metadata is loaded with it).
pub(crate) fn recognise(fits: &[(&'static str, Config, usize)]) -> Option<(&'static str, Config)> {
    let mut exact = fits.iter().filter(|(_, _, n)| *n == 0);
    match (exact.next(), exact.next()) {
        (Some((name, c, _)), None) => Some((name, c.clone())),
        _ => None,
    }
}

/// The problems of `file` against the schema's keys (none: it loads).
pub(crate) fn problems(file: &WeightFile, keys: &[KeySpec]) -> Problems {
    let mut problems = Vec::new();
    let mut ok = BTreeSet::new();
    for k in keys {
        match file.shape(&k.name) {
            None if k.required() => {
                let note = if k.name == PE_MATRIX {
                    " (random per training run: only the SAMatcher checkpoint holds it, never take it from SAM 2.1-HQ)"
                } else {
                    ""
                };
                problems.push(format!(
                    "missing `{}` (expected shape {:?}){note}",
                    k.name, k.shape
                ))
            }
            None => {}
            Some(s) if s != k.shape.as_slice() => problems.push(format!(
                "`{}` has shape {s:?}, expected {:?}",
                k.name, k.shape
            )),
            Some(_) if !file.dtype(&k.name).is_some_and(DType::is_float) => problems.push(format!(
                "`{}` has dtype {}; model parameters and buffers must be float \
                     (F32, F16, BF16 or F64)",
                k.name,
                file.dtype(&k.name).map_or("?", DType::safetensors_name)
            )),
            Some(_) => {
                ok.insert(k.name.clone());
            }
        }
    }
    let has = |k: &str| file.contains(k);
    let per_view = PER_VIEW_PROMPTS;
    let mut head = String::new();
    if (!has(SPARSE_PROMPT) || !has(DENSE_PROMPT)) && per_view.iter().any(|k| has(k)) {
        head = "the file holds the per-view prompts `sparse_lemb0/1.weight`, `dense_lemb0/1` but not the shared \
                `sparse_lemb.weight` / `dense_lemb` that the official forward uses. The official code at this \
                commit defines only the shared prompts and would silently run with random ones (its \
                `train_layers` name `*_lemb0/1`, which match nothing), so the result would be irreproducible; \
                refusing to run (MODEL.md §12, §15)."
            .to_string();
    } else if has(SPARSE_PROMPT) && per_view.iter().any(|k| has(k)) {
        log::warn!(
            "{}: both the shared prompts (`sparse_lemb`, `dense_lemb`) and per-view `*_lemb0/1` are present; \
             using the shared ones, as the official code does",
            file.label()
        );
    }
    if problems.is_empty() {
        let used: BTreeSet<&str> = keys.iter().map(|k| k.name.as_str()).collect();
        let unused: Vec<&str> = file.names().filter(|n| !used.contains(n)).collect();
        if !unused.is_empty() {
            log::debug!(
                "{}: {} keys not used by the forward pass: {}",
                file.label(),
                unused.len(),
                unused.join(", ")
            );
        }
    }
    Problems {
        list: problems,
        head,
        ok,
    }
}

/// Takes tensors after a successful [`check`].
pub(crate) struct Taker<'a> {
    pub file: &'a WeightFile,
    pub ok: BTreeSet<String>,
    /// Weights taken now stay at full precision under a reduced one that leaves the choice to
    /// the model ([`crate::backend::Backend::upload_param_full`]): set while the decoder loads.
    full: std::cell::Cell<bool>,
}

impl<'a> Taker<'a> {
    pub fn new(file: &'a WeightFile, ok: BTreeSet<String>) -> Self {
        Taker {
            file,
            ok,
            full: std::cell::Cell::new(false),
        }
    }

    /// See [`Taker::full`].
    pub fn set_full_precision(&self, on: bool) {
        self.full.set(on);
    }

    pub fn full_precision(&self) -> bool {
        self.full.get()
    }

    pub fn has(&self, name: &str) -> bool {
        self.ok.contains(name)
    }

    /// A checked key (an error if it was not in the plan or is absent).
    pub fn get(&self, name: &str) -> Result<HostTensor> {
        if !self.ok.contains(name) {
            return Err(Error::Weights(format!(
                "{}: internal: key `{name}` was not validated",
                self.file.label()
            )));
        }
        let t = self
            .file
            .get(name)?
            .ok_or_else(|| Error::Weights(format!("{}: missing `{name}`", self.file.label())))?;
        // A NaN or ±inf weight would turn every mask into NaN behind plausible boxes.
        match crate::finite::non_finite(&format!("`{name}`"), &t.data) {
            Some(m) => Err(Error::Weights(format!("{}: {m}", self.file.label()))),
            None => Ok(t),
        }
    }
}
