#!/usr/bin/env bash
# Multi-sequence pick-n-pack (paper §V-C, Table IV), the trial recipe (not shipped): collect
# 3 000 expert demonstrations of tasks/multi-sequence.toml (each episode's region and
# ordering drawn from its seed), join them with the shipped pick-n-pack demonstrations, train
# MuST from scratch on both, give it the map of the demonstrated sequences (Alg. 1), and
# evaluate it on the multi-sequence task and on pick-n-pack, tuning seed 7000. About 25 min
# on two cores. OUT is the model folder (default runs/multi-sequence).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
must=./target/release/must
out="${OUT:-runs/multi-sequence}"
[ -f data/pick-n-pack-2000p-disturbed/dataset.json ] || $must collect --task tasks/pick-n-pack.toml \
    --episodes 2000 --seed 1 --disturb knock-back,pre-flipped,drop,drop,nudge,nudge \
    --disturb-rate 1 --out data/pick-n-pack-2000p-disturbed
[ -f data/multi-sequence-3000p/dataset.json ] || $must collect --task tasks/multi-sequence.toml \
    --episodes 3000 --seed 22 --out data/multi-sequence-3000p
rm -rf data/pick-n-pack+multi-sequence "$out" "$out.ckpt"
$must join --out data/pick-n-pack+multi-sequence data/pick-n-pack-2000p-disturbed \
    data/multi-sequence-3000p
$must train --data data/pick-n-pack+multi-sequence --out "$out" --policy must --threads 2
rm -rf "$out.ckpt"
$must map-sequences --model "$out" --data data/multi-sequence-3000p
for task in multi-sequence pick-n-pack; do
    per_goal=$([ $task = multi-sequence ] && echo 20 || echo 10)
    rm -rf "out/$task-$(basename "$out")"
    $must eval --task "tasks/$task.toml" --policy model --model "$out" --episodes-per-goal "$per_goal" \
        --seed 7000 --out "out/$task-$(basename "$out")"
done
