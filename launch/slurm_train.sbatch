#!/bin/bash
# Train across nodes with jax.distributed under SLURM: one process (task) per node, each
# driving every accelerator of its node (or its CPU cores); the "data" mesh spans them all.
#
#   sbatch --nodes=4 launch/slurm_train.sbatch configs/highd.py /shared/runs/highd/train
#   sbatch launch/slurm_train.sbatch highd /shared/runs/hd --set train.epochs=8
#
# Arguments: CONFIG (a file or a packaged name, [:ARG]), WORKDIR, then any --set KEY=VALUE
# (or --config.KEY=VALUE) overrides. Run it from the
# repository (or set COTDRIVE_REPO): every node must see the code, the prepared data and
# WORKDIR at the same paths, i.e. on shared storage (orbax writes one checkpoint from all
# processes). train.batch_size is the global batch: a multiple of the device count.
# Resubmitting the same command resumes from WORKDIR's newest checkpoint, with the same
# number of nodes (the data iterator's position is saved per process).
#
# How the processes find each other (cotdrive_jax/sharding.py): process 0's coordinator
# runs on the first node of the allocation; every task gets JAX_COORDINATOR_ADDRESS,
# JAX_NUM_PROCESSES and its own JAX_PROCESS_ID (= SLURM_PROCID).
# Alternative: one task per GPU (--ntasks-per-node=<GPUs per node>, all GPUs visible to
# every task, no JAX_* variables): jax then reads SLURM's variables itself and gives each
# process the GPU of its SLURM_LOCALID.
#
#SBATCH --job-name=cotdrive-train
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --gpus-per-node=1
#SBATCH --time=04:00:00
#SBATCH --output=%x-%j.out
# (CPU-only cluster: drop --gpus-per-node; the processes then talk over gloo.)

set -euo pipefail

CONFIG=${1:?usage: sbatch launch/slurm_train.sbatch CONFIG WORKDIR [--set KEY=VALUE ...]}
WORKDIR=${2:?usage: sbatch launch/slurm_train.sbatch CONFIG WORKDIR [--set KEY=VALUE ...]}
shift 2
cd "${COTDRIVE_REPO:-$SLURM_SUBMIT_DIR}"

# Process 0's coordinator: the first node, a port derived from the job id (override with
# COORDINATOR_PORT if it is taken).
head_node=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export JAX_COORDINATOR_ADDRESS="${head_node}:${COORDINATOR_PORT:-$((20000 + SLURM_JOB_ID % 20000))}"
export JAX_NUM_PROCESSES="$SLURM_NTASKS"
export COTDRIVE_DISTRIBUTED_TIMEOUT="${COTDRIVE_DISTRIBUTED_TIMEOUT:-600}"
export HF_HUB_OFFLINE=1
# Optional, recommended: one compilation cache on shared storage.
# export JAX_COMPILATION_CACHE_DIR=/shared/jax_cache

echo "coordinator $JAX_COORDINATOR_ADDRESS, $JAX_NUM_PROCESSES processes, workdir $WORKDIR"

# One process per task; JAX_PROCESS_ID is set inside each task. --kill-on-bad-exit: one
# process failing stops the others at once instead of leaving them in a collective.
srun --kill-on-bad-exit=1 bash -c \
    'export JAX_PROCESS_ID="$SLURM_PROCID"; exec python -m cotdrive_jax.train --config "$0" --workdir "$1" "${@:2}"' \
    "$CONFIG" "$WORKDIR" "$@"
