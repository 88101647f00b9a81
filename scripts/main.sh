#!/usr/bin/env bash
# The main job on whatever adapter exists (lavapipe included): adapter info, every kernel
# validated against its CPU reference, the kernel bench, and the whole model benchmarked with
# seeded random weights at the tiny config (GPU and CPU backends), and the image-pair demo (on
# a real GPU if there is one, else the CPU backend).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  else sudo apt-get update -qq && sudo apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null; fi
fi
cargo build --release
B=target/release/samatcher
$B info
$B validate
$B bench --kernels --iters 3
# --gpu: the GPU path on whatever adapter exists (lavapipe included), next to the CPU backend.
$B bench --model random --iters 3 --gpu
$B demo -o target/demo
