#!/usr/bin/env bash
# Install the AsyncDriver services: binaries, systemd units, configuration, service user
# and the default model.
#
# Usage: deploy/install.sh [--root DIR] [--prefix PREFIX] [--bin-from DIR] [--no-model]
#   --root DIR       install under DIR instead of / (staging, packaging, CI checks)
#   --prefix PREFIX  binaries go to ROOT/PREFIX/bin (default /usr/local)
#   --bin-from DIR   take already built binaries from DIR instead of building release ones
#   --no-model       do not fetch the default model into the state directory
#
# Existing files under ROOT/etc/asyncdriver are kept (they are the operator's), new
# defaults are written beside them as *.dist. On a live system (ROOT=/ with systemd as
# PID 1) it creates the user and reloads systemd; it enables nothing by itself.
set -euo pipefail

repo="$(cd "$(dirname "$0")/.." && pwd)"
root=""
prefix="/usr/local"
bin_from=""
fetch_model=1
while [[ $# -gt 0 ]]; do
    case "$1" in
        --root) root="${2:?--root needs a directory}"; shift 2 ;;
        --prefix) prefix="${2:?--prefix needs a path}"; shift 2 ;;
        --bin-from) bin_from="${2:?--bin-from needs a directory}"; shift 2 ;;
        --no-model) fetch_model=0; shift ;;
        -h|--help) sed -n '2,14p' "$0"; exit 0 ;;
        *) echo "install: unknown argument: $1" >&2; exit 2 ;;
    esac
done

readonly binaries=(asyncdriver-llm asyncdriver-planner asyncdriver-sim asyncdriver-ctl)
bindir="$prefix/bin"
confdir="/etc/asyncdriver"
statedir="/var/lib/asyncdriver"
docdir="$prefix/share/doc/asyncdriver"
unitdir="/etc/systemd/system"

if [[ -z "$bin_from" ]]; then
    (cd "$repo" && cargo build --release --bin asyncdriver-llm --bin asyncdriver-planner \
        --bin asyncdriver-sim --bin asyncdriver-ctl)
    bin_from="$repo/target/release"
fi

install -d "$root$bindir" "$root$confdir" "$root$unitdir" "$root$statedir/models" "$root$docdir" \
    "$root/usr/lib/sysusers.d"
for b in "${binaries[@]}"; do
    [[ -x "$bin_from/$b" ]] || { echo "install: $bin_from/$b is missing or not executable" >&2; exit 1; }
    install -m 0755 "$bin_from/$b" "$root$bindir/$b"
done

# Units and config files carry @BINDIR@-style placeholders so that one copy serves any prefix.
render() {
    sed -e "s|@BINDIR@|$bindir|g" -e "s|@CONFDIR@|$confdir|g" -e "s|@STATEDIR@|$statedir|g" \
        -e "s|@DOCDIR@|$docdir|g" "$1"
}
for unit in "$repo"/deploy/systemd/*; do
    render "$unit" >"$root$unitdir/$(basename "$unit")"
done
for conf in "$repo"/deploy/config/*; do
    dest="$root$confdir/$(basename "$conf")"
    if [[ -e "$dest" ]]; then
        render "$conf" >"$dest.dist"
        echo "install: kept $dest (new defaults in $dest.dist)"
    else
        render "$conf" >"$dest"
    fi
done
# The planner's committed real-time checkpoint (planner.toml points at this copy; its
# llm-fingerprint pins the LLM side below).
planner_weights="cpu-small-injected"
weights_src="$repo/planner-rt/weights/$planner_weights"
if [[ -f "$weights_src/model.safetensors" ]]; then
    install -d "$root$statedir/planner/$planner_weights"
    install -m 0644 "$weights_src"/* "$root$statedir/planner/$planner_weights/"
else
    echo "install: $weights_src/model.safetensors not found; the planner will not start without --weights" >&2
fi
# The committed LLM side (stage A's LoRA and map side with stage B's Feature Adapter;
# llm.toml points at these copies).
aligned_src="$repo/llm-server/weights/aligned"
for part in adapters lora; do
    if [[ -f "$aligned_src/$part.safetensors" ]]; then
        install -m 0644 "$aligned_src/$part.safetensors" "$root$statedir/models/llm-$part.safetensors"
    else
        echo "install: $aligned_src/$part.safetensors not found; the LLM daemon will not start without --adapters" >&2
    fi
done
install -m 0644 "$repo/deploy/sysusers.d/asyncdriver.conf" "$root/usr/lib/sysusers.d/asyncdriver.conf"
install -m 0644 "$repo/README.md" "$root$docdir/README.md"
install -m 0644 "$repo/ARCHITECTURE.md" "$root$docdir/ARCHITECTURE.md"
install -D -m 0644 "$repo/docs/simulator.md" "$root$docdir/docs/simulator.md"

if [[ "$fetch_model" == 1 ]]; then
    bash "$repo/scripts/fetch-model.sh" "$root$statedir/models" >/dev/null
fi

if [[ -z "$root" && -d /run/systemd/system ]]; then
    systemd-sysusers asyncdriver.conf 2>/dev/null || systemd-sysusers
    chown -R asyncdriver:asyncdriver "$statedir"
    systemctl daemon-reload
    echo "install: done; start with: systemctl enable --now asyncdriver.target"
else
    echo "install: staged under ${root:-/} (systemd not running here: no user created, nothing reloaded)"
fi
