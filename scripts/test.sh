#!/usr/bin/env bash
# Installs the lavapipe Vulkan driver if missing (Debian), then runs every test: the engine
# (`cargo test`), the C ABI (`cargo test -p samatcher-capi`: header, C example, C++ smoke) and
# the Python package (a fresh venv, `pip install ./python`, pytest).
set -euo pipefail
cd "$(dirname "$0")/.."
apt_install() {
  if [ "$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq "$@" >/dev/null
  else sudo apt-get update -qq && sudo apt-get install -y -qq "$@" >/dev/null; fi
}
if ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  apt_install mesa-vulkan-drivers libvulkan1
fi
if ! command -v c++ >/dev/null 2>&1; then apt_install g++; fi
if ! python3 -c 'import venv, ensurepip' >/dev/null 2>&1; then apt_install python3-venv python3-dev; fi
cargo test
cargo test -p samatcher-capi
# The wheel is built with the test build's profile, reusing its compiled engine.
venv=target/py-venv
rm -rf "$venv"
python3 -m venv "$venv"
"$venv/bin/pip" install -q --disable-pip-version-check pytest numpy
MATURIN_PEP517_ARGS="--profile dev" "$venv/bin/pip" install -q --disable-pip-version-check ./python
SAMATCHER_BIN="$PWD/target/debug/samatcher" "$venv/bin/python" -m pytest -q python/tests
