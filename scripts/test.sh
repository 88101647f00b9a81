#!/usr/bin/env bash
# Installs the lavapipe Vulkan driver if missing (Debian), then runs every test; then runs the
# GPU test binaries (kernels, golden parity) a second time on the bundled Mesa 26 lavapipe with
# cooperative matrices (tools/mesa-coop: needs libllvm19 and zstd, installed here on Debian).
# SAMATCHER_SKIP_COOP=1 skips that second pass (printed); under CI=true it cannot be skipped
# silently: a failed set-up fails the script.
set -euo pipefail
cd "$(dirname "$0")/.."
as_root() { if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi; }
if ! ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1; then
  as_root apt-get update -qq && as_root apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
fi
cargo test

# --- second pass: mesa-coop lavapipe (cooperative matrices 8x8 f16->f32, SHADER_F16) ---
if [ "${SAMATCHER_SKIP_COOP:-0}" = 1 ]; then
  echo "mesa-coop pass skipped (SAMATCHER_SKIP_COOP=1)"
  exit 0
fi
T0=$(date +%s)
TARBALL=tools/mesa-coop/mesa-coop.tar.zst
SHA=5e1f4040d07e722f1ad3acf8f8ff0a88ea3285e70a1346d882eb05d45c8a1fc2
echo "$SHA  $TARBALL" | sha256sum -c --quiet
if ! ldconfig -p | grep -q 'libLLVM-19.so\|libLLVM.so.19' || ! command -v zstd >/dev/null 2>&1; then
  as_root apt-get update -qq
  as_root apt-get install -y -qq --no-install-recommends libllvm19 zstd libvulkan1 >/dev/null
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
