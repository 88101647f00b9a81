#!/usr/bin/env bash
# The browser test (README, "In the browser"): builds the page (scripts/web.sh --build), serves
# web/ on 127.0.0.1 and drives headless Chromium with WebGPU on SwiftShader through
# web/test/browser.mjs: the validation table in the page, the tiny golden file, the page's own
# flow against the CLI's covis on the same model and images, a screenshot. Needs Debian's
# chromium and Node.js (npm installs the pinned playwright-core, no browser download).
# `--whole` runs the whole validation table instead of the quick one. Output: target/web-test/.
set -euo pipefail
cd "$(dirname "$0")/.."
whole=()
[ "${1:-}" = "--whole" ] && whole=(--whole)
out=target/web-test
rm -rf "$out"
mkdir -p "$out"
bash scripts/web.sh --build
# The CLI side: the test build's binary (`cargo test` made it; SAMATCHER_BIN overrides).
bin=${SAMATCHER_BIN:-target/debug/samatcher}
[ -n "${SAMATCHER_BIN:-}" ] || cargo build --bin samatcher
# The same model file for the page and the CLI: the seeded random tiny model.
"$bin" bench --cpu-only --model random --iters 1 --write-model "$out/tiny-random.safetensors" >/dev/null
img0=examples/images/slambook_1.png
img1=examples/images/slambook_3.png
"$bin" covis --cpu --model "$out/tiny-random.safetensors" -o "$out/cli" "$img0" "$img1" >/dev/null
(cd web/test && npm ci --no-audit --no-fund --loglevel=error)
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
python3 -m http.server --bind 127.0.0.1 --directory web "$port" >"$out/http.log" 2>&1 &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
python3 - "$port" <<'PY'
import sys, time, urllib.request
for _ in range(100):
    try:
        urllib.request.urlopen(f"http://127.0.0.1:{sys.argv[1]}/index.html", timeout=1)
        break
    except OSError:
        time.sleep(0.1)
else:
    sys.exit("the page server did not start")
PY
node web/test/browser.mjs --url "http://127.0.0.1:$port/index.html" \
  --golden "http://127.0.0.1:$port/pkg/golden" \
  --model "$out/tiny-random.safetensors" --cli "$out/cli" --img0 "$img0" --img1 "$img1" \
  --out "$out/browser" "${whole[@]}"
