#!/usr/bin/env bash
# One shard of a run, on any engine: SHARD (the index, from 0) of SHARDS, written to
# RESULTS/shard-SHARD. The engine's own index variable is passed as SHARD by the
# Kubernetes and SLURM files beside this one. JOB is the command: eval (the main job's
# evaluation of the shipped models), collect (the shipped models' demonstrations) or
# regress (every skill of the shipped model against its floor).
#   SHARD=0 SHARDS=4 RESULTS=/results JOB=eval bash deploy/run-shard.sh
set -euo pipefail
shard="${SHARD:?set SHARD to the index of this shard (from 0)}"
shards="${SHARDS:?set SHARDS to the number of shards}"
results="${RESULTS:?set RESULTS to a folder every shard and the merge can reach}"
must="${MUST:-must}"
out="$results/shard-$shard"
rm -rf "$out"
case "${JOB:-eval}" in
    eval)
        "$must" eval --task tasks/pick-n-pack.toml --policy model \
            --model models/default --model models/single-head \
            --episodes-per-goal 10 --seed 1000 --shard "$shard/$shards" --out "$out" ;;
    collect)
        "$must" collect --task tasks/pick-n-pack.toml --episodes 1000 --seed 1 \
            --shard "$shard/$shards" --out "$out" ;;
    regress)
        "$must" regress --model models/default --shard "$shard/$shards" --out "$out" ;;
    *) echo "run-shard: JOB must be eval, collect or regress, not ${JOB}" >&2; exit 2 ;;
esac
