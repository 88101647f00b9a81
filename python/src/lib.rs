//! `samatcher._native`: the Python extension module over [`samatcher::pipeline::Session`]. It
//! takes and returns raw little-endian bytes plus shapes; `python/samatcher/__init__.py` turns
//! numpy arrays into them and back (the public API, documented in `samatcher/__init__.pyi`).
//! The GIL is released during every model call; a model's calls are serialised by its
//! [`Session`].

use pyo3::exceptions::{PyFileNotFoundError, PyMemoryError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict};
use samatcher::convert::{convert as convert_files, ConvertOptions, FloatStorage};
use samatcher::decode::MAX_PIXELS;
use samatcher::error::Error;
use samatcher::gpu::Precision;
use samatcher::model::{Config, HostTensor};
use samatcher::pipeline::output::mask_u8;
use samatcher::pipeline::{Covis, CovisOpts, Device, Session, SessionEmbedding};
use std::path::PathBuf;

/// The engine's error as a Python exception: bad input (a bad config or weight file included) →
/// ValueError, a missing file →
/// FileNotFoundError, anything else → RuntimeError; the message is the engine's.
fn py_err(e: Error) -> PyErr {
    let msg = e.to_string();
    match &e {
        Error::Input(_)
        | Error::Shape { .. }
        | Error::Config(_)
        | Error::Weights(_)
        | Error::Checkpoint { .. } => PyValueError::new_err(msg),
        Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
            PyFileNotFoundError::new_err(msg)
        }
        _ => PyRuntimeError::new_err(msg),
    }
}

/// `v` as a bytearray of little-endian floats (allocated by Python: MemoryError if it fails).
fn f32_bytes<'py>(py: Python<'py>, v: &[f32]) -> PyResult<Bound<'py, PyByteArray>> {
    PyByteArray::new_with(py, std::mem::size_of_val(v), |b| {
        for (d, x) in b.chunks_exact_mut(4).zip(v) {
            d.copy_from_slice(&x.to_le_bytes());
        }
        Ok(())
    })
}

/// An empty vector with room for `n` values, allocated fallibly: MemoryError, not an abort of
/// the interpreter, when it does not fit.
fn room<T>(n: usize, what: &str) -> PyResult<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| {
        PyMemoryError::new_err(format!(
            "{what}: cannot allocate {} bytes (out of memory)",
            n.saturating_mul(std::mem::size_of::<T>())
        ))
    })?;
    Ok(v)
}

/// Checks a forward input of `shape` held in `data` before anything is allocated: at most [`MAX_PIXELS`] pixels of 3 channels per view and call (the image
/// decoder's limit), and exactly the buffer's size.
fn forward_values(data: &[u8], shape: &[usize], what: &str) -> PyResult<()> {
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| PyValueError::new_err(format!("{what}: shape {shape:?} overflows")))?;
    if n as u64 / 3 > MAX_PIXELS {
        return Err(PyValueError::new_err(format!(
            "{what}: shape {shape:?} holds {n} values, more than the limit of {MAX_PIXELS} \
             pixels of 3 channels per view and call (the image decoder's limit{})",
            match shape {
                [_, _, h, w] if h * w > 0 => format!(
                    "; at most {} pairs of {h}×{w} per call",
                    MAX_PIXELS / (h * w) as u64
                ),
                _ => String::new(),
            }
        )));
    }
    if !data.len().is_multiple_of(4) {
        return Err(PyValueError::new_err(format!(
            "{what}: {} bytes is not a float32 buffer",
            data.len()
        )));
    }
    if n != data.len() / 4 {
        return Err(PyValueError::new_err(format!(
            "{what}: shape {shape:?} needs {n} values, the buffer holds {}",
            data.len() / 4
        )));
    }
    Ok(())
}

/// Little-endian float32 bytes as a host tensor, allocated fallibly (MemoryError).
fn host(data: &[u8], shape: Vec<usize>, what: &str) -> PyResult<HostTensor> {
    let mut v = room::<f32>(data.len() / 4, what)?;
    v.extend(
        data.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
    );
    Ok(HostTensor::new(shape, v))
}

fn rgb(data: &[u8], w: u32, h: u32, v: usize) -> PyResult<image::RgbImage> {
    if w == 0 || h == 0 {
        return Err(PyValueError::new_err(format!(
            "image {v} is {w}×{h}: both sides must be positive"
        )));
    }
    let px = w as u64 * h as u64;
    if px > MAX_PIXELS {
        return Err(PyValueError::new_err(format!(
            "image {v} is {w}×{h} = {px} pixels, more than the limit of {MAX_PIXELS} pixels (the \
             image decoder's)"
        )));
    }
    if data.len() as u64 != px * 3 {
        return Err(PyValueError::new_err(format!(
            "image {v}: {} bytes for {w}×{h}×3",
            data.len()
        )));
    }
    let mut buf = room::<u8>(data.len(), &format!("image {v}"))?;
    buf.extend_from_slice(data);
    image::RgbImage::from_raw(w, h, buf).ok_or_else(|| {
        PyValueError::new_err(format!("image {v}: {} bytes for {w}×{h}×3", data.len()))
    })
}

fn opts(bgr: bool, stride: usize) -> CovisOpts {
    CovisOpts {
        stride,
        bgr,
        ..Default::default()
    }
}

/// One result as a dict of plain values (the Python side makes arrays and the result object).
fn covis_dict<'py>(py: Python<'py>, c: &Covis) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (v, r) in c.post.views.iter().enumerate() {
        let m = mask_u8(&r.soft).map_err(py_err)?;
        let (w, h) = m.dimensions();
        d.set_item(format!("mask{v}"), PyByteArray::new(py, m.as_raw()))?;
        d.set_item(format!("size{v}"), (w, h))?;
        d.set_item(format!("box{v}"), r.model_box.to_array().to_vec())?;
        d.set_item(format!("refined_box{v}"), r.refined_box.to_array().to_vec())?;
        d.set_item(format!("box_input{v}"), r.box_input.to_vec())?;
        let s = PyDict::new(py);
        s.set_item("iou_pred", r.scores.iou_pred.to_vec())?;
        s.set_item("mask_token", r.scores.mask_token)?;
        s.set_item("iou_selected", r.scores.iou_selected)?;
        s.set_item("stability", r.scores.stability)?;
        s.set_item("object_score", r.scores.object_score)?;
        d.set_item(format!("scores{v}"), s)?;
    }
    d.set_item("degenerate", c.post.degenerate)?;
    d.set_item("degenerate_reason", c.post.degenerate_reason.clone())?;
    let t = &c.timings;
    let td = PyDict::new(py);
    for (k, x) in [
        ("decode_ms", t.decode_ms),
        ("preprocess_ms", t.preprocess_ms),
        ("upload_ms", t.upload_ms),
        ("forward_ms", t.forward_ms),
        ("embed_ms", t.embed_ms),
        ("pair_ms", t.pair_ms),
        ("postprocess_ms", t.postprocess_ms),
        ("total_ms", t.total_ms),
    ] {
        td.set_item(k, x)?;
    }
    d.set_item("timings", td)?;
    Ok(d)
}

/// An image's embedding (see `samatcher.Embedding`): opaque, holds the backend's tensors.
#[pyclass(frozen, module = "samatcher._native")]
struct Embedding {
    e: SessionEmbedding,
}

#[pymethods]
impl Embedding {
    /// What it was made with, as JSON (model and config SHA-256, preprocessing, precision,
    /// engine version, the image's content SHA-256).
    #[getter]
    fn key_json(&self) -> String {
        serde_json::to_string(self.e.key()).unwrap_or_default()
    }

    /// Bytes its tensors hold.
    #[getter]
    fn nbytes(&self) -> u64 {
        self.e.bytes()
    }
}

/// A model loaded on one device (see `samatcher.Model`).
#[pyclass(frozen, module = "samatcher._native")]
struct Model {
    session: Session,
}

#[pymethods]
impl Model {
    #[new]
    #[pyo3(signature = (path, config_json=None, config_path=None, device="auto", precision=None))]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        config_json: Option<String>,
        config_path: Option<PathBuf>,
        device: &str,
        precision: Option<&str>,
    ) -> PyResult<Self> {
        let dev = Device::parse(device).map_err(py_err)?;
        let precision = precision
            .map(|s| Precision::parse_for(s, "precision"))
            .transpose()
            .map_err(py_err)?;
        py.detach(|| {
            let cfg = match (config_json, config_path) {
                (Some(j), _) => Some(Config::from_json(&j)?),
                (None, Some(p)) => Some(Config::from_json_file(p)?),
                (None, None) => None,
            };
            Session::open_with(&path, cfg, &dev, precision)
        })
        .map(|session| Model { session })
        .map_err(py_err)
    }

    #[getter]
    fn backend(&self) -> &'static str {
        self.session.backend()
    }

    #[getter]
    fn precision(&self) -> &'static str {
        self.session.precision().name()
    }

    #[getter]
    fn adapter(&self) -> String {
        self.session.adapter()
    }

    #[getter]
    fn image_size(&self) -> usize {
        self.session.image_size()
    }

    #[getter]
    fn info_json(&self) -> String {
        serde_json::to_string(self.session.info()).unwrap_or_default()
    }

    /// Raw forward: (masks bytes, masks shape, boxes0 bytes, boxes1 bytes, boxes shape,
    /// milliseconds spent in the engine's forward: what the Python layer's overhead is
    /// measured against).
    #[allow(clippy::type_complexity)]
    fn forward<'py>(
        &self,
        py: Python<'py>,
        img0: &[u8],
        img1: &[u8],
        shape0: Vec<usize>,
        shape1: Vec<usize>,
    ) -> PyResult<(
        Bound<'py, PyByteArray>,
        Vec<usize>,
        Bound<'py, PyByteArray>,
        Bound<'py, PyByteArray>,
        Vec<usize>,
        f64,
    )> {
        let (masks, ms_shape, b0, b1, b_shape, ms) = py.detach(|| -> PyResult<_> {
            // The limit and sizes first: nothing is allocated for an input beyond them.
            forward_values(img0, &shape0, "img0")?;
            forward_values(img1, &shape1, "img1")?;
            let a = host(img0, shape0, "img0")?;
            let b = host(img1, shape1, "img1")?;
            let t = std::time::Instant::now();
            let o = self.session.forward(&a, &b).map_err(py_err)?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let bs = o.boxes0.shape;
            Ok((
                o.masks.data,
                o.masks.shape,
                o.boxes0.data,
                o.boxes1.data,
                bs,
                ms,
            ))
        })?;
        Ok((
            f32_bytes(py, &masks)?,
            ms_shape,
            f32_bytes(py, &b0)?,
            f32_bytes(py, &b1)?,
            b_shape,
            ms,
        ))
    }

    /// The image pipeline on two RGB8 buffers (h*w*3 bytes each).
    #[allow(clippy::too_many_arguments)]
    fn covis_rgb8<'py>(
        &self,
        py: Python<'py>,
        rgb0: &[u8],
        w0: u32,
        h0: u32,
        rgb1: &[u8],
        w1: u32,
        h1: u32,
        bgr: bool,
        stride: usize,
    ) -> PyResult<Bound<'py, PyDict>> {
        let c = py.detach(|| -> PyResult<_> {
            let a = rgb(rgb0, w0, h0, 0)?;
            let b = rgb(rgb1, w1, h1, 1)?;
            self.session
                .covis(&a, &b, &opts(bgr, stride))
                .map_err(py_err)
        })?;
        covis_dict(py, &c)
    }

    /// The embedding of an RGB8 buffer (h*w*3 bytes).
    fn embed_rgb8(
        &self,
        py: Python<'_>,
        rgb0: &[u8],
        w: u32,
        h: u32,
        bgr: bool,
        stride: usize,
    ) -> PyResult<Embedding> {
        py.detach(|| -> PyResult<_> {
            let a = rgb(rgb0, w, h, 0)?;
            self.session
                .embed(&a, None, &opts(bgr, stride))
                .map_err(py_err)
        })
        .map(|e| Embedding { e })
    }

    /// The embedding of an image file (decoded by the engine, keyed by its content hash).
    fn embed_path(
        &self,
        py: Python<'_>,
        path: PathBuf,
        bgr: bool,
        stride: usize,
    ) -> PyResult<Embedding> {
        py.detach(|| self.session.embed_path(&path, &opts(bgr, stride)))
            .map(|e| Embedding { e })
            .map_err(py_err)
    }

    /// The pair step on two embeddings of this model: the result `covis_*` gives.
    fn covis_embedded<'py>(
        &self,
        py: Python<'py>,
        e0: &Embedding,
        e1: &Embedding,
        bgr: bool,
        stride: usize,
    ) -> PyResult<Bound<'py, PyDict>> {
        let c = py
            .detach(|| {
                self.session
                    .covis_embedded(&e0.e, &e1.e, &opts(bgr, stride))
            })
            .map_err(py_err)?;
        covis_dict(py, &c)
    }

    /// Writes an embedding file (atomically).
    fn save_embedding(&self, py: Python<'_>, e: &Embedding, path: PathBuf) -> PyResult<()> {
        py.detach(|| self.session.save_embedding(&e.e, &path))
            .map_err(py_err)
    }

    /// Reads an embedding file made by this model.
    fn load_embedding(&self, py: Python<'_>, path: PathBuf) -> PyResult<Embedding> {
        py.detach(|| self.session.load_embedding(&path))
            .map(|e| Embedding { e })
            .map_err(py_err)
    }

    /// The image pipeline on two image files (decoded by the engine, as `samatcher covis`).
    fn covis_paths<'py>(
        &self,
        py: Python<'py>,
        path0: PathBuf,
        path1: PathBuf,
        bgr: bool,
        stride: usize,
    ) -> PyResult<Bound<'py, PyDict>> {
        let (c, _) = py
            .detach(|| self.session.covis_paths(&path0, &path1, &opts(bgr, stride)))
            .map_err(py_err)?;
        covis_dict(py, &c)
    }
}

/// The GPU adapters that enumerate, as JSON (see `samatcher.adapters`).
#[pyfunction]
fn adapters_json(py: Python<'_>) -> PyResult<String> {
    let list = py
        .detach(|| samatcher::gpu::device::enumerate(&samatcher::gpu::AdapterChoice::from_env()?))
        .map_err(py_err)?;
    serde_json::to_string(&list).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

/// Converts the official checkpoints (see `samatcher.convert`); returns (report, warnings).
#[pyfunction]
#[pyo3(signature = (sam2, samatcher_ckpt, out, dtype="f32", config=None, keep_all=false))]
fn convert(
    py: Python<'_>,
    sam2: PathBuf,
    samatcher_ckpt: PathBuf,
    out: PathBuf,
    dtype: &str,
    config: Option<PathBuf>,
    keep_all: bool,
) -> PyResult<(String, Vec<String>)> {
    let dtype = match dtype.to_ascii_lowercase().as_str() {
        "f32" | "float32" => FloatStorage::F32,
        "f16" | "float16" => FloatStorage::F16,
        other => {
            return Err(PyValueError::new_err(format!(
                "dtype `{other}`: expected \"f32\" or \"f16\""
            )))
        }
    };
    let o = ConvertOptions {
        sam2,
        samatcher: samatcher_ckpt,
        output: out,
        config,
        dtype,
        keep_all,
        progress: false,
    };
    let r = py.detach(|| convert_files(&o)).map_err(py_err)?;
    Ok((r.to_string(), r.warnings.clone()))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Model>()?;
    m.add_class::<Embedding>()?;
    m.add_function(wrap_pyfunction!(adapters_json, m)?)?;
    m.add_function(wrap_pyfunction!(convert, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
