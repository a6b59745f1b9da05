#!/usr/bin/env bash
# The project's whole test suite (the README's test command).
# Real-data and fixture tests read ../shared/data unless ASYNCDRIVER_DATA / ASYNCDRIVER_FIXTURES say otherwise.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace
