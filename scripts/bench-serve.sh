#!/usr/bin/env bash
# Time `must serve` on this machine: one client's round trips split into the forward pass,
# the server's own work and the transport; then CLIENTS clients at once (8) for throughput,
# the server's memory followed over REQUESTS requests (100 000). MODEL (models/default) is
# served on ADDR (a Unix socket in a temporary folder; HOST:PORT for TCP). Extra arguments
# go to `must bench-serve` (e.g. --json).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/light-build.sh
MODEL="${MODEL:-models/default}"
DIR="$(mktemp -d)"
ADDR="${ADDR:-unix:$DIR/must.sock}"
echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //'), $(nproc) cores" >&2
./target/light/must serve --model "$MODEL" --listen "$ADDR" &
PID=$!
trap 'kill $PID 2>/dev/null || true; rm -rf "$DIR"' EXIT
# Ready once the socket accepts.
for _ in $(seq 300); do
    case "$ADDR" in
        unix:*) [ -S "${ADDR#unix:}" ] && break ;;
        *) (exec 3<>"/dev/tcp/${ADDR%:*}/${ADDR##*:}") 2>/dev/null && break ;;
    esac
    kill -0 $PID 2>/dev/null || { echo "must serve stopped" >&2; exit 1; }
    sleep 0.1
done
./target/light/must bench-serve --server "$ADDR" --clients "${CLIENTS:-8}" \
    --requests "${REQUESTS:-100000}" --server-pid $PID "$@"
