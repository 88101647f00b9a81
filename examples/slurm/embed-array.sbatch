#!/usr/bin/env bash
# Stage 1 of a collection job: every image's embedding (trunk + neck, ~95 % of a pair's work)
# once, into an embedding cache on a shared file system. A Slurm job array, one shard per task:
# `samatcher embed --shard i/n` takes the images with index ≡ i (mod n) of the sorted list.
# Entries are written atomically and keyed by content, so tasks never clash (two writers of one
# entry write the same bytes) and a resubmitted task skips what is done.
#
# Stage 2 (`covis-array.sbatch` with CACHE set) pairs them; run it after this array:
#   jid=$(MODEL=… IMAGES=… LIST=pairs.txt CACHE=/scratch/emb sbatch --parsable --array=0-15 \
#           examples/slurm/embed-array.sbatch)
#   MODEL=… PAIRS=pairs.txt IMAGES=… OUT=/scratch/covis CACHE=/scratch/emb \
#     sbatch --dependency=afterok:"$jid" --array=0-15 examples/slurm/covis-array.sbatch
#
# Without a GPU on the nodes, set SAMATCHER_FLAGS=--cpu. Preprocessing flags (--stride, --bgr)
# must be the same in both stages: they are part of each entry's key.
#SBATCH --job-name=samatcher-embed
#SBATCH --output=embed-%A_%a.log
#SBATCH --array=0-15
#SBATCH --cpus-per-task=4
#SBATCH --gres=gpu:1
#SBATCH --mem=16G
#SBATCH --time=04:00:00
set -euo pipefail

: "${MODEL:?set MODEL to the model file, the output of samatcher convert}"
: "${IMAGES:?set IMAGES to the root folder of the images}"
: "${CACHE:?set CACHE to the embedding cache folder, shared by all tasks of both stages}"
SAMATCHER=${SAMATCHER:-samatcher}

i=${SLURM_ARRAY_TASK_ID:?run this script with sbatch --array}
n=${SHARDS:-$(( ${SLURM_ARRAY_TASK_MAX:-0} + 1 ))}
mkdir -p "$CACHE"
# LIST: a pair file or an image list (names under IMAGES); without it, every image under IMAGES.
list=()
if [ -n "${LIST:-}" ]; then list=(--list "$LIST"); fi
# shellcheck disable=SC2086
exec "$SAMATCHER" embed --model "$MODEL" --images "$IMAGES" "${list[@]}" -o "$CACHE" \
    --shard "$i/$n" ${SAMATCHER_FLAGS:-}
