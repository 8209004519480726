#!/usr/bin/env bash
# The step after the shards: join every shard folder under RESULTS (shard-0, shard-1, ...)
# into RESULTS/merged with `must merge`, which checks that each shard is there exactly once.
# Used by the Kubernetes merge Job and the SLURM merge step alike.
#   RESULTS=/results MUST=must bash deploy/merge-shards.sh
set -euo pipefail
results="${RESULTS:?set RESULTS to the folder that holds the shard-N folders}"
must="${MUST:-must}"
shopt -s nullglob
shards=("$results"/shard-*)
if [ "${#shards[@]}" -eq 0 ]; then
    echo "merge-shards: no shard-N folders in $results" >&2
    exit 2
fi
rm -rf "$results/merged"
"$must" merge --out "$results/merged" "${shards[@]}"
