//! The C ABI of samatcher: opaque model handles over [`samatcher::pipeline::Session`], error
//! codes plus a thread-local message, every entry point behind `catch_unwind`. The header
//! `include/samatcher.h` is generated from this file by cbindgen (`capi/cbindgen.toml`; the
//! test `capi/tests/header.rs` keeps it up to date); the rules of threads and ownership are
//! stated there.
#![allow(non_camel_case_types)]
// The raw-pointer entry points are `unsafe extern "C"`; their safety contract is the header.
#![allow(clippy::missing_safety_doc)]

use samatcher::decode::{decode_file, MAX_PIXELS};
use samatcher::error::Error;
use samatcher::gpu::Precision;
use samatcher::model::{Config, HostTensor};
use samatcher::pipeline::output::mask_u8;
use samatcher::pipeline::{CovisOpts, Device, Session, SessionEmbedding};
use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

/// Status codes: every function returning int returns one of these.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum samatcher_status {
    /// Success.
    SAMATCHER_OK = 0,
    /// A NULL pointer, a string that is not UTF-8, or an unknown device or precision string.
    SAMATCHER_ERR_ARGUMENT = 1,
    /// Bad input data: sizes, shapes, NaN/inf values, an unsupported stride.
    SAMATCHER_ERR_INPUT = 2,
    /// A file does not exist.
    SAMATCHER_ERR_NOT_FOUND = 3,
    /// Any other I/O error.
    SAMATCHER_ERR_IO = 4,
    /// The model file or its config is invalid (weights, checkpoint, config), or the model
    /// option cannot run on the chosen backend (precision "f16" on the CPU backend, "bf16" on a GPU).
    SAMATCHER_ERR_MODEL = 5,
    /// An image file could not be decoded.
    SAMATCHER_ERR_IMAGE = 6,
    /// No GPU adapter (or none matching the device string).
    SAMATCHER_ERR_NO_ADAPTER = 7,
    /// A GPU device error (device lost, out of memory, shader compilation).
    SAMATCHER_ERR_DEVICE = 8,
    /// An internal error (a caught Rust panic): please report it.
    SAMATCHER_ERR_PANIC = 9,
    /// Any other error.
    SAMATCHER_ERR_OTHER = 10,
    /// A copy of a caller's buffer (within the size limits) could not be allocated: the host
    /// is out of memory. Nothing was changed; a smaller input may succeed.
    SAMATCHER_ERR_NO_MEMORY = 11,
}

use samatcher_status::*;

/// The status code of an engine error (also used by the Python package's exception mapping).
pub fn status_of(e: &Error) -> samatcher_status {
    match e {
        Error::NoAdapter(_) => SAMATCHER_ERR_NO_ADAPTER,
        Error::Device(_) | Error::DeviceLost(_) | Error::OutOfMemory(_) | Error::Shader { .. } => {
            SAMATCHER_ERR_DEVICE
        }
        Error::Shape { .. } | Error::Input(_) => SAMATCHER_ERR_INPUT,
        Error::Config(_) | Error::Weights(_) | Error::Checkpoint { .. } => SAMATCHER_ERR_MODEL,
        Error::Image { .. } => SAMATCHER_ERR_IMAGE,
        Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
            SAMATCHER_ERR_NOT_FOUND
        }
        Error::Io { .. } => SAMATCHER_ERR_IO,
        Error::Other(_) => SAMATCHER_ERR_OTHER,
    }
}

/// An open model: an engine on one device with a model loaded on it (opaque).
pub struct samatcher_model {
    session: Session,
    adapter: CString,
}

/// Options of samatcher_covis_rgb8; fill with samatcher_covis_options_init first.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct samatcher_covis_options {
    /// Stride alignment of the model input content: 1 (default), 8 (dloc LoFTR) or 16 (DISK).
    pub stride: u32,
    /// Non-zero: feed the model BGR (the official DISK / LoFTR pipelines do). Default 0.
    pub bgr: i32,
}

/// Per-stage wall-clock milliseconds of one samatcher_covis_rgb8 call.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct samatcher_timings {
    pub preprocess_ms: f64,
    pub upload_ms: f64,
    /// The forward pass until its small outputs are read back.
    pub forward_ms: f64,
    /// Mask upsampling to the original size, box mapping, refinement.
    pub postprocess_ms: f64,
    pub total_ms: f64,
}

/// One view of a co-visibility result. Boxes are (x1, y1, x2, y2) in pixels.
#[repr(C)]
#[derive(Debug)]
pub struct samatcher_view {
    /// Original image size (the mask's size).
    pub width: u32,
    pub height: u32,
    /// width*height bytes, row-major: the soft co-visibility mask P at original resolution as
    /// round(P*255), byte for byte the `maskN.png` of `samatcher covis`. Owned by the result.
    pub mask: *mut u8,
    /// The model box mapped to original pixels (result.json `bboxN`).
    pub model_box: [f32; 4],
    /// The refined box: model box ∩ tight box of {P > 0.3} (result.json `refined_bboxN`).
    pub refined_box: [f32; 4],
    /// The model box in model-input pixels, as the network returns it.
    pub box_input: [f32; 4],
    /// Predicted IoU (sigmoid) of the four SAM mask tokens.
    pub iou_pred: [f32; 4],
    /// iou_pred[mask_token].
    pub iou_selected: f32,
    /// SAM token the mask selection used (0..3).
    pub mask_token: u32,
    /// Stability score of SAM token 0.
    pub stability: f32,
    /// Object-score logit; meaningful only when has_object_score is non-zero.
    pub object_score: f32,
    pub has_object_score: i32,
}

/// The result of samatcher_covis_rgb8; release with samatcher_covis_result_free.
#[repr(C)]
#[derive(Debug)]
pub struct samatcher_covis_result {
    pub views: [samatcher_view; 2],
    /// Non-zero when the degenerate-region test fired (a guided matcher falls back to the full
    /// images).
    pub degenerate: i32,
    pub timings: samatcher_timings,
}

/// A decoded RGB8 image (samatcher_load_rgb8); release with samatcher_image_free.
#[repr(C)]
#[derive(Debug)]
pub struct samatcher_image {
    /// width*height*3 bytes, row-major RGB.
    pub data: *mut u8,
    pub width: u32,
    pub height: u32,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
    static ADAPTERS: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(msg: &str) {
    let c = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

/// An error of this layer (argument checks) or of the engine.
struct Fail(samatcher_status, String);

impl From<Error> for Fail {
    fn from(e: Error) -> Self {
        Fail(status_of(&e), e.to_string())
    }
}

fn arg(msg: impl Into<String>) -> Fail {
    Fail(SAMATCHER_ERR_ARGUMENT, msg.into())
}

fn input(msg: impl Into<String>) -> Fail {
    Fail(SAMATCHER_ERR_INPUT, msg.into())
}

fn no_memory(msg: impl Into<String>) -> Fail {
    Fail(SAMATCHER_ERR_NO_MEMORY, msg.into())
}

/// Runs `f`, catching panics; sets (or clears) the thread's last error; returns the status.
fn guard(f: impl FnOnce() -> Result<(), Fail>) -> c_int {
    let r = catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|p| {
        let m = p
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "unknown panic".into());
        Err(Fail(
            SAMATCHER_ERR_PANIC,
            format!("internal error (caught panic): {m}"),
        ))
    });
    match r {
        Ok(()) => {
            set_error("");
            SAMATCHER_OK as c_int
        }
        Err(Fail(code, msg)) => {
            set_error(&msg);
            code as c_int
        }
    }
}

/// Runs a cleanup `f`, catching panics (a void function cannot report one), and leaves the
/// thread's last error as it was: a caller may free its objects before reading the message.
fn cleanup(f: impl FnOnce()) {
    let _ = catch_unwind(AssertUnwindSafe(f));
}

unsafe fn str_arg<'a>(p: *const c_char, what: &str) -> Result<&'a str, Fail> {
    if p.is_null() {
        return Err(arg(format!("{what} is NULL")));
    }
    CStr::from_ptr(p)
        .to_str()
        .map_err(|_| arg(format!("{what} is not valid UTF-8")))
}

unsafe fn model_ref<'a>(m: *const samatcher_model) -> Result<&'a samatcher_model, Fail> {
    m.as_ref().ok_or_else(|| arg("model is NULL"))
}

/// Elements of `dims` multiplied, or an input error on overflow.
fn count(dims: &[usize], what: &str) -> Result<usize, Fail> {
    dims.iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| input(format!("{what}: {dims:?} elements overflow")))
}

/// A copy of the caller's `n` values at `p`, allocated fallibly: SAMATCHER_ERR_NO_MEMORY, not
/// an abort of the host process, when it does not fit.
unsafe fn copy_in<T: Copy>(p: *const T, n: usize, what: &str) -> Result<Vec<T>, Fail> {
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| {
        no_memory(format!(
            "{what}: cannot allocate {} bytes to copy the input (out of memory)",
            n.saturating_mul(std::mem::size_of::<T>())
        ))
    })?;
    v.extend_from_slice(std::slice::from_raw_parts(p, n));
    Ok(v)
}

/// The values of one input of a samatcher_forward of `batch` pairs at `size`: at most
/// [`MAX_PIXELS`] pixels per view (batch × size², the image decoder's limit), checked before
/// anything is read or allocated.
fn forward_values(batch: usize, size: usize) -> Result<usize, Fail> {
    let px = batch.checked_mul(size).and_then(|v| v.checked_mul(size));
    match px {
        Some(px) if px as u64 <= MAX_PIXELS => count(&[px, 3], "inputs"),
        _ => Err(input(format!(
            "batch {batch} of {size}×{size} images is {} pixels per view, more than the limit \
             of {MAX_PIXELS} pixels per view and call (the image decoder's limit; at most \
             {} pairs of this size per call)",
            px.map_or_else(|| "overflowing".to_string(), |p| p.to_string()),
            MAX_PIXELS / (size as u64 * size as u64).max(1)
        ))),
    }
}

/// The library version ("0.1.0"), a static string.
#[no_mangle]
pub extern "C" fn samatcher_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The message of the last samatcher_* call on this thread that returns a status (or
/// samatcher_adapters): "" when it succeeded. The cleanup calls (samatcher_close,
/// samatcher_covis_result_free, samatcher_image_free), the options initialiser and the model
/// accessors leave it unchanged, so it may be read after cleaning up. Valid until the next
/// samatcher_* call that sets it on the same thread; never NULL.
#[no_mangle]
pub extern "C" fn samatcher_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// The GPU adapters that enumerate, as a JSON array of {index, name, backend, device_type,
/// driver} (the list `samatcher info` prints; an index or a name substring selects one through
/// the device string "gpu:INDEX" / "gpu:NAME"). Returns NULL on error (see
/// samatcher_last_error). The string is valid until the next samatcher_adapters call on the
/// same thread.
#[no_mangle]
pub extern "C" fn samatcher_adapters() -> *const c_char {
    let mut out: *const c_char = std::ptr::null();
    let rc = guard(|| {
        let list = samatcher::gpu::device::enumerate(&samatcher::gpu::AdapterChoice::from_env()?)?;
        let js =
            serde_json::to_string(&list).map_err(|e| Fail(SAMATCHER_ERR_OTHER, e.to_string()))?;
        let c = CString::new(js).map_err(|e| Fail(SAMATCHER_ERR_OTHER, e.to_string()))?;
        ADAPTERS.with(|a| {
            *a.borrow_mut() = c;
            out = a.borrow().as_ptr();
        });
        Ok(())
    });
    if rc == 0 {
        out
    } else {
        std::ptr::null()
    }
}

/// Opens a device and loads a model file (safetensors, as `samatcher convert` writes it).
///
/// `config_json_or_null`: the model config as JSON text (starting with `{`) or the path of a
/// JSON file, or NULL for the file's metadata (else
/// the shipped config its weight shapes fit exactly, else the official one). `device`: "auto" (a
/// real GPU adapter, else the CPU backend; a CPU adapter such as lavapipe/llvmpipe only when
/// named), "gpu" (the best adapter of any kind, CPU adapters included),
/// "gpu:INDEX" or "gpu:NAME" (as the CLI's --adapter; SAMATCHER_BACKEND / SAMATCHER_ADAPTER
/// apply) or "cpu". The precision is SAMATCHER_PRECISION's, else "f32" (samatcher_open_with
/// chooses it). On success `*out` holds the model (free it with samatcher_close); on error
/// `*out` is set to NULL.
#[no_mangle]
pub unsafe extern "C" fn samatcher_open(
    model_path: *const c_char,
    config_json_or_null: *const c_char,
    device: *const c_char,
    out: *mut *mut samatcher_model,
) -> c_int {
    samatcher_open_with(
        model_path,
        config_json_or_null,
        device,
        std::ptr::null(),
        out,
    )
}

/// samatcher_open with the model's precision: "f32" (exact official parity), "f16" (linear and
/// conv weights stored as f16 on the GPU, f32 accumulation; needs an adapter with SHADER_F16:
/// SAMATCHER_ERR_DEVICE otherwise, and SAMATCHER_ERR_MODEL on the CPU backend), "bf16" (the
/// CPU backend's: the trunk and neck's products on bf16 operands with f32 accumulation, half
/// their weight memory; SAMATCHER_ERR_MODEL on a GPU device), or NULL (the SAMATCHER_PRECISION
/// variable, else "f32"). An unknown string is
/// SAMATCHER_ERR_ARGUMENT. samatcher_model_precision tells which one a model runs in.
#[no_mangle]
pub unsafe extern "C" fn samatcher_open_with(
    model_path: *const c_char,
    config_json_or_null: *const c_char,
    device: *const c_char,
    precision_or_null: *const c_char,
    out: *mut *mut samatcher_model,
) -> c_int {
    guard(|| {
        if out.is_null() {
            return Err(arg("out is NULL"));
        }
        *out = std::ptr::null_mut();
        let path = str_arg(model_path, "model_path")?;
        let cfg = if config_json_or_null.is_null() {
            None
        } else {
            // JSON text, or the path of a JSON file (as the CLI's --config and Python's config=).
            let c = str_arg(config_json_or_null, "config_json_or_null")?;
            Some(if c.trim_start().starts_with('{') {
                Config::from_json(c)?
            } else {
                Config::from_json_file(c)?
            })
        };
        let dev = Device::parse(str_arg(device, "device")?).map_err(|e| arg(e.to_string()))?;
        let precision = if precision_or_null.is_null() {
            None
        } else {
            let s = str_arg(precision_or_null, "precision_or_null")?;
            Some(Precision::parse_for(s, "precision_or_null").map_err(|e| arg(e.to_string()))?)
        };
        let session = Session::open_with(Path::new(path), cfg, &dev, precision)?;
        let adapter = CString::new(session.adapter().replace('\0', " ")).unwrap_or_default();
        *out = Box::into_raw(Box::new(samatcher_model { session, adapter }));
        Ok(())
    })
}

/// Releases a model (NULL is a no-op); samatcher_last_error is left unchanged. No other call on
/// it may run concurrently or follow.
#[no_mangle]
pub unsafe extern "C" fn samatcher_close(m: *mut samatcher_model) {
    cleanup(|| {
        if !m.is_null() {
            drop(Box::from_raw(m));
        }
    });
}

/// The model input size S (the model's image_size), 0 when m is NULL.
#[no_mangle]
pub unsafe extern "C" fn samatcher_model_image_size(m: *const samatcher_model) -> u32 {
    m.as_ref()
        .map_or(0, |m| m.session.image_size().try_into().unwrap_or(0))
}

/// "gpu" or "cpu": the backend the model runs on (a static string), NULL when m is NULL.
#[no_mangle]
pub unsafe extern "C" fn samatcher_model_backend(m: *const samatcher_model) -> *const c_char {
    match m.as_ref().map(|m| m.session.backend()) {
        Some("gpu") => c"gpu".as_ptr(),
        Some(_) => c"cpu".as_ptr(),
        None => std::ptr::null(),
    }
}

/// "f32", "f16" or "bf16": the precision the model runs in (a static string), NULL when m is NULL.
#[no_mangle]
pub unsafe extern "C" fn samatcher_model_precision(m: *const samatcher_model) -> *const c_char {
    match m.as_ref().map(|m| m.session.precision()) {
        Some(Precision::F16) => c"f16".as_ptr(),
        Some(Precision::F32) => c"f32".as_ptr(),
        Some(Precision::Bf16) => c"bf16".as_ptr(),
        None => std::ptr::null(),
    }
}

/// The adapter's name (or the CPU backend's), valid while the model is open; NULL when m is
/// NULL.
#[no_mangle]
pub unsafe extern "C" fn samatcher_model_adapter(m: *const samatcher_model) -> *const c_char {
    m.as_ref().map_or(std::ptr::null(), |m| m.adapter.as_ptr())
}

/// The raw model, exactly what `samatcher forward` writes: `img0`, `img1` are preprocessed
/// images (batch, 3, size, size) float32, row-major (size must be the model's image size, see
/// samatcher_model_image_size), prepared as covis prepares a photo: the long side resized to
/// size (the other to round(side·size/long), half to even, then up to the stride), bilinear as
/// OpenCV's INTER_LINEAR, placed top left and zero-padded to size×size, RGB planar, values =
/// 8-bit pixel / 255 in [0, 1], no mean/std normalisation. Outputs, caller-allocated: `masks_out` batch*2*(size/4)*(size/4)
/// floats (the (B, 2, S/4, S/4) mask logits, channel 0 = view 0), `boxes0_out` and
/// `boxes1_out` batch*4 floats each ((x1, y1, x2, y2) in input pixels). NaN/inf in an input or
/// an output is an error. A call takes at most as many pixels per view (batch*size*size) as the
/// image decoder's pixel limit (SAMATCHER_ERR_INPUT, naming it, beyond: nothing is read); a
/// copy of the inputs that cannot be allocated is SAMATCHER_ERR_NO_MEMORY. The whole batch runs
/// as one (the bits of `samatcher forward`), so memory grows with it: split a large batch into
/// several calls to bound it. On error the outputs are left untouched.
#[no_mangle]
pub unsafe extern "C" fn samatcher_forward(
    m: *mut samatcher_model,
    img0: *const f32,
    img1: *const f32,
    batch: u32,
    size: u32,
    masks_out: *mut f32,
    boxes0_out: *mut f32,
    boxes1_out: *mut f32,
) -> c_int {
    guard(|| {
        let m = model_ref(m)?;
        for (p, n) in [
            (img0.is_null(), "img0"),
            (img1.is_null(), "img1"),
            (masks_out.is_null(), "masks_out"),
            (boxes0_out.is_null(), "boxes0_out"),
            (boxes1_out.is_null(), "boxes1_out"),
        ] {
            if p {
                return Err(arg(format!("{n} is NULL")));
            }
        }
        let (b, s) = (batch as usize, size as usize);
        let want = m.session.image_size();
        if b == 0 {
            return Err(input("batch is 0"));
        }
        if s != want {
            return Err(input(format!(
                "size {s} differs from the model's image size {want}"
            )));
        }
        // The limit first: nothing is read or allocated for a batch beyond it.
        let shape = [b, 3, s, s];
        let n = forward_values(b, s)?;
        let host = |p: *const f32, what: &str| -> Result<HostTensor, Fail> {
            Ok(HostTensor::new(shape.to_vec(), copy_in(p, n, what)?))
        };
        let out = m
            .session
            .forward(&host(img0, "img0")?, &host(img1, "img1")?)?;
        let ms = [b, 2, s / 4, s / 4];
        if out.masks.shape != ms || out.boxes0.shape != [b, 4] || out.boxes1.shape != [b, 4] {
            return Err(Fail(
                SAMATCHER_ERR_OTHER,
                format!(
                    "model outputs {:?}, {:?}, {:?} differ from the documented {ms:?}, [{b}, 4]",
                    out.masks.shape, out.boxes0.shape, out.boxes1.shape
                ),
            ));
        }
        std::ptr::copy_nonoverlapping(out.masks.data.as_ptr(), masks_out, out.masks.data.len());
        std::ptr::copy_nonoverlapping(out.boxes0.data.as_ptr(), boxes0_out, 4 * b);
        std::ptr::copy_nonoverlapping(out.boxes1.data.as_ptr(), boxes1_out, 4 * b);
        Ok(())
    })
}

/// Fills `opt` with the defaults (stride 1, RGB). NULL is a no-op.
#[no_mangle]
pub unsafe extern "C" fn samatcher_covis_options_init(opt: *mut samatcher_covis_options) {
    if let Some(o) = opt.as_mut() {
        let d = CovisOpts::default();
        *o = samatcher_covis_options {
            stride: d.stride as u32,
            bgr: d.bgr as i32,
        };
    }
}

fn rgb_image(p: *const u8, w: u32, h: u32, v: usize) -> Result<image::RgbImage, Fail> {
    if p.is_null() {
        return Err(arg(format!("rgb{v} is NULL")));
    }
    if w == 0 || h == 0 {
        return Err(input(format!(
            "image {v} is {w}×{h}: both sides must be positive"
        )));
    }
    let px = w as u64 * h as u64;
    if px > MAX_PIXELS {
        return Err(input(format!(
            "image {v} is {w}×{h} = {px} pixels, more than the limit of {MAX_PIXELS} pixels \
             (the image decoder's)"
        )));
    }
    let n = count(&[w as usize, h as usize, 3], &format!("image {v}"))?;
    let data = unsafe { copy_in(p, n, &format!("image {v}")) }?;
    image::RgbImage::from_raw(w, h, data).ok_or_else(|| input(format!("image {v}: buffer size")))
}

/// The image pipeline of `samatcher covis` on two RGB8 images (w*h*3 bytes each, row-major,
/// already oriented): dloc preprocessing, the forward, masks at original resolution (8-bit),
/// model and refined boxes, scores, timings. `opt` may be NULL (defaults). Each image has at
/// most the image decoder's pixel limit (samatcher_load_rgb8's; SAMATCHER_ERR_INPUT, naming
/// it, beyond: nothing is read); a copy that cannot be allocated is SAMATCHER_ERR_NO_MEMORY. On
/// success `*out` holds the result (free its masks with samatcher_covis_result_free); on error
/// `*out` is zeroed.
#[no_mangle]
pub unsafe extern "C" fn samatcher_covis_rgb8(
    m: *mut samatcher_model,
    rgb0: *const u8,
    w0: u32,
    h0: u32,
    rgb1: *const u8,
    w1: u32,
    h1: u32,
    opt: *const samatcher_covis_options,
    out: *mut samatcher_covis_result,
) -> c_int {
    guard(|| {
        let m = covis_call(m, out)?;
        let o = covis_opts(opt)?;
        let (a, b) = (rgb_image(rgb0, w0, h0, 0)?, rgb_image(rgb1, w1, h1, 1)?);
        *out = covis_result(&m.session.covis(&a, &b, &o)?)?;
        Ok(())
    })
}

/// The start of a call that fills a covis result: `out` checked and zeroed, the model checked.
unsafe fn covis_call<'a>(
    m: *mut samatcher_model,
    out: *mut samatcher_covis_result,
) -> Result<&'a samatcher_model, Fail> {
    if out.is_null() {
        return Err(arg("out is NULL"));
    }
    std::ptr::write_bytes(out, 0, 1);
    model_ref(m)
}

/// The options of a covis call (NULL: the defaults).
unsafe fn covis_opts(opt: *const samatcher_covis_options) -> Result<CovisOpts, Fail> {
    let mut o = CovisOpts::default();
    if let Some(opt) = opt.as_ref() {
        o.stride = opt.stride as usize;
        o.bgr = match opt.bgr {
            0 => false,
            1 => true,
            v => return Err(arg(format!("options.bgr is {v}: use 0 or 1"))),
        };
    }
    Ok(o)
}

/// A result as the C struct (the masks moved to the heap, freed by samatcher_covis_result_free).
fn covis_result(c: &samatcher::pipeline::Covis) -> Result<samatcher_covis_result, Fail> {
    let masks = [
        mask_u8(&c.post.views[0].soft)?,
        mask_u8(&c.post.views[1].soft)?,
    ];
    let view = |v: usize, mask: image::GrayImage| {
        let r = &c.post.views[v];
        let (w, h) = mask.dimensions();
        samatcher_view {
            width: w,
            height: h,
            mask: Box::into_raw(mask.into_raw().into_boxed_slice()).cast(),
            model_box: r.model_box.to_array(),
            refined_box: r.refined_box.to_array(),
            box_input: r.box_input,
            iou_pred: r.scores.iou_pred,
            iou_selected: r.scores.iou_selected,
            mask_token: r.scores.mask_token,
            stability: r.scores.stability,
            object_score: r.scores.object_score.unwrap_or(0.0),
            has_object_score: r.scores.object_score.is_some() as i32,
        }
    };
    let [m0, m1] = masks;
    let t = &c.timings;
    Ok(samatcher_covis_result {
        views: [view(0, m0), view(1, m1)],
        degenerate: c.post.degenerate as i32,
        timings: samatcher_timings {
            preprocess_ms: t.preprocess_ms,
            upload_ms: t.upload_ms,
            forward_ms: t.forward_ms,
            postprocess_ms: t.postprocess_ms,
            total_ms: t.total_ms,
        },
    })
}

/// An image's embedding (opaque): its trunk + neck outputs on the model's backend (device
/// memory on the GPU) and what it was made with. Made by samatcher_embed_rgb8, paired by
/// samatcher_covis_embedded, released by samatcher_embedding_free.
pub struct samatcher_embedding {
    e: SessionEmbedding,
}

/// The embedding of one RGB8 image (`rgb`: h*w*3 bytes, row-major, as for samatcher_covis_rgb8;
/// `opt`: bgr / stride, NULL for the defaults, part of the embedding's key): the image's trunk +
/// neck, about 95 % of a pair's work at the official size, computed once. On success `*out`
/// holds it (free it with samatcher_embedding_free); on error `*out` is NULL.
///
/// Ownership and threads: an embedding belongs to the model that made it and pairs only with
/// that model's embeddings made with the same options (SAMATCHER_ERR_INPUT otherwise). Calls
/// on one model are serialised inside; an embedding may be paired from any thread while no
/// other call frees it. It may outlive samatcher_close of its model (its memory stays valid
/// until samatcher_embedding_free), but it can no longer be paired then.
#[no_mangle]
pub unsafe extern "C" fn samatcher_embed_rgb8(
    m: *mut samatcher_model,
    rgb: *const u8,
    w: u32,
    h: u32,
    opt: *const samatcher_covis_options,
    out: *mut *mut samatcher_embedding,
) -> c_int {
    guard(|| {
        if out.is_null() {
            return Err(arg("out is NULL"));
        }
        *out = std::ptr::null_mut();
        let m = model_ref(m)?;
        let o = covis_opts(opt)?;
        let img = rgb_image(rgb, w, h, 0)?;
        let e = m.session.embed(&img, None, &o)?;
        *out = Box::into_raw(Box::new(samatcher_embedding { e }));
        Ok(())
    })
}

/// The pair step on two embeddings of this model (fuser + decoder + post-processing, a few
/// percent of a pair's work): the result samatcher_covis_rgb8 gives for the two images, with
/// the same options (`opt` must match the embeddings': SAMATCHER_ERR_INPUT otherwise). `*out`
/// as for samatcher_covis_rgb8 (free with samatcher_covis_result_free); its timings are the
/// pair step's.
#[no_mangle]
pub unsafe extern "C" fn samatcher_covis_embedded(
    m: *mut samatcher_model,
    e0: *const samatcher_embedding,
    e1: *const samatcher_embedding,
    opt: *const samatcher_covis_options,
    out: *mut samatcher_covis_result,
) -> c_int {
    guard(|| {
        let m = covis_call(m, out)?;
        let a = e0.as_ref().ok_or_else(|| arg("e0 is NULL"))?;
        let b = e1.as_ref().ok_or_else(|| arg("e1 is NULL"))?;
        let o = covis_opts(opt)?;
        *out = covis_result(&m.session.covis_embedded(&a.e, &b.e, &o)?)?;
        Ok(())
    })
}

/// Releases an embedding (NULL is a no-op); samatcher_last_error is left unchanged.
#[no_mangle]
pub unsafe extern "C" fn samatcher_embedding_free(e: *mut samatcher_embedding) {
    cleanup(|| {
        if !e.is_null() {
            drop(Box::from_raw(e));
        }
    });
}

unsafe fn free_bytes(p: &mut *mut u8, len: usize) {
    if !p.is_null() {
        drop(Box::from_raw(std::ptr::slice_from_raw_parts_mut(*p, len)));
        *p = std::ptr::null_mut();
    }
}

/// Frees the masks of a result (the struct itself is the caller's) and zeroes their pointers;
/// NULL, a zeroed result and a second call are no-ops. Do not change width/height before.
/// samatcher_last_error is left unchanged.
#[no_mangle]
pub unsafe extern "C" fn samatcher_covis_result_free(r: *mut samatcher_covis_result) {
    cleanup(|| {
        if let Some(r) = r.as_mut() {
            for v in &mut r.views {
                free_bytes(&mut v.mask, v.width as usize * v.height as usize);
            }
        }
    });
}

/// Decodes an image file with the engine's loader (the one `samatcher covis` uses: PNG, JPEG,
/// TIFF, BMP, WebP, and PGM / PPM of maxval 255 or 65535, binary or ASCII; EXIF orientation
/// applied; grey/RGBA/16-bit converted as imread does) into `*out` (free with
/// samatcher_image_free). On error `*out` is zeroed.
#[no_mangle]
pub unsafe extern "C" fn samatcher_load_rgb8(
    path: *const c_char,
    out: *mut samatcher_image,
) -> c_int {
    guard(|| {
        if out.is_null() {
            return Err(arg("out is NULL"));
        }
        std::ptr::write_bytes(out, 0, 1);
        let p = str_arg(path, "path")?;
        let d = decode_file(Path::new(p))?;
        let (w, h) = d.rgb.dimensions();
        *out = samatcher_image {
            data: Box::into_raw(d.rgb.into_raw().into_boxed_slice()).cast(),
            width: w,
            height: h,
        };
        Ok(())
    })
}

/// Frees the pixels of an image and zeroes its pointer; NULL and a zeroed image are no-ops.
/// samatcher_last_error is left unchanged.
#[no_mangle]
pub unsafe extern "C" fn samatcher_image_free(img: *mut samatcher_image) {
    cleanup(|| {
        if let Some(i) = img.as_mut() {
            free_bytes(&mut i.data, i.width as usize * i.height as usize * 3);
        }
    });
}

/// Test hook: panics inside the guard, to check that no panic crosses the boundary.
#[doc(hidden)]
pub fn panic_through_guard_for_tests() -> c_int {
    guard(|| panic!("deliberate test panic"))
}
