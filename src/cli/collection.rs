//! Image collections: `samatcher embed` (images → the on-disk embedding cache) and
//! `samatcher bench --collection N` (a collection's wall time through per-image embeddings vs
//! the per-pair path, with the ideal ratio from the measured stage times).

use crate::backend::Backend;
use crate::error::{Error, Result};
use crate::pipeline::cache::{EmbedCache, Origin};
use crate::pipeline::engine::{CovisOpts, Engine, Model};

use std::path::{Path, PathBuf};
use web_time::Instant;

/// `samatcher embed`.
#[derive(clap::Args, Debug, Clone)]
pub struct EmbedArgs {
    /// Model weights (safetensors).
    #[arg(long)]
    pub model: PathBuf,
    /// Model config JSON (default: the file's metadata, else the official config).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The images: a folder (its image files, recursively, in name order), or the root of
    /// `--list`'s names.
    #[arg(long)]
    pub images: PathBuf,
    /// A list of image names under `--images`, one per line (`#` comments and blank lines
    /// skipped; a pairs file's first two names per line are taken too).
    #[arg(long)]
    pub list: Option<PathBuf>,
    /// The embedding cache folder to fill (`covis --cache DIR` reads it).
    #[arg(short = 'o', long = "out")]
    pub out: PathBuf,
    /// Feed BGR instead of RGB (as `covis --bgr`: the embeddings are keyed by it).
    #[arg(long)]
    pub bgr: bool,
    /// Stride alignment of the model input content (as `covis --stride`).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Process only images with index ≡ i (mod n), written `i/n`.
    #[arg(long)]
    pub shard: Option<String>,
    #[command(flatten)]
    pub run: super::RunArgs,
}

/// Image files are recognised by these extensions (any case) when `--images` is a folder.
pub const IMAGE_EXTENSIONS: [&str; 8] = ["png", "jpg", "jpeg", "tif", "tiff", "bmp", "webp", "pgm"];

/// The image names of `embed`: a list's names, or the folder's image files (relative, sorted).
pub fn image_names(root: &Path, list: Option<&Path>) -> Result<Vec<String>> {
    let mut names = Vec::new();
    if let Some(l) = list {
        let text = crate::fsutil::read_text(l, "image list")?;
        for (line, t) in crate::fsutil::text_lines(&text) {
            let t = t.trim();
            if t.is_empty() || t.starts_with('#') {
                continue;
            }
            let tok = crate::pipeline::batch::split_line(t)
                .map_err(|m| Error::Input(format!("{}: line {line}: {m}", l.display())))?;
            names.extend(tok.into_iter().take(2));
        }
    } else {
        let mut stack = vec![root.to_path_buf()];
        while let Some(d) = stack.pop() {
            let rd = std::fs::read_dir(&d).map_err(|e| Error::io(&d, e))?;
            for e in rd.flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.extension().is_some_and(|x| {
                    IMAGE_EXTENSIONS.contains(&x.to_string_lossy().to_ascii_lowercase().as_str())
                }) {
                    if let Ok(rel) = p.strip_prefix(root) {
                        names.push(rel.to_string_lossy().replace('\\', "/"));
                    }
                }
            }
        }
    }
    names.sort();
    names.dedup();
    if names.is_empty() {
        return Err(Error::Input(format!(
            "no images in {}",
            list.unwrap_or(root).display()
        )));
    }
    Ok(names)
}

/// `samatcher embed` entry point.
pub fn run_embed(a: &EmbedArgs) -> Result<()> {
    crate::fsutil::prepare_out_dir(&a.out)?;
    let names = image_names(&a.images, a.list.as_deref())?;
    let shard = a
        .shard
        .as_deref()
        .map(super::covis::parse_shard)
        .transpose()?;
    let cfg = a
        .config
        .as_ref()
        .map(crate::model::Config::from_json_file)
        .transpose()?;
    let loaded = a.run.open(&a.model, cfg)?;
    crate::with_loaded!(&loaded, |e, m| embed_with(e, m, a, &names, shard))
}

fn embed_with<B: Backend>(
    e: &Engine<B>,
    model: &Model<B>,
    a: &EmbedArgs,
    names: &[String],
    shard: Option<(usize, usize)>,
) -> Result<()> {
    let opts = CovisOpts {
        stride: a.stride,
        bgr: a.bgr,
        ..Default::default()
    };
    let mine: Vec<&String> = names
        .iter()
        .enumerate()
        .filter(|(i, _)| shard.is_none_or(|(k, n)| i % n == k))
        .map(|(_, n)| n)
        .collect();
    // No embedding is kept in memory: each goes to disk and is dropped.
    let mut cache = EmbedCache::new(e, model, &opts, 0, Some(a.out.clone()));
    let pb = super::progress(mine.len(), "embed");
    let t0 = Instant::now();
    let mut failures = Vec::new();
    let (mut made, mut had) = (0usize, 0usize);
    for name in mine.iter() {
        pb.set_message(name.to_string());
        match cache.get(e, model, &opts, &a.images.join(name)) {
            Ok((_, _, Origin::Disk)) => had += 1,
            Ok(_) => made += 1,
            Err(err) => {
                let m = format!("{name}: {err}");
                pb.suspend(|| eprintln!("FAILED {m}"));
                failures.push(m);
            }
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let st = cache.stats;
    println!(
        "embed: {} images in this shard, {made} embedded now, {had} already in {}, {} failed, \
         {} cache entries refused and made again ({:.1} s, {} on {})",
        mine.len(),
        a.out.display(),
        failures.len(),
        st.disk_refused,
        t0.elapsed().as_secs_f64(),
        model.info.label,
        e.adapter()
    );
    if st.disk_write_failures > 0 {
        return Err(Error::Other(format!(
            "{} embedding(s) could not be written to {} (see the warnings)",
            st.disk_write_failures,
            a.out.display()
        )));
    }
    if !failures.is_empty() {
        return Err(Error::Other(format!("{} image(s) failed", failures.len())));
    }
    Ok(())
}

/// The pairs of a synthetic collection: image `i` with `i+1 … i+k` (mod `n`), each unordered
/// pair once (`k ≥ n−1`: every pair, as an exhaustive list).
pub fn ring_pairs(n: usize, k: usize) -> Vec<(usize, usize)> {
    let mut seen = std::collections::BTreeSet::new();
    let mut out = Vec::new();
    for i in 0..n {
        for d in 1..=k.min(n.saturating_sub(1)) {
            let j = (i + d) % n;
            if seen.insert((i.min(j), i.max(j))) {
                out.push((i, j));
            }
        }
    }
    out
}

/// Max |a − b| (infinite where either is NaN, or the lengths differ).
fn logit_diff(a: &[f32], b: &[f32]) -> f32 {
    if a.len() != b.len() {
        return f32::INFINITY;
    }
    a.iter().zip(b).fold(0f32, |m, (x, y)| {
        let d = (x - y).abs();
        if d.is_nan() {
            f32::INFINITY
        } else {
            m.max(d)
        }
    })
}

/// `bench --collection N`: see the module docs. `sample` pairs run the per-pair path (its time
/// per pair extrapolated to the collection; `None`: 3, or every pair where there are fewer);
/// every pair runs the embedding path.
pub fn bench_collection<B: Backend>(
    e: &Engine<B>,
    model: &Model<B>,
    n: usize,
    k: usize,
    sample: Option<usize>,
    json: bool,
) -> Result<serde_json::Value> {
    if n < 2 {
        return Err(Error::Input(format!(
            "--collection {n}: a collection needs at least 2 images"
        )));
    }
    if k == 0 {
        return Err(Error::Input(
            "--pairs-per-image 0: each image needs at least one partner".into(),
        ));
    }
    let s = model.net.config().image_size;
    let imgs: Vec<image::RgbImage> = (0..n)
        .map(|i| {
            image::RgbImage::from_fn(s as u32, (s * 3 / 4) as u32, |x, y| {
                let v = (x as usize * (7 + i) + y as usize * (13 + 3 * i) + i * 31) % 251;
                image::Rgb([
                    v as u8,
                    ((v * 3 + i) % 256) as u8,
                    ((x ^ y) as usize % 256) as u8,
                ])
            })
        })
        .collect();
    let pairs = ring_pairs(n, k);
    let p = pairs.len();
    let sample = match sample {
        None => p.min(3),
        Some(s) if (1..=p).contains(&s) => s,
        Some(s) => {
            return Err(Error::Input(format!(
                "--per-pair-sample {s}: from 1 to the collection's {p} pairs"
            )))
        }
    };
    let o = CovisOpts::default();
    // Warm-up (first dispatch of every pipeline, page faults of the weights).
    let _ = e.run(model, &imgs[0], &imgs[1], &o)?;
    // The embedding path over the whole collection (each image embedded when its first pair
    // comes, pairs in the order `covis --pairs` runs them), with the per-pair path run on
    // `sample` pairs spread over the same period: a machine whose speed drifts during the run
    // then moves both sides alike (stage times are the sums of their own timed segments; the
    // path's wall time is the loop's but for the per-pair runs).
    let order = crate::pipeline::cache::cache_order(&pairs);
    let every = p.div_ceil(sample);
    let mut embs: Vec<Option<crate::pipeline::Embedding<B>>> = (0..n).map(|_| None).collect();
    let mut cached: Vec<Option<crate::pipeline::Covis>> = (0..p).map(|_| None).collect();
    let mut per_pair = Vec::with_capacity(sample);
    let (mut t_embed_all, mut t_pairs_all, mut t_per_pair) = (0f64, 0f64, 0f64);
    let t_loop = Instant::now();
    for (rank, &q) in order.iter().enumerate() {
        let (i, j) = pairs[q];
        if rank % every == 0 && per_pair.len() < sample {
            let t = Instant::now();
            per_pair.push((q, e.run(model, &imgs[i], &imgs[j], &o)?));
            t_per_pair += t.elapsed().as_secs_f64();
        }
        for v in [i, j] {
            if embs[v].is_none() {
                let t = Instant::now();
                embs[v] = Some(e.embed(model, &imgs[v], None, &o)?);
                t_embed_all += t.elapsed().as_secs_f64();
            }
        }
        let (Some(a), Some(b)) = (&embs[i], &embs[j]) else {
            return Err(Error::Other(
                "internal: a pair's image was not embedded".into(),
            ));
        };
        let t = Instant::now();
        cached[q] = Some(e.pair(model, a, b, &o)?);
        t_pairs_all += t.elapsed().as_secs_f64();
    }
    let sample = per_pair.len();
    let t_pair = t_per_pair / sample as f64;
    // The embedding path's wall time: the whole loop but the per-pair samples.
    let wall_cached = t_loop.elapsed().as_secs_f64() - t_per_pair;
    // Every image is in a pair (k ≥ 1), and every pair ran.
    let missing =
        || Error::Other("internal: an image or pair of the collection did not run".into());
    let embs: Vec<_> = embs
        .into_iter()
        .collect::<Option<_>>()
        .ok_or_else(missing)?;
    let cached: Vec<_> = cached
        .into_iter()
        .collect::<Option<_>>()
        .ok_or_else(missing)?;
    // The same outputs both ways.
    let mut max_diff = 0f32;
    for (c, r) in per_pair.iter().map(|(q, r)| (&cached[*q], r)) {
        for v in 0..2 {
            max_diff = max_diff.max(logit_diff(
                &c.post.views[v].logits.data,
                &r.post.views[v].logits.data,
            ));
        }
    }
    // The pair step in batches (`--pair-batch`): one group of each size on the collection's
    // first pairs, its time per pair, and its outputs against the batch-of-one ones.
    let mut batches = Vec::new();
    for &size in crate::pipeline::pair_batch::TRIAL_SIZES.iter() {
        if size > p {
            break;
        }
        let refs: Vec<_> = pairs[..size]
            .iter()
            .map(|&(i, j)| (&embs[i], &embs[j]))
            .collect();
        let t = Instant::now();
        let got = e.pair_many(model, &refs, &o)?;
        let per = t.elapsed().as_secs_f64() / size as f64;
        let mut diff = 0f32;
        for (g, c) in got.into_iter().zip(&cached) {
            let g = g?;
            for v in 0..2 {
                diff = diff.max(logit_diff(
                    &g.post.views[v].logits.data,
                    &c.post.views[v].logits.data,
                ));
            }
        }
        batches.push(serde_json::json!({
            "pair_batch": size, "pair_step_s": per, "pairs_per_s": 1.0 / per,
            "max_abs_logit_diff": diff,
        }));
    }
    let (t_img, t_step) = (t_embed_all / n as f64, t_pairs_all / p as f64);
    let uncached = p as f64 * t_pair;
    let ideal = uncached / (n as f64 * t_img + p as f64 * t_step);
    let measured = uncached / wall_cached;
    let v = serde_json::json!({
        "images": n, "pairs": p, "pairs_per_image": k, "adapter": e.adapter(),
        "backend": e.be.kind(), "image_size": s,
        "per_pair_s": t_pair, "per_pair_sample": sample,
        "embed_s_per_image": t_img, "pair_step_s": t_step,
        "pair_step_share": t_step / t_pair,
        "pair_step_share_of_stages": t_step / (2.0 * t_img + t_step),
        "images_per_s": 1.0 / t_img, "pairs_per_s": 1.0 / t_step,
        "uncached_s": uncached, "cached_s": wall_cached,
        "speedup_ideal": ideal, "speedup_measured": measured,
        "fraction_of_ideal": measured / ideal,
        "max_abs_logit_diff": max_diff,
        "pair_batches": batches,
    });
    if !json {
        println!(
            "collection bench on {} ({}), image {s}²: {n} images, {p} pairs ({k} per image)",
            e.adapter(),
            e.be.kind()
        );
        println!(
            "  per-pair path: {:.3} s per pair (mean of {sample}) → {uncached:.1} s for the collection",
            t_pair
        );
        println!(
            "  embeddings: {:.3} s per image ({:.2} images/s), pair step {:.3} s ({:.2} pairs/s, {:.1} % of a pair; {:.1} % of two embeddings + a pair step)",
            t_img,
            1.0 / t_img,
            t_step,
            1.0 / t_step,
            100.0 * t_step / t_pair,
            100.0 * t_step / (2.0 * t_img + t_step)
        );
        println!(
            "  collection through embeddings: {wall_cached:.1} s; speed-up {measured:.2}× (ideal {ideal:.2}× from the stage times: {:.0} % of it)",
            100.0 * measured / ideal
        );
        println!("  outputs, per-pair vs embeddings: max |Δ logit| {max_diff:e}");
        for b in v["pair_batches"].as_array().into_iter().flatten() {
            println!(
                "  pair step in batches of {}: {:.3} s per pair ({:.2} pairs/s), max |Δ logit| vs one by one {:e}",
                b["pair_batch"],
                b["pair_step_s"].as_f64().unwrap_or(f64::NAN),
                b["pairs_per_s"].as_f64().unwrap_or(f64::NAN),
                b["max_abs_logit_diff"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(v)
}
