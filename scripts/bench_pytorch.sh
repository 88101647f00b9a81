#!/usr/bin/env bash
# Side-by-side CPU benchmark at the official full config (1024², Hiera-L): the official PyTorch
# forward in fp32 and under bf16 autocast, and samatcher's CPU backend in f32 and bf16, on the
# same seeded weights and the same inputs, runs interleaved (PyTorch fp32, PyTorch bf16, ours
# f32, ours bf16, then the next round). Each run is a process of its own: its forward time,
# whole-process peak RSS (/usr/bin/time) and outputs; at the end every output's error against
# PyTorch fp32's (max |diff| / max |ref|), and the peak RSS of `samatcher covis` on two photos.
#
#   scripts/bench_pytorch.sh /path/to/SAMatcher-clone [REPEATS]
#
# Needs: a clone of https://github.com/TwSphinx54/SAMatcher (the official code: not copied
# here), python3 with venv, /usr/bin/time, and network access to PyPI for the first run. The
# venv lives in $VENV (default /work/venv-torch, outside the repository); THREADS (default
# "2") the thread counts; OUT (default target/bench-pytorch) the outputs.
set -euo pipefail
repo=${1:?usage: $0 /path/to/SAMatcher-clone [REPEATS]}
reps=${2:-3}
here=$(cd "$(dirname "$0")/.." && pwd)
venv=${VENV:-/work/venv-torch}
weights=${WEIGHTS:-/tmp/samatcher_full_cosine_seed7.safetensors}
threads=${THREADS:-"2"}
out=${OUT:-$here/target/bench-pytorch}
py="$venv/bin/python"

if [ ! -x "$py" ] || ! "$py" -c 'import torch, hydra, timm, cv2, safetensors' 2>/dev/null; then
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
mkdir -p "$out"
if [ ! -f "$weights" ]; then
  # Seeded random weights under the official names; --cosine-fuser: the official code without
  # flash-attn (any CPU) runs the fuser's single blocks with cosine attention.
  "$bin" bench --cpu-only --model random --full --cosine-fuser --write-model "$weights" --iters 1
fi
inputs=$out/inputs_1024.safetensors
[ -f "$inputs" ] || "$py" scripts/bench_pytorch.py --write-inputs "$inputs" --size 1024

# `run NAME CMD...`: CMD's output, then its whole-process peak RSS (GB = 1e9 bytes; /usr/bin/time
# reports KiB). A failed command stops the benchmark.
run() {
  local name=$1 rc=0
  shift
  echo "== $name"
  /usr/bin/time -f '%M' -o "$out/rss.txt" "$@" >"$out/run.log" 2>&1 || rc=$?
  grep -v "^Flash Attention not available" "$out/run.log" || true
  if [ "$rc" -ne 0 ]; then
    echo "$name failed (exit $rc)" >&2
    exit "$rc"
  fi
  echo "   $name: whole-process peak RSS $(awk '{printf "%.2f", $1 * 1024 / 1e9}' <(tail -n 1 "$out/rss.txt")) GB"
}
for r in $(seq 1 "$reps"); do
  for t in $threads; do
    echo "#### round $r, $t thread(s)"
    run "PyTorch fp32" "$py" scripts/bench_pytorch.py --samatcher "$repo" --weights "$weights" \
      --threads "$t" --iters 1 --whole-process --inputs "$inputs" --save "$out/torch_fp32.safetensors"
    run "PyTorch bf16 autocast" "$py" scripts/bench_pytorch.py --samatcher "$repo" --weights "$weights" \
      --threads "$t" --iters 1 --whole-process --inputs "$inputs" --bf16 --save "$out/torch_bf16.safetensors"
    for p in f32 bf16; do
      run "samatcher $p" "$bin" forward --cpu --precision "$p" --threads "$t" --model "$weights" \
        --inputs "$inputs" -o "$out/ours_$p.safetensors"
    done
  done
done
echo "#### errors against PyTorch fp32 (max |diff| / max |ref|)"
"$py" scripts/bench_pytorch.py --compare "$out/torch_fp32.safetensors" "$out/torch_bf16.safetensors" \
  "$out/ours_f32.safetensors" "$out/ours_bf16.safetensors"
echo "#### samatcher covis on two photos (load, preprocessing, forward, outputs)"
for p in f32 bf16; do
  run "samatcher covis $p" "$bin" covis --cpu --precision "$p" --model "$weights" \
    tests/data/slambook_rgbd/color/1.png tests/data/slambook_rgbd/color/2.png -o "$out/covis_$p"
done
