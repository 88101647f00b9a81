#!/usr/bin/env bash
# One prepared GPU benchmark: every number of the performance section from one command.
#
#   bash scripts/gpu-bench.sh OUTDIR [--allow-cpu] [--config C.json] [--quick] [--iters N] [--pack F.tar.gz]
#   bash scripts/gpu-bench.sh --bundle DIR    # a copy that runs on a machine without a toolchain
#
# Builds the release binary if needed (or uses $SAMATCHER_BIN), refuses to run on a CPU adapter
# (llvmpipe, ...) unless --allow-cpu, then writes into OUTDIR (and with --pack also packs it
# into one archive, summary.md beside it):
#   info.json          adapters, the chosen one, features, limits
#   validate.json      every kernel vs. the CPU reference (--full shapes unless --quick)
#   kernels.json       kernel bench with GFLOP/s, GB/s, % of peak (--full-shapes unless --quick)
#   model-<p>.json     the whole model, random weights, official full config (or --config),
#                      per precision / GEMM variant the binary supports (detected: `--precision`
#                      in `bench --help`, variants from the SAMATCHER_GEMM error message), and
#                      per forced attention variant (model-<p>-attn-<v>.json: scalar, simt,
#                      coop from the SAMATCHER_ATTN error message; coop where the GPU has it;
#                      subgroup, the CPU adapters' kernel, only with --allow-cpu)
#   cold-<n>.json      two fresh processes on an empty pipeline cache: first (cold) and second
#                      (cache warm) process start -> first result, first vs warm forward
#   collection.json    8 images, 24 pairs: embeddings + pair steps vs the per-pair path, and the
#                      pair step in batches of 1, 2, 4, 8 (what `--pair-batch auto` chooses from)
#   summary.md         one page: pair latency, stages, top kernels, % of peak, cold start
#   *.log              each command's human-readable output (stderr)
# Target: < 8 minutes on an H100. Exit status non-zero when any step failed (the summary says
# which); a missing GPU is a loud failure before anything runs.
#
# --bundle DIR writes DIR/samatcher (the stripped release binary), DIR/gpu-bench.sh (this
# script), DIR/commit and, where apt works, DIR/debs/ (the Vulkan loader and the GL vendor
# libraries a bare NVIDIA machine's driver needs); `bash DIR/gpu-bench.sh OUT` then runs there
# with the bundled binary, unpacking the loader first (as root) when the machine has none and
# pointing it at the NVIDIA driver's ICD when none is registered.
set -uo pipefail

usage() { sed -n '2,30p' "$0" >&2; exit 2; }
HERE="$(cd "$(dirname "$0")" && pwd)"
OUT="" ALLOW_CPU=0 CONFIG="" QUICK=0 ITERS=5 PACK="" BUNDLE=""
while [ $# -gt 0 ]; do
  case "$1" in
    --bundle) BUNDLE="${2:?--bundle needs a folder}"; shift ;;
    --pack) PACK="${2:?--pack needs a file name}"; shift ;;
    --allow-cpu) ALLOW_CPU=1 ;;
    --config) CONFIG="${2:?--config needs a file}"; shift ;;
    --quick) QUICK=1 ;;
    --iters) ITERS="${2:?--iters needs a number}"; shift ;;
    -h|--help) usage ;;
    -*) echo "gpu-bench: unknown option $1" >&2; usage ;;
    *) [ -z "$OUT" ] || usage; OUT="$1" ;;
  esac
  shift
done
ROOT="$(cd "$HERE/.." && pwd)"

if [ -n "$BUNDLE" ]; then
  [ -f "$ROOT/Cargo.toml" ] || { echo "gpu-bench: FAILED: --bundle runs in the repository" >&2; exit 1; }
  mkdir -p "$BUNDLE/debs" || exit 1
  BIN="${SAMATCHER_BIN:-}"
  if [ -z "$BIN" ]; then
    (cd "$ROOT" && cargo build --release --bin samatcher) || { echo "gpu-bench: FAILED: release build" >&2; exit 1; }
    BIN="${CARGO_TARGET_DIR:-$ROOT/target}/release/samatcher"
  fi
  strip -o "$BUNDLE/samatcher" "$BIN" 2>/dev/null || cp "$BIN" "$BUNDLE/samatcher"
  cp "$0" "$BUNDLE/gpu-bench.sh"
  git -C "$ROOT" rev-parse HEAD >"$BUNDLE/commit" 2>/dev/null || echo unknown >"$BUNDLE/commit"
  if command -v apt-get >/dev/null && ! ls "$BUNDLE"/debs/libvulkan1_*.deb >/dev/null 2>&1; then
    o=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/gpu-bench-apt)
    mkdir -p /tmp/gpu-bench-apt/partial
    apt-get "${o[@]}" update -qq && (cd "$BUNDLE/debs" &&
      apt-get "${o[@]}" download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2) ||
      echo "gpu-bench: WARNING: no loader packages fetched (the target machine then needs libvulkan1)" >&2
  fi
  du -sh "$BUNDLE" >&2
  echo "gpu-bench: bundle of $(cat "$BUNDLE/commit") in $BUNDLE: run 'bash $BUNDLE/gpu-bench.sh OUTDIR' on the GPU machine" >&2
  exit 0
fi

[ -n "$OUT" ] || usage
command -v python3 >/dev/null || { echo "gpu-bench: FAILED: python3 is needed to read the JSON reports" >&2; exit 1; }
mkdir -p "$OUT" || exit 1
OUT="$(cd "$OUT" && pwd)"
T0=$(date +%s)

# A bundle (--bundle): its binary, and the machine's Vulkan loader and driver made findable.
if [ -x "$HERE/samatcher" ] && [ -z "${SAMATCHER_BIN:-}" ]; then
  SAMATCHER_BIN="$HERE/samatcher"
  echo "gpu-bench: bundled binary of commit $(cat "$HERE/commit" 2>/dev/null || echo unknown)" >&2
  if ! ldconfig -p 2>/dev/null | grep 'libvulkan\.so\.1' >/dev/null; then  # (not -q: under pipefail an early exit reads as a failure)
    n=0
    for f in "$HERE"/debs/*.deb; do [ -e "$f" ] && dpkg -x "$f" / && n=$((n + 1)); done
    ldconfig 2>/dev/null
    echo "gpu-bench: unpacked $n loader packages" >&2
  fi
  if [ -z "${VK_DRIVER_FILES:-}${VK_ICD_FILENAMES:-}" ]; then
    for j in /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json /usr/share/vulkan/icd.d/nvidia_icd.json /etc/vulkan/icd.d/nvidia_icd.json; do
      if [ -e "$j" ]; then export VK_DRIVER_FILES="$j"; break; fi
    done
  fi
  e=/usr/local/nvidia/share/glvnd/egl_vendor.d/10_nvidia.json
  [ -e "$e" ] && export __EGL_VENDOR_LIBRARY_FILENAMES="$e"
fi
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,clocks.max.sm,memory.total --format=csv >"$OUT/nvidia-smi.csv" 2>&1

BIN="${SAMATCHER_BIN:-$ROOT/target/release/samatcher}"
if [ -z "${SAMATCHER_BIN:-}" ]; then
  # Rebuild when the binary is missing or older than any source it is built from.
  if [ ! -x "$BIN" ] || [ -n "$(find "$ROOT/src" "$ROOT/shaders" "$ROOT/Cargo.toml" "$ROOT/configs" -newer "$BIN" -print -quit)" ]; then
    echo "gpu-bench: building the release binary" >&2
    (cd "$ROOT" && cargo build --release --bin samatcher) || { echo "gpu-bench: FAILED: release build" >&2; exit 1; }
  fi
fi
[ -x "$BIN" ] || { echo "gpu-bench: FAILED: no binary at $BIN" >&2; exit 1; }

FAILED=()
step() { # step NAME OUTFILE -- command...: stdout to OUTFILE, stderr to NAME.log
  local name="$1" file="$2"; shift 3
  local t=$(date +%s)
  echo "gpu-bench: $name ..." >&2
  "$@" >"$file" 2>"$OUT/$name.log"
  local rc=$?
  echo "gpu-bench: $name: exit $rc, $(( $(date +%s) - t )) s" >&2
  if [ $rc -ne 0 ]; then FAILED+=("$name (exit $rc, see $name.log)"); tail -5 "$OUT/$name.log" >&2; fi
  return $rc
}

# 1. The adapter: a GPU, or a loud failure.
step info "$OUT/info.json" -- "$BIN" info --json
KIND=$(python3 -c 'import json,sys; c=json.load(open(sys.argv[1])).get("chosen"); print(c["adapter"]["device_type"] if c else "none")' "$OUT/info.json" 2>/dev/null || echo none)
NAME=$(python3 -c 'import json,sys; c=json.load(open(sys.argv[1])).get("chosen"); print(c["adapter"]["name"] if c else "")' "$OUT/info.json" 2>/dev/null || echo "")
case "$KIND" in
  none) echo "gpu-bench: FAILED: no adapter opens (see $OUT/info.log and info.json)" >&2; exit 1 ;;
  Cpu) if [ $ALLOW_CPU -eq 0 ]; then
         echo "gpu-bench: FAILED: the chosen adapter '$NAME' is a CPU adapter, not a GPU (install the GPU's Vulkan driver, pick it with --adapter/SAMATCHER_ADAPTER, or pass --allow-cpu to measure it anyway)" >&2
         exit 1
       fi
       echo "gpu-bench: WARNING: CPU adapter '$NAME' (--allow-cpu)" >&2 ;;
esac
echo "gpu-bench: adapter '$NAME' ($KIND)" >&2

FULL_V=(--full) FULL_K=(--full-shapes)
[ $QUICK -eq 1 ] && FULL_V=() FULL_K=()
if [ -n "$CONFIG" ]; then MODEL=(--model random --config "$CONFIG"); else MODEL=(--model random --full); fi
# The GPU path whatever the adapter (--allow-cpu: a CPU adapter; the binary's default would run
# the model bench on the CPU backend there); older binaries without --gpu always ran it on the GPU.
"$BIN" bench --help 2>/dev/null | grep -q -- '--gpu' && MODEL+=(--gpu)

# 2. Kernels.
step validate "$OUT/validate.json" -- "$BIN" validate ${FULL_V[@]+"${FULL_V[@]}"} --json
step kernels "$OUT/kernels.json" -- "$BIN" bench --kernels ${FULL_K[@]+"${FULL_K[@]}"} --iters "$ITERS" --json

# 3. The model, per precision and GEMM variant the binary has.
VARIANTS=$(SAMATCHER_GEMM=__list__ "$BIN" info 2>&1 | sed -n 's/.*valid: \([^)]*\)).*/\1/p' | tr -d ' ' | tr ',' ' ')
ATTN_VARIANTS=$(SAMATCHER_ATTN=__list__ "$BIN" info 2>&1 | sed -n 's/.*SAMATCHER_ATTN; valid: \([^)]*\)).*/\1/p' | tr -d ' ' | tr ',' ' ')
COOP_OK=$(python3 -c 'import json,sys; c=json.load(open(sys.argv[1])).get("chosen") or {}; print(1 if c.get("cooperative_matrix") and c.get("shader_f16") else 0)' "$OUT/info.json" 2>/dev/null || echo 0)
PRECISIONS="f32"
"$BIN" bench --help 2>/dev/null | grep -q -- '--precision' && PRECISIONS="f32 f16"
for p in $PRECISIONS; do
  PFLAG=()
  [ "$p" != f32 ] && PFLAG=(--precision "$p")
  step "model-$p" "$OUT/model-$p.json" -- "$BIN" bench "${MODEL[@]}" ${PFLAG[@]+"${PFLAG[@]}"} --no-cpu --iters "$ITERS" --json
  # Cooperative matrices on and off: force each GEMM variant whose name says coop, and a SIMT one.
  for v in $VARIANTS; do
    case "$v" in
      *coop*)
        [ "$COOP_OK" != 1 ] && { echo "gpu-bench: gemm $v: not supported here (no cooperative matrices / f16)" >&2; continue; }
        SAMATCHER_GEMM="$v" step "model-$p-gemm-$v" "$OUT/model-$p-gemm-$v.json" -- "$BIN" bench "${MODEL[@]}" ${PFLAG[@]+"${PFLAG[@]}"} --no-cpu --iters "$ITERS" --json ;;
    esac
  done
  # Each attention variant forced (the automatic choice is in model-<p>.json).
  for v in $ATTN_VARIANTS; do
    [ "$v" = coop ] && [ "$COOP_OK" != 1 ] && { echo "gpu-bench: attention coop: not supported here (no cooperative matrices / f16)" >&2; continue; }
    # The subgroup kernel is for CPU adapters (8-lane subgroups); a GPU would run scalar.
    [ "$v" = subgroup ] && [ $ALLOW_CPU -eq 0 ] && { echo "gpu-bench: attention subgroup: CPU adapters only, skipped" >&2; continue; }
    SAMATCHER_ATTN="$v" step "model-$p-attn-$v" "$OUT/model-$p-attn-$v.json" -- "$BIN" bench "${MODEL[@]}" ${PFLAG[@]+"${PFLAG[@]}"} --no-cpu --iters "$ITERS" --json
  done
done

# 4. Cold start: two fresh processes on an empty pipeline cache.
PC="$OUT/pipeline-cache"
rm -rf "$PC"
for n in 1 2; do
  SAMATCHER_PIPELINE_CACHE="$PC" step "cold-$n" "$OUT/cold-$n.json" -- "$BIN" bench "${MODEL[@]}" --no-cpu --iters 3 --json
done

# 5. A collection: per-image embeddings, pair steps, pair batches (binaries that have them).
if "$BIN" bench --help 2>/dev/null | grep -q -- '--collection'; then
  step collection "$OUT/collection.json" -- "$BIN" bench "${MODEL[@]}" --collection 8 --pairs-per-image 3 --json
fi

# 6. The one-page summary.
python3 - "$OUT" "$(( $(date +%s) - T0 ))" "${FAILED[@]+"${FAILED[@]}"}" <<'PY' >"$OUT/summary.md"
import json, os, sys
out, secs, failed = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
def load(n):
    try:
        with open(os.path.join(out, n)) as f:
            return json.load(f)
    except Exception:
        return None
def pct(v):
    return "-" if v is None else f"{v:.1f}"
info = load("info.json") or {}
ch = (info.get("chosen") or {})
ad = ch.get("adapter", {})
print(f"# samatcher GPU benchmark\n")
print(f"adapter: **{ad.get('name','?')}** ({ad.get('backend','?')}, {ad.get('device_type','?')}), driver `{ad.get('driver','?')}`; "
      f"f16 {ch.get('shader_f16')}, subgroups {ch.get('subgroups')} ({ch.get('subgroup_min_size')}..{ch.get('subgroup_max_size')}), timestamps {ch.get('timestamps')}; script wall time {secs} s\n")
if failed:
    print("**FAILED steps:** " + "; ".join(failed) + "\n")
v = load("validate.json")
if v:
    cases = v.get("cases", [])
    run = [c for c in cases if c.get("supported", True)]
    errs = [c["rel_err"] for c in run if isinstance(c.get("rel_err"), (int, float)) and c["rel_err"] == c["rel_err"]]
    worst = f"{max(errs):.2e}" if errs else "-"
    print(f"validate: {sum(1 for c in run if c.get('pass'))}/{len(run)} kernel cases pass, {len(cases) - len(run)} not supported here "
          f"(worst rel. error {worst})\n")
    bad = [c for c in run if not c.get("pass")]
    for c in bad[:10]:
        print(f"- FAILED {c.get('kernel')} {c.get('label')}: rel {c.get('rel_err')} (tol {c.get('tol')}) {c.get('note', '')}")
    if bad:
        print()
models = sorted(f for f in os.listdir(out) if f.startswith("model-") and f.endswith(".json"))
peak = None
print("## Pair latency (random weights)\n")
print("| run | image | forward median ms | min ms | first forward s | weights MB | peak tensors MB | GFLOP/s at the median | % peak FLOP |")
print("|---|---|---|---|---|---|---|---|---|")
for f in models:
    m = load(f)
    if not m: continue
    peak = peak or m.get("peak")
    g = m["model"]["gpu"]; t = g["profile"]["total"]
    print(f"| {f[6:-5]} | {m['model']['image_size']}² | {g['forward_ms_median']:.1f} | {min(g['forward_ms_all']):.1f} | {g['first_forward_s']:.2f} | "
          f"{g['weights_bytes']/1e6:.0f} | {g['peak_tensor_bytes']/1e6:.0f} | {t['flops']/1e9/max(g['forward_ms_median'],1e-9)*1e3:.1f} | "
          f"{pct(100*t['flops']/(g['forward_ms_median']*1e-3)/(m['peak']['tflops']*1e12) if m.get('peak') else None)} |")
if peak:
    print(f"\npeak used for %: {peak['tflops']} TFLOP/s f32, {peak['gbs']} GB/s ({peak['source']})")
else:
    print("\npeak: unknown for this adapter (pass --peak-tflops/--peak-gbs to `samatcher bench`)")
# The automatic choices' runs first (f32, then f16), else whatever ran.
main = next((f for f in ("model-f32.json", "model-f16.json") if f in models), models[0] if models else None)
m = load(main) if main else None
if m:
    p = m["model"]["gpu"]["profile"]
    tot = p["total"]["ms"] or 1
    print(f"\n## Stages and top kernels ({main[6:-5]}, one profiled forward, {p['source']}, {p['total']['dispatches']} dispatches)\n")
    print("| stage | ms | GFLOP/s | GB/s | %FLOP | %BW |\n|---|---|---|---|---|---|")
    for r in p["stages"]:
        print(f"| {r['name']} | {r['ms']:.2f} | {r['gflops']:.1f} | {r['gbps']:.1f} | {pct(r['pct_peak_flops'])} | {pct(r['pct_peak_bw'])} |")
    print("\n| kernel | ms | share | dispatches | GFLOP/s | GB/s | %FLOP | %BW |\n|---|---|---|---|---|---|---|---|")
    for r in p["kernels"][:12]:
        print(f"| {r['name']} | {r['ms']:.2f} | {100*r['ms']/tot:.1f} % | {r['dispatches']} | {r['gflops']:.1f} | {r['gbps']:.1f} | {pct(r['pct_peak_flops'] if r['flops'] else None)} | {pct(r['pct_peak_bw'])} |")
k = load("kernels.json")
if k and k.get("kernels"):
    rows = sorted(k["kernels"], key=lambda r: -r["gflops"])[:10]
    print("\n## Kernel bench: fastest cases by GFLOP/s\n\n| kernel | shape | median ms | GFLOP/s | GB/s | %FLOP | %BW |\n|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['kernel']} | {r['label']} | {r['median_ms']:.3f} | {r['gflops']:.1f} | {r['gbps']:.1f} | {pct(r['pct_peak_flops'])} | {pct(r['pct_peak_bw'])} |")
if k and k.get("kernels"):
    att = [r for r in k["kernels"] if r["kernel"] == "attention"]
    if att:
        print("\n## Attention by variant (kernel bench; unprefixed rows: the automatic choice)\n\n| shape | median ms | GFLOP/s | %FLOP |\n|---|---|---|---|")
        for r in att:
            print(f"| {r['label']} | {r['median_ms']:.3f} | {r['gflops']:.1f} | {pct(r['pct_peak_flops'])} |")
c = load("collection.json")
if c:
    print(f"\n## Collection ({c['images']} images, {c['pairs']} pairs, {c['image_size']}²)\n")
    print(f"per-pair path {c['per_pair_s']*1e3:.1f} ms, embedding {c['embed_s_per_image']*1e3:.1f} ms per image, "
          f"pair step {c['pair_step_s']*1e3:.1f} ms ({100*c['pair_step_share']:.1f} % of a pair); speed-up "
          f"{c['speedup_measured']:.2f}× (ideal {c['speedup_ideal']:.2f}×), max |Δ logit| {c['max_abs_logit_diff']:g}\n")
    print("| pair batch | ms per pair | pairs/s | max abs Δ logit vs one by one |\n|---|---|---|---|")
    for b in c.get("pair_batches", []):
        print(f"| {b['pair_batch']} | {b['pair_step_s']*1e3:.1f} | {b['pairs_per_s']:.2f} | {b['max_abs_logit_diff']:g} |")
print("\n## Cold start (fresh processes, empty pipeline cache first)\n\n| process | cache | load s (pipelines created at load) | process start → first result s | first forward s | first / warm |\n|---|---|---|---|---|---|")
for n in (1, 2):
    c = load(f"cold-{n}.json")
    if c:
        g = c["model"]["gpu"]
        pre = g.get("precompile")
        pre_s = f"{pre['pipelines']} in {pre['seconds']:.2f} s on {pre['threads']} threads" if pre else "none"
        print(f"| {n} | {g['pipeline_cache_line']} | {g['load_s']:.2f} ({pre_s}) | {g['process_start_to_first_result_s']:.2f} | {g['first_forward_s']:.2f} | {g['first_over_warm']:.2f}× |")
PY
echo "gpu-bench: wrote $OUT/summary.md ($(( $(date +%s) - T0 )) s)" >&2
if [ -n "$PACK" ]; then
  tar -C "$(dirname "$OUT")" --exclude="$(basename "$OUT")/pipeline-cache" -czf "$PACK" "$(basename "$OUT")" &&
    cp "$OUT/summary.md" "$(dirname "$PACK")/summary.md" 2>/dev/null
  echo "gpu-bench: packed into $PACK" >&2
fi
if [ ${#FAILED[@]} -gt 0 ]; then
  printf 'gpu-bench: FAILED: %s\n' "${FAILED[@]}" >&2
  exit 1
fi
