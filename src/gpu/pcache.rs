//! Compiled pipelines persisted across processes (cold start): a wgpu [`wgpu::PipelineCache`]
//! (`Features::PIPELINE_CACHE`; wgpu 30 implements it on Vulkan only) loaded from and saved to
//! one file per adapter, driver and engine version under the user's cache directory.
//!
//! Location: `SAMATCHER_PIPELINE_CACHE=off` disables it, any other value is the directory to
//! use; by default `$XDG_CACHE_HOME/samatcher`, else `~/.cache/samatcher`. The file is
//! `pipelines-<hash>.bin`, where the hash is of the key (engine version, wgpu version, adapter
//! name, backend, driver); it holds a small envelope — magic, the key in full, the payload's
//! length and SHA-256 — around wgpu's data. A file whose envelope does not check out (garbage,
//! truncated, another key) is ignored and replaced by a valid one on the next save: never handed
//! to the driver, never a crash. Saving writes a temporary file and renames it over the old one.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

/// The feature the cache needs (requested when the adapter has it).
pub const FEATURE: wgpu::Features = wgpu::Features::PIPELINE_CACHE;

const MAGIC: &[u8; 8] = b"SAMPLC01";
/// Larger files are not read (a pipeline cache of this engine is a few MB).
const MAX_FILE: u64 = 512 << 20;

/// Where the cache lives (`None`: disabled by `SAMATCHER_PIPELINE_CACHE=off` or no home).
pub fn dir_from_env() -> Option<PathBuf> {
    match std::env::var_os("SAMATCHER_PIPELINE_CACHE") {
        Some(v) if v == "off" => None,
        Some(v) if !v.is_empty() => Some(PathBuf::from(v)),
        _ => std::env::var_os("XDG_CACHE_HOME")
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
            .or_else(|| {
                std::env::var_os("HOME")
                    .filter(|v| !v.is_empty())
                    .map(|h| PathBuf::from(h).join(".cache"))
            })
            .map(|d| d.join("samatcher")),
    }
}

/// The key of this engine on this adapter.
pub fn key(info: &super::DeviceInfo) -> String {
    format!(
        "samatcher {} | wgpu 30 | {} | {} | {}",
        env!("CARGO_PKG_VERSION"),
        info.adapter.name,
        info.adapter.backend,
        info.adapter.driver
    )
}

/// Why a file was or was not used, for `bench` / `covis` reports.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case", tag = "state", content = "detail")]
pub enum CacheState {
    /// Off (`SAMATCHER_PIPELINE_CACHE=off`, no cache directory, or the backend lacks
    /// `PIPELINE_CACHE`).
    Disabled(String),
    /// No file yet: pipelines compile, and the cache is written on save.
    Empty,
    /// A valid file of this many payload bytes was handed to the driver.
    Loaded(u64),
    /// A file was there but was not used (the reason); it is rebuilt on save.
    Ignored(String),
}

pub(crate) struct DiskCache {
    file: Option<PathBuf>,
    key: String,
    pub cache: Option<wgpu::PipelineCache>,
    pub state: CacheState,
    /// Pipelines compiled when the file was last written (nothing new: no write).
    pub saved_at: usize,
}

/// Encodes `payload` under `key` in the file envelope.
pub fn encode(key: &str, payload: &[u8]) -> Vec<u8> {
    let mut v = Vec::with_capacity(payload.len() + key.len() + 56);
    v.extend_from_slice(MAGIC);
    v.extend_from_slice(&(key.len() as u32).to_le_bytes());
    v.extend_from_slice(key.as_bytes());
    v.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    v.extend_from_slice(&Sha256::digest(payload));
    v.extend_from_slice(payload);
    v
}

/// The payload of a file envelope made by [`encode`] for `key`, or why it is not usable.
pub fn decode<'a>(key: &str, bytes: &'a [u8]) -> std::result::Result<&'a [u8], String> {
    let take = |at: &mut usize, n: usize| -> std::result::Result<&'a [u8], String> {
        let s = bytes
            .get(*at..at.checked_add(n).ok_or("length overflow")?)
            .ok_or_else(|| "truncated".to_string())?;
        *at += n;
        Ok(s)
    };
    let mut at = 0;
    if take(&mut at, 8)? != MAGIC {
        return Err("not a samatcher pipeline cache (bad magic)".into());
    }
    let kl = u32::from_le_bytes(take(&mut at, 4)?.try_into().expect("4 bytes")) as usize;
    let k = take(&mut at, kl)?;
    if k != key.as_bytes() {
        return Err(format!(
            "made for another adapter, driver or engine version: `{}`",
            String::from_utf8_lossy(k)
        ));
    }
    let len = u64::from_le_bytes(take(&mut at, 8)?.try_into().expect("8 bytes"));
    let sum = take(&mut at, 32)?;
    let len = usize::try_from(len).map_err(|_| "length overflow".to_string())?;
    let payload = take(&mut at, len)?;
    if at != bytes.len() {
        return Err("trailing bytes after the payload".into());
    }
    if Sha256::digest(payload).as_slice() != sum {
        return Err("checksum mismatch (corrupt)".into());
    }
    Ok(payload)
}

fn read_bounded(p: &Path) -> std::io::Result<Option<Vec<u8>>> {
    let md = match std::fs::metadata(p) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e),
    };
    if !md.is_file() {
        return Err(std::io::Error::other("not a regular file"));
    }
    if md.len() > MAX_FILE {
        return Err(std::io::Error::other(format!(
            "{} bytes, above the {} MiB limit",
            md.len(),
            MAX_FILE >> 20
        )));
    }
    std::fs::read(p).map(Some)
}

impl DiskCache {
    /// Opens the cache for `device` (with the file from `dir`, when it has `PIPELINE_CACHE`).
    pub fn open(device: &wgpu::Device, info: &super::DeviceInfo, dir: Option<PathBuf>) -> Self {
        let key = key(info);
        let disabled = |why: &str| DiskCache {
            file: None,
            key: key.clone(),
            cache: None,
            state: CacheState::Disabled(why.into()),
            saved_at: 0,
        };
        if !device.features().contains(FEATURE) {
            return disabled(&format!(
                "the {} backend has no PIPELINE_CACHE in wgpu 30",
                info.adapter.backend
            ));
        }
        let Some(dir) = dir else {
            return disabled("SAMATCHER_PIPELINE_CACHE=off or no cache directory");
        };
        let mut h = Sha256::digest(key.as_bytes())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<String>();
        h.truncate(16);
        let file = dir.join(format!("pipelines-{h}.bin"));
        let (data, state) = match read_bounded(&file) {
            Ok(None) => (None, CacheState::Empty),
            Ok(Some(bytes)) => match decode(&key, &bytes) {
                Ok(p) => (Some(p.to_vec()), CacheState::Loaded(p.len() as u64)),
                Err(why) => (None, CacheState::Ignored(why)),
            },
            Err(e) => (None, CacheState::Ignored(format!("unreadable: {e}"))),
        };
        let (cache, err) = super::scoped(device, wgpu::ErrorFilter::Validation, || {
            // SAFETY: `data` is only ever bytes that `PipelineCache::get_data` returned for
            // this key (adapter, driver, engine and wgpu version), verified by length and
            // SHA-256 before use; wgpu checks its own header (adapter and driver) too, and
            // `fallback` makes it start an empty cache when the driver does not accept the
            // data.
            unsafe {
                device.create_pipeline_cache(&wgpu::PipelineCacheDescriptor {
                    label: Some("samatcher pipelines"),
                    data: data.as_deref(),
                    fallback: true,
                })
            }
        });
        if let Some(e) = err {
            return disabled(&format!("create_pipeline_cache failed: {e}"));
        }
        DiskCache {
            file: Some(file),
            key,
            cache: Some(cache),
            state,
            saved_at: 0,
        }
    }

    /// The cache file (when enabled).
    pub fn file(&self) -> Option<&Path> {
        self.file.as_deref()
    }

    /// Writes the cache's current data (atomically: a temporary file renamed over the old).
    pub fn save(&mut self, pipelines: usize) -> std::io::Result<Option<u64>> {
        let (Some(file), Some(cache)) = (&self.file, &self.cache) else {
            return Ok(None);
        };
        let Some(data) = cache.get_data() else {
            return Ok(None);
        };
        if let Some(d) = file.parent() {
            std::fs::create_dir_all(d)?;
        }
        let tmp = file.with_extension(format!("tmp-{}", std::process::id()));
        let bytes = encode(&self.key, &data);
        std::fs::write(&tmp, &bytes)?;
        if let Err(e) = std::fs::rename(&tmp, file) {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
        self.saved_at = pipelines;
        Ok(Some(data.len() as u64))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn envelope_round_trip_and_every_corruption_is_refused() {
        let p: Vec<u8> = (0..1000u32).map(|i| (i * 7) as u8).collect();
        let f = encode("key A", &p);
        assert_eq!(decode("key A", &f).unwrap(), &p[..]);
        assert!(decode("key B", &f).unwrap_err().contains("another adapter"));
        for cut in [0, 5, 12, 20, f.len() - 1] {
            assert!(decode("key A", &f[..cut]).is_err(), "cut {cut}");
        }
        let mut g = f.clone();
        *g.last_mut().unwrap() ^= 1;
        assert!(decode("key A", &g).unwrap_err().contains("checksum"));
        let mut g = f.clone();
        g.push(0);
        assert!(decode("key A", &g).is_err());
        assert!(decode("key A", b"garbage garbage garbage").is_err());
        // A huge claimed key length must not overflow or allocate.
        let mut g = MAGIC.to_vec();
        g.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode("key A", &g).is_err());
    }
}
