#!/usr/bin/env bash
# A closed-loop evaluation fanned out over a Slurm array: task i evaluates shard i of SHARDS
# (scenario k of the split belongs to shard k mod SHARDS), then one dependent job merges the
# shard reports into one report.
#
#   job=$(sbatch --parsable deploy/cluster/slurm-eval.sbatch)
#   sbatch --dependency=afterok:$job deploy/cluster/slurm-merge.sbatch
#
# Settings (environment, all optional): ASYNCDRIVER_BIN (directory of the release binaries,
# default target/release), SPLIT (default hard20), PLANNERS (default log-replay,idm,pdm-closed),
# OUT (default out/cluster-eval). SHARDS must equal the array's size: --array=0-(SHARDS-1).
#SBATCH --job-name=asyncdriver-eval
#SBATCH --array=0-7
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=01:00:00
#SBATCH --output=asyncdriver-eval-%A-%a.log
set -euo pipefail

SHARDS=8
bin="${ASYNCDRIVER_BIN:-target/release}"
split="${SPLIT:-hard20}"
out="${OUT:-out/cluster-eval}"
task="${SLURM_ARRAY_TASK_ID:?run this script with sbatch --array}"

"$bin/asyncdriver-sim" eval \
    --split "$split" \
    --planner "${PLANNERS:-log-replay,idm,pdm-closed}" \
    --jobs "${SLURM_CPUS_PER_TASK:-2}" \
    --quiet \
    --shard "${task}/${SHARDS}" \
    --out-dir "$out/shard-${task}"
