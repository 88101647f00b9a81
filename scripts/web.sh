#!/usr/bin/env bash
# The browser page: builds the engine for wasm32-unknown-unknown into web/pkg/ and serves web/
# on 127.0.0.1. `bash scripts/web.sh --build` only builds (any static file server serving web/
# then gives a working page); `--port N` picks the port (default 8123).
set -euo pipefail
cd "$(dirname "$0")/.."
WASM_BINDGEN_VERSION=0.2.130 # = the wasm-bindgen crate version web/Cargo.toml pins
build_only=0
port=8123
while [ $# -gt 0 ]; do
  case "$1" in
    --build) build_only=1 ;;
    --port) port="$2"; shift ;;
    *) echo "usage: bash scripts/web.sh [--build] [--port N]" >&2; exit 2 ;;
  esac
  shift
done
if ! rustup target list --installed 2>/dev/null | grep -qx wasm32-unknown-unknown; then
  echo "== rustup target add wasm32-unknown-unknown"
  rustup target add wasm32-unknown-unknown
fi
if [ "$(wasm-bindgen --version 2>/dev/null)" != "wasm-bindgen $WASM_BINDGEN_VERSION" ]; then
  echo "== cargo install wasm-bindgen-cli $WASM_BINDGEN_VERSION (the JS glue generator, once)"
  # Without its default TLS features (the test runner's downloads): no C build.
  cargo install wasm-bindgen-cli --version "$WASM_BINDGEN_VERSION" --no-default-features \
    --bin wasm-bindgen
fi
echo "== cargo build -p samatcher-web --target wasm32-unknown-unknown --profile web"
cargo build -p samatcher-web --target wasm32-unknown-unknown --profile web
wasm-bindgen --target web --no-typescript --out-dir web/pkg \
  target/wasm32-unknown-unknown/web/samatcher_web.wasm
# The tiny golden files, for the page's golden check (`window.samatcher.runGolden`).
mkdir -p web/pkg/golden
cp tests/data/golden/tiny_seed7_common.safetensors tests/data/golden/tiny_cosine_seed7.safetensors \
  web/pkg/golden/
echo "built web/pkg/ ($(du -sh web/pkg | cut -f1))"
if [ "$build_only" = 1 ]; then
  exit 0
fi
echo "== serving web/ on http://127.0.0.1:$port/ (index.html?demo runs the demo on load; Ctrl-C stops)"
exec python3 -m http.server --bind 127.0.0.1 --directory web "$port"
