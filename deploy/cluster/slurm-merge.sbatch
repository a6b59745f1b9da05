#!/usr/bin/env bash
# Joins the shard reports of deploy/cluster/slurm-eval.sbatch (run it with
# --dependency=afterok:<array job>): a shard missing or of another split fails the merge.
#SBATCH --job-name=asyncdriver-merge
#SBATCH --cpus-per-task=1
#SBATCH --time=00:10:00
#SBATCH --output=asyncdriver-merge-%j.log
set -euo pipefail

bin="${ASYNCDRIVER_BIN:-target/release}"
out="${OUT:-out/cluster-eval}"
"$bin/asyncdriver-sim" merge "$out/report.json" "$out"/shard-*/report.json --csv "$out/report.csv"
