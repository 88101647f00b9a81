// The browser test of the page (run by scripts/web-test.sh): headless Chromium with WebGPU on
// SwiftShader, driven over the DevTools protocol (playwright-core), against the page served
// on 127.0.0.1. Four checks, each a failure of its own:
//   1. the validation table runs in the page: every kernel compiled by the browser's WGSL
//      compiler and within its tolerance of the CPU reference (rows the browser cannot run
//      are "not supported", never passes);
//   2. the tiny golden file: masks and boxes within 1e-4 of the golden outputs;
//   3. the page's own flow: the model file and both images set on the file inputs, "run"
//      clicked; the masks it shows equal the CLI's `covis` masks for the same model and
//      images (8-bit masks, at most 1 level apart), the boxes too (1e-3 px);
//   4. a screenshot shows the result (the overlay and both masks loaded).
// Usage: node browser.mjs --url URL --model FILE --cli DIR --img0 F --img1 F --out DIR
//        [--whole] [--golden URL-of-the-folder-holding-the-golden-files]
//    or: node browser.mjs --url URL --out DIR --bench CONFIG [--iters N]

import { chromium } from "playwright-core";
import fs from "node:fs";
import path from "node:path";

const args = {};
for (let i = 2; i < process.argv.length; i++) {
  const a = process.argv[i].replace(/^--/, "");
  if (a === "whole") args.whole = true;
  else args[a] = process.argv[++i];
}
// `--bench CONFIG [--iters N]`: only the page's forward benchmark, printed as one JSON line.
for (const k of args.bench ? ["url", "out"] : ["url", "model", "cli", "img0", "img1", "out"]) {
  if (!args[k]) throw new Error(`--${k} is required`);
}
fs.mkdirSync(args.out, { recursive: true });

const failures = [];
const check = (ok, what) => {
  console.log(`${ok ? "ok  " : "FAIL"} ${what}`);
  if (!ok) failures.push(what);
};

const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  headless: true,
  args: [
    "--no-sandbox",
    "--enable-unsafe-webgpu",
    "--use-webgpu-adapter=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--no-first-run",
    // Extra flags for experiments, e.g. Dawn toggles (`--enable-dawn-features=…`).
    ...(process.env.CHROMIUM_FLAGS ? process.env.CHROMIUM_FLAGS.split(" ") : []),
  ],
});
const page = await browser.newPage({ viewport: { width: 1280, height: 900 } });
const log = fs.createWriteStream(path.join(args.out, "console.log"));
page.on("console", (m) => log.write(`${m.type()}: ${m.text()}\n`));
page.on("pageerror", (e) => {
  log.write(`pageerror: ${e.message}\n`);
  console.log(`page error: ${e.message}`);
});

const state = () => page.evaluate(() => ({ status: window.samatcher?.status, error: window.samatcher?.error }));
async function waitIdle(what, ms) {
  const t0 = Date.now();
  for (;;) {
    const s = await state();
    if (s.status === "error") throw new Error(`${what}: the page says: ${s.error}`);
    if (s.status === "ready" || s.status === "done") return (Date.now() - t0) / 1000;
    if (Date.now() - t0 > ms) throw new Error(`${what}: still ${s.status} after ${ms / 1000} s`);
    await new Promise((r) => setTimeout(r, 250));
  }
}

try {
  await page.goto(args.url);
  await waitIdle("opening WebGPU", 60000);
  const info = await page.evaluate(() => window.samatcher.info);
  if (args.bench) {
    const b = await page.evaluate(([c, n]) => window.samatcher.bench(c, n), [args.bench, Number(args.iters || 5)]);
    console.log("BENCH " + JSON.stringify(b));
    await browser.close();
    process.exit(0);
  }
  console.log(
    `adapter: ${info.adapter.name || "(unnamed)"} (${info.adapter.backend}, ${info.adapter.device_type}), ` +
      `parameters via ${info.params}, shader-f16 ${info.shader_f16}, subgroups ${info.subgroups}`,
  );

  // 1. The validation table.
  let t = Date.now();
  const v = await page.evaluate((quick) => window.samatcher.validate(quick), !args.whole);
  const secs = ((Date.now() - t) / 1000).toFixed(1);
  fs.writeFileSync(path.join(args.out, "validation.json"), JSON.stringify(v, null, 1));
  const bad = v.rows.filter((r) => r.supported && !r.pass);
  const passFlags = v.rows.filter((r) => !r.supported && r.pass);
  for (const r of bad) console.log(`  FAIL ${r.kernel} ${r.label}: rel ${r.rel_err} (tol ${r.tol}) ${r.note}`);
  const why = {};
  for (const r of v.rows.filter((r) => !r.supported)) why[r.note] = (why[r.note] || 0) + 1;
  for (const [w, n] of Object.entries(why)) console.log(`  not supported (${n}): ${w}`);
  check(
    v.done && bad.length === 0 && passFlags.length === 0 && v.passed > 0,
    `validation table (${v.quick ? "quick" : "whole"}) in the page: ${v.rows.length} cases, ` +
      `${v.passed} passed, ${v.failed} failed, ${v.not_supported} not supported, ${secs} s`,
  );

  // 2. The tiny golden file.
  if (args.golden) {
    t = Date.now();
    const g = await page.evaluate(
      (u) => window.samatcher.runGolden(u + "/tiny_seed7_common.safetensors", u + "/tiny_cosine_seed7.safetensors"),
      args.golden,
    );
    const worst = Math.max(g["output.masks"], g["output.boxes0"], g["output.boxes1"]);
    check(
      worst <= 1e-4,
      `tiny golden in the page: masks ${g["output.masks"].toExponential(2)}, boxes ` +
        `${g["output.boxes0"].toExponential(2)} / ${g["output.boxes1"].toExponential(2)} ` +
        `(max |diff| / max |ref|, bound 1e-4), forward ${g.forward_ms.toFixed(0)} ms`,
    );
  }

  // 3. The page's own flow, through its inputs.
  t = Date.now();
  await page.setInputFiles("#model", args.model);
  await waitIdle("loading the model file", 120000);
  const model = await page.evaluate(() => window.samatcher.model);
  check(model && model.sha256, `model file streamed in and loaded: ${model && model.label}`);
  await page.setInputFiles("#img0", args.img0);
  await page.setInputFiles("#img1", args.img1);
  const runs = [];
  for (let i = 0; i < 2; i++) {
    await page.click("#run");
    await waitIdle("running the pair", 300000);
    runs.push(await page.evaluate(() => window.samatcher.last));
  }
  const res = runs[runs.length - 1];
  fs.writeFileSync(path.join(args.out, "result.json"), JSON.stringify(res, null, 1));
  const cli = JSON.parse(fs.readFileSync(path.join(args.cli, "result.json"), "utf8"));
  let boxDiff = 0;
  for (const k of ["bbox0", "bbox1", "refined_bbox0", "refined_bbox1"]) {
    res[k].forEach((x, i) => (boxDiff = Math.max(boxDiff, Math.abs(x - cli[k][i]))));
  }
  check(boxDiff <= 1e-3, `boxes equal the CLI's covis boxes: max |diff| ${boxDiff.toExponential(2)} px`);
  for (const m of ["mask0.png", "mask1.png"]) {
    const ours = await page.evaluate((n) => window.samatcher.file(n), m);
    fs.writeFileSync(path.join(args.out, m), Buffer.from(ours, "base64"));
    const theirs = fs.readFileSync(path.join(args.cli, m)).toString("base64");
    // Decoded by the browser itself: the pixels, compared.
    const d = await page.evaluate(
      async ([a, b]) => {
        const pixels = async (b64) => {
          const img = new Image();
          img.src = "data:image/png;base64," + b64;
          await img.decode();
          const c = document.createElement("canvas");
          c.width = img.naturalWidth;
          c.height = img.naturalHeight;
          const x = c.getContext("2d");
          x.drawImage(img, 0, 0);
          return { w: c.width, h: c.height, d: x.getImageData(0, 0, c.width, c.height).data };
        };
        const [p, q] = [await pixels(a), await pixels(b)];
        if (p.w !== q.w || p.h !== q.h) return { size: `${p.w}×${p.h} vs ${q.w}×${q.h}` };
        let max = 0;
        let n = 0;
        for (let i = 0; i < p.d.length; i += 4) {
          const e = Math.abs(p.d[i] - q.d[i]);
          max = Math.max(max, e);
          if (e) n++;
        }
        return { max, n, size: `${p.w}×${p.h}` };
      },
      [ours, theirs],
    );
    check(
      d.max !== undefined && d.max <= 1,
      `${m} shown equals the CLI's (${d.size}): max |diff| ${d.max} of 255, ${d.n} pixels differ`,
    );
  }
  const warm = runs[runs.length - 1].timings_ms;
  console.log(
    `page flow: first run ${runs[0].timings_ms.total_ms.toFixed(0)} ms (pipelines compiled), ` +
      `warm ${warm.total_ms.toFixed(0)} ms (embed ${warm.embed_ms.toFixed(0)}, pair ${warm.pair_ms.toFixed(0)})`,
  );

  // 4. The screenshot shows them.
  const shown = await page.evaluate(() =>
    ["overlay", "mask0", "mask1"].map((id) => document.getElementById(id).naturalWidth),
  );
  const shot = path.join(args.out, "page.png");
  await page.locator("#result").screenshot({ path: shot });
  check(
    shown.every((w) => w > 0) && fs.statSync(shot).size > 10000,
    `screenshot ${shot}: overlay and masks shown (widths ${shown.join(", ")})`,
  );
} catch (e) {
  check(false, e.message);
} finally {
  await browser.close();
  log.end();
}
if (failures.length) {
  console.log(`${failures.length} browser check(s) failed (console: ${path.join(args.out, "console.log")})`);
  process.exit(1);
}
console.log("browser checks passed");
