#!/usr/bin/env bash
# The main job's evaluation as a SLURM job array: 4 tasks, each one shard (its index from
# SLURM_ARRAY_TASK_ID), then the merge as a job that starts once every task has succeeded.
# Run from the repository root on the login node, with `must` on PATH on the compute nodes
# (or MUST=path/to/must) and RESULTS on a file system they share:
#   RESULTS=$PWD/results bash deploy/slurm/eval-shards.sh
#SBATCH --job-name=must-eval
#SBATCH --array=0-3
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=01:00:00
set -euo pipefail
if [ -z "${SLURM_ARRAY_TASK_ID:-}" ]; then
    # On the login node: submit the array, then the merge after it.
    : "${RESULTS:?set RESULTS to a folder the compute nodes share}"
    array=$(sbatch --parsable --export=ALL "$0")
    sbatch --dependency="afterok:$array" --job-name=must-merge --export=ALL \
        --wrap "bash deploy/merge-shards.sh"
    echo "submitted shards as job $array and the merge after it"
    exit 0
fi
SHARD="$SLURM_ARRAY_TASK_ID" SHARDS="${SLURM_ARRAY_TASK_COUNT:-4}" JOB="${JOB:-eval}" \
    bash deploy/run-shard.sh
