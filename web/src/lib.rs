//! The SAMatcher engine in the browser: the library's GPU backend on the browser's WebGPU (the
//! same WGSL kernels as native, parameters through a uniform buffer where the browser has no
//! immediates), driven from `web/app.js` through wasm-bindgen.
//!
//! Every GPU answer in a browser is asynchronous (adapter, device, readback), so the calls
//! that read results back return promises; the rest is the native library's code: image
//! decoding and preprocessing, the model, the CPU reference kernels, the validation table, the
//! post-processing and the files a pair folder gets.

use std::cell::RefCell;
use std::rc::Rc;

use samatcher::cpu::Cpu;
use samatcher::gpu::{AdapterChoice, Gpu};
use samatcher::model::{Config, SingleAttn, WeightFile};
use samatcher::pipeline::output::{pair_files, RunInfo};
use samatcher::pipeline::{CovisOpts, Engine, Model};
use samatcher::validate::{self, Case};
use samatcher::TensorLike;
use wasm_bindgen::prelude::*;

#[wasm_bindgen]
extern "C" {
    #[wasm_bindgen(js_namespace = console, js_name = error)]
    fn console_error(s: &str);
}

/// A panic's message on the console (a wasm trap says only "unreachable").
#[wasm_bindgen(start)]
fn start() {
    std::panic::set_hook(Box::new(|info| {
        console_error(&format!("samatcher: {info}"))
    }));
}

fn js(e: impl std::fmt::Display) -> JsError {
    JsError::new(&e.to_string())
}

/// What `navigator.gpu.requestAdapter()` says of the adapter (`GPUAdapterInfo`), which wgpu
/// does not pass on: the engine names the adapter with it and treats a software adapter
/// (SwiftShader) as the CPU adapter it is, with native's kernel choices. `None` where WebGPU is
/// missing or gives no adapter (opening the device then says so).
async fn adapter_info() -> Option<samatcher::gpu::device::BrowserAdapterInfo> {
    use js_sys::Reflect;
    let get = |o: &JsValue, k: &str| Reflect::get(o, &JsValue::from_str(k)).ok();
    let nav = get(&js_sys::global(), "navigator")?;
    let gpu = get(&nav, "gpu").filter(|g| g.is_object())?;
    let request: js_sys::Function = get(&gpu, "requestAdapter")?.dyn_into().ok()?;
    let promise: js_sys::Promise = request.call0(&gpu).ok()?.dyn_into().ok()?;
    let adapter = wasm_bindgen_futures::JsFuture::from(promise)
        .await
        .ok()
        .filter(|a| a.is_object())?;
    let info = get(&adapter, "info").filter(|i| i.is_object())?;
    let text = |k| {
        get(&info, k)
            .and_then(|v| v.as_string())
            .unwrap_or_default()
    };
    // `isFallbackAdapter` moved from the adapter to its info; either says it.
    let fallback = [&info, &adapter]
        .iter()
        .any(|o| get(o, "isFallbackAdapter").and_then(|v| v.as_bool()) == Some(true));
    Some(samatcher::gpu::device::BrowserAdapterInfo {
        vendor: text("vendor"),
        architecture: text("architecture"),
        device: text("device"),
        description: text("description"),
        fallback,
    })
}

/// The bundled example pair (`samatcher demo`'s): slambook frames 1 and 3.
const DEMO0: &[u8] = include_bytes!("../../examples/images/slambook_1.png");
const DEMO1: &[u8] = include_bytes!("../../examples/images/slambook_3.png");

struct State {
    engine: Engine<Gpu>,
    model: RefCell<Option<Rc<Model<Gpu>>>>,
    /// A model file being received chunk by chunk ([`Samatcher::begin_model`]).
    incoming: RefCell<Option<Vec<u8>>>,
    /// The files of the last pair (`mask0.png`, `mask1.png`, `overlay.png`, `result.json`).
    files: RefCell<Vec<(&'static str, Vec<u8>)>>,
    cases: RefCell<Vec<Case>>,
}

/// The engine on this page's WebGPU device.
#[wasm_bindgen]
pub struct Samatcher {
    st: Rc<State>,
}

/// Opens the browser's WebGPU adapter (`params`: `"uniform"` or `"immediate"`, or nothing for
/// the adapter's choice). Rejects with the reason when WebGPU is missing or the adapter's
/// limits are too small.
#[wasm_bindgen]
pub async fn open(params: Option<String>) -> Result<Samatcher, JsError> {
    let params = params
        .map(|p| samatcher::gpu::ParamsVia::parse(&p))
        .transpose()
        .map_err(js)?;
    let choice = AdapterChoice {
        backend: Some(samatcher::gpu::device::parse_backends("webgpu").map_err(js)?),
        params,
        browser_info: adapter_info().await,
        ..Default::default()
    };
    let gpu = Gpu::new_async(&choice).await.map_err(js)?;
    Ok(Samatcher {
        st: Rc::new(State {
            engine: Engine::new(gpu),
            model: RefCell::new(None),
            incoming: RefCell::new(None),
            files: RefCell::new(Vec::new()),
            cases: RefCell::new(Vec::new()),
        }),
    })
}

#[wasm_bindgen]
impl Samatcher {
    /// What the device granted (adapter, features, limits), as JSON.
    pub fn info(&self) -> String {
        serde_json::to_string(&self.st.engine.be.info).unwrap_or_default()
    }

    /// Starts receiving a model file of `size` bytes (the page streams it from the `File`
    /// object in chunks, so it is held once, here).
    pub fn begin_model(&self, size: f64) -> Result<(), JsError> {
        if !(size.is_finite() && size >= 0.0 && size < 4.0e9) {
            return Err(js(format!(
                "a model file of {size} bytes does not fit the browser's 4 GB memory"
            )));
        }
        let mut v = Vec::new();
        v.try_reserve_exact(size as usize)
            .map_err(|_| js(format!("cannot allocate {size} bytes for the model file")))?;
        *self.st.incoming.borrow_mut() = Some(v);
        Ok(())
    }

    /// Appends one chunk of the model file.
    pub fn push_model(&self, chunk: &[u8]) -> Result<(), JsError> {
        let mut inc = self.st.incoming.borrow_mut();
        let v = inc
            .as_mut()
            .ok_or_else(|| js("push_model before begin_model"))?;
        if v.len() + chunk.len() > v.capacity() {
            return Err(js("the model file is longer than announced"));
        }
        v.extend_from_slice(chunk);
        Ok(())
    }

    /// Loads the received model file (safetensors; its config from the file's metadata, else
    /// the official one) onto the GPU; returns the model's facts as JSON.
    pub fn finish_model(&self, label: String) -> Result<String, JsError> {
        let bytes = self
            .st
            .incoming
            .borrow_mut()
            .take()
            .ok_or_else(|| js("finish_model before begin_model"))?;
        let sha = samatcher::pipeline::output::sha256_hex(&bytes);
        let file = WeightFile::from_bytes(bytes, &label).map_err(js)?;
        let mut m = self.load(&file, None, &label)?;
        m.info.sha256 = Some(sha);
        self.set_model(m)
    }

    /// Loads the seeded random tiny model (`samatcher demo`'s: seed 7; its outputs are not
    /// meaningful); returns the model's facts as JSON.
    pub fn demo_model(&self) -> Result<String, JsError> {
        let cfg = Config::shipped("tiny").map_err(js)?;
        let file =
            samatcher::model::random::random_weights(&cfg, 7, SingleAttn::Dot).map_err(js)?;
        let m = self.load(&file, Some(cfg), "random(seed 7, tiny config)")?;
        self.set_model(m)
    }

    fn load(
        &self,
        file: &WeightFile,
        cfg: Option<Config>,
        label: &str,
    ) -> Result<Model<Gpu>, JsError> {
        *self.st.model.borrow_mut() = None;
        self.st.engine.load_weights(file, cfg, label).map_err(js)
    }

    fn set_model(&self, m: Model<Gpu>) -> Result<String, JsError> {
        let s = serde_json::to_string(&m.info).map_err(js)?;
        *self.st.model.borrow_mut() = Some(Rc::new(m));
        Ok(s)
    }

    /// The bundled example images (PNG bytes), `view` 0 or 1.
    pub fn demo_image(view: u32) -> Vec<u8> {
        if view == 0 { DEMO0 } else { DEMO1 }.to_vec()
    }

    /// Runs the loaded model on two encoded images (PNG, JPEG, … as the CLI decodes them);
    /// resolves to `result.json`'s text (boxes, scores, timings). The pair's files are then
    /// available from [`Samatcher::file`].
    pub fn covis(
        &self,
        img0: Vec<u8>,
        img1: Vec<u8>,
        name0: String,
        name1: String,
    ) -> js_sys::Promise {
        let st = self.st.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let r = covis(&st, &img0, &img1, [name0, name1]).await;
            r.map(|s| JsValue::from_str(&s))
                .map_err(|e| JsValue::from(js(e)))
        })
    }

    /// One file of the last pair: `mask0.png`, `mask1.png`, `overlay.png` or `result.json`.
    pub fn file(&self, name: &str) -> Option<Vec<u8>> {
        self.st
            .files
            .borrow()
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, b)| b.clone())
    }

    /// Prepares the validation table (`quick`: one case per kernel variant and op, else the
    /// whole table of `samatcher validate`); returns its number of rows.
    pub fn validate_begin(&self, quick: bool) -> usize {
        let list = if quick {
            validate::quick_cases()
        } else {
            validate::cases(false)
        };
        let n = list.len();
        *self.st.cases.borrow_mut() = list;
        n
    }

    /// Runs row `i` of the table (seed `seed + i`, as the CLI); resolves to the row as JSON
    /// (kernel, label, rel_err, tol, pass, supported, gpu_ms, note).
    pub fn validate_row(&self, i: usize, seed: f64) -> js_sys::Promise {
        let st = self.st.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let c = st
                .cases
                .borrow()
                .get(i)
                .cloned()
                .ok_or_else(|| JsValue::from(js(format!("no validation row {i}"))))?;
            let cpu = Cpu::new();
            let o = validate::run_case_async(&st.engine.be, &cpu, &c, seed as u64 + i as u64).await;
            let mut v = serde_json::to_value(&o).map_err(|e| JsValue::from(js(e)))?;
            v["verdict"] = o.verdict().into();
            Ok(JsValue::from_str(&v.to_string()))
        })
    }

    /// `samatcher bench --model random --config CONFIG --iters ITERS` in the page (the shipped
    /// configs: tiny, small, official); resolves to JSON with the warm forward median (ms).
    pub fn bench(&self, config: String, iters: u32) -> js_sys::Promise {
        let st = self.st.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            bench(&st, &config, iters as usize)
                .await
                .map(|s| JsValue::from_str(&s))
                .map_err(|e| JsValue::from(js(e)))
        })
    }

    /// Runs a golden file (weights, inputs and the reference outputs, stored as
    /// `tests/data/golden/` stores them: the tensors the variants share in `common`, the
    /// variant's own in `own`): the forward on this device, then per output the max |diff| /
    /// max |ref| against the file's; resolves to JSON `{output: error, forward_ms}`.
    pub fn golden(&self, common: Vec<u8>, own: Vec<u8>) -> js_sys::Promise {
        let st = self.st.clone();
        wasm_bindgen_futures::future_to_promise(async move {
            let bytes = samatcher::tensorio::golden::merge(&common, &own)
                .map_err(|e| JsValue::from(js(format!("golden files: {e}"))))?;
            golden(&st, bytes)
                .await
                .map(|s| JsValue::from_str(&s))
                .map_err(|e| JsValue::from(js(e)))
        })
    }
}

/// `samatcher bench --model random --config NAME`'s model forward in the page: the seeded
/// random model (seed 7, dot-product single attention), the same synthetic inputs, a warm-up
/// forward (pipelines compile), then `iters` timed forwards, each until its masks are read
/// back.
async fn bench(st: &State, config: &str, iters: usize) -> samatcher::Result<String> {
    use samatcher::Backend;
    let g = &st.engine.be;
    let cfg = Config::shipped(config)?;
    let file = samatcher::model::random::random_weights(&cfg, 7, SingleAttn::Dot)?;
    let t0 = web_time::Instant::now();
    let net = samatcher::model::SamMatcher::load(g, &file, Some(cfg))?;
    g.wait_async().await?;
    let load_s = t0.elapsed().as_secs_f64();
    let s = net.config().image_size;
    let [img, img2] = samatcher::model::random::bench_images(s);
    let i0 = g.upload(&[1, 3, s, s], &img)?;
    let i1 = g.upload(&[1, 3, s, s], &img2)?;
    let t1 = web_time::Instant::now();
    let o = net.forward(g, &i0, &i1)?;
    g.download_f32_async(&o.masks).await?;
    let first_s = t1.elapsed().as_secs_f64();
    let mut times = Vec::new();
    for _ in 0..iters.max(1) {
        let t = web_time::Instant::now();
        let o = net.forward(g, &i0, &i1)?;
        g.download_f32_async(&o.masks).await?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(|a, b| a.total_cmp(b));
    Ok(serde_json::json!({
        "config": config, "image_size": s, "load_s": load_s, "first_forward_s": first_s,
        "forward_ms_median": times[times.len() / 2], "forward_ms_all": times,
        "adapter": st.engine.adapter(),
    })
    .to_string())
}

async fn covis(
    st: &State,
    img0: &[u8],
    img1: &[u8],
    names: [String; 2],
) -> samatcher::Result<String> {
    let model = st
        .model
        .borrow()
        .clone()
        .ok_or_else(|| samatcher::Error::Config("no model loaded".into()))?;
    let t = web_time::Instant::now();
    let d0 = samatcher::decode::decode_bytes(img0, &names[0])?;
    let d1 = samatcher::decode::decode_bytes(img1, &names[1])?;
    let decode_ms = t.elapsed().as_secs_f64() * 1e3;
    let opts = CovisOpts::default();
    let mut c = st.engine.run_async(&model, &d0.rgb, &d1.rgb, &opts).await?;
    c.timings.decode_ms = decode_ms;
    c.timings.total_ms += decode_ms;
    let sha = |b: &[u8]| samatcher::pipeline::output::sha256_hex(b);
    let info = RunInfo {
        images: names,
        image_root: None,
        image_sha256: [sha(img0), sha(img1)],
        model: &model.info,
        config_sha256: sha(model.net.config().to_json().as_bytes()),
        adapter: st.engine.adapter(),
        backend: "gpu",
        precision: st.engine.be.precision().name(),
        stride: opts.stride,
        bgr: opts.bgr,
        raw: false,
    };
    let files = pair_files(&c, [&d0.rgb, &d1.rgb], &info)?;
    let json = files
        .iter()
        .find(|(n, _)| *n == "result.json")
        .map(|(_, b)| String::from_utf8_lossy(b).into_owned())
        .unwrap_or_default();
    *st.files.borrow_mut() = files;
    Ok(json)
}

async fn golden(st: &State, bytes: Vec<u8>) -> samatcher::Result<String> {
    let g = &st.engine.be;
    let file = WeightFile::from_bytes(bytes, "golden file")?;
    let net = samatcher::model::SamMatcher::load(g, &file, None)?;
    let input = |n: &str| -> samatcher::Result<_> {
        let t = file
            .get(n)?
            .ok_or_else(|| samatcher::Error::Input(format!("the golden file has no {n}")))?;
        g.upload(&t.shape, &t.data)
    };
    use samatcher::Backend;
    let (i0, i1) = (input("input.img0")?, input("input.img1")?);
    let t = web_time::Instant::now();
    let out = net.forward(g, &i0, &i1)?;
    let mut errs = serde_json::Map::new();
    for (name, tensor) in [
        ("output.masks", &out.masks),
        ("output.boxes0", &out.boxes0),
        ("output.boxes1", &out.boxes1),
    ] {
        let got = g.download_f32_async(tensor).await?;
        let want = file
            .get(name)?
            .ok_or_else(|| samatcher::Error::Input(format!("the golden file has no {name}")))?;
        if want.shape != tensor.shape() {
            return Err(samatcher::Error::Input(format!(
                "{name}: shape {:?}, the golden file's {:?}",
                tensor.shape(),
                want.shape
            )));
        }
        let e = samatcher::numerics::max_rel_err(&got, &want.data);
        errs.insert(name.into(), e.into());
    }
    errs.insert(
        "forward_ms".into(),
        (t.elapsed().as_secs_f64() * 1e3).into(),
    );
    Ok(serde_json::Value::Object(errs).to_string())
}
