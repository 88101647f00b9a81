#!/usr/bin/env bash
# Keeps a copy of the working tree small for a remote run (a machine that receives the tree
# under a size cap and only runs `scripts/gpu-bench.sh` from a bundle, which needs no test data):
#
#   bash scripts/slim-tree.sh size      # what a copy holds: tracked + untracked-not-ignored + .dev
#   bash scripts/slim-tree.sh hide      # the test data untracked and ignored (still on disk)
#   bash scripts/slim-tree.sh restore   # undo `hide` (always before committing)
#
# With a bundle: `bash scripts/gpu-bench.sh --bundle .dev`, `hide`, run
# `bash .dev/gpu-bench.sh OUT/gpu-bench --pack OUT/gpu-bench.tar.gz` there, then `restore`.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
cd "$ROOT"
DEV=.dev
LIMIT=$(( ${SLIM_LIMIT_MIB:-64} * 1024 * 1024 ))  # the cap (MiB), SLIM_LIMIT_MIB
# Tracked data a bench run does not need (the tests' inputs; gpu-bench uses random weights).
HIDE=(tests/data tools/mesa-coop examples/images)
EXCLUDE=.git/info/exclude
MARK="# slim-tree hide (run: bash scripts/slim-tree.sh restore)"

travel_bytes() {
  local t=0 s
  while IFS= read -r -d '' f; do
    [ -f "$f" ] && { s=$(stat -c %s "$f"); t=$((t + s)); }
  done < <(git ls-files -z --cached --others --exclude-standard)
  if [ -d "$DEV" ]; then s=$(du -sb "$DEV" | cut -f1); t=$((t + s)); fi
  echo "$t"
}

case "${1:-}" in
  hide)
    mkdir -p "$(dirname "$EXCLUDE")"
    touch "$EXCLUDE"
    if grep -qxF "$MARK" "$EXCLUDE"; then
      echo "slim-tree: already hidden; copy size $(( $(travel_bytes) / 1048576 )) MiB" >&2
      exit 0
    fi
    if [ -n "$(git diff --cached --name-only)" ]; then
      echo "slim-tree: FAILED: staged changes present; commit or unstage them first (restore resets the index of the hidden paths)" >&2
      exit 1
    fi
    echo "$MARK" >>"$EXCLUDE"
    for p in "${HIDE[@]}"; do echo "/$p/" >>"$EXCLUDE"; done
    git rm -r -q --cached -- "${HIDE[@]}"
    echo "slim-tree: hidden ${HIDE[*]} (still on disk); copy size $(( $(travel_bytes) / 1048576 )) MiB. Run 'restore' afterwards." >&2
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
      echo "slim-tree: FAILED: ${HIDE[*]} differ from HEAD after restore:" >&2
      git status --short -- "${HIDE[@]}" | head >&2
      exit 1
    fi
    echo "slim-tree: restored ${HIDE[*]}" >&2
    ;;
  size)
    b=$(travel_bytes)
    echo "$(( b / 1048576 )) MiB in a copy (cap $(( LIMIT / 1048576 )) MiB)"
    [ "$b" -le "$LIMIT" ]
    ;;
  *)
    sed -n '2,10p' "$0" >&2
    exit 2
    ;;
esac
