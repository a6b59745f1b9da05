#!/usr/bin/env bash
# The README's main command: build the stack in release and run it on the default split —
# the simulator bridge, asyncdriver-llm and asyncdriver-planner as separate processes in
# lock-step — then print the closed-loop tables and the daemons' latency summaries.
#
# Usage: scripts/run-stack.sh [asyncdriver-stack options]   (e.g. --per-type 2, --split random20)
#
# The LLM adapters (map encoder, map/feature adapters, heads) have no trained checkpoint yet,
# so the LLM daemon runs with --fresh-adapters (it logs that, and the stats say so). The
# committed planner weights are the GameFormer-only baseline; its injection gates are not
# trained, so the feature does not change the plan yet.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/fetch-model.sh >/dev/null
cargo build --release --bins
exec target/release/asyncdriver-stack --llm-arg=--fresh-adapters "$@"
