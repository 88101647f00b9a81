#!/usr/bin/env bash
# The GPU golden and kernel tests under the Khronos Vulkan validation layer (Debian's
# vulkan-validationlayers) with synchronization validation on: every message the layer reports
# (errors and warnings) goes to a log file, and a non-empty log fails the run. First a self-test
# proves the wiring: with the layer's best-practices checks on, `samatcher info` must produce a
# message in the log (it always does: the loader enables a deprecated extension), else the check
# could not see one. Run by scripts/test.sh; needs the test build (`cargo test` made it).
set -euo pipefail
cd "$(dirname "$0")/.."
dir="$PWD/target/vk-validation"
rm -rf "$dir"
mkdir -p "$dir"
settings() { # $1 = file, $2 = log, $3 = enables
  cat >"$1" <<EOS
khronos_validation.debug_action = VK_DBG_LAYER_ACTION_LOG_MSG
khronos_validation.log_filename = $2
khronos_validation.report_flags = error,warn
khronos_validation.enables = $3
EOS
}
export VK_INSTANCE_LAYERS=VK_LAYER_KHRONOS_validation
settings "$dir/self-test.txt" "$dir/self-test.log" VK_VALIDATION_FEATURE_ENABLE_BEST_PRACTICES_EXT
VK_LAYER_SETTINGS_PATH="$dir/self-test.txt" target/debug/samatcher info >/dev/null 2>&1 || true
if [ ! -s "$dir/self-test.log" ]; then
  echo "validation layer: the self-test logged no message: the layer did not load or its log is not wired" >&2
  exit 1
fi
echo "validation layer self-test: $(grep -c 'msgNum' "$dir/self-test.log") message(s) caught, as expected"
settings "$dir/sync.txt" "$dir/messages.log" VK_VALIDATION_FEATURE_ENABLE_SYNCHRONIZATION_VALIDATION_EXT
VK_LAYER_SETTINGS_PATH="$dir/sync.txt" cargo test -q --test golden_gpu --test kernels_gpu
if [ -s "$dir/messages.log" ]; then
  echo "validation layer: $(grep -c 'msgNum' "$dir/messages.log") message(s) (the first below; all in $dir/messages.log):" >&2
  head -c 4000 "$dir/messages.log" >&2
  exit 1
fi
echo "validation layer (synchronization validation on): golden and kernel GPU tests, 0 messages"
