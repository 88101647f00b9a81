//! The embedding cache of `covis --pairs`, `covis --sequence` and `embed`: each image's
//! trunk + neck computed once per run (in memory, least recently used first out, bounded in
//! bytes) and optionally once across runs and machines (on disk).
//!
//! ## On disk (`--cache DIR`)
//! One safetensors file per image and run: `DIR/<h[0..2]>/<h>.safetensors`, `h` the SHA-256 of
//! the [`EmbedKey`] (the image file's content hash, the model's and config's SHA-256,
//! preprocessing, precision, engine version) as JSON. The file holds `feat_s0`, `feat_s1`,
//! `level2` (f32, batch 1) and the key and image geometry in its metadata
//! (`samatcher.embedding`). It is written atomically (temporary name + rename), so concurrent
//! writers of one entry (two shards embedding the same image) are safe: both write the same
//! content, the last rename stands. An entry that cannot be read, is truncated or edited, or
//! whose key differs is never used: it is computed again with a warning and rewritten. A failed
//! write (a full disk) is a warning; the pair is still computed and written.

use super::embed::{EmbedKey, Embedding, RunKey};
use super::engine::{CovisOpts, Engine, Model};
use crate::backend::Backend;
use crate::decode::{decode_bytes, Decoded, MAX_FILE_BYTES};
use crate::error::Result;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Where a cached embedding came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Origin {
    Memory,
    Disk,
    Computed,
}

/// Counts of one run, for its summary line.
#[derive(Clone, Copy, Debug, Default)]
pub struct CacheStats {
    pub memory_hits: usize,
    pub disk_hits: usize,
    pub computed: usize,
    /// Disk entries refused (unreadable, edited, another key) and computed again.
    pub disk_refused: usize,
    /// Disk writes that failed (a warning each).
    pub disk_write_failures: usize,
    /// Embeddings dropped from memory to stay within the budget.
    pub evicted: usize,
}

/// The default in-memory budget: a quarter of the memory available now (Linux
/// `MemAvailable`), else 2 GiB.
pub fn default_cache_bytes() -> u64 {
    let avail = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
        s.lines()
            .find(|l| l.starts_with("MemAvailable:"))
            .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
            .map(|kb| kb * 1024)
    });
    avail.map_or(2 << 30, |b| b / 4)
}

/// Parses `--cache-bytes`: a byte count with an optional K/M/G/T suffix (powers of 1024).
pub fn parse_bytes(s: &str) -> std::result::Result<u64, String> {
    let t = s.trim();
    let (num, mul) = match t.char_indices().last() {
        Some((i, c)) if c.is_ascii_alphabetic() => {
            let m: u64 = match c.to_ascii_uppercase() {
                'K' => 1 << 10,
                'M' => 1 << 20,
                'G' => 1 << 30,
                'T' => 1 << 40,
                _ => return Err(format!("`{s}`: unknown unit `{c}` (use K, M, G or T)")),
            };
            (&t[..i], m)
        }
        _ => (t, 1),
    };
    num.trim()
        .parse::<u64>()
        .ok()
        .and_then(|n| n.checked_mul(mul))
        .ok_or_else(|| format!("`{s}` is not a byte count (e.g. 4G, 512M, 1000000)"))
}

/// The file of `key` in the disk cache `dir`.
pub fn entry_path(dir: &Path, key: &EmbedKey) -> PathBuf {
    let h = super::output::sha256_hex(
        serde_json::to_string(key)
            .expect("embedding keys serialise")
            .as_bytes(),
    );
    dir.join(&h[..2]).join(format!("{h}.safetensors"))
}

struct Slot<B: crate::backend::Backend> {
    e: Arc<Embedding<B>>,
    bytes: u64,
    used: u64,
}

/// The cache of one run: one engine, model and options (module docs).
pub struct EmbedCache<B: crate::backend::Backend> {
    budget: u64,
    disk: Option<PathBuf>,
    run: RunKey,
    mem: HashMap<String, Slot<B>>,
    held: u64,
    tick: u64,
    pub stats: CacheStats,
}

impl<B: Backend> EmbedCache<B> {
    /// A cache of at most `budget` bytes in memory (0: none kept), with an optional disk folder.
    pub fn new(
        engine: &Engine<B>,
        model: &Model<B>,
        opts: &CovisOpts,
        budget: u64,
        disk: Option<PathBuf>,
    ) -> Self {
        EmbedCache {
            budget,
            disk,
            run: engine.run_key(model, opts),
            mem: HashMap::new(),
            held: 0,
            tick: 0,
            stats: CacheStats::default(),
        }
    }

    /// Bytes held in memory now.
    pub fn held_bytes(&self) -> u64 {
        self.held
    }

    /// The embedding of the image file `path` and the decoded image: from memory, else from the
    /// disk cache, else computed (and stored in both). The file is read once; its content hash
    /// keys the cache, so an image edited since it was embedded is embedded again.
    pub fn get(
        &mut self,
        engine: &Engine<B>,
        model: &Model<B>,
        opts: &CovisOpts,
        path: &Path,
    ) -> Result<(Arc<Embedding<B>>, Decoded, Origin)> {
        let bytes = crate::fsutil::read_bounded(path, MAX_FILE_BYTES, "image")?;
        let sha = super::output::sha256_hex(&bytes);
        let decoded = decode_bytes(&bytes, &path.display().to_string())?;
        drop(bytes);
        self.tick += 1;
        if let Some(s) = self.mem.get_mut(&sha) {
            s.used = self.tick;
            self.stats.memory_hits += 1;
            return Ok((s.e.clone(), decoded, Origin::Memory));
        }
        let key = EmbedKey {
            run: self.run.clone(),
            image_sha256: sha.clone(),
        };
        let mut origin = Origin::Computed;
        let mut found = None;
        if let Some(dir) = &self.disk {
            let p = entry_path(dir, &key);
            if p.is_file() {
                match engine.load_embedding(model, &p, Some(&key)) {
                    Ok(e) => {
                        found = Some(e);
                        origin = Origin::Disk;
                        self.stats.disk_hits += 1;
                    }
                    Err(err) => {
                        self.stats.disk_refused += 1;
                        log::warn!(
                            "embedding cache: {} is not usable ({err}); computing it again",
                            p.display()
                        );
                    }
                }
            }
        }
        let e = match found {
            Some(e) => e,
            None => {
                let e = engine.embed(model, &decoded.rgb, Some(sha.clone()), opts)?;
                self.stats.computed += 1;
                if let Some(dir) = self.disk.clone() {
                    self.store(engine, &dir, &e);
                }
                e
            }
        };
        let e = Arc::new(e);
        self.keep(sha, e.clone());
        Ok((e, decoded, origin))
    }

    /// Writes `e` to the disk cache; a failure is a warning (module docs).
    fn store(&mut self, engine: &Engine<B>, dir: &Path, e: &Embedding<B>) {
        let p = entry_path(dir, &e.key);
        let r = p
            .parent()
            .map_or(Ok(()), |d| {
                std::fs::create_dir_all(d).map_err(|x| crate::Error::io(d, x))
            })
            .and_then(|()| engine.save_embedding(e, &p));
        if let Err(err) = r {
            self.stats.disk_write_failures += 1;
            log::warn!(
                "embedding cache: cannot write {} ({err}); going on without it",
                p.display()
            );
        }
    }

    /// Keeps `e` in memory, dropping the least recently used ones past the budget.
    fn keep(&mut self, sha: String, e: Arc<Embedding<B>>) {
        let bytes = e.bytes();
        if bytes > self.budget {
            return;
        }
        while self.held + bytes > self.budget {
            let Some(old) = self
                .mem
                .iter()
                .min_by_key(|(_, s)| s.used)
                .map(|(k, _)| k.clone())
            else {
                break;
            };
            if let Some(s) = self.mem.remove(&old) {
                self.held -= s.bytes;
                self.stats.evicted += 1;
            }
        }
        self.held += bytes;
        self.mem.insert(
            sha,
            Slot {
                e,
                bytes,
                used: self.tick,
            },
        );
    }
}

/// An order of `pairs` (pairs of image indices) that keeps cache hits high: grouped by the
/// image seen first, so each image's pairs run while it is in memory. Returns indices into
/// `pairs`; stable for pairs of equal rank.
pub fn cache_order(pairs: &[(usize, usize)]) -> Vec<usize> {
    let mut first_seen: HashMap<usize, usize> = HashMap::new();
    for &(a, b) in pairs {
        let n = first_seen.len();
        first_seen.entry(a).or_insert(n);
        let n = first_seen.len();
        first_seen.entry(b).or_insert(n);
    }
    let rank = |i: usize| first_seen[&i];
    let mut order: Vec<usize> = (0..pairs.len()).collect();
    order.sort_by_key(|&k| {
        let (a, b) = (rank(pairs[k].0), rank(pairs[k].1));
        (a.min(b), a.max(b))
    });
    order
}

/// [`cache_order`] of pairs of image names.
pub fn cache_order_by_name<'a>(pairs: impl IntoIterator<Item = (&'a str, &'a str)>) -> Vec<usize> {
    let mut ids: HashMap<&str, usize> = HashMap::new();
    let mut idx = Vec::new();
    for (a, b) in pairs {
        let mut id = |n: &'a str| {
            let k = ids.len();
            *ids.entry(n).or_insert(k)
        };
        let i = id(a);
        idx.push((i, id(b)));
    }
    cache_order(&idx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_counts_parse() {
        assert_eq!(parse_bytes("1000").unwrap(), 1000);
        assert_eq!(parse_bytes("4G").unwrap(), 4 << 30);
        assert_eq!(parse_bytes(" 512m ").unwrap(), 512 << 20);
        for bad in ["", "G", "1.5G", "-1", "7Q", "99999999999T"] {
            assert!(parse_bytes(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn pairs_are_grouped_by_image() {
        // A retrieval list in arbitrary order: each image's pairs come together.
        let pairs = [(0, 1), (2, 3), (0, 2), (1, 3), (0, 3), (2, 1)];
        let o = cache_order(&pairs);
        let seq: Vec<(usize, usize)> = o.iter().map(|&k| pairs[k]).collect();
        assert_eq!(seq, [(0, 1), (0, 2), (0, 3), (2, 1), (1, 3), (2, 3)]);
        let mut sorted = o.clone();
        sorted.sort();
        assert_eq!(sorted, (0..pairs.len()).collect::<Vec<_>>());
    }
}
