#!/usr/bin/env bash
# A many-scene dataset on a Slurm cluster: one array task per shard of tools/datagen/shard.sh.
# Submit from the repository root (Slurm runs a copy of this script, so it finds the repository
# through SLURM_SUBMIT_DIR), with the release binary built and the asset library installed where
# every node sees them (ASSETS, MATCHGS_BIN: see shard.sh):
#
#   sbatch --array=0-31 tools/datagen/slurm_array.sh /shared/datasets/gs200
#
# Tasks are independent and resumable: resubmitting the same array finishes what a failed or
# pre-empted task left. The shard of a task is its index among the array's (SLURM_ARRAY_TASK_ID
# minus SLURM_ARRAY_TASK_MIN, of SLURM_ARRAY_TASK_COUNT), so any array range works.
#SBATCH --job-name=matchgs-datagen
#SBATCH --cpus-per-task=4
#SBATCH --mem=8G
#SBATCH --time=08:00:00
#SBATCH --output=matchgs-datagen-%A_%a.log
set -euo pipefail
ROOT="${1:?usage: sbatch --array=0-(N-1) tools/datagen/slurm_array.sh ROOT}"
repo="${MATCHGS_REPO:-${SLURM_SUBMIT_DIR:-$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)}}"
id="${SLURM_ARRAY_TASK_ID:?not an array task: submit with sbatch --array=0-(N-1)}"
count="${SLURM_ARRAY_TASK_COUNT:?not an array task: submit with sbatch --array=0-(N-1)}"
index=$((id - ${SLURM_ARRAY_TASK_MIN:-0}))
THREADS="${THREADS:-${SLURM_CPUS_PER_TASK:-0}}" exec bash "$repo/tools/datagen/shard.sh" "$ROOT" "$index" "$count"
