//! A loaded model behind one device choice, for the language bindings (the C ABI in `capi/`,
//! the Python package in `python/`): [`Device`] parses the device string the bindings take,
//! [`Session`] holds an [`Engine`] + [`Model`] on the GPU or the CPU backend and serves the two
//! calls the bindings expose, the raw forward ([`forward_host`], the path of
//! `samatcher forward`) and the image pipeline ([`Engine::run`], the path of `samatcher covis`).
//! No logic of its own: it only picks the backend and serialises calls.
//!
//! ## Thread-safety
//! `Session` is `Send + Sync`. Calls are serialised by an internal lock (one forward at a time,
//! so peak memory stays that of one call); open one `Session` per thread or device for parallel
//! work.

use super::embed::{EmbedKey, Embedding};
use super::engine::{forward_host, Covis, CovisOpts, Engine, Loaded, ModelInfo, RawOutput};
use crate::cpu::Cpu;
use crate::decode::Decoded;
use crate::error::{Error, Result};
use crate::gpu::{AdapterChoice, Gpu, Precision};
use crate::model::{Config, HostTensor};
use image::RgbImage;
use std::path::Path;
use std::sync::Mutex;

/// Where a [`Session`] runs: `auto` (a real GPU adapter, else the CPU backend: a CPU adapter
/// such as lavapipe/llvmpipe only when `SAMATCHER_BACKEND` / `SAMATCHER_ADAPTER` name it; the
/// rule of [`crate::gpu::device::auto_pick`], the command line's default too), `gpu` (the best
/// adapter of any kind, CPU adapters included, or an error), `gpu:SEL` (adapter index or name
/// substring, as the CLI's `--adapter`) or `cpu`. `SAMATCHER_BACKEND` / `SAMATCHER_ADAPTER`
/// apply as for the CLI.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Device {
    Auto,
    Cpu,
    Gpu(Option<String>),
}

impl Device {
    pub fn parse(s: &str) -> Result<Device> {
        let t = s.trim();
        match t.to_ascii_lowercase().as_str() {
            "auto" => return Ok(Device::Auto),
            "cpu" => return Ok(Device::Cpu),
            "gpu" => return Ok(Device::Gpu(None)),
            _ => {}
        }
        match t.split_once(':') {
            Some((g, sel)) if g.eq_ignore_ascii_case("gpu") && !sel.trim().is_empty() => {
                Ok(Device::Gpu(Some(sel.trim().to_string())))
            }
            _ => Err(Error::Input(format!(
                "the device argument `{s}`: expected \"auto\", \"gpu\", \"gpu:INDEX\", \"gpu:NAME\" or \"cpu\""
            ))),
        }
    }
}

/// An engine and a model loaded on it; see the module docs.
pub struct Session {
    inner: Loaded,
    lock: Mutex<()>,
}

impl Session {
    /// Opens the device and loads a model file (config: `config`, else the file's metadata,
    /// else the shipped config its weights' shapes match: [`crate::model::SamMatcher::load`]).
    pub fn open(model: &Path, config: Option<Config>, device: &Device) -> Result<Session> {
        Self::open_with(model, config, device, None)
    }

    /// [`Session::open`] in `precision` (`None`: `SAMATCHER_PRECISION`, else f32); f16 runs on
    /// a GPU with `SHADER_F16` only (the CPU backend and other adapters refuse it).
    pub fn open_with(
        model: &Path,
        config: Option<Config>,
        device: &Device,
        precision: Option<Precision>,
    ) -> Result<Session> {
        // The model file is checked first: a missing file is reported as such, not as an
        // adapter problem.
        crate::fsutil::open_regular(model)?;
        let mut choice = match device {
            Device::Gpu(sel) => AdapterChoice::with_flags(None, sel.as_deref())?,
            Device::Auto => AdapterChoice::from_env()?,
            Device::Cpu => AdapterChoice::default(),
        };
        choice.precision = precision;
        let cpu = match device {
            Device::Cpu => true,
            Device::Gpu(_) => false,
            Device::Auto => {
                // The rule the command line's default follows too (`gpu::device::auto_pick`):
                // a real GPU, else the CPU backend; a CPU adapter only when named.
                // bf16 only runs on the CPU backend: auto picks it.
                let pick = crate::gpu::device::auto_pick(&choice)?;
                log::info!("device auto: {} ({})", pick.backend, pick.reason);
                !pick.gpu()
            }
        };
        let inner = Loaded::open(model, config, cpu, &choice)?;
        Ok(Session {
            inner,
            lock: Mutex::new(()),
        })
    }

    /// `"gpu"` or `"cpu"`.
    pub fn backend(&self) -> &'static str {
        match &self.inner {
            Loaded::Gpu(..) => "gpu",
            Loaded::Cpu(..) => "cpu",
        }
    }

    /// The precision the model runs in.
    pub fn precision(&self) -> Precision {
        crate::with_loaded!(&self.inner, |e, _| e.be.precision())
    }

    /// The adapter's (or the CPU backend's) name.
    pub fn adapter(&self) -> String {
        crate::with_loaded!(&self.inner, |e, _| e.adapter())
    }

    /// The model's file label, SHA-256, image size and width.
    pub fn info(&self) -> &ModelInfo {
        crate::with_loaded!(&self.inner, |_, m| &m.info)
    }

    /// The model input size S.
    pub fn image_size(&self) -> usize {
        self.info().image_size
    }

    fn serial(&self) -> std::sync::MutexGuard<'_, ()> {
        self.lock.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The raw model on `(B,3,S,S)` preprocessed images ([`forward_host`]).
    pub fn forward(&self, img0: &HostTensor, img1: &HostTensor) -> Result<RawOutput> {
        let _g = self.serial();
        crate::with_loaded!(&self.inner, |e, m| forward_host(
            &e.be, &m.net, img0, img1, None
        ))
    }

    /// The image pipeline on two decoded RGB8 images ([`Engine::run`]).
    pub fn covis(&self, img0: &RgbImage, img1: &RgbImage, opts: &CovisOpts) -> Result<Covis> {
        let _g = self.serial();
        crate::with_loaded!(&self.inner, |e, m| e.run(m, img0, img1, opts))
    }

    /// The image pipeline on two image files ([`Engine::run_paths`], the path of
    /// `samatcher covis IMG0 IMG1`); also returns the decoded images.
    pub fn covis_paths(
        &self,
        path0: &Path,
        path1: &Path,
        opts: &CovisOpts,
    ) -> Result<(Covis, [Decoded; 2])> {
        let _g = self.serial();
        crate::with_loaded!(&self.inner, |e, m| e.run_paths(m, path0, path1, opts))
    }
}

/// An image's embedding made by a [`Session`] ([`Session::embed`]): its backend's tensors
/// (device memory on the GPU, held while alive) and what it was made with. It pairs only with
/// embeddings of the same model, backend and options ([`Session::covis_embedded`]).
pub struct SessionEmbedding {
    inner: EmbeddingOn,
}

enum EmbeddingOn {
    Gpu(Embedding<Gpu>),
    Cpu(Embedding<Cpu>),
}

impl SessionEmbedding {
    /// What it was made with (model, config, preprocessing, precision, version, image hash).
    pub fn key(&self) -> &EmbedKey {
        match &self.inner {
            EmbeddingOn::Gpu(e) => &e.key,
            EmbeddingOn::Cpu(e) => &e.key,
        }
    }

    /// Bytes its tensors hold.
    pub fn bytes(&self) -> u64 {
        match &self.inner {
            EmbeddingOn::Gpu(e) => e.bytes(),
            EmbeddingOn::Cpu(e) => e.bytes(),
        }
    }
}

fn other_backend() -> Error {
    Error::Input(
        "this embedding was made on another backend (GPU vs CPU) than this model's: embed the \
         image with this model"
            .into(),
    )
}

impl Session {
    /// The embedding of a decoded RGB8 image ([`Engine::embed`]); `image_sha256` names its
    /// content (`None`: the hash of its pixels).
    pub fn embed(
        &self,
        img: &RgbImage,
        image_sha256: Option<String>,
        opts: &CovisOpts,
    ) -> Result<SessionEmbedding> {
        let _g = self.serial();
        let inner = match &self.inner {
            Loaded::Gpu(e, m) => EmbeddingOn::Gpu(e.embed(m, img, image_sha256, opts)?),
            Loaded::Cpu(e, m) => EmbeddingOn::Cpu(e.embed(m, img, image_sha256, opts)?),
        };
        Ok(SessionEmbedding { inner })
    }

    /// The embedding of an image file (decoded by the engine's loader; keyed by the file's
    /// content hash, as the embedding cache keys it).
    pub fn embed_path(&self, path: &Path, opts: &CovisOpts) -> Result<SessionEmbedding> {
        let bytes = crate::fsutil::read_bounded(path, crate::decode::MAX_FILE_BYTES, "image")?;
        let sha = super::output::sha256_hex(&bytes);
        let d = crate::decode::decode_bytes(&bytes, &path.display().to_string())?;
        drop(bytes);
        self.embed(&d.rgb, Some(sha), opts)
    }

    /// The pair step on two embeddings of this model ([`Engine::pair`]): the result
    /// [`Session::covis`] gives for the two images.
    pub fn covis_embedded(
        &self,
        e0: &SessionEmbedding,
        e1: &SessionEmbedding,
        opts: &CovisOpts,
    ) -> Result<Covis> {
        let _g = self.serial();
        match (&self.inner, &e0.inner, &e1.inner) {
            (Loaded::Gpu(e, m), EmbeddingOn::Gpu(a), EmbeddingOn::Gpu(b)) => e.pair(m, a, b, opts),
            (Loaded::Cpu(e, m), EmbeddingOn::Cpu(a), EmbeddingOn::Cpu(b)) => e.pair(m, a, b, opts),
            _ => Err(other_backend()),
        }
    }

    /// Writes an embedding as a safetensors file (atomically), the format of the embedding
    /// cache's entries.
    pub fn save_embedding(&self, emb: &SessionEmbedding, path: &Path) -> Result<()> {
        let _g = self.serial();
        match (&self.inner, &emb.inner) {
            (Loaded::Gpu(e, _), EmbeddingOn::Gpu(x)) => e.save_embedding(x, path),
            (Loaded::Cpu(e, _), EmbeddingOn::Cpu(x)) => e.save_embedding(x, path),
            _ => Err(other_backend()),
        }
    }

    /// Reads an embedding file; it must have been made by this model (model and config
    /// SHA-256, precision, engine version: an error says what differs). Its preprocessing is
    /// checked when it is paired.
    pub fn load_embedding(&self, path: &Path) -> Result<SessionEmbedding> {
        let _g = self.serial();
        fn check<B: crate::backend::Backend>(
            e: &Engine<B>,
            m: &super::engine::Model<B>,
            x: &Embedding<B>,
            path: &Path,
        ) -> Result<()> {
            let o = CovisOpts {
                stride: x.key.run.stride,
                bgr: x.key.run.bgr,
                ..Default::default()
            };
            if x.key.run != e.run_key(m, &o) {
                return Err(Error::Input(format!(
                    "{}: an embedding of another model, config, precision or engine version \
                     ({} {}, samatcher {}): embed the image with this model",
                    path.display(),
                    x.key.run.model_label,
                    x.key.run.precision,
                    x.key.run.version
                )));
            }
            Ok(())
        }
        let inner = match &self.inner {
            Loaded::Gpu(e, m) => {
                let x = e.load_embedding(m, path, None)?;
                check(e, m, &x, path)?;
                EmbeddingOn::Gpu(x)
            }
            Loaded::Cpu(e, m) => {
                let x = e.load_embedding(m, path, None)?;
                check(e, m, &x, path)?;
                EmbeddingOn::Cpu(x)
            }
        };
        Ok(SessionEmbedding { inner })
    }
}

#[allow(dead_code)]
fn _assert_send_sync() {
    fn f<T: Send + Sync>() {}
    f::<Session>();
    f::<SessionEmbedding>();
}

#[cfg(test)]
mod tests {
    use super::Device;

    #[test]
    fn the_cpu_backend_refuses_f16_precision() {
        use crate::gpu::Precision;
        use crate::pipeline::Engine;
        assert!(Engine::cpu_with(Some(Precision::F32)).is_ok());
        let e = Engine::cpu_with(Some(Precision::F16))
            .err()
            .expect("f16 on the CPU backend")
            .to_string();
        assert!(e.contains("the CPU reference runs f32"), "{e}");
    }

    #[test]
    fn device_strings() {
        assert_eq!(Device::parse("auto").unwrap(), Device::Auto);
        assert_eq!(Device::parse("CPU").unwrap(), Device::Cpu);
        assert_eq!(Device::parse("gpu").unwrap(), Device::Gpu(None));
        assert_eq!(
            Device::parse("gpu:0").unwrap(),
            Device::Gpu(Some("0".into()))
        );
        assert_eq!(
            Device::parse("gpu:llvmpipe").unwrap(),
            Device::Gpu(Some("llvmpipe".into()))
        );
        for bad in ["", "gpu:", "cuda", "tpu:0", "gpu0"] {
            let e = Device::parse(bad).unwrap_err();
            assert!(matches!(e, crate::Error::Input(_)), "{bad}: {e:?}");
            let e = e.to_string();
            assert!(e.contains("expected \"auto\""), "{bad}: {e}");
            assert!(
                e.contains("device argument") && !e.contains("config"),
                "{bad}: {e}"
            );
        }
    }
}
