//! Loading official state_dict tensors from safetensors files, and the key plan of the model.
//!
//! A file may hold a full official state_dict (including modules the forward never runs, and
//! for the golden files also `input.*`/`output.*`/`inter.*` tensors): whatever the model does
//! not need is ignored and listed at debug level. Missing or mis-shaped keys are reported as
//! ONE [`Error::Weights`] listing every problem.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use super::config::{consts, Config};
use crate::error::{Error, Result};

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
    dtype: Dtype,
    shape: Vec<usize>,
    start: usize,
    end: usize,
}

/// An opened safetensors file: raw bytes plus an index; tensors are converted to f32 on access
/// (f32, f64, f16, bf16 and integer/bool dtypes are accepted).
pub struct WeightFile {
    label: String,
    bytes: Vec<u8>,
    entries: BTreeMap<String, Entry>,
    metadata: HashMap<String, String>,
}

fn widen(dtype: Dtype, b: &[u8]) -> Option<Vec<f32>> {
    macro_rules! conv {
        ($n:expr, $f:expr) => {
            b.chunks_exact($n).map($f).collect()
        };
    }
    Some(match dtype {
        Dtype::F32 => conv!(4, |c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
        Dtype::F64 => conv!(8, |c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))
            as f32),
        Dtype::F16 => conv!(2, |c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()),
        Dtype::BF16 => conv!(2, |c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()),
        Dtype::I64 => conv!(8, |c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8]))
            as f32),
        Dtype::I32 => conv!(4, |c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32),
        Dtype::I16 => conv!(2, |c| i16::from_le_bytes([c[0], c[1]]) as f32),
        Dtype::I8 => conv!(1, |c| c[0] as i8 as f32),
        Dtype::U8 | Dtype::BOOL => conv!(1, |c| c[0] as f32),
        Dtype::U16 => conv!(2, |c| u16::from_le_bytes([c[0], c[1]]) as f32),
        Dtype::U32 => conv!(4, |c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32),
        Dtype::U64 => conv!(8, |c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8]))
            as f32),
        _ => return None,
    })
}

impl WeightFile {
    /// Reads a safetensors file.
    pub fn open(path: impl AsRef<Path>) -> Result<WeightFile> {
        let p = path.as_ref();
        let bytes = std::fs::read(p).map_err(|e| Error::io(p, e))?;
        WeightFile::from_bytes(bytes, &p.display().to_string())
    }

    /// Parses safetensors bytes (`label` names the source in error messages).
    pub fn from_bytes(bytes: Vec<u8>, label: &str) -> Result<WeightFile> {
        let ckpt = |msg: String| Error::Checkpoint {
            path: label.to_string(),
            msg,
        };
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| ckpt(format!("not a valid safetensors file: {e}")))?;
        let (header_len, meta) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| ckpt(format!("bad safetensors header: {e}")))?;
        let base = 8 + header_len;
        let mut entries = BTreeMap::new();
        for (name, info) in meta.tensors() {
            let (s, e) = info.data_offsets;
            entries.insert(
                name.clone(),
                Entry {
                    dtype: info.dtype,
                    shape: info.shape.clone(),
                    start: base + s,
                    end: base + e,
                },
            );
        }
        drop(st);
        let metadata = meta.metadata().clone().unwrap_or_default();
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
        Ok(WeightFile {
            label: label.to_string(),
            bytes,
            entries,
            metadata,
        })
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

    /// The tensor converted to f32; `Ok(None)` if absent, an error for an unsupported dtype.
    pub fn get(&self, name: &str) -> Result<Option<HostTensor>> {
        let Some(e) = self.entries.get(name) else {
            return Ok(None);
        };
        let data = widen(e.dtype, &self.bytes[e.start..e.end]).ok_or_else(|| {
            Error::Weights(format!(
                "{}: tensor `{name}` has unsupported dtype {:?}",
                self.label, e.dtype
            ))
        })?;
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
                let c: Config = serde_json::from_value(pv.clone())
                    .map_err(|e| cfg(format!("metadata `config` → `preset_values`: {e}")))?;
                c.validate()
                    .map_err(|e| cfg(format!("metadata `config` → `preset_values`: {e}")))?;
                return Ok(Some(c));
            }
        }
        Ok(None)
    }
}

/// Which variant a fuser single block uses (decided by the presence of its `logit_scale`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SingleAttn {
    /// `fuser.single_layers.*.attn.logit_scale` present: cosine attention (no flash-attn).
    Cosine,
    /// Absent: plain scaled dot product (flash-attn semantics, how the release was trained).
    Dot,
}

/// How a key is needed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Need {
    /// Must be present with this shape.
    Required,
    /// Used when present (dead compute recorded as intermediates, or buffers to verify);
    /// a wrong shape is still an error.
    Optional,
}

/// One expected key.
#[derive(Clone, Debug)]
pub(crate) struct KeySpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub need: Need,
}

/// Accumulates the key plan.
#[derive(Default)]
pub(crate) struct Plan {
    pub keys: Vec<KeySpec>,
}

impl Plan {
    fn req(&mut self, name: String, shape: &[usize]) {
        self.keys.push(KeySpec {
            name,
            shape: shape.to_vec(),
            need: Need::Required,
        });
    }
    fn opt(&mut self, name: String, shape: &[usize]) {
        self.keys.push(KeySpec {
            name,
            shape: shape.to_vec(),
            need: Need::Optional,
        });
    }
    fn linear(&mut self, p: &str, out: usize, inp: usize, need: Need) {
        let f = if need == Need::Required {
            Plan::req
        } else {
            Plan::opt
        };
        f(self, format!("{p}.weight"), &[out, inp]);
        f(self, format!("{p}.bias"), &[out]);
    }
    fn norm(&mut self, p: &str, c: usize, need: Need) {
        let f = if need == Need::Required {
            Plan::req
        } else {
            Plan::opt
        };
        f(self, format!("{p}.weight"), &[c]);
        f(self, format!("{p}.bias"), &[c]);
    }
}

pub(crate) const PE_KEY: &str = "sam_prompt_encoder.pe_layer.positional_encoding_gaussian_matrix";

/// The parameter keys of one fuser block (buffers excluded).
pub(crate) fn fuser_block_plan(p: &str, d: usize, heads: usize, cosine: bool, need: Need) -> Plan {
    let mut plan = Plan::default();
    fuser_block_keys(&mut plan, p, d, heads, cosine, need);
    plan
}

fn fuser_block_keys(plan: &mut Plan, p: &str, d: usize, heads: usize, cosine: bool, need: Need) {
    plan.norm(&format!("{p}.norm1"), d, need);
    plan.linear(&format!("{p}.attn.qkv"), 3 * d, d, need);
    plan.linear(&format!("{p}.attn.proj"), d, d, need);
    if cosine {
        let f = if need == Need::Required {
            Plan::req
        } else {
            Plan::opt
        };
        f(plan, format!("{p}.attn.logit_scale"), &[heads, 1, 1]);
    }
    plan.norm(&format!("{p}.norm2"), d, need);
    plan.linear(
        &format!("{p}.mlp.fc1"),
        consts::FUSER_MLP_RATIO * d,
        d,
        need,
    );
    plan.linear(
        &format!("{p}.mlp.fc2"),
        d,
        consts::FUSER_MLP_RATIO * d,
        need,
    );
}

/// Decides the single-block attention variant per block from the file.
pub(crate) fn single_variants(cfg: &Config, file: &WeightFile) -> Vec<Vec<SingleAttn>> {
    cfg.single_blocks()
        .iter()
        .enumerate()
        .map(|(i, st)| {
            (0..st.len())
                .map(|j| {
                    if file.contains(&format!("fuser.single_layers.{i}.{j}.attn.logit_scale")) {
                        SingleAttn::Cosine
                    } else {
                        SingleAttn::Dot
                    }
                })
                .collect()
        })
        .collect()
}

/// The full key plan of the model for `cfg` (dead double-stage-0 blocks and the object-score
/// head are optional; deterministic buffers are optional and verified when present).
pub(crate) fn plan(cfg: &Config, single: &[Vec<SingleAttn>]) -> Plan {
    let mut p = Plan::default();
    let t = &cfg.trunk;
    let e = t.embed_dim;
    let d = cfg.d_model;
    let r = Need::Required;
    // Trunk.
    p.req(
        "image_encoder.trunk.patch_embed.proj.weight".into(),
        &[e, 3, 7, 7],
    );
    p.req("image_encoder.trunk.patch_embed.proj.bias".into(), &[e]);
    let bs = &t.window_pos_embed_bkg_spatial_size;
    p.req(
        "image_encoder.trunk.pos_embed".into(),
        &[1, e, bs[0], bs[1]],
    );
    p.req(
        "image_encoder.trunk.pos_embed_window".into(),
        &[1, e, t.window_spec[0], t.window_spec[0]],
    );
    for (i, b) in cfg.hiera_blocks().iter().enumerate() {
        let pre = format!("image_encoder.trunk.blocks.{i}");
        p.norm(&format!("{pre}.norm1"), b.dim, r);
        p.linear(&format!("{pre}.attn.qkv"), 3 * b.dim_out, b.dim, r);
        p.linear(&format!("{pre}.attn.proj"), b.dim_out, b.dim_out, r);
        p.norm(&format!("{pre}.norm2"), b.dim_out, r);
        p.linear(
            &format!("{pre}.mlp.layers.0"),
            consts::HIERA_MLP_RATIO * b.dim_out,
            b.dim_out,
            r,
        );
        p.linear(
            &format!("{pre}.mlp.layers.1"),
            b.dim_out,
            consts::HIERA_MLP_RATIO * b.dim_out,
            r,
        );
        if b.dim != b.dim_out {
            p.linear(&format!("{pre}.proj"), b.dim_out, b.dim, r);
        }
    }
    // Neck: convs.k maps backbone level 3-k.
    let dims = cfg.stage_dims();
    for k in 0..4 {
        p.req(
            format!("image_encoder.neck.convs.{k}.conv.weight"),
            &[d, dims[3 - k], 1, 1],
        );
        p.req(format!("image_encoder.neck.convs.{k}.conv.bias"), &[d]);
    }
    p.req("sam_mask_decoder.conv_s0.weight".into(), &[d / 8, d, 1, 1]);
    p.req("sam_mask_decoder.conv_s0.bias".into(), &[d / 8]);
    p.req("sam_mask_decoder.conv_s1.weight".into(), &[d / 4, d, 1, 1]);
    p.req("sam_mask_decoder.conv_s1.bias".into(), &[d / 4]);
    // Fuser.
    let seq0 = cfg.paper_variant.double_stage0_sequential;
    for (i, st) in cfg.double_blocks().iter().enumerate() {
        for (j, b) in st.iter().enumerate() {
            let dead = i == 0 && !seq0 && j + 1 < st.len();
            let need = if dead { Need::Optional } else { r };
            let pre = format!("fuser.double_layers.{i}.{j}");
            fuser_block_keys(&mut p, &pre, d, b.heads, true, need);
            fuser_buffers(&mut p, &pre, b);
        }
    }
    for (i, st) in cfg.single_blocks().iter().enumerate() {
        for (j, b) in st.iter().enumerate() {
            let pre = format!("fuser.single_layers.{i}.{j}");
            let cos = single.get(i).and_then(|s| s.get(j)) == Some(&SingleAttn::Cosine);
            fuser_block_keys(&mut p, &pre, d, b.heads, cos, r);
            fuser_buffers(&mut p, &pre, b);
        }
    }
    // Prompts and the dense PE.
    let f = cfg.feat_size();
    p.req("sparse_lemb.weight".into(), &[1, d]);
    p.req("dense_lemb".into(), &[1, d, f, f]);
    p.req(PE_KEY.into(), &[2, d / 2]);
    // Mask decoder.
    let md = "sam_mask_decoder";
    for tok in ["obj_score_token", "iou_token", "hf_token", "bbox_token"] {
        p.req(format!("{md}.{tok}.weight"), &[1, d]);
    }
    p.req(
        format!("{md}.mask_tokens.weight"),
        &[consts::NUM_MASK_TOKENS, d],
    );
    let ci = d / consts::TWOWAY_DOWNSAMPLE;
    let attn = |p: &mut Plan, pre: &str, inner: usize| {
        for n in ["q_proj", "k_proj", "v_proj"] {
            p.linear(&format!("{pre}.{n}"), inner, d, r);
        }
        p.linear(&format!("{pre}.out_proj"), d, inner, r);
    };
    for l in 0..consts::TWOWAY_DEPTH {
        let pre = format!("{md}.transformer.layers.{l}");
        attn(&mut p, &format!("{pre}.self_attn"), d);
        attn(&mut p, &format!("{pre}.cross_attn_token_to_image"), ci);
        attn(&mut p, &format!("{pre}.cross_attn_image_to_token"), ci);
        p.linear(&format!("{pre}.mlp.layers.0"), consts::TWOWAY_MLP, d, r);
        p.linear(&format!("{pre}.mlp.layers.1"), d, consts::TWOWAY_MLP, r);
        for n in 1..=4 {
            p.norm(&format!("{pre}.norm{n}"), d, r);
        }
    }
    attn(
        &mut p,
        &format!("{md}.transformer.final_attn_token_to_image"),
        ci,
    );
    p.norm(&format!("{md}.transformer.norm_final_attn"), d, r);
    p.req(format!("{md}.output_upscaling.0.weight"), &[d, d / 4, 2, 2]);
    p.req(format!("{md}.output_upscaling.0.bias"), &[d / 4]);
    p.norm(&format!("{md}.output_upscaling.1"), d / 4, r);
    p.req(
        format!("{md}.output_upscaling.3.weight"),
        &[d / 4, d / 8, 2, 2],
    );
    p.req(format!("{md}.output_upscaling.3.bias"), &[d / 8]);
    p.req(
        format!("{md}.embedding_maskfeature.0.weight"),
        &[d / 4, d / 8, 3, 3],
    );
    p.req(format!("{md}.embedding_maskfeature.0.bias"), &[d / 4]);
    p.norm(&format!("{md}.embedding_maskfeature.1"), d / 4, r);
    p.req(
        format!("{md}.embedding_maskfeature.3.weight"),
        &[d / 8, d / 4, 3, 3],
    );
    p.req(format!("{md}.embedding_maskfeature.3.bias"), &[d / 8]);
    let mlp3 = |p: &mut Plan, pre: &str, hidden: usize, out: usize, need: Need| {
        p.linear(&format!("{pre}.layers.0"), hidden, d, need);
        p.linear(&format!("{pre}.layers.1"), hidden, hidden, need);
        p.linear(&format!("{pre}.layers.2"), out, hidden, need);
    };
    for i in 0..consts::NUM_MASK_TOKENS {
        mlp3(
            &mut p,
            &format!("{md}.output_hypernetworks_mlps.{i}"),
            d,
            d / 8,
            r,
        );
    }
    mlp3(&mut p, &format!("{md}.hf_mlp"), d, d / 8, r);
    mlp3(
        &mut p,
        &format!("{md}.iou_prediction_head"),
        consts::HEAD_HIDDEN,
        consts::NUM_MASK_TOKENS,
        r,
    );
    mlp3(
        &mut p,
        &format!("{md}.bbox_prediction_head"),
        consts::HEAD_HIDDEN,
        4,
        r,
    );
    mlp3(
        &mut p,
        &format!("{md}.pred_obj_score_head"),
        d,
        1,
        Need::Optional,
    );
    p
}

fn fuser_buffers(p: &mut Plan, pre: &str, b: &super::config::FuserBlockSpec) {
    p.opt(format!("{pre}.attn.rope.inv_freq"), &[b.head_dim / 2]);
    if b.shift > 0 {
        let nw = (b.grid.0 / b.window) * (b.grid.1 / b.window);
        let n = b.window * b.window;
        p.opt(format!("{pre}.attn_mask"), &[nw, n, n]);
    }
}

/// Every key the model reads for `cfg`, with its shape and whether it is required (optional:
/// the dead double-stage-0 blocks, the object-score head and the deterministic buffers), when
/// every fuser single block uses `single` attention. Useful to build or convert checkpoints.
pub fn expected_keys(cfg: &Config, single: SingleAttn) -> Vec<(String, Vec<usize>, bool)> {
    let variants: Vec<Vec<SingleAttn>> = cfg
        .single_blocks()
        .iter()
        .map(|s| vec![single; s.len()])
        .collect();
    plan(cfg, &variants)
        .keys
        .into_iter()
        .map(|k| (k.name, k.shape, k.need == Need::Required))
        .collect()
}

/// Checks a file against a plan; returns the set of usable keys, or ONE error listing every
/// missing / mis-shaped key (and a prompt-naming explanation where it applies).
pub(crate) fn check(file: &WeightFile, plan: &Plan) -> Result<BTreeSet<String>> {
    let mut problems = Vec::new();
    let mut ok = BTreeSet::new();
    for k in &plan.keys {
        match file.shape(&k.name) {
            None if k.need == Need::Required => {
                let note = if k.name == PE_KEY {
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
            Some(_) => {
                ok.insert(k.name.clone());
            }
        }
    }
    let has = |k: &str| file.contains(k);
    let per_view = [
        "sparse_lemb0.weight",
        "sparse_lemb1.weight",
        "dense_lemb0",
        "dense_lemb1",
    ];
    let mut head = String::new();
    if (!has("sparse_lemb.weight") || !has("dense_lemb")) && per_view.iter().any(|k| has(k)) {
        head = "the file holds the per-view prompts `sparse_lemb0/1.weight`, `dense_lemb0/1` but not the shared \
                `sparse_lemb.weight` / `dense_lemb` that the official forward uses. The official code at this \
                commit defines only the shared prompts and would silently run with random ones (its \
                `train_layers` name `*_lemb0/1`, which match nothing), so the result would be irreproducible; \
                refusing to run (MODEL.md §12, §15)."
            .to_string();
    } else if has("sparse_lemb.weight") && per_view.iter().any(|k| has(k)) {
        log::warn!(
            "{}: both the shared prompts (`sparse_lemb`, `dense_lemb`) and per-view `*_lemb0/1` are present; \
             using the shared ones, as the official code does",
            file.label()
        );
    }
    if problems.is_empty() {
        let used: BTreeSet<&str> = plan.keys.iter().map(|k| k.name.as_str()).collect();
        let unused: Vec<&str> = file.names().filter(|n| !used.contains(n)).collect();
        if !unused.is_empty() {
            log::debug!(
                "{}: {} keys not used by the forward pass: {}",
                file.label(),
                unused.len(),
                unused.join(", ")
            );
        }
        return Ok(ok);
    }
    let mut msg = format!("{}: ", file.label());
    if !head.is_empty() {
        msg.push_str(&head);
        msg.push(' ');
    }
    msg.push_str(&format!(
        "{} key problem(s): {}",
        problems.len(),
        problems.join("; ")
    ));
    Err(Error::Weights(msg))
}

/// Takes tensors after a successful [`check`].
pub(crate) struct Taker<'a> {
    pub file: &'a WeightFile,
    pub ok: BTreeSet<String>,
}

impl<'a> Taker<'a> {
    pub fn new(file: &'a WeightFile, ok: BTreeSet<String>) -> Self {
        Taker { file, ok }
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
        self.file
            .get(name)?
            .ok_or_else(|| Error::Weights(format!("{}: missing `{name}`", self.file.label())))
    }
}
