#!/usr/bin/env bash
# Check every systemd unit in deploy/systemd with `systemd-analyze verify` (works offline,
# without systemd as PID 1). The units are staged with deploy/install.sh into a temporary
# root, taking the binaries from BIN_DIR, so the ExecStart= paths that verify checks are
# real executables.
#
# Usage: deploy/verify.sh [BIN_DIR]    (default: target/debug)
# Any message from verify about our units fails the check, warnings included.
set -euo pipefail

repo="$(cd "$(dirname "$0")/.." && pwd)"
bin_dir="$(cd "${1:-$repo/target/debug}" && pwd)"
stage="$(mktemp -d)"
trap 'rm -rf "$stage"' EXIT

bash "$repo/deploy/install.sh" --root "$stage" --prefix /usr/local --bin-from "$bin_dir" --no-model >/dev/null

status=0
# The trained checkpoints the shipped configuration points at are staged with the units.
for f in var/lib/asyncdriver/models/llm-adapters.safetensors var/lib/asyncdriver/models/llm-lora.safetensors \
    var/lib/asyncdriver/planner/cpu-small-injected/model.safetensors \
    var/lib/asyncdriver/planner/cpu-small-injected/llm-fingerprint; do
    if [[ ! -s "$stage/$f" ]]; then
        echo "verify: install.sh did not stage /$f" >&2
        status=1
    fi
done
units=("$stage"/etc/systemd/system/*)
for unit in "${units[@]}"; do
    # verify resolves ExecStart= and EnvironmentFile-independent settings against the real
    # filesystem, so point the binary paths at the staged copies.
    sed -i -e "s|/usr/local/bin/|$stage/usr/local/bin/|g" "$unit"
done
# Verify all units together so that Wants=/PartOf= between them resolve.
if ! out="$(SYSTEMD_LOG_LEVEL=notice systemd-analyze verify --man=no "${units[@]}" 2>&1)"; then
    status=1
fi
ours="$(grep -E 'asyncdriver' <<<"$out" || true)"
if [[ -n "$ours" ]]; then
    echo "$ours" >&2
    status=1
fi
if [[ "$status" != 0 ]]; then
    echo "verify: systemd-analyze verify reported problems" >&2
    [[ -z "$ours" ]] && echo "$out" >&2
    exit 1
fi
echo "verify: ${#units[@]} units clean: $(cd "$stage/etc/systemd/system" && echo *)"
