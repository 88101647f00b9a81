//! Native checkpoint conversion: the two official PyTorch downloads (SAM 2.1-HQ `.pt` and the
//! SAMatcher `.ckpt`) → one safetensors model file, without Python.
//!
//! * [`pickle`]: a restricted pickle reader that never executes anything;
//! * [`torchzip`]: PyTorch's zip checkpoint format, storages streamed entry by entry;
//! * [`merge`]: the official loading rule and the selection of the tensors the forward uses;
//! * [`crate::tensorio::stfile`]: streaming safetensors writer and a validating reader;
//! * [`inspect`]: listing of either format;
//! * [`cli`]: the `convert` and `inspect` subcommands.
//!
//! Model files carry metadata `samatcher.config` (the model config JSON),
//! `samatcher.attention_variant` (`flash`/`cosine`), `samatcher.dtype`, `samatcher.selection`
//! and `samatcher.source.{sam2,samatcher}.{name,size,sha256}`.

pub mod inspect;
pub mod merge;
pub mod pickle;
pub mod torchzip;

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use web_time::Instant;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

pub use crate::tensorio::dtype::{DType, FloatStorage};
pub use merge::{AttentionVariant, DropReason, PromptStatus, Source, OFFICIAL_CONFIG_JSON};

use crate::error::{Error, Result};
use crate::tensorio::dtype::ConvStats;
use crate::tensorio::stfile;
use torchzip::{file_name, TorchCheckpoint};

/// Metadata keys of a converted model file.
pub mod meta {
    pub const CONFIG: &str = "samatcher.config";
    pub const ATTENTION_VARIANT: &str = "samatcher.attention_variant";
    pub const DTYPE: &str = "samatcher.dtype";
    pub const SELECTION: &str = "samatcher.selection";
    pub const FORMAT_VERSION: &str = "samatcher.format_version";
    pub const CONVERTER: &str = "samatcher.converter";
    pub const PROMPTS: &str = "samatcher.prompts";
    /// `samatcher.source.{sam2,samatcher}.{name,size,sha256}`.
    pub const SOURCE_PREFIX: &str = "samatcher.source.";
}

/// What to convert and how.
#[derive(Debug, Clone)]
pub struct ConvertOptions {
    /// `sam2.1_hq_hiera_large.pt` (its `image_encoder.*` entries are used).
    pub sam2: PathBuf,
    /// The SAMatcher checkpoint (every entry overlays the SAM 2.1-HQ ones).
    pub samatcher: PathBuf,
    pub output: PathBuf,
    /// Model config JSON; `None`: the official config.
    pub config: Option<PathBuf>,
    pub dtype: FloatStorage,
    /// Write every merged tensor, not only those the forward uses.
    pub keep_all: bool,
    /// Draw progress bars on stderr (only when it is a terminal).
    pub progress: bool,
}

/// A source file as recorded in the metadata.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CheckpointInfo {
    pub name: String,
    pub size: u64,
    pub sha256: String,
    /// The archive's top folder.
    pub top: String,
    /// Where the state_dict was found (`None`: the file is a bare state_dict).
    pub wrapper: Option<String>,
    pub stripped: Vec<String>,
    /// State_dict entries (tensors and others).
    pub entries: usize,
}

/// What a conversion did.
#[derive(Debug, Clone)]
pub struct ConvertReport {
    pub output: PathBuf,
    pub sam2: CheckpointInfo,
    pub samatcher: CheckpointInfo,
    /// Written tensors per source, by name.
    pub from_sam2: Vec<String>,
    pub from_samatcher: Vec<String>,
    pub dropped: Vec<(String, Source, DropReason)>,
    pub sam2_ignored: usize,
    pub encoder_overridden: usize,
    pub prompts: PromptStatus,
    pub variant: AttentionVariant,
    pub dtype: FloatStorage,
    pub keep_all: bool,
    pub config_name: String,
    pub bytes_written: u64,
    pub stats: ConvStats,
    pub warnings: Vec<String>,
    pub seconds: f64,
}

impl fmt::Display for ConvertReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let src = |f: &mut fmt::Formatter<'_>, label: &str, s: &CheckpointInfo| {
            writeln!(
                f,
                "{label}: {} ({} bytes, sha256 {}), state_dict {} ({} entries{})",
                s.name,
                s.size,
                s.sha256,
                s.wrapper
                    .as_deref()
                    .map(|w| format!("under `{w}`"))
                    .unwrap_or_else(|| "at the top level".into()),
                s.entries,
                if s.stripped.is_empty() {
                    String::new()
                } else {
                    format!(", stripped prefix {}", s.stripped.join(" "))
                }
            )
        };
        src(f, "SAM 2.1-HQ", &self.sam2)?;
        src(f, "SAMatcher ", &self.samatcher)?;
        let groups = |names: &[String]| {
            let mut g: BTreeMap<&str, usize> = BTreeMap::new();
            for n in names {
                *g.entry(n.split('.').next().unwrap_or(n)).or_default() += 1;
            }
            if g.is_empty() {
                return "none".to_string();
            }
            g.iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        writeln!(
            f,
            "wrote {} tensors ({} data bytes, {}{}) to {} in {:.2} s",
            self.from_sam2.len() + self.from_samatcher.len(),
            self.bytes_written,
            match self.dtype {
                FloatStorage::F32 => "f32",
                FloatStorage::F16 => "f16",
            },
            if self.keep_all { ", all tensors" } else { "" },
            self.output.display(),
            self.seconds
        )?;
        writeln!(
            f,
            "  from the SAM 2.1-HQ file: {} ({})",
            self.from_sam2.len(),
            groups(&self.from_sam2)
        )?;
        writeln!(
            f,
            "  from the SAMatcher file:  {} ({})",
            self.from_samatcher.len(),
            groups(&self.from_samatcher)
        )?;
        writeln!(
            f,
            "  image_encoder.* in both files: {} (the SAMatcher file's taken); SAM 2.1-HQ entries \
             outside image_encoder.* ignored: {}",
            self.encoder_overridden, self.sam2_ignored
        )?;
        let mut by_reason: BTreeMap<String, Vec<&str>> = BTreeMap::new();
        for (n, _, r) in &self.dropped {
            by_reason.entry(r.describe()).or_default().push(n);
        }
        for (r, names) in &by_reason {
            writeln!(
                f,
                "  dropped, {r}: {} ({})",
                names.len(),
                torchzip::preview(names.iter().copied(), 3)
            )?;
        }
        let yn = |b: bool| if b { "present" } else { "MISSING" };
        writeln!(
            f,
            "  SAMatcher-only tensors: sparse_lemb.weight {}, dense_lemb {}, PE matrix {}{}",
            yn(self.prompts.sparse_lemb),
            yn(self.prompts.dense_lemb),
            yn(self.prompts.pe_matrix),
            if self.prompts.per_view_keys {
                " (per-view *_lemb0/1 also present, ignored)"
            } else {
                ""
            }
        )?;
        writeln!(
            f,
            "  attention variant: {} ({}); config: {}",
            self.variant.as_str(),
            match self.variant {
                AttentionVariant::Flash => "single blocks without logit_scale",
                AttentionVariant::Cosine => "single blocks with logit_scale",
            },
            self.config_name
        )?;
        if self.stats.rounded > 0 {
            writeln!(
                f,
                "  {} values rounded to the output type ({} overflowed to inf)",
                self.stats.rounded, self.stats.overflowed
            )?;
        }
        Ok(())
    }
}

fn progress_bar(enabled: bool, len: u64, msg: String) -> ProgressBar {
    let target = if enabled {
        ProgressDrawTarget::stderr()
    } else {
        ProgressDrawTarget::hidden()
    };
    let pb = ProgressBar::with_draw_target(Some(len), target);
    if let Ok(style) = ProgressStyle::with_template(
        "{msg:28} [{bar:40}] {bytes}/{total_bytes} ({bytes_per_sec}, {eta})",
    ) {
        pb.set_style(style.progress_chars("=> "));
    }
    pb.set_message(msg);
    pb
}

/// SHA-256 (hex) and size of a checkpoint, with a progress bar when `progress`.
fn sha256_checkpoint(path: &Path, progress: bool) -> Result<(String, u64)> {
    let len = std::fs::metadata(path)
        .map_err(|e| Error::io(path, e))?
        .len();
    let pb = progress_bar(progress, len, format!("hashing {}", file_name(path)));
    let r = crate::fsutil::sha256_file_progress(path, |n| pb.inc(n));
    pb.finish_and_clear();
    r
}

/// Converts a SAM 2.1-HQ + SAMatcher checkpoint pair into one safetensors model file.
/// Memory stays bounded by the pickles plus one 1 MiB chunk (plus the span of a strided view,
/// if any): storages are read entry by entry and the output is written incrementally to
/// a temporary file next to the output, renamed when complete ([`crate::fsutil::write`]).
/// The output of `convert` is at most this many times the two checkpoints' total size ...
pub const MAX_OUTPUT_FACTOR: u64 = 2;
/// ... plus this.
pub const MAX_OUTPUT_SLACK: u64 = 64 << 20;

pub fn convert(opts: &ConvertOptions) -> Result<ConvertReport> {
    let t0 = Instant::now();
    let (cfg_text, config_name) = match &opts.config {
        Some(p) => (
            std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?,
            p.display().to_string(),
        ),
        None => (
            OFFICIAL_CONFIG_JSON.to_string(),
            "official (built in)".to_string(),
        ),
    };
    let (cfg, cfg_json) = merge::parse_config(&cfg_text, &config_name)?;
    let mut inputs = vec![
        ("--sam2", opts.sam2.as_path()),
        ("--samatcher", &opts.samatcher),
    ];
    if let Some(c) = &opts.config {
        inputs.push(("--config", c));
    }
    crate::fsutil::write::refuse_input_as_output(&opts.output, &inputs)?;
    let mut ck_sam2 = TorchCheckpoint::open(&opts.sam2)?;
    let mut ck_sam = TorchCheckpoint::open(&opts.samatcher)?;
    let sd_sam2 = ck_sam2.state_dict()?;
    let sd_sam = ck_sam.state_dict()?;
    if let Some(why) = merge::swapped_inputs(&sd_sam2, &sd_sam) {
        return Err(Error::Input(format!(
            "the two checkpoints look swapped: {why}. Did you mean `--sam2 {} --samatcher {}`?",
            opts.samatcher.display(),
            opts.sam2.display()
        )));
    }
    let sel = merge::merge_and_select(&sd_sam2, &sd_sam, &cfg, opts.keep_all)?;
    let mut warnings: Vec<String> = sd_sam2
        .warnings
        .iter()
        .chain(&sd_sam.warnings)
        .cloned()
        .collect();
    warnings.extend(sel.warnings.iter().cloned());

    // Validate every tensor against its storage before writing anything.
    for (name, src, t) in &sel.kept {
        let ck = if *src == Source::Sam2 {
            &mut ck_sam2
        } else {
            &mut ck_sam
        };
        ck.check_tensor(name, t)?;
    }

    let (sha_a, size_a) = sha256_checkpoint(&opts.sam2, opts.progress)?;
    let (sha_b, size_b) = sha256_checkpoint(&opts.samatcher, opts.progress)?;
    let info =
        |path: &Path, sha: String, size: u64, ck: &TorchCheckpoint, sd: &torchzip::StateDict| {
            CheckpointInfo {
                name: file_name(path),
                size,
                sha256: sha,
                top: ck.prefix.trim_end_matches('/').to_string(),
                wrapper: sd.wrapper.clone(),
                stripped: sd.stripped.clone(),
                entries: sd.entries.len(),
            }
        };
    let sam2_info = info(&opts.sam2, sha_a, size_a, &ck_sam2, &sd_sam2);
    let sam_info = info(&opts.samatcher, sha_b, size_b, &ck_sam, &sd_sam);

    // Data order: by output element size (keeps every tensor aligned), then storage by storage
    // in offset order so that each archive entry is read once, sequentially.
    let key_order = |k: &str| (k.parse::<u64>().unwrap_or(u64::MAX), k.to_string());
    let mut plan: Vec<(&str, Source, &pickle::TensorRef, DType)> = sel
        .kept
        .iter()
        .map(|(n, s, t)| (n.as_str(), *s, t, opts.dtype.output_dtype(t.dtype())))
        .collect();
    plan.sort_by(|a, b| {
        (
            std::cmp::Reverse(a.3.size()),
            a.1,
            key_order(&a.2.storage.key),
            a.2.offset,
            a.0,
        )
            .cmp(&(
                std::cmp::Reverse(b.3.size()),
                b.1,
                key_order(&b.2.storage.key),
                b.2.offset,
                b.0,
            ))
    });

    let mut md = BTreeMap::new();
    md.insert(meta::CONFIG.to_string(), cfg_json.to_string());
    md.insert(
        meta::ATTENTION_VARIANT.to_string(),
        sel.variant.as_str().to_string(),
    );
    md.insert(
        meta::DTYPE.to_string(),
        match opts.dtype {
            FloatStorage::F32 => "f32",
            FloatStorage::F16 => "f16",
        }
        .to_string(),
    );
    md.insert(
        meta::SELECTION.to_string(),
        if opts.keep_all { "all" } else { "forward" }.to_string(),
    );
    md.insert(meta::FORMAT_VERSION.to_string(), "1".to_string());
    md.insert(
        meta::CONVERTER.to_string(),
        format!("samatcher-rs {}", env!("CARGO_PKG_VERSION")),
    );
    md.insert(meta::PROMPTS.to_string(), "shared".to_string());
    for (role, s) in [("sam2", &sam2_info), ("samatcher", &sam_info)] {
        md.insert(
            format!("{}{role}.name", meta::SOURCE_PREFIX),
            s.name.clone(),
        );
        md.insert(
            format!("{}{role}.size", meta::SOURCE_PREFIX),
            s.size.to_string(),
        );
        md.insert(
            format!("{}{role}.sha256", meta::SOURCE_PREFIX),
            s.sha256.clone(),
        );
    }
    let header_tensors: Vec<(String, DType, Vec<u64>)> = plan
        .iter()
        .map(|(n, _, t, d)| (n.to_string(), *d, t.shape.clone()))
        .collect();
    let (header, data_len) = stfile::encode_header(&header_tensors, &md)?;
    // The total output is capped, not only each tensor: views (e.g. zero-stride broadcasts)
    // of small storages must not turn a few MB of checkpoint into GBs of output.
    let cap = (size_a + size_b).saturating_mul(MAX_OUTPUT_FACTOR) + MAX_OUTPUT_SLACK;
    if data_len > cap {
        return Err(Error::Checkpoint {
            path: opts.output.display().to_string(),
            msg: format!(
                "the selected tensors would write {data_len} bytes, more than \
                 {MAX_OUTPUT_FACTOR}× the two checkpoints' {} bytes + {} MiB: refusing (tensors \
                 that are broadcast views of small storages?{})",
                size_a + size_b,
                MAX_OUTPUT_SLACK >> 20,
                if opts.keep_all {
                    " --keep-all keeps every one"
                } else {
                    ""
                }
            ),
        });
    }

    let mut w = stfile::StWriter::create(&opts.output, &header, data_len)?;
    let pb = progress_bar(
        opts.progress,
        data_len,
        format!("writing {}", file_name(&opts.output)),
    );
    let mut stats = ConvStats::default();
    let mut i = 0;
    while i < plan.len() {
        let (src, key) = (plan[i].1, &plan[i].2.storage.key);
        let mut j = i;
        while j < plan.len()
            && plan[j].1 == src
            && &plan[j].2.storage.key == key
            && plan[j].3.size() == plan[i].3.size()
        {
            j += 1;
        }
        let group: Vec<(&str, &pickle::TensorRef, DType)> =
            plan[i..j].iter().map(|(n, _, t, d)| (*n, *t, *d)).collect();
        let ck = if src == Source::Sam2 {
            &mut ck_sam2
        } else {
            &mut ck_sam
        };
        ck.stream_storage(key, &group, &mut w, &mut stats, &mut |n| pb.inc(n))?;
        i = j;
    }
    pb.finish_and_clear();
    let bytes_written = w.finish()?;
    if stats.overflowed > 0 {
        warnings.push(format!(
            "{} finite values overflowed to infinity in the output type",
            stats.overflowed
        ));
    }
    // NaN / ±inf weights are converted as they are, with a warning (loading them is an error,
    // see `crate::finite`).
    {
        let mut f = stfile::SafetensorsFile::open(&opts.output)?;
        let names: Vec<String> = f.header.tensors.iter().map(|t| t.name.clone()).collect();
        let mut bad = Vec::new();
        for n in names {
            if f.header.get(&n).is_some_and(|t| t.dtype.is_float()) {
                let (a, b) = crate::finite::count_non_finite(&f.read_f32(&n)?);
                if a + b > 0 {
                    bad.push(format!("`{n}` ({a} NaN, {b} ±inf)"));
                }
            }
        }
        if !bad.is_empty() {
            warnings.push(format!(
                "{} tensor(s) hold NaN or ±inf (the engine refuses to load them): {}{}",
                bad.len(),
                bad.iter().take(5).cloned().collect::<Vec<_>>().join(", "),
                if bad.len() > 5 { ", ..." } else { "" }
            ));
        }
    }
    let names = |s: Source| {
        sel.kept
            .iter()
            .filter(|(_, src, _)| *src == s)
            .map(|(n, _, _)| n.clone())
            .collect()
    };
    Ok(ConvertReport {
        output: opts.output.clone(),
        sam2: sam2_info,
        samatcher: sam_info,
        from_sam2: names(Source::Sam2),
        from_samatcher: names(Source::Samatcher),
        dropped: sel.dropped,
        sam2_ignored: sel.sam2_ignored,
        encoder_overridden: sel.encoder_overridden,
        prompts: sel.prompts,
        variant: sel.variant,
        dtype: opts.dtype,
        keep_all: opts.keep_all,
        config_name,
        bytes_written,
        stats,
        warnings,
        seconds: t0.elapsed().as_secs_f64(),
    })
}
