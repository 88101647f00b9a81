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

use super::engine::{forward_host, Covis, CovisOpts, Engine, ModelInfo, RawOutput};
use crate::cpu::Cpu;
use crate::decode::Decoded;
use crate::error::{Error, Result};
use crate::gpu::{AdapterChoice, Gpu, Precision};
use crate::model::{Config, HostTensor};
use image::RgbImage;
use std::path::Path;
use std::sync::Mutex;

/// Where a [`Session`] runs: `auto` (the best GPU adapter, else the CPU backend), `gpu` (the best
/// adapter, or an error), `gpu:SEL` (adapter index or name substring, as the CLI's `--adapter`)
/// or `cpu`. `SAMATCHER_BACKEND` / `SAMATCHER_ADAPTER` apply as for the CLI.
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
            _ => Err(Error::Config(format!(
                "device `{s}`: expected \"auto\", \"gpu\", \"gpu:INDEX\", \"gpu:NAME\" or \"cpu\""
            ))),
        }
    }
}

enum Inner {
    Gpu(Engine<Gpu>, super::engine::Model<Gpu>),
    Cpu(Engine<Cpu>, super::engine::Model<Cpu>),
}

/// An engine and a model loaded on it; see the module docs.
pub struct Session {
    inner: Inner,
    lock: Mutex<()>,
}

impl Session {
    /// Opens the device and loads a model file (config: `config`, else the file's metadata,
    /// else the official one).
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
        let gpu = |sel: Option<String>| {
            let mut c = AdapterChoice::with_flags(None, sel);
            c.precision = precision;
            Engine::gpu(&c)
        };
        let inner = match device {
            Device::Cpu => {
                let e = Engine::cpu_with(precision)?;
                let m = e.load_model(model, config)?;
                Inner::Cpu(e, m)
            }
            Device::Gpu(sel) => {
                let e = gpu(sel.clone())?;
                let m = e.load_model(model, config)?;
                Inner::Gpu(e, m)
            }
            Device::Auto => match gpu(None) {
                Ok(e) => {
                    let m = e.load_model(model, config)?;
                    Inner::Gpu(e, m)
                }
                Err(Error::NoAdapter(msg)) => {
                    log::info!("device auto: no GPU adapter ({msg}); using the CPU backend");
                    let e = Engine::cpu_with(precision)?;
                    let m = e.load_model(model, config)?;
                    Inner::Cpu(e, m)
                }
                Err(e) => return Err(e),
            },
        };
        Ok(Session {
            inner,
            lock: Mutex::new(()),
        })
    }

    /// `"gpu"` or `"cpu"`.
    pub fn backend(&self) -> &'static str {
        match &self.inner {
            Inner::Gpu(..) => "gpu",
            Inner::Cpu(..) => "cpu",
        }
    }

    /// The precision the model runs in (the CPU backend: always f32).
    pub fn precision(&self) -> Precision {
        match &self.inner {
            Inner::Gpu(e, _) => e.be.precision(),
            Inner::Cpu(..) => Precision::F32,
        }
    }

    /// The adapter's (or the CPU backend's) name.
    pub fn adapter(&self) -> String {
        match &self.inner {
            Inner::Gpu(e, _) => e.adapter(),
            Inner::Cpu(e, _) => e.adapter(),
        }
    }

    /// The model's file label, SHA-256, image size and width.
    pub fn info(&self) -> &ModelInfo {
        match &self.inner {
            Inner::Gpu(_, m) => &m.info,
            Inner::Cpu(_, m) => &m.info,
        }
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
        match &self.inner {
            Inner::Gpu(e, m) => forward_host(&e.be, &m.net, img0, img1, None),
            Inner::Cpu(e, m) => forward_host(&e.be, &m.net, img0, img1, None),
        }
    }

    /// The image pipeline on two decoded RGB8 images ([`Engine::run`]).
    pub fn covis(&self, img0: &RgbImage, img1: &RgbImage, opts: &CovisOpts) -> Result<Covis> {
        let _g = self.serial();
        match &self.inner {
            Inner::Gpu(e, m) => e.run(m, img0, img1, opts),
            Inner::Cpu(e, m) => e.run(m, img0, img1, opts),
        }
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
        match &self.inner {
            Inner::Gpu(e, m) => e.run_paths(m, path0, path1, opts),
            Inner::Cpu(e, m) => e.run_paths(m, path0, path1, opts),
        }
    }
}

#[allow(dead_code)]
fn _assert_send_sync() {
    fn f<T: Send + Sync>() {}
    f::<Session>();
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
            let e = Device::parse(bad).unwrap_err().to_string();
            assert!(e.contains("expected \"auto\""), "{bad}: {e}");
        }
    }
}
