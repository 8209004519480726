#!/usr/bin/env bash
# The paper's open loop (§V-D) on the shipped models: `must open-loop` retrains each head of
# models/default and models/single-head, backbone and progress head frozen, to give the rest
# of a skill from one look (the shipped demonstrations' recipe, collected again with
# world-change redos, so that push also learns to redo a near miss from where its trajectory
# left the tool; center-n-pack's demonstrations for center), then
# the main job's episodes run open loop, both models on the same episodes, seeds 1000 and
# 3000. About 5 minutes on two cores, collections included.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
must=./target/release/must
out="${OUT:-out/open-loop}"
mkdir -p "$out"
[ -f data/pick-n-pack-1000p-redo/dataset.json ] || $must collect --task tasks/pick-n-pack.toml \
    --episodes 1000 --seed 1 --redo 0.5 --out data/pick-n-pack-1000p-redo
[ -f data/center-n-pack-400p/dataset.json ] || $must collect --task tasks/center-n-pack.toml \
    --episodes 400 --seed 0 --out data/center-n-pack-400p
rm -rf "$out/must" "$out/single-head"
$must open-loop --model models/default --data data/pick-n-pack-1000p-redo \
    --data data/center-n-pack-400p --out "$out/must"
$must open-loop --model models/single-head --data data/pick-n-pack-1000p-redo --out "$out/single-head"
for seed in 1000 3000; do
    rm -rf "$out/eval-$seed"
    $must eval --task tasks/pick-n-pack.toml --policy model --model "$out/must" \
        --model "$out/single-head" --episodes-per-goal 10 --seed "$seed" --out "$out/eval-$seed"
done
