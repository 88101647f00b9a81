//! The official loading rule (MODEL.md §12) and the selection of the tensors the forward uses.
//!
//! Merge: start from the SAM 2.1-HQ file's `image_encoder.*` entries, then overlay every entry of
//! the SAMatcher file. Selection: the key set the forward reads is derived from the model config
//! (trunk blocks, FPN laterals, the live fuser blocks, the HQ mask decoder without the
//! object-score head, the learnable prompts and the dense-PE matrix).

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use super::pickle::TensorRef;
use super::torchzip::{preview, Entry, StateDict};
use crate::error::{Error, Result};

/// The official (full, Hiera-L) model config, embedded at compile time.
pub const OFFICIAL_CONFIG_JSON: &str = include_str!("../../configs/official.json");

/// The model config fields the converter checks against the weights (the engine's config
/// schema; unknown fields are kept in the JSON written to the model file).
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
pub struct ModelConfigView {
    pub image_size: u64,
    pub trunk: TrunkConfigView,
    pub d_model: u64,
    pub fuser: FuserConfigView,
}

#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
pub struct TrunkConfigView {
    pub embed_dim: u64,
    pub num_heads: u64,
    pub stages: Vec<u64>,
    pub global_att_blocks: Vec<u64>,
    pub window_pos_embed_bkg_spatial_size: Vec<u64>,
    pub window_spec: Vec<u64>,
}

#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
pub struct FuserConfigView {
    pub double_depths: Vec<u64>,
    pub single_depths: Vec<u64>,
    pub num_heads: Vec<u64>,
    pub window_size: u64,
}

/// Parses and sanity-checks a config; returns the view and the full JSON value.
pub fn parse_config(json: &str, what: &str) -> Result<(ModelConfigView, serde_json::Value)> {
    let value: serde_json::Value = serde_json::from_str(json)
        .map_err(|e| Error::Config(format!("{what}: not valid JSON: {e}")))?;
    let cfg: ModelConfigView =
        serde_json::from_value(value.clone()).map_err(|e| Error::Config(format!("{what}: {e}")))?;
    let bad = |m: String| Err(Error::Config(format!("{what}: {m}")));
    let t = &cfg.trunk;
    let f = &cfg.fuser;
    if t.stages.len() != 4 || t.window_spec.len() != 4 {
        return bad("trunk.stages and trunk.window_spec must have 4 entries".into());
    }
    if t.window_pos_embed_bkg_spatial_size.len() != 2 {
        return bad("trunk.window_pos_embed_bkg_spatial_size must have 2 entries".into());
    }
    if f.double_depths.len() != 2 || f.single_depths.len() != 2 || f.num_heads.len() != 4 {
        return bad("fuser needs 2 double_depths, 2 single_depths and 4 num_heads".into());
    }
    if cfg.image_size == 0 || cfg.image_size % 16 != 0 {
        return bad(format!(
            "image_size {} is not a positive multiple of 16",
            cfg.image_size
        ));
    }
    if t.embed_dim == 0 || t.stages.contains(&0) || f.double_depths[0] == 0 || cfg.d_model == 0 {
        return bad(
            "embed_dim, d_model, trunk stages and double_depths[0] must be positive".into(),
        );
    }
    for &h in &f.num_heads {
        if h == 0 || cfg.d_model % h != 0 || (cfg.d_model / h) % 2 != 0 {
            return bad(format!(
                "fuser head count {h} does not split d_model {} into even head dims",
                cfg.d_model
            ));
        }
    }
    if cfg.d_model % 2 != 0 {
        return bad("d_model must be even".into());
    }
    Ok((cfg, value))
}

/// Single-block attention of the fuser (MODEL.md §9).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttentionVariant {
    /// Trained with flash-attn: no `logit_scale` in single blocks, plain scaled dot product.
    Flash,
    /// The cosine fallback: single blocks carry `attn.logit_scale`.
    Cosine,
}

impl AttentionVariant {
    pub fn as_str(self) -> &'static str {
        match self {
            AttentionVariant::Flash => "flash",
            AttentionVariant::Cosine => "cosine",
        }
    }
}

pub const SPARSE_PROMPT: &str = "sparse_lemb.weight";
pub const DENSE_PROMPT: &str = "dense_lemb";
pub const PE_MATRIX: &str = "sam_prompt_encoder.pe_layer.positional_encoding_gaussian_matrix";
/// The per-view prompt names of an earlier code version (ignored by the official code).
pub const PER_VIEW_PROMPTS: [&str; 4] = [
    "sparse_lemb0.weight",
    "sparse_lemb1.weight",
    "dense_lemb0",
    "dense_lemb1",
];

/// Decoder keys (fixed structure: 2 two-way layers, 4 mask tokens, HQ branch, box head),
/// without the dead object-score head.
fn decoder_keys() -> Vec<String> {
    let mut k = Vec::new();
    let wb = |k: &mut Vec<String>, p: &str| {
        k.push(format!("sam_mask_decoder.{p}.weight"));
        k.push(format!("sam_mask_decoder.{p}.bias"));
    };
    for t in [
        "iou_token",
        "mask_tokens",
        "obj_score_token",
        "hf_token",
        "bbox_token",
    ] {
        k.push(format!("sam_mask_decoder.{t}.weight"));
    }
    let attn = |k: &mut Vec<String>, p: &str| {
        for proj in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            wb(k, &format!("{p}.{proj}"));
        }
    };
    for l in 0..2 {
        let p = format!("transformer.layers.{l}");
        attn(&mut k, &format!("{p}.self_attn"));
        attn(&mut k, &format!("{p}.cross_attn_token_to_image"));
        attn(&mut k, &format!("{p}.cross_attn_image_to_token"));
        for n in 1..=4 {
            wb(&mut k, &format!("{p}.norm{n}"));
        }
        wb(&mut k, &format!("{p}.mlp.layers.0"));
        wb(&mut k, &format!("{p}.mlp.layers.1"));
    }
    attn(&mut k, "transformer.final_attn_token_to_image");
    wb(&mut k, "transformer.norm_final_attn");
    for i in [0, 1, 3] {
        wb(&mut k, &format!("output_upscaling.{i}"));
        wb(&mut k, &format!("embedding_maskfeature.{i}"));
    }
    wb(&mut k, "conv_s0");
    wb(&mut k, "conv_s1");
    for m in 0..4 {
        for l in 0..3 {
            wb(&mut k, &format!("output_hypernetworks_mlps.{m}.layers.{l}"));
        }
    }
    for head in ["iou_prediction_head", "hf_mlp", "bbox_prediction_head"] {
        for l in 0..3 {
            wb(&mut k, &format!("{head}.layers.{l}"));
        }
    }
    k
}

/// The tensors the forward reads for `cfg`: `(required, optional)`. Optional are the
/// deterministic fuser buffers (`attn.rope.inv_freq`, `attn_mask`), which an engine may recompute.
pub fn expected_keys(
    cfg: &ModelConfigView,
    variant: AttentionVariant,
) -> (BTreeSet<String>, BTreeSet<String>) {
    let mut req = BTreeSet::new();
    let mut opt = BTreeSet::new();
    let tr = "image_encoder.trunk";
    for k in [
        "patch_embed.proj.weight",
        "patch_embed.proj.bias",
        "pos_embed",
        "pos_embed_window",
    ] {
        req.insert(format!("{tr}.{k}"));
    }
    let mut first_of_stage = BTreeSet::new();
    let mut acc = 0;
    for &s in &cfg.trunk.stages {
        first_of_stage.insert(acc);
        acc += s;
    }
    for i in 0..acc {
        let mut parts = vec![
            "norm1",
            "attn.qkv",
            "attn.proj",
            "norm2",
            "mlp.layers.0",
            "mlp.layers.1",
        ];
        if i > 0 && first_of_stage.contains(&i) {
            parts.push("proj");
        }
        for p in parts {
            req.insert(format!("{tr}.blocks.{i}.{p}.weight"));
            req.insert(format!("{tr}.blocks.{i}.{p}.bias"));
        }
    }
    for k in 0..4 {
        req.insert(format!("image_encoder.neck.convs.{k}.conv.weight"));
        req.insert(format!("image_encoder.neck.convs.{k}.conv.bias"));
    }
    let fuser_block = |req: &mut BTreeSet<String>,
                       opt: &mut BTreeSet<String>,
                       p: String,
                       j: u64,
                       cosine: bool| {
        for part in [
            "norm1",
            "attn.qkv",
            "attn.proj",
            "norm2",
            "mlp.fc1",
            "mlp.fc2",
        ] {
            req.insert(format!("{p}.{part}.weight"));
            req.insert(format!("{p}.{part}.bias"));
        }
        if cosine {
            req.insert(format!("{p}.attn.logit_scale"));
        }
        opt.insert(format!("{p}.attn.rope.inv_freq"));
        if j % 2 == 1 {
            opt.insert(format!("{p}.attn_mask"));
        }
    };
    for (s, &depth) in cfg.fuser.double_depths.iter().enumerate() {
        // Double stage 0 overwrites each block's output with the next one's: only the last lives.
        let first = if s == 0 { depth.saturating_sub(1) } else { 0 };
        for j in first..depth {
            fuser_block(
                &mut req,
                &mut opt,
                format!("fuser.double_layers.{s}.{j}"),
                j,
                true,
            );
        }
    }
    for (s, &depth) in cfg.fuser.single_depths.iter().enumerate() {
        for j in 0..depth {
            let cos = variant == AttentionVariant::Cosine;
            fuser_block(
                &mut req,
                &mut opt,
                format!("fuser.single_layers.{s}.{j}"),
                j,
                cos,
            );
        }
    }
    req.extend(decoder_keys());
    for k in [SPARSE_PROMPT, DENSE_PROMPT, PE_MATRIX] {
        req.insert(k.to_string());
    }
    (req, opt)
}

/// Whether `name` belongs to a module the forward runs (the groups whose every tensor a config
/// must account for), or is a dead part of one (`Some(true)`).
fn forward_group(name: &str, cfg: &ModelConfigView) -> Option<bool> {
    if name.starts_with("sam_mask_decoder.pred_obj_score_head.") {
        return Some(true);
    }
    if let Some(rest) = name.strip_prefix("fuser.double_layers.0.") {
        let j: Option<u64> = rest.split('.').next().and_then(|j| j.parse().ok());
        return Some(j.is_some_and(|j| j + 1 < cfg.fuser.double_depths[0]));
    }
    let live = name.starts_with("image_encoder.trunk.")
        || name.starts_with("image_encoder.neck.convs.")
        || name.starts_with("fuser.")
        || name.starts_with("sam_mask_decoder.")
        || [SPARSE_PROMPT, DENSE_PROMPT, PE_MATRIX].contains(&name);
    live.then_some(false)
}

/// Which file a tensor comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Source {
    /// The SAM 2.1-HQ checkpoint (`image_encoder.*` only).
    Sam2,
    /// The SAMatcher checkpoint.
    Samatcher,
}

impl Source {
    pub fn label(self) -> &'static str {
        match self {
            Source::Sam2 => "SAM 2.1-HQ file",
            Source::Samatcher => "SAMatcher file",
        }
    }
}

/// Why a merged entry is not written.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub enum DropReason {
    /// Never executed by `forward(img0, img1)` (memory attention, prompt encoder, ...).
    NotRun,
    /// Computed but without effect (double stage 0 blocks before the last, object-score head).
    Dead,
    /// `sparse_lemb0/1`, `dense_lemb0/1` next to the shared prompts the official code uses.
    PerViewPrompt,
    /// Not a tensor (the description says what it is).
    NotTensor(String),
}

impl DropReason {
    pub fn describe(&self) -> String {
        match self {
            DropReason::NotRun => "not run by the forward".into(),
            DropReason::Dead => "dead compute (no effect on the outputs)".into(),
            DropReason::PerViewPrompt => "per-view prompts ignored by the official code".into(),
            DropReason::NotTensor(k) => format!("not a tensor: {k}"),
        }
    }
}

/// Whether the SAMatcher-only tensors were found (MODEL.md §12).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct PromptStatus {
    pub sparse_lemb: bool,
    pub dense_lemb: bool,
    pub pe_matrix: bool,
    /// Any of `sparse_lemb0/1.weight`, `dense_lemb0/1` present.
    pub per_view_keys: bool,
}

/// The result of the official merge followed by the selection.
#[derive(Debug, Clone)]
pub struct Selection {
    /// Tensors to write, by name.
    pub kept: Vec<(String, Source, TensorRef)>,
    pub dropped: Vec<(String, Source, DropReason)>,
    /// SAM 2.1-HQ entries outside `image_encoder.*` (never taken).
    pub sam2_ignored: usize,
    /// `image_encoder.*` entries both files have (the SAMatcher file's win).
    pub encoder_overridden: usize,
    pub prompts: PromptStatus,
    pub variant: AttentionVariant,
    pub warnings: Vec<String>,
}

/// Merges two state_dicts by the official rule and selects what the forward uses (or every
/// tensor with `keep_all`). Refuses a model that cannot run: missing required tensors,
/// per-view prompts only, mixed attention variants, shapes that contradict `cfg`, or live
/// blocks that `cfg` does not have.
pub fn merge_and_select(
    sam2: &StateDict,
    samatcher: &StateDict,
    cfg: &ModelConfigView,
    keep_all: bool,
) -> Result<Selection> {
    let mut merged: BTreeMap<String, (Source, Entry)> = BTreeMap::new();
    let mut sam2_ignored = 0;
    for (k, e) in &sam2.entries {
        if k.starts_with("image_encoder.") {
            merged.insert(k.clone(), (Source::Sam2, e.clone()));
        } else {
            sam2_ignored += 1;
        }
    }
    let mut encoder_overridden = 0;
    for (k, e) in &samatcher.entries {
        if merged
            .insert(k.clone(), (Source::Samatcher, e.clone()))
            .is_some()
        {
            encoder_overridden += 1;
        }
    }
    let mut warnings = Vec::new();
    let has = |k: &str| merged.contains_key(k);
    let prompts = PromptStatus {
        sparse_lemb: has(SPARSE_PROMPT),
        dense_lemb: has(DENSE_PROMPT),
        pe_matrix: has(PE_MATRIX),
        per_view_keys: PER_VIEW_PROMPTS.iter().any(|k| has(k)),
    };
    if !(prompts.sparse_lemb && prompts.dense_lemb) && prompts.per_view_keys {
        return Err(Error::Weights(format!(
            "the SAMatcher checkpoint has per-view prompts ({}) but not the shared `{SPARSE_PROMPT}` \
             and `{DENSE_PROMPT}` the official model defines. The official code at this commit \
             ignores the per-view keys and runs with random, untrained prompts, so its results \
             cannot be reproduced from this file (MODEL.md §12); refusing to write a model",
            preview(PER_VIEW_PROMPTS.iter().copied().filter(|k| has(k)), 4)
        )));
    }
    let missing_prompts: Vec<&str> = [SPARSE_PROMPT, DENSE_PROMPT, PE_MATRIX]
        .into_iter()
        .filter(|k| !has(k))
        .collect();
    if !missing_prompts.is_empty() {
        return Err(Error::Weights(format!(
            "the SAMatcher checkpoint lacks {}: these are random per training run and only the \
             SAMatcher checkpoint holds them (never taken from SAM 2.1-HQ); is it a full \
             `state_dict()` of the trained model?",
            preview(missing_prompts.iter().copied(), 3)
        )));
    }
    if prompts.per_view_keys {
        warnings.push(format!(
            "both shared prompts and per-view prompts ({}) are present; using the shared \
             `{SPARSE_PROMPT}`/`{DENSE_PROMPT}` as the official code does",
            preview(PER_VIEW_PROMPTS.iter().copied().filter(|k| has(k)), 4)
        ));
    }

    let variant = detect_variant(merged.keys().map(String::as_str))?;
    let (req, opt) = expected_keys(cfg, variant);

    let missing: Vec<&str> = req.iter().map(String::as_str).filter(|k| !has(k)).collect();
    if !missing.is_empty() {
        return Err(Error::Weights(format!(
            "{} tensors the forward needs are missing: {} (wrong files, or a config that does \
             not match the weights? pass --config)",
            missing.len(),
            preview(missing.iter().copied(), 6)
        )));
    }
    for k in req.iter().chain(&opt) {
        if let Some((src, Entry::Other(what))) = merged.get(k) {
            return Err(Error::Weights(format!(
                "`{k}` in the {} is {what}, not a tensor",
                src.label()
            )));
        }
    }
    let unexpected: Vec<&str> = merged
        .keys()
        .map(String::as_str)
        .filter(|k| forward_group(k, cfg) == Some(false) && !req.contains(*k) && !opt.contains(*k))
        .collect();
    if !unexpected.is_empty() {
        return Err(Error::Weights(format!(
            "{} tensors of the model's modules are not part of the configured model: {} (the \
             config does not match the weights; pass --config)",
            unexpected.len(),
            preview(unexpected.iter().copied(), 6)
        )));
    }
    check_shapes(&merged, cfg)?;

    let mut kept = Vec::new();
    let mut dropped = Vec::new();
    for (k, (src, e)) in merged {
        let reason = if req.contains(&k) || opt.contains(&k) {
            None
        } else if PER_VIEW_PROMPTS.contains(&k.as_str()) {
            Some(DropReason::PerViewPrompt)
        } else if forward_group(&k, cfg) == Some(true) {
            Some(DropReason::Dead)
        } else {
            Some(DropReason::NotRun)
        };
        match (e, reason) {
            (Entry::Tensor(t), None) => kept.push((k, src, t)),
            (Entry::Tensor(t), Some(_)) if keep_all => kept.push((k, src, t)),
            (Entry::Tensor(_), Some(r)) => dropped.push((k, src, r)),
            (Entry::Other(what), _) => {
                if keep_all {
                    warnings.push(format!("`{k}` is {what}, not a tensor: not written"));
                }
                dropped.push((k, src, DropReason::NotTensor(what)));
            }
        }
    }
    let opt_missing = opt
        .iter()
        .filter(|k| !kept.iter().any(|(n, _, _)| n == *k))
        .count();
    if opt_missing > 0 {
        warnings.push(format!(
            "{opt_missing} deterministic fuser buffers (rope.inv_freq/attn_mask) are absent; the \
             engine must recompute them"
        ));
    }
    Ok(Selection {
        kept,
        dropped,
        sam2_ignored,
        encoder_overridden,
        prompts,
        variant,
        warnings,
    })
}

/// Flash unless the single blocks have `attn.logit_scale`; an error if only some have it.
pub fn detect_variant<'a>(
    names: impl Iterator<Item = &'a str> + Clone,
) -> Result<AttentionVariant> {
    let blocks: BTreeSet<&str> = names
        .clone()
        .filter_map(|n| n.strip_suffix(".attn.qkv.weight"))
        .filter(|b| b.starts_with("fuser.single_layers."))
        .collect();
    let scaled: BTreeSet<&str> = names
        .filter_map(|n| n.strip_suffix(".attn.logit_scale"))
        .filter(|b| b.starts_with("fuser.single_layers."))
        .collect();
    if scaled.is_empty() {
        Ok(AttentionVariant::Flash)
    } else if scaled == blocks {
        Ok(AttentionVariant::Cosine)
    } else {
        let without: Vec<&str> = blocks.difference(&scaled).copied().collect();
        Err(Error::Weights(format!(
            "mixed attention variants: single blocks {} have `attn.logit_scale` (cosine) but {} \
             do not (flash)",
            preview(scaled.iter().copied(), 3),
            preview(without.into_iter(), 3)
        )))
    }
}

fn check_shapes(merged: &BTreeMap<String, (Source, Entry)>, cfg: &ModelConfigView) -> Result<()> {
    let d = cfg.d_model;
    let e = cfg.trunk.embed_dim;
    let g = cfg.image_size / 16;
    let mut want: Vec<(String, Vec<u64>)> = vec![
        (SPARSE_PROMPT.into(), vec![1, d]),
        (DENSE_PROMPT.into(), vec![1, d, g, g]),
        (PE_MATRIX.into(), vec![2, d / 2]),
        (
            "image_encoder.trunk.patch_embed.proj.weight".into(),
            vec![e, 3, 7, 7],
        ),
        ("sam_mask_decoder.iou_token.weight".into(), vec![1, d]),
    ];
    let bkg = &cfg.trunk.window_pos_embed_bkg_spatial_size;
    want.push((
        "image_encoder.trunk.pos_embed".into(),
        vec![1, e, bkg[0], bkg[1]],
    ));
    let ws = cfg.trunk.window_spec[0];
    want.push((
        "image_encoder.trunk.pos_embed_window".into(),
        vec![1, e, ws, ws],
    ));
    // Trunk channel schedule: doubling at the first block of stages 2-4.
    let mut dim = e;
    let mut dims = Vec::new();
    let mut i = 0;
    for (s, &n) in cfg.trunk.stages.iter().enumerate() {
        for b in 0..n {
            let din = dim;
            if s > 0 && b == 0 {
                dim *= 2;
            }
            want.push((
                format!("image_encoder.trunk.blocks.{i}.attn.qkv.weight"),
                vec![3 * dim, din],
            ));
            i += 1;
        }
        dims.push(dim);
    }
    for k in 0..4 {
        want.push((
            format!("image_encoder.neck.convs.{k}.conv.weight"),
            vec![d, dims[3 - k], 1, 1],
        ));
    }
    let f = &cfg.fuser;
    for (s, &depth) in f.double_depths.iter().enumerate() {
        for j in 0..depth {
            let p = format!("fuser.double_layers.{s}.{j}.attn");
            want.push((format!("{p}.qkv.weight"), vec![3 * d, d]));
            want.push((format!("{p}.logit_scale"), vec![f.num_heads[s], 1, 1]));
            want.push((format!("{p}.rope.inv_freq"), vec![d / f.num_heads[s] / 2]));
        }
    }
    for (s, &depth) in f.single_depths.iter().enumerate() {
        for j in 0..depth {
            let p = format!("fuser.single_layers.{s}.{j}.attn");
            let h = f.num_heads[2 + s];
            want.push((format!("{p}.qkv.weight"), vec![3 * d, d]));
            want.push((format!("{p}.logit_scale"), vec![h, 1, 1]));
            want.push((format!("{p}.rope.inv_freq"), vec![d / h / 2]));
        }
    }
    let mut bad = Vec::new();
    for (k, shape) in want {
        if let Some((_, Entry::Tensor(t))) = merged.get(&k) {
            if t.shape != shape {
                bad.push(format!(
                    "`{k}` is {:?}, the config implies {shape:?}",
                    t.shape
                ));
            }
        }
    }
    if bad.is_empty() {
        Ok(())
    } else {
        Err(Error::Weights(format!(
            "the weights do not match the config ({} shape mismatches; pass the right --config): {}{}",
            bad.len(),
            bad.iter().take(4).cloned().collect::<Vec<_>>().join("; "),
            if bad.len() > 4 { "; ..." } else { "" }
        )))
    }
}
