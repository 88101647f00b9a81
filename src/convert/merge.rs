//! The official loading rule (MODEL.md §12) and the selection of the tensors the forward uses.
//!
//! Merge: start from the SAM 2.1-HQ file's `image_encoder.*` entries, then overlay every entry of
//! the SAMatcher file. Selection: the key set the forward reads, its shapes and which keys are
//! dead come from the model's weight schema (`model::schema`), the config rules from
//! `model::config` (the converter accepts exactly the configs the engine runs).

use std::collections::{BTreeMap, BTreeSet};

use super::pickle::TensorRef;
use super::torchzip::{preview, Entry, StateDict};
use crate::error::{Error, Result};
use crate::model::schema::{
    self, KeySpec, Role, SingleAttn, DENSE_PROMPT, FUSER_PREFIX, LOGIT_SCALE, PER_VIEW_PROMPTS,
    PE_MATRIX, SINGLE_PREFIX, SPARSE_PROMPT,
};
use crate::model::Config;

pub use crate::model::config::OFFICIAL_CONFIG_JSON;

/// Parses a config through the engine's own rules ([`Config::from_json`]: the converter
/// accepts exactly the configs the engine runs); returns it and the full JSON value (unknown
/// fields are kept in the JSON written to the model file).
pub fn parse_config(json: &str, what: &str) -> Result<(Config, serde_json::Value)> {
    let value: serde_json::Value = serde_json::from_str(json)
        .map_err(|e| Error::Config(format!("{what}: not valid JSON: {e}")))?;
    let cfg = Config::from_json(json).map_err(|e| match e {
        Error::Config(m) => Error::Config(format!("{what}: {m}")),
        e => e,
    })?;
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

impl AttentionVariant {
    /// The engine's attention of every single block under this variant.
    pub fn single(self) -> SingleAttn {
        match self {
            AttentionVariant::Flash => SingleAttn::Dot,
            AttentionVariant::Cosine => SingleAttn::Cosine,
        }
    }
}

/// The schema's keys for `cfg` under `variant` (every single block alike).
pub fn schema_keys(cfg: &Config, variant: AttentionVariant) -> Vec<KeySpec> {
    schema::keys(cfg, &schema::uniform_single(cfg, variant.single()))
}

/// The tensors the forward reads for `cfg`: `(required, optional)`, from the model's schema.
/// Optional are the deterministic fuser buffers of live blocks (`attn.rope.inv_freq`,
/// `attn_mask`), which an engine may recompute; dead keys are in neither.
pub fn expected_keys(
    cfg: &Config,
    variant: AttentionVariant,
) -> (BTreeSet<String>, BTreeSet<String>) {
    let mut req = BTreeSet::new();
    let mut opt = BTreeSet::new();
    for k in schema_keys(cfg, variant) {
        match (k.role, k.required()) {
            (Role::Dead, _) => {}
            (Role::Used, true) => {
                req.insert(k.name);
            }
            (Role::Used, false) => {
                opt.insert(k.name);
            }
        }
    }
    (req, opt)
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

/// Why the two inputs look swapped (`--sam2` given the SAMatcher checkpoint and `--samatcher`
/// the SAM 2.1-HQ one), or `None`. The rule: SAM 2.1-HQ has no `fuser.*` tensor, so
/// * a `--samatcher` file without `fuser.*` next to a `--sam2` file with it is swapped;
/// * when both have `fuser.*` (test fixtures built from the full model), the wrapper decides:
///   SAM 2.1-HQ is saved as `{'model': state_dict}`, a SAMatcher checkpoint as a bare
///   `state_dict()` (or a `model_state_dict` / `state_dict` training wrapper), so a `--samatcher`
///   file in the `model` wrapper next to a `--sam2` file in another form is swapped.
pub fn swapped_inputs(sam2: &StateDict, samatcher: &StateDict) -> Option<String> {
    let fuser = |sd: &StateDict| sd.entries.iter().any(|(k, _)| k.starts_with(FUSER_PREFIX));
    let model_wrapped = |sd: &StateDict| sd.wrapper.as_deref() == Some(SAM2_WRAPPER);
    match (fuser(sam2), fuser(samatcher)) {
        (true, false) => Some(format!(
            "the --samatcher file has no `{FUSER_PREFIX}*` tensor but the --sam2 file has (SAM 2.1-HQ has none)"
        )),
        (true, true) if model_wrapped(samatcher) && !model_wrapped(sam2) => Some(format!(
            "the --samatcher file is wrapped as `{{'{SAM2_WRAPPER}': state_dict}}` like SAM 2.1-HQ, \
             while the --sam2 file, holding `{FUSER_PREFIX}*` tensors, is {}",
            match &sam2.wrapper {
                Some(w) => format!("wrapped as `{{'{w}': ...}}`"),
                None => "a bare state_dict".to_string(),
            }
        )),
        _ => None,
    }
}

/// The top-level key of the official SAM 2.1-HQ checkpoint.
const SAM2_WRAPPER: &str = "model";

/// Merges two state_dicts by the official rule and selects what the forward uses (or every
/// tensor with `keep_all`). Refuses a model that cannot run: missing required tensors,
/// per-view prompts only, mixed attention variants, shapes that contradict `cfg`, or live
/// blocks that `cfg` does not have.
pub fn merge_and_select(
    sam2: &StateDict,
    samatcher: &StateDict,
    cfg: &Config,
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
    let keys = schema_keys(cfg, variant);
    let (req, opt) = expected_keys(cfg, variant);
    let dead: BTreeSet<&str> = keys
        .iter()
        .filter(|k| k.role == Role::Dead)
        .map(|k| k.name.as_str())
        .collect();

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
        .filter(|k| {
            schema::in_model(k) && !req.contains(*k) && !opt.contains(*k) && !dead.contains(*k)
        })
        .collect();
    if !unexpected.is_empty() {
        return Err(Error::Weights(format!(
            "{} tensors of the model's modules are not part of the configured model: {} (the \
             config does not match the weights; pass --config)",
            unexpected.len(),
            preview(unexpected.iter().copied(), 6)
        )));
    }
    check_shapes(&merged, &keys)?;

    let mut kept = Vec::new();
    let mut dropped = Vec::new();
    for (k, (src, e)) in merged {
        let reason = if req.contains(&k) || opt.contains(&k) {
            None
        } else if PER_VIEW_PROMPTS.contains(&k.as_str()) {
            Some(DropReason::PerViewPrompt)
        } else if dead.contains(k.as_str()) {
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
        .filter(|b| b.starts_with(SINGLE_PREFIX))
        .collect();
    let scaled: BTreeSet<&str> = names
        .filter_map(|n| n.strip_suffix(LOGIT_SCALE)?.strip_suffix('.'))
        .filter(|b| b.starts_with(SINGLE_PREFIX))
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

/// Every present tensor of the schema has the shape the config implies.
fn check_shapes(merged: &BTreeMap<String, (Source, Entry)>, keys: &[KeySpec]) -> Result<()> {
    let mut bad = Vec::new();
    for k in keys {
        if let Some((_, Entry::Tensor(t))) = merged.get(&k.name) {
            if !t
                .shape
                .iter()
                .map(|&n| n as usize)
                .eq(k.shape.iter().copied())
            {
                bad.push(format!(
                    "`{}` is {:?}, the config implies {:?}",
                    k.name, t.shape, k.shape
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
