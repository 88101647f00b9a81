#!/usr/bin/env bash
# The page's forward vs the native engine on the same adapter: SwiftShader, which Chromium runs
# WebGPU on here and which its package also ships as a native Vulkan driver. Interleaved rounds
# of `samatcher bench --gpu --model random --config configs/CONFIG.json` on SwiftShader's
# Vulkan ICD and the page's bench (the same seeded model, inputs and timing), median forward of
# each. Usage: bash scripts/web-bench.sh [CONFIG (small)] [ROUNDS (3)] [ITERS (5)]
set -euo pipefail
cd "$(dirname "$0")/.."
config=${1:-small}
rounds=${2:-3}
iters=${3:-5}
icd=${SWIFTSHADER_ICD:-/usr/lib/chromium/vk_swiftshader_icd.json}
out=target/web-bench
mkdir -p "$out"
bash scripts/web.sh --build >/dev/null
cargo build --release --bin samatcher
(cd web/test && npm ci --no-audit --no-fund --loglevel=error)
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
python3 -m http.server --bind 127.0.0.1 --directory web "$port" >"$out/http.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
sleep 1
for r in $(seq "$rounds"); do
  VK_ICD_FILENAMES="$icd" target/release/samatcher bench --gpu --model random \
    --config "configs/$config.json" --iters "$iters" --json 2>/dev/null >"$out/native-$r.json"
  node web/test/browser.mjs --url "http://127.0.0.1:$port/index.html" --out "$out" \
    --bench "$config" --iters "$iters" | sed -n 's/^BENCH //p' >"$out/web-$r.json"
  python3 - "$out/native-$r.json" "$out/web-$r.json" "$r" <<'PY'
import json, sys
def find(o, k):
    if isinstance(o, dict):
        if k in o: return o[k]
        for v in o.values():
            x = find(v, k)
            if x is not None: return x
    return None
n = find(json.load(open(sys.argv[1])), "forward_ms_median")
w = json.load(open(sys.argv[2]))["forward_ms_median"]
print(f"round {sys.argv[3]}: native SwiftShader {n:.1f} ms, browser {w:.1f} ms: browser/native {w / n:.2f}x")
PY
done
