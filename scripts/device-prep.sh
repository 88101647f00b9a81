#!/usr/bin/env bash
# Prepares a run of scripts/gpu-bench.sh on a lent device machine (the workplace's `device`
# tool: a bare x86-64 machine with an NVIDIA GPU and its driver, but no Rust toolchain, no
# Vulkan loader, no network, and a 64 MiB limit on the working tree that travels).
#
#   bash scripts/device-prep.sh prepare   # .dev/: stripped release binary + Vulkan loader .debs
#   bash scripts/device-prep.sh hide      # test data untracked + ignored, so the tree fits
#   bash scripts/device-prep.sh size      # what would travel (tracked + untracked-not-ignored + .dev)
#   bash scripts/device-prep.sh restore   # undo `hide` (always do this before committing)
#
# Then one device call: command `bash scripts/device-run.sh`, carry [".dev"], timeout_s 560
# (gpu-bench's own target is < 8 minutes on an H100). The results come back as
# $OUT/gpu-bench.tar.gz plus $OUT/summary.md.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
DEV=.dev
LIMIT=$((64 * 1024 * 1024))
# Tracked data the device run does not need (the tests' inputs; gpu-bench uses random weights).
HIDE=(tests/data tools/mesa-coop examples/images)
EXCLUDE=.git/info/exclude
MARK="# device-prep hide (run: bash scripts/device-prep.sh restore)"

travel_bytes() {
  local t=0 s
  while IFS= read -r -d '' f; do
    [ -f "$f" ] && { s=$(stat -c %s "$f"); t=$((t + s)); }
  done < <(git ls-files -z --cached --others --exclude-standard)
  if [ -d "$DEV" ]; then s=$(du -sb "$DEV" | cut -f1); t=$((t + s)); fi
  echo "$t"
}

case "${1:-}" in
  prepare)
    if [ -n "$(git status --porcelain -- src shaders Cargo.toml Cargo.lock)" ]; then
      echo "device-prep: note: uncommitted changes in src/shaders are built in" >&2
    fi
    cargo build --release --bin samatcher
    mkdir -p "$DEV/gl"
    BIN="${CARGO_TARGET_DIR:-target}/release/samatcher"
    # The release profile strips already (Cargo.toml); strip again for binaries built with an
    # older profile or under CARGO_PROFILE_RELEASE_* overrides.
    strip -o "$DEV/samatcher" "$BIN"
    git rev-parse HEAD >"$DEV/commit"
    if ! ls "$DEV"/gl/libvulkan1_*.deb >/dev/null 2>&1; then
      # The device README's loader set (Vulkan needs libvulkan1; the NVIDIA ICD lives in
      # libGLX_nvidia, which wants the glvnd libraries).
      o=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64)
      mkdir -p /tmp/amd64/partial
      apt-get "${o[@]}" update -qq
      (cd "$DEV/gl" && apt-get "${o[@]}" download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2)
    fi
    ls -la "$DEV" "$DEV/gl"
    echo "device-prep: binary of $(cat "$DEV/commit"); travel size now $(( $(travel_bytes) / 1048576 )) MiB (limit 64; 'hide' if over)" >&2
    ;;
  hide)
    mkdir -p "$(dirname "$EXCLUDE")"
    touch "$EXCLUDE"
    if grep -qxF "$MARK" "$EXCLUDE"; then
      echo "device-prep: already hidden; travel size $(( $(travel_bytes) / 1048576 )) MiB" >&2
      exit 0
    fi
    if [ -n "$(git diff --cached --name-only)" ]; then
      echo "device-prep: FAILED: staged changes present; commit or unstage them first (restore resets the index of the hidden paths)" >&2
      exit 1
    fi
    echo "$MARK" >>"$EXCLUDE"
    for p in "${HIDE[@]}"; do echo "/$p/" >>"$EXCLUDE"; done
    git rm -r -q --cached -- "${HIDE[@]}"
    echo "device-prep: hidden ${HIDE[*]} (still on disk); travel size $(( $(travel_bytes) / 1048576 )) MiB. Run 'restore' afterwards." >&2
    ;;
  restore)
    git reset -q -- "${HIDE[@]}"
    if [ -f "$EXCLUDE" ] && grep -qxF "$MARK" "$EXCLUDE"; then
      python3 - "$EXCLUDE" "$MARK" "${HIDE[@]}" <<'PY'
import sys
path, mark, *hide = sys.argv[1:]
drop = {mark} | {f"/{p}/" for p in hide}
lines = [l for l in open(path).read().splitlines() if l not in drop]
open(path, "w").write("".join(l + "\n" for l in lines))
PY
    fi
    if [ -n "$(git status --porcelain -- "${HIDE[@]}")" ]; then
      echo "device-prep: FAILED: ${HIDE[*]} differ from HEAD after restore:" >&2
      git status --short -- "${HIDE[@]}" | head >&2
      exit 1
    fi
    echo "device-prep: restored ${HIDE[*]}" >&2
    ;;
  size)
    b=$(travel_bytes)
    echo "$(( b / 1048576 )) MiB would travel (limit 64 MiB)"
    [ "$b" -le "$LIMIT" ]
    ;;
  *)
    sed -n '2,14p' "$0" >&2
    exit 2
    ;;
esac
