#!/usr/bin/env bash
# Multi-node GPU run of the pipeline: one process per GPU (set --ntasks-per-node to the GPUs per node
# and --gpus-per-task=1), or one process per node (--ntasks-per-node=1, all GPUs of the node).
# jax.distributed.initialize() reads the SLURM variables; the coordinator is the first node of the job.
#
#   sbatch --nodes=2 launch/slurm.sbatch push:gpu runs/push_gpu [--config.key=value ...]
#
#SBATCH --job-name=wmdagger
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=12
#SBATCH --time=04:00:00
#SBATCH --output=%x-%j.out
set -euo pipefail
config=${1:?usage: sbatch launch/slurm.sbatch CONFIG WORKDIR [overrides...]}
workdir=${2:?usage: sbatch launch/slurm.sbatch CONFIG WORKDIR [overrides...]}
shift 2
export NCCL_NVLS_ENABLE=${NCCL_NVLS_ENABLE:-0}   # NVLink multicast off (see launch/README.md)
export XLA_PYTHON_CLIENT_PREALLOCATE=${XLA_PYTHON_CLIENT_PREALLOCATE:-true}
# Explicit coordinator from the first node, so the run does not depend on jax's SLURM detection.
head=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
export WMDAGGER_COORDINATOR="${head}:${COORDINATOR_PORT:-12355}"
export WMDAGGER_NUM_PROCESSES="$SLURM_NTASKS"
srun --kill-on-bad-exit=1 bash -c 'WMDAGGER_PROCESS_ID=$SLURM_PROCID exec python -m wmdagger_jax.train \
  --config "$0" --workdir "$1" "${@:2}"' "$config" "$workdir" "$@"
