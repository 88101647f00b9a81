#!/usr/bin/env bash
# Installs the lavapipe Vulkan driver if missing (Debian), then runs every test.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  else sudo apt-get update -qq && sudo apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null; fi
fi
cargo test
