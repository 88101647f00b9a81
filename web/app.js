// The page: the engine (pkg/samatcher_web.js, built by `bash scripts/web.sh --build`) on this
// browser's WebGPU. Its state and last result are on `window.samatcher` for scripts and
// tests: status (loading | ready | running | done | error), last (result.json of the last
// pair), error (the message), validation (the table), golden (a golden file's errors).

import init, { open, Samatcher } from "./pkg/samatcher_web.js";

const $ = (id) => document.getElementById(id);
const CHUNK = 8 << 20; // model file bytes per read

const state = {
  status: "loading",
  last: null,
  error: null,
  info: null,
  model: null,
  validation: null,
  golden: null,
  // The last pair's files as base64 (`mask0.png`, `mask1.png`, `overlay.png`, `result.json`).
  file(name) {
    const b = engine && engine.file(name);
    return b ? btoa(Array.from(b, (c) => String.fromCharCode(c)).join("")) : null;
  },
  run: () => run(),
  demo: () => demoModel(),
  validate: (quick = true) => validate(quick),
  runGolden: (common, own) => runGolden(common, own),
  bench: (config = "small", iters = 5) => bench(config, iters),
  benchResult: null,
};
window.samatcher = state;
let engine = null;

function setStatus(s, text) {
  state.status = s;
  const el = $("status");
  el.textContent = text || s;
  el.className = "status" + (s === "error" ? " error" : "");
}

function fail(e) {
  const msg = e && e.message ? e.message : String(e);
  state.error = msg;
  setStatus("error", "error: " + msg);
  console.error(msg);
}

// Runs `f` as the page's one task at a time (buttons off meanwhile).
async function task(label, f) {
  const buttons = ["run", "validate", "demo-model", "bench"].map($);
  buttons.forEach((b) => (b.disabled = true));
  state.error = null;
  setStatus("running", label + "…");
  try {
    const r = await f();
    setStatus(state.model ? "done" : "ready", label + ": done");
    return r;
  } catch (e) {
    fail(e);
    throw e;
  } finally {
    buttons.forEach((b) => (b.disabled = false));
    $("run").disabled = !state.model;
  }
}

async function start() {
  if (!navigator.gpu) {
    throw new Error(
      "this browser has no WebGPU (navigator.gpu is missing): use a recent Chrome, Edge or " +
        "Firefox, served from http://127.0.0.1 or https (WebGPU needs a secure context)",
    );
  }
  await init();
  const params = new URLSearchParams(location.search).get("params") || undefined;
  engine = await open(params);
  state.info = JSON.parse(engine.info());
  const i = state.info;
  $("adapter").textContent =
    `adapter: ${i.adapter.name} (${i.adapter.backend}); shader-f16 ${i.shader_f16}, ` +
    `subgroups ${i.subgroups}, parameters via ${i.params.toLowerCase()}, ` +
    `max storage binding ${(i.max_storage_binding / 2 ** 20).toFixed(0)} MiB, ` +
    `workgroup memory ${i.max_workgroup_storage / 1024} KiB`;
  setStatus("ready", "ready: pick a model (or the demo model) and two images");
  ["validate", "demo-model", "bench"].forEach((id) => ($(id).disabled = false));
}

function showModel(json, note) {
  state.model = JSON.parse(json);
  $("model-info").textContent =
    `${state.model.label}: image ${state.model.image_size}², d_model ${state.model.d_model}` +
    (note ? ` — ${note}` : "");
  $("run").disabled = false;
}

function demoModel() {
  return task("loading the demo model (and compiling its pipelines)", async () => {
    await pause();
    showModel(engine.demo_model(), "random weights: its masks and boxes are NOT meaningful");
  });
}

// Streams the model file into the engine in chunks (held once, in the engine's memory).
function loadModel(file) {
  return task(`loading ${file.name}`, async () => {
    const bar = $("model-progress");
    bar.hidden = false;
    bar.value = 0;
    engine.begin_model(file.size);
    for (let at = 0; at < file.size; at += CHUNK) {
      const buf = await file.slice(at, Math.min(at + CHUNK, file.size)).arrayBuffer();
      engine.push_model(new Uint8Array(buf));
      bar.value = Math.min(at + CHUNK, file.size) / file.size;
      setStatus("running", `reading ${file.name}: ${Math.round(bar.value * 100)} %`);
    }
    setStatus("running", "uploading the weights and compiling the pipelines…");
    await pause();
    showModel(engine.finish_model(file.name));
    bar.hidden = true;
  });
}

// Lets the page repaint before a long synchronous call.
const pause = () => new Promise((r) => setTimeout(r, 20));

async function imageBytes(id, view) {
  const f = $(id).files[0];
  if (f) return [new Uint8Array(await f.arrayBuffer()), f.name];
  return [Samatcher.demo_image(view), `examples/images/slambook_${view === 0 ? 1 : 3}.png`];
}

function pngUrl(name, type = "image/png") {
  const b = engine.file(name);
  return b ? URL.createObjectURL(new Blob([b], { type })) : "";
}

function run() {
  return task("running the pair", async () => {
    if (!state.model) throw new Error("no model loaded: pick a model file or the demo model");
    const [a, na] = await imageBytes("img0", 0);
    const [b, nb] = await imageBytes("img1", 1);
    const res = JSON.parse(await engine.covis(a, b, na, nb));
    state.last = res;
    $("result").hidden = false;
    $("overlay").src = pngUrl("overlay.png");
    $("mask0").src = pngUrl("mask0.png");
    $("mask1").src = pngUrl("mask1.png");
    const note = $("note");
    note.hidden = !state.model.label.startsWith("random");
    note.textContent = "Random demo weights: these regions are not meaningful.";
    const f = (x, d = 3) => (x == null ? "–" : Number(x).toFixed(d));
    const views = res.views;
    $("scores").innerHTML =
      "<tr><th>view</th><th>image</th><th>model box (x1 y1 x2 y2)</th><th>refined box</th>" +
      "<th>IoU pred</th><th>stability</th><th>object score</th></tr>" +
      views
        .map(
          (v, i) =>
            `<tr><td>${i}</td><td>${v.image} (${v.width}×${v.height})</td>` +
            `<td>${v.model_box.map((x) => f(x, 1)).join(" ")}</td>` +
            `<td>${v.refined_box.map((x) => f(x, 1)).join(" ")}</td>` +
            `<td class="num">${f(v.scores.iou_selected)}</td>` +
            `<td class="num">${f(v.scores.stability)}</td>` +
            `<td class="num">${f(v.scores.object_score)}</td></tr>`,
        )
        .join("") +
      (res.degenerate ? `<tr><td colspan="7">degenerate: ${res.degenerate_reason}</td></tr>` : "");
    $("timings").innerHTML =
      "<tr><th>stage</th><th>ms</th></tr>" +
      Object.entries(res.timings_ms)
        .map(([k, v]) => `<tr><td>${k.replace(/_ms$/, "")}</td><td class="num">${f(v, 1)}</td></tr>`)
        .join("");
    return res;
  });
}

function validate(quick) {
  return task("validating the kernels", async () => {
    const n = engine.validate_begin(quick);
    const v = { rows: [], passed: 0, failed: 0, not_supported: 0, done: false, quick };
    state.validation = v;
    const table = $("validation");
    table.innerHTML =
      "<tr><th>kernel</th><th>case</th><th>rel. error</th><th>tol</th><th>verdict</th>" +
      "<th>GPU ms</th><th>note</th></tr>";
    for (let i = 0; i < n; i++) {
      setStatus("running", `validating: row ${i + 1} of ${n}`);
      const r = JSON.parse(await engine.validate_row(i, 42));
      v.rows.push(r);
      if (!r.supported) v.not_supported++;
      else if (r.pass) v.passed++;
      else v.failed++;
      const tr = document.createElement("tr");
      tr.className = r.supported ? r.verdict : "unsupported";
      const e = r.rel_err == null ? "–" : Number(r.rel_err).toExponential(2);
      tr.innerHTML =
        `<td>${r.kernel}</td><td>${r.label}</td><td class="num">${e}</td>` +
        `<td class="num">${Number(r.tol).toExponential(0)}</td><td>${r.verdict}</td>` +
        `<td class="num">${Number(r.gpu_ms).toFixed(2)}</td><td>${r.note}</td>`;
      table.appendChild(tr);
      $("validate-summary").textContent =
        `${v.rows.length} of ${n} cases: ${v.passed} passed, ${v.failed} failed, ` +
        `${v.not_supported} not supported here`;
    }
    v.done = true;
    return v;
  });
}

// `samatcher bench --model random --config CONFIG`'s forward, in the page.
function bench(config, iters) {
  return task(`benchmarking the ${config} config`, async () => {
    state.benchResult = JSON.parse(await engine.bench(config, iters));
    const b = state.benchResult;
    $("bench-result").textContent =
      `${config} config (${b.image_size}²): forward median ${b.forward_ms_median.toFixed(1)} ms ` +
      `over ${b.forward_ms_all.length} (first ${(b.first_forward_s * 1e3).toFixed(0)} ms, load ${b.load_s.toFixed(2)} s)`;
    return b;
  });
}

// A golden file as tests/data/golden/ stores it: the variants' shared tensors and one's own.
function runGolden(commonUrl, ownUrl) {
  return task("running the golden file", async () => {
    const get = async (url) => {
      const resp = await fetch(url);
      if (!resp.ok) throw new Error(`${url}: HTTP ${resp.status}`);
      return new Uint8Array(await resp.arrayBuffer());
    };
    state.golden = JSON.parse(await engine.golden(await get(commonUrl), await get(ownUrl)));
    return state.golden;
  });
}

$("model").addEventListener("change", (e) => e.target.files[0] && loadModel(e.target.files[0]).catch(() => {}));
$("demo-model").addEventListener("click", () => demoModel().catch(() => {}));
$("run").addEventListener("click", () => run().catch(() => {}));
$("validate").addEventListener("click", () => validate(!$("whole").checked).catch(() => {}));
$("bench").addEventListener("click", () => bench($("bench-config").value, 5).catch(() => {}));

start()
  .then(async () => {
    const q = new URLSearchParams(location.search);
    if (q.has("demo")) {
      await demoModel();
      await run();
    }
  })
  .catch(fail);
