#!/usr/bin/env bash
# Co-visibility for a pair file too big for one machine: a Slurm job array, one shard per task.
# Every task runs `samatcher covis --pairs … --shard i/n` into the same output folder on a
# shared file system; the shards are disjoint (pair index mod n), each holds its own lock, and
# the union of their folders is exactly the unsharded run (tests/shards.rs). A task that dies is
# resumed by resubmitting it: finished pair folders are kept, partial ones never appear.
#
#   sbatch --array=0-15 examples/slurm/covis-array.sbatch          # 16 shards
#   MODEL=/models/samatcher.safetensors PAIRS=pairs.txt IMAGES=/data/images OUT=/scratch/covis \
#     sbatch --array=0-15 examples/slurm/covis-array.sbatch
#
# With CACHE set to the embedding cache that `embed-array.sbatch` filled (stage 1), no trunk is
# computed again here: each pair costs its pair step only.
#
# Without a GPU on the nodes, set SAMATCHER_FLAGS=--cpu (the CPU reference backend).
#SBATCH --job-name=samatcher-covis
#SBATCH --output=covis-%A_%a.log
#SBATCH --array=0-15
#SBATCH --cpus-per-task=4
#SBATCH --gres=gpu:1
#SBATCH --mem=16G
#SBATCH --time=04:00:00
set -euo pipefail

: "${MODEL:?set MODEL to the model file, the output of samatcher convert}"
: "${PAIRS:?set PAIRS to the pair file}"
: "${IMAGES:?set IMAGES to the root folder of the image paths in PAIRS}"
: "${OUT:?set OUT to the output folder, shared by all tasks}"
SAMATCHER=${SAMATCHER:-samatcher}

# Shard i of n: the array index and the array's size (its highest index + 1 for 0-based arrays).
i=${SLURM_ARRAY_TASK_ID:?run this script with sbatch --array}
n=${SHARDS:-$(( ${SLURM_ARRAY_TASK_MAX:-0} + 1 ))}
mkdir -p "$OUT"
# A failed pair is listed in $OUT/covis-failures-$i-of-$n.txt and makes the task fail; the
# other pairs are still written. SAMATCHER_FLAGS: e.g. --cpu, --stride 16 --bgr, --raw.
cache=()
if [ -n "${CACHE:-}" ]; then cache=(--cache "$CACHE"); fi
# shellcheck disable=SC2086
exec "$SAMATCHER" covis --model "$MODEL" --pairs "$PAIRS" --images "$IMAGES" -o "$OUT" \
    --shard "$i/$n" "${cache[@]}" ${SAMATCHER_FLAGS:-}
