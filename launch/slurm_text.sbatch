#!/bin/bash
# The text stage of a full-size dataset as a SLURM array: task K of N annotates windows
# K::N of every split (the teacher), then encodes the distinct texts whose content hash
# falls in shard K (MiniLM). docs/text_at_scale.md has the costs and the details.
#
#   sbatch --array=0-63 launch/slurm_text.sbatch /shared/highd_windows /shared/highway_text
#   sbatch --array=0-63 launch/slurm_text.sbatch WINDOWS OUT --teacher openai --option ...
#
# Arguments: WINDOWS (a prepared windows folder), OUT (the text dataset folder), then any
# build_dataset options. N is the array's size (SLURM_ARRAY_TASK_COUNT). Both folders
# must be on storage every node shares, with flock (NFSv4; Lustre mounted with -o flock):
# the shard processes take turns at set-up and at the merge through a lock on OUT.
#
# Each stage resumes per shard: resubmitting the same array redoes only what a killed
# task had not written. The teacher's last shard to finish merges every shard into
# OUT/{split}.jsonl (streaming, byte-identical to one process); the encoder waits for
# that merge (the polling loop below), and its last shard assembles
# OUT/features/<encoder>/{split}.npy.
#
#SBATCH --job-name=cotdrive-text
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=1
#SBATCH --time=04:00:00
#SBATCH --output=%x-%A_%a.out

set -euo pipefail

WINDOWS=${1:?usage: sbatch --array=0-N launch/slurm_text.sbatch WINDOWS OUT [options]}
OUT=${2:?usage: sbatch --array=0-N launch/slurm_text.sbatch WINDOWS OUT [options]}
shift 2
cd "${COTDRIVE_REPO:-$SLURM_SUBMIT_DIR}"
export HF_HUB_OFFLINE=1 OMP_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"

K=${SLURM_ARRAY_TASK_ID:?submit as an array: sbatch --array=0-N}
N=${SLURM_ARRAY_TASK_COUNT:?submit as an array: sbatch --array=0-N}

python -m cotdrive_jax.text.build_dataset --windows "$WINDOWS" --out "$OUT" \
    --shard "$K/$N" --no-progress "$@"

# The encoder needs the merged records: wait until every split's file is in place.
until [ -f "$OUT/train.jsonl" ] && [ -f "$OUT/val.jsonl" ] && [ -f "$OUT/test.jsonl" ]; do
    sleep 60
done
python -m cotdrive_jax.text.features --dataset "$OUT" --shard "$K/$N" --no-progress
