//! `samatcher covis` (one pair or a batch) and `samatcher demo`.

use crate::backend::Backend;
use crate::decode::decode_bytes;
use crate::error::{Error, Result};
use crate::fsutil::sha256_file;
use crate::gpu::Gpu;
use crate::model::random::random_weights;
use crate::model::{Config, SingleAttn};
use crate::pipeline::batch::{self, BatchPair, Done};
use crate::pipeline::engine::{Covis, CovisOpts, Engine, Model, Timings};
use crate::pipeline::output::{sha256_hex, write_atomic, write_pair, PairDir, RunInfo};
use crate::pipeline::pair_batch::{pair_group, BatchSizer, PairBatch};
use std::path::{Path, PathBuf};
use web_time::Instant;

/// `samatcher covis`.
#[derive(clap::Args, Debug, Clone)]
pub struct CovisArgs {
    /// Model weights (safetensors).
    #[arg(long)]
    pub model: PathBuf,
    /// Model config JSON (default: the file's metadata, else the official config).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// First image (single-pair mode).
    #[arg(required_unless_present_any = ["pairs", "sequence"])]
    pub img0: Option<PathBuf>,
    /// Second image (single-pair mode).
    #[arg(required_unless_present_any = ["pairs", "sequence"])]
    pub img1: Option<PathBuf>,
    /// Output folder (single pair: the pair folder; batch: the root of the pair folders).
    #[command(flatten)]
    pub out: super::OutDirArgs,
    /// Feed BGR instead of RGB (the official DISK / LoFTR pipelines do).
    #[arg(long)]
    pub bgr: bool,
    /// Stride alignment of the model input content: 1, 8 (LoFTR) or 16 (DISK).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Also write raw.safetensors (logits at model resolution, soft masks, boxes).
    #[arg(long)]
    pub raw: bool,
    /// Batch mode: a pair file (the first two tokens of a line are image paths under --images).
    #[arg(long, conflicts_with_all = ["img0", "img1"], requires = "images")]
    pub pairs: Option<PathBuf>,
    /// Batch mode: root of the pair file's image paths.
    #[arg(long)]
    pub images: Option<PathBuf>,
    /// Batch / sequence mode: process only pairs with index ≡ i (mod n), written `i/n`.
    #[arg(long)]
    pub shard: Option<String>,
    /// Sequence mode: a list of frames (names under `--images`, one per line, in order); each
    /// frame is paired with its `--window` predecessors, each frame's trunk computed once.
    #[arg(long, conflicts_with_all = ["img0", "img1", "pairs"], requires = "images")]
    pub sequence: Option<PathBuf>,
    /// Sequence mode: how many predecessors each frame is paired with.
    #[arg(long, default_value_t = 1, requires = "sequence")]
    pub window: usize,
    /// Batch / sequence mode: the in-memory embedding cache in bytes (K/M/G/T suffixes; default
    /// a quarter of the memory available; 0 keeps none).
    #[arg(long, value_parser = crate::pipeline::cache::parse_bytes)]
    pub cache_bytes: Option<u64>,
    /// Batch / sequence mode: an on-disk embedding cache folder, read and filled (as
    /// `samatcher embed -o DIR` fills it).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Batch / sequence mode: pairs per pair step (fuser + decoder), `auto` or 1–16. `auto`
    /// measures on the run's first pairs (1, 2, 4, 8 tried, the fastest per pair kept).
    /// Results equal one-by-one ones up to float summation order.
    #[arg(long, default_value = "auto", value_parser = PairBatch::parse)]
    pub pair_batch: PairBatch,
    #[command(flatten)]
    pub run: super::RunArgs,
}

/// `samatcher demo`.
#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    /// Real weights; without them a seeded random model at the tiny config is used.
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Where to write the pair folder.
    #[arg(short = 'o', long = "out", default_value = "samatcher-demo")]
    pub out: PathBuf,
    /// Timed repetitions after the first (warm-up) call.
    #[arg(long, default_value_t = 3)]
    pub iters: usize,
    #[command(flatten)]
    pub run: super::RunArgs,
}

fn load_cfg(p: &Option<PathBuf>) -> Result<Option<Config>> {
    p.as_ref().map(Config::from_json_file).transpose()
}

/// Parse `i/n` (0 ≤ i < n).
pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let bad = || Error::Config(format!("--shard must be i/n with 0 ≤ i < n, got `{s}`"));
    let (a, b) = s.split_once('/').ok_or_else(bad)?;
    let (i, n): (usize, usize) = (
        a.trim().parse().map_err(|_| bad())?,
        b.trim().parse().map_err(|_| bad())?,
    );
    if n == 0 || i >= n {
        return Err(bad());
    }
    Ok((i, n))
}

fn print_timings(t: &Timings) {
    println!(
        "  decode {:.1} ms · preprocess {:.1} ms · upload {:.1} ms · forward {:.1} ms · post-process {:.1} ms · total {:.1} ms",
        t.decode_ms, t.preprocess_ms, t.upload_ms, t.forward_ms, t.postprocess_ms, t.total_ms
    );
}

fn print_result(c: &Covis) {
    for (v, r) in c.post.views.iter().enumerate() {
        let b = |x: [f32; 4]| format!("[{:.1}, {:.1}, {:.1}, {:.1}]", x[0], x[1], x[2], x[3]);
        println!(
            "  view {v}: {}×{}, model box {}, refined {}, IoU pred {:.3} (token {}), stability {:.3}{}",
            r.meta.orig_w,
            r.meta.orig_h,
            b(r.model_box.to_array()),
            b(r.refined_box.to_array()),
            r.scores.iou_selected,
            r.scores.mask_token,
            r.scores.stability,
            r.scores
                .object_score
                .map_or(String::new(), |o| format!(", object score {o:.3}"))
        );
    }
    if c.post.degenerate {
        println!(
            "  degenerate region: {}",
            c.post.degenerate_reason.as_deref().unwrap_or("")
        );
    }
}

/// `samatcher covis` entry point.
pub fn run_covis(a: &CovisArgs) -> Result<()> {
    // `-o` is checked before the adapter, the model or any image is touched.
    a.out.prepare()?;
    if a.run.wants_cpu()? {
        covis_with(&Engine::cpu_with(a.run.precision.precision)?, a)
    } else {
        let e: Engine<Gpu> = Engine::gpu(&a.run.choice()?)?;
        let cache = super::pipeline_cache_line(&e.be);
        covis_with(&e, a)?;
        if a.pairs.is_none() {
            let pre = match e.be.precompiled() {
                Some(p) => format!(
                    "the model load created {} pipelines in {:.2} s on {} threads",
                    p.pipelines, p.seconds, p.threads
                ),
                None => "pipelines created on first use (SAMATCHER_PRECOMPILE=0)".into(),
            };
            println!(
                "cold start: process start → result written {:.2} s (one pair, this process's first forward; {pre}; {cache})",
                super::process_start().elapsed().as_secs_f64()
            );
        }
        Ok(())
    }
}

/// SHA-256 of the model config in force (its JSON), recorded with every result.
pub fn config_sha256<B: Backend>(model: &Model<B>) -> String {
    sha256_hex(model.net.config().to_json().as_bytes())
}

/// The run record of a pair computed by `covis` with options `a` (`root`: batch mode's image
/// root, absolute).
fn run_info<'m, B: Backend>(
    e: &Engine<B>,
    model: &'m Model<B>,
    a: &CovisArgs,
    images: [String; 2],
    root: Option<&Path>,
    image_sha256: [String; 2],
) -> RunInfo<'m> {
    RunInfo {
        images,
        image_root: root.map(|r| r.display().to_string()),
        image_sha256,
        model: &model.info,
        config_sha256: config_sha256(model),
        adapter: e.adapter(),
        backend: e.be.kind(),
        precision: e.be.precision_name(),
        stride: a.stride,
        bgr: a.bgr,
        raw: a.raw,
    }
}

fn covis_with<B: Backend>(e: &Engine<B>, a: &CovisArgs) -> Result<()> {
    let opts = CovisOpts {
        stride: a.stride,
        bgr: a.bgr,
        ..Default::default()
    };
    if a.pairs.is_some() || a.sequence.is_some() {
        let b = match (&a.pairs, &a.sequence) {
            (Some(pf), _) => batch::read_batch(pf)?,
            (None, Some(sf)) => {
                batch::sequence_batch(&crate::fsutil::read_text(sf, "frame list")?, a.window)?
            }
            (None, None) => unreachable!("checked above"),
        };
        let model = e.load_model(&a.model, load_cfg(&a.config)?)?;
        let root = a.images.clone().unwrap_or_else(|| PathBuf::from("."));
        return batch(e, &model, &opts, a, b, &root);
    }
    if a.shard.is_some()
        || a.cache.is_some()
        || a.cache_bytes.is_some()
        || a.pair_batch != PairBatch::Auto
    {
        return Err(Error::Config(
            "--shard, --cache, --cache-bytes and --pair-batch are for --pairs and --sequence"
                .into(),
        ));
    }
    let (Some(p0), Some(p1)) = (&a.img0, &a.img1) else {
        return Err(Error::Config("covis needs IMG0 IMG1 or --pairs".into()));
    };
    let inputs: Vec<(&str, &Path)> = [("--model", a.model.as_path()), ("IMG0", p0), ("IMG1", p1)]
        .into_iter()
        .chain(a.config.as_deref().map(|c| ("--config", c)))
        .collect();
    for f in crate::pipeline::output::PAIR_FILES {
        crate::fsutil::write::refuse_input_as_output(&a.out.out.join(f), &inputs)?;
    }
    // The folder is ours from before the forward until its result is written.
    let dir = PairDir::lock(&a.out.out)?;
    let model = e.load_model(&a.model, load_cfg(&a.config)?)?;
    let sha = [sha256_file(p0)?, sha256_file(p1)?];
    let (c, d) = e.run_paths(&model, p0, p1, &opts)?;
    let images = [p0.display().to_string(), p1.display().to_string()];
    let ri = run_info(e, &model, a, images, None, sha);
    dir.write(&c, [&d[0].rgb, &d[1].rgb], &ri)?;
    println!(
        "{} on {} → {}",
        model.info.label,
        e.adapter(),
        a.out.out.display()
    );
    print_result(&c);
    print_timings(&c.timings);
    Ok(())
}

/// SHA-256 of each image file, computed once per name.
struct ImageHashes<'r> {
    root: &'r Path,
    known: std::collections::HashMap<String, Option<String>>,
}

impl ImageHashes<'_> {
    fn get(&mut self, name: &str) -> Option<String> {
        let root = self.root;
        self.known
            .entry(name.to_string())
            .or_insert_with(|| sha256_file(&root.join(name)).ok())
            .clone()
    }
}

fn batch<B: Backend>(
    e: &Engine<B>,
    model: &Model<B>,
    opts: &CovisOpts,
    a: &CovisArgs,
    b: batch::Batch,
    root: &Path,
) -> Result<()> {
    let (mut pairs, bad) = (b.pairs, b.bad);
    let shard = a.shard.as_deref().map(parse_shard).transpose()?;
    if let Some((i, n)) = shard {
        pairs.retain(|p| p.index % n == i);
    }
    let _lock = batch::lock_out_dir(&a.out.out, shard)?;
    let stale = batch::clean_stale(&a.out.out);
    if stale > 0 {
        println!("removed {stale} stale temporary file(s) of earlier, killed runs");
    }
    for (line, first) in &b.repeats {
        println!("note: line {line} repeats the pair of line {first} (computed once)");
    }
    // The image root as recorded: absolute, so another root is another run.
    let root_abs = std::fs::canonicalize(root)
        .map_err(|e| Error::Input(format!("--images {}: {e}", root.display())))?;
    let mut hashes = ImageHashes {
        root,
        known: Default::default(),
    };
    let info = |p: &BatchPair, sha: [String; 2]| {
        let images = [p.name0.clone(), p.name1.clone()];
        run_info(e, model, a, images, Some(&root_abs), sha)
    };
    let mut todo: Vec<&BatchPair> = Vec::new();
    for p in &pairs {
        // A pair whose image cannot be read now is not done (it fails below, with the reason).
        let (Some(h0), Some(h1)) = (hashes.get(&p.name0), hashes.get(&p.name1)) else {
            todo.push(p);
            continue;
        };
        match batch::done_state(&a.out.out.join(&p.key), &info(p, [h0, h1]).record()) {
            Done::Yes => {}
            Done::No => todo.push(p),
            Done::Other(m) => {
                return Err(Error::Input(format!(
                    "resume: {m}; move that folder away (or use another -o) and rerun"
                )))
            }
        }
    }
    let done_before = pairs.len() - todo.len();
    // Each image's trunk once: pairs grouped by image, embeddings cached (module docs of
    // `pipeline::cache`).
    let todo: Vec<&BatchPair> = {
        crate::pipeline::cache::cache_order_by_name(
            todo.iter().map(|p| (p.name0.as_str(), p.name1.as_str())),
        )
        .into_iter()
        .map(|k| todo[k])
        .collect()
    };
    let budget = a
        .cache_bytes
        .unwrap_or_else(crate::pipeline::cache::default_cache_bytes);
    if let Some(d) = &a.cache {
        crate::fsutil::prepare_out_dir(d)?;
    }
    let mut cache =
        crate::pipeline::cache::EmbedCache::new(e, model, opts, budget, a.cache.clone());
    batch::catch_interrupts();
    let pb = super::progress(todo.len(), "covis");
    let mut failures: Vec<String> = bad.iter().map(|(_, m)| m.clone()).collect();
    for (_, m) in &bad {
        pb.suspend(|| eprintln!("FAILED {m}"));
    }
    let mut ok = 0usize;
    let mut sum = Timings::default();
    let t0 = Instant::now();
    let mut stopped = 0;
    let mut sizer = BatchSizer::new(a.pair_batch)?;
    let mut rest = &todo[..];
    'groups: while !rest.is_empty() {
        let (group, tail) = rest.split_at(sizer.next().min(rest.len()));
        rest = tail;
        // Each pair's embeddings (decoded, from the cache or computed now), then one pair step
        // for the group.
        let mut prepared = Vec::with_capacity(group.len());
        for p in group {
            if batch::interrupted() != 0 {
                stopped = batch::interrupted();
                break 'groups;
            }
            pb.set_message(p.key.clone());
            let t = Instant::now();
            prepared.push(
                cache
                    .get(e, model, opts, &root.join(&p.name0))
                    .and_then(|v0| Ok((v0, cache.get(e, model, opts, &root.join(&p.name1))?)))
                    .map(|(v0, v1)| (v0, v1, t.elapsed())),
            );
        }
        let results = pair_group(e, model, opts, &mut sizer, prepared, |(v0, v1, _)| {
            (&*v0.0, &*v1.0)
        });
        for (p, r) in group.iter().zip(results) {
            if batch::interrupted() != 0 {
                stopped = batch::interrupted();
                break 'groups;
            }
            let r = r.and_then(|(((e0, d0, o0), (e1, d1, o1), got), mut c)| {
                // The stages this pair paid for: decode always, embeddings where computed now.
                let mut embed_ms = 0.0;
                for (em, o) in [(&e0, o0), (&e1, o1)] {
                    if o == crate::pipeline::cache::Origin::Computed {
                        c.timings.add_embedding(&em.timings);
                        let t = &em.timings;
                        embed_ms += t.preprocess_ms + t.upload_ms + t.embed_ms;
                    }
                }
                c.timings.decode_ms = (got.as_secs_f64() * 1e3 - embed_ms).max(0.0);
                c.timings.total_ms += c.timings.decode_ms;
                c.sources = Some([d0.info.clone(), d1.info.clone()]);
                let sha = [e0.key.image_sha256.clone(), e1.key.image_sha256.clone()];
                write_pair(
                    &a.out.out.join(&p.key),
                    &c,
                    [&d0.rgb, &d1.rgb],
                    &info(p, sha),
                )?;
                Ok(c.timings)
            });
            match r {
                Ok(t) => {
                    ok += 1;
                    sum.decode_ms += t.decode_ms;
                    sum.preprocess_ms += t.preprocess_ms;
                    sum.upload_ms += t.upload_ms;
                    sum.forward_ms += t.forward_ms;
                    sum.embed_ms += t.embed_ms;
                    sum.pair_ms += t.pair_ms;
                    sum.postprocess_ms += t.postprocess_ms;
                    sum.total_ms += t.total_ms;
                }
                Err(err) => {
                    let m = format!("line {} ({} {}): {err}", p.line, p.name0, p.name1);
                    pb.suspend(|| eprintln!("FAILED {m}"));
                    failures.push(m);
                }
            }
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    println!(
        "covis batch: {} pairs in this shard, {ok} done now, {done_before} already done, {} failed ({secs:.1} s, {} on {}, {})",
        pairs.len() + bad.len(),
        failures.len(),
        model.info.label,
        e.adapter(),
        sizer.describe()
    );
    if ok > 0 {
        let n = ok as f64;
        print_timings(&Timings {
            decode_ms: sum.decode_ms / n,
            preprocess_ms: sum.preprocess_ms / n,
            upload_ms: sum.upload_ms / n,
            forward_ms: sum.forward_ms / n,
            embed_ms: sum.embed_ms / n,
            pair_ms: sum.pair_ms / n,
            postprocess_ms: sum.postprocess_ms / n,
            total_ms: sum.total_ms / n,
        });
    }
    let st = cache.stats;
    println!(
        "embeddings: {} computed, {} from memory, {} from {} ({} refused and computed again), \
         {} dropped from memory to stay within {} bytes",
        st.computed,
        st.memory_hits,
        st.disk_hits,
        a.cache
            .as_deref()
            .map_or("no disk cache".to_string(), |d| d.display().to_string()),
        st.disk_refused,
        st.evicted,
        budget
    );
    if stopped != 0 {
        return Err(Error::Other(format!(
            "interrupted by signal {stopped} after {ok} pair(s) of this run; no partial folder \
             was left: rerun the same command to resume"
        )));
    }
    let log = a.out.out.join(match shard {
        Some((i, n)) => format!("covis-failures-{i}-of-{n}.txt"),
        None => "covis-failures.txt".into(),
    });
    if failures.is_empty() {
        let _ = std::fs::remove_file(&log);
        Ok(())
    } else {
        write_atomic(&log, (failures.join("\n") + "\n").as_bytes())?;
        Err(Error::Other(format!(
            "{} pair(s) failed (listed in {})",
            failures.len(),
            log.display()
        )))
    }
}

const DEMO0: &[u8] = include_bytes!("../../examples/images/slambook_1.png");
const DEMO1: &[u8] = include_bytes!("../../examples/images/slambook_3.png");

/// `samatcher demo` entry point.
pub fn run_demo(a: &DemoArgs) -> Result<()> {
    if a.run.wants_cpu()? {
        demo_with(Engine::cpu_with(a.run.precision.precision)?, a)
    } else {
        let e: Engine<Gpu> = Engine::gpu(&a.run.choice()?)?;
        demo_with(e, a)
    }
}

fn demo_with<B: Backend>(e: Engine<B>, a: &DemoArgs) -> Result<()> {
    let t = Instant::now();
    let d0 = decode_bytes(DEMO0, "examples/images/slambook_1.png")?;
    let d1 = decode_bytes(DEMO1, "examples/images/slambook_3.png")?;
    let decode_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let model = match &a.model {
        Some(p) => e.load_model(p, load_cfg(&a.config)?)?,
        None => {
            let cfg = match load_cfg(&a.config)? {
                Some(c) => c,
                None => Config::shipped("tiny")?,
            };
            println!(
                "NOTE: no --model given: using a seeded RANDOM model at the tiny config (image {}, d_model {}).\n      Its masks and boxes are NOT meaningful; this run only shows that the whole path works and how fast.",
                cfg.image_size, cfg.d_model
            );
            let f = random_weights(&cfg, 7, SingleAttn::Dot)?;
            e.load_weights(&f, Some(cfg), "random(seed 7, tiny config)")?
        }
    };
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    println!(
        "demo: {} on {} ({}), images {}×{} and {}×{} (slambook frames 1 and 3, MIT, Gao Xiang et al.)",
        model.info.label,
        e.adapter(),
        e.be.kind(),
        d0.rgb.width(),
        d0.rgb.height(),
        d1.rgb.width(),
        d1.rgb.height()
    );
    println!("decode (both embedded PNGs) {decode_ms:.1} ms, model load {load_ms:.1} ms");
    let opts = CovisOpts::default();
    let first = e.run(&model, &d0.rgb, &d1.rgb, &opts)?;
    println!("first call (the first dispatch of every pipeline included):");
    print_timings(&first.timings);
    let mut runs = Vec::new();
    for _ in 0..a.iters {
        runs.push(e.run(&model, &d0.rgb, &d1.rgb, &opts)?);
    }
    let c = if runs.is_empty() {
        first
    } else {
        runs.sort_by(|x, y| x.timings.total_ms.total_cmp(&y.timings.total_ms));
        let m = runs.swap_remove(runs.len() / 2);
        println!("warm call (median of {}):", a.iters);
        print_timings(&m.timings);
        m
    };
    print_result(&c);
    let ri = RunInfo {
        images: [
            "examples/images/slambook_1.png".into(),
            "examples/images/slambook_3.png".into(),
        ],
        image_root: None,
        image_sha256: [sha256_hex(DEMO0), sha256_hex(DEMO1)],
        model: &model.info,
        config_sha256: config_sha256(&model),
        adapter: e.adapter(),
        backend: e.be.kind(),
        precision: e.be.precision_name(),
        stride: opts.stride,
        bgr: opts.bgr,
        raw: false,
    };
    write_pair(&a.out, &c, [&d0.rgb, &d1.rgb], &ri)?;
    println!("wrote {}", a.out.display());
    if a.model.is_none() {
        println!("(random weights: the outputs above are not meaningful)");
    }
    Ok(())
}
