#!/usr/bin/env bash
# The README's main command: build the stack in release and run it on the default split —
# the simulator bridge, asyncdriver-llm and asyncdriver-planner as separate processes in
# lock-step — then print the closed-loop tables and the daemons' latency summaries.
#
# Usage: scripts/run-stack.sh [asyncdriver-stack options]   (e.g. --per-type 2, --split random20)
#
# Both daemons run their committed defaults: the LLM with the aligned adapters and LoRA factors
# of llm-server/weights/aligned, the planner with the injection-trained weights of
# planner-rt/weights/cpu-small-injected, which inject only features of that LLM side (its
# llm-fingerprint pin).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/fetch-model.sh >/dev/null
cargo build --release --bins
exec target/release/asyncdriver-stack "$@"
