#!/usr/bin/env bash
# Side-by-side CPU benchmark: samatcher's CPU backend vs the official PyTorch forward, same
# seeded full-config weights (1024², Hiera-L, fp32), same inputs, runs interleaved
# (ours, PyTorch, ours, PyTorch, ...) at 1 and 2 threads.
#
#   scripts/bench_pytorch.sh /path/to/SAMatcher-clone [REPEATS]
#
# Needs: a clone of https://github.com/TwSphinx54/SAMatcher (the official code: not copied
# here), python3 with venv, and network access to PyPI for the first run. The venv lives in
# $VENV (default /work/venv-torch, outside the repository). Each forward pass is a process of
# its own, so each peak RSS is that run's.
set -euo pipefail
repo=${1:?usage: $0 /path/to/SAMatcher-clone [REPEATS]}
reps=${2:-3}
here=$(cd "$(dirname "$0")/.." && pwd)
venv=${VENV:-/work/venv-torch}
weights=${WEIGHTS:-/tmp/samatcher_full_cosine_seed7.safetensors}
threads=${THREADS:-"1 2"}

if [ ! -x "$venv/bin/python" ] || ! "$venv/bin/python" -c 'import torch, hydra, timm, cv2, safetensors' 2>/dev/null; then
  python3 -m venv "$venv"
  # The CPU wheel index first; where it is unreachable, PyPI's (CUDA-built) wheel, which
  # also runs on a CPU once its CUDA libraries are installed (~3 GB).
  "$venv/bin/pip" install --no-cache-dir torch torchvision --index-url https://download.pytorch.org/whl/cpu \
    || "$venv/bin/pip" install --no-cache-dir torch torchvision
  # What the official model code imports.
  "$venv/bin/pip" install --no-cache-dir safetensors numpy hydra-core omegaconf iopath einops timm \
    pillow tqdm pyyaml loguru opencv-python-headless
  "$venv/bin/pip" cache purge || true
fi

cd "$here"
cargo build --release --bin samatcher
bin=${CARGO_TARGET_DIR:-$here/target}/release/samatcher
if [ ! -f "$weights" ]; then
  # Seeded random weights under the official names; --cosine-fuser: the official code without
  # flash-attn (any CPU) runs the fuser's single blocks with cosine attention.
  "$bin" bench --cpu-only --model random --full --cosine-fuser --write-model "$weights" --iters 1
fi
for r in $(seq 1 "$reps"); do
  for t in $threads; do
    echo "== round $r, $t thread(s): samatcher"
    "$bin" bench --cpu-only --model "$weights" --threads "$t" --iters 1
    echo "== round $r, $t thread(s): PyTorch"
    "$venv/bin/python" scripts/bench_pytorch.py --samatcher "$repo" --weights "$weights" --threads "$t" --iters 1
  done
done
