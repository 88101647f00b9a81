#!/usr/bin/env bash
# Installs what a fresh Debian machine lacks (the lavapipe Vulkan driver, a C++ compiler, python3-venv),
# then runs every test: the engine (`cargo test`), the C ABI (`cargo test -p samatcher-capi`: header,
# C example, C++ smoke), the Python package (a fresh venv, `pip install ./python`, pytest), and the GPU
# test binaries (kernels, golden parity) a second time on the bundled Mesa 26 lavapipe with cooperative
# matrices (tools/mesa-coop: needs libllvm19 and zstd, installed here on Debian). Between them, the
# browser pass (scripts/web-test.sh: Debian's chromium and Node.js, installed here if missing) and
# the validation-layer pass (scripts/vk-validation.sh: Debian's vulkan-validationlayers).
# SAMATCHER_SKIP_COOP=1 skips that last pass (printed); a failed set-up fails the script.
set -euo pipefail
cd "$(dirname "$0")/.."
as_root() { if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi; }
apt_install() { as_root apt-get update -qq && as_root apt-get install -y -qq --no-install-recommends "$@" >/dev/null; }
if ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  apt_install mesa-vulkan-drivers libvulkan1
fi
if ! command -v c++ >/dev/null 2>&1; then apt_install g++; fi
if ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then apt_install python3-venv python3-dev; fi
# Mesa's shader disk cache in the build tree: every test process (and every lavapipe) shares the
# pipelines it compiled, whatever HOME is on the machine (an empty cache costs minutes).
export MESA_SHADER_CACHE_DIR="${MESA_SHADER_CACHE_DIR:-$PWD/target/mesa-shader-cache}"
cargo test
# `cargo test` builds only the rlib of capi; its C tests link the cdylib and staticlib.
cargo build -p samatcher-capi
cargo test -p samatcher-capi
# The wheel is built with the test build's profile, reusing its compiled engine where features agree.
venv=target/py-venv
rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/pip" install -q --disable-pip-version-check pytest numpy
MATURIN_PEP517_ARGS="--profile dev" "$venv/bin/pip" install -q --disable-pip-version-check ./python
SAMATCHER_BIN="$PWD/target/debug/samatcher" "$venv/bin/python" -m pytest -q python/tests
# The README's Python snippet as written, with this wheel (tests/readme.rs; skipped in the
# `cargo test` above, which runs before the wheel exists).
SAMATCHER_PYTHON="$PWD/$venv/bin/python" cargo test -q --test readme python_snippet

# --- the browser: the page built for wasm32 and tested in headless Chromium (WebGPU on
# SwiftShader); then the GPU golden tests and the quick validation table on SwiftShader's native
# Vulkan driver (another compiler, subgroup size 4) ---
# (with its recommended packages, fonts among them, as the test was written against)
if ! command -v chromium >/dev/null 2>&1; then
  as_root apt-get update -qq && as_root apt-get install -y -qq chromium >/dev/null
fi
if ! command -v node >/dev/null 2>&1; then apt_install nodejs npm; fi
T0=$(date +%s)
bash scripts/web-test.sh
SS_ICD=/usr/lib/chromium/vk_swiftshader_icd.json
echo "GPU golden tests and the quick validation table on SwiftShader's native Vulkan driver ($SS_ICD)"
VK_ICD_FILENAMES="$SS_ICD" cargo test -q --test golden_gpu
VK_ICD_FILENAMES="$SS_ICD" target/debug/samatcher validate --gpu --quick | tail -1
echo "browser pass: $(( $(date +%s) - T0 )) s"

# --- the GPU tests once under the Khronos validation layer (synchronization validation on) ---
if [ ! -f /usr/share/vulkan/explicit_layer.d/VkLayer_khronos_validation.json ]; then
  apt_install vulkan-validationlayers
fi
T0=$(date +%s)
bash scripts/vk-validation.sh
echo "validation-layer pass: $(( $(date +%s) - T0 )) s"

# --- last pass: mesa-coop lavapipe (cooperative matrices 8x8 f16->f32, SHADER_F16) ---
if [ "${SAMATCHER_SKIP_COOP:-0}" = 1 ]; then
  echo "mesa-coop pass skipped (SAMATCHER_SKIP_COOP=1)"
  exit 0
fi
T0=$(date +%s)
TARBALL=tools/mesa-coop/mesa-coop.tar.zst
SHA=5e1f4040d07e722f1ad3acf8f8ff0a88ea3285e70a1346d882eb05d45c8a1fc2
echo "$SHA  $TARBALL" | sha256sum -c --quiet
if ! ldconfig -p | grep -q 'libLLVM-19.so\|libLLVM.so.19' || ! command -v zstd >/dev/null 2>&1; then
  apt_install libllvm19 zstd libvulkan1
fi
DEST=target/mesa-coop
if [ ! -f "$DEST/.sha256" ] || [ "$(cat "$DEST/.sha256")" != "$SHA" ]; then
  rm -rf "$DEST" && mkdir -p "$DEST"
  tar -C "$DEST" --zstd -xf "$TARBALL"
  echo "$SHA" > "$DEST/.sha256"
fi
ICD="$PWD/$DEST/mesa-coop/lvp.json"
echo "GPU tests again on mesa-coop lavapipe ($ICD)"
VK_ICD_FILENAMES="$ICD" SAMATCHER_EXPECT_COOP=1 cargo test --test kernels_gpu --test golden_gpu
echo "mesa-coop pass: $(( $(date +%s) - T0 )) s"
