#!/usr/bin/env bash
# Rerun every figure the README's results tables give, with the shipped models and
# whatever closed-loop defaults this tree ships, into out/remeasure/ (one report folder and
# one .txt of its printout per figure). About 20 min on two cores (with the draws and the
# open-loop pair), no training: run it after a change to the closed loop, the cell or the
# plugins, then copy the figures across.
# The training draws and the open-loop pair (out/open-loop/..., scripts/open-loop.sh) are
# measured when present. A MuST draw S (1, 2) is the shipped recipe at another training seed:
#   must train --data data/pick-n-pack-2000p-disturbed --out runs/draws/must-sS-kb-drop \
#       --policy must --seed S --threads 2
#   MODEL=runs/draws/must-sS-kb-drop bash scripts/refine-knock-back.sh   # then refine-drop.sh
# and runs/draws/single-s1-kb the single head's (--policy single-head --seed 1, knock-back).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
m=./target/release/must
o=out/remeasure
rm -rf "$o"
mkdir -p "$o"
ev() {
    local name=$1
    shift
    $m eval --policy model --episodes-per-goal 10 --videos 0 --plots 0 "$@" --out "$o/$name" \
        > "$o/$name.txt" 2>&1
}
pair=(--task tasks/pick-n-pack.toml --model models/default --model models/single-head)
for s in 1000 3000; do
    ev main-$s "${pair[@]}" --seed $s
    ev main50-$s "${pair[@]}" --seed $s --infer-every 50
    ev center-$s --task tasks/center-n-pack.toml --model models/default --seed $s
    ev center-lt-$s --task tasks/center-n-pack.toml --model models/default --seed $s \
        --inference libtorch --batch 1
done
ev main-lt-1000 "${pair[@]}" --seed 1000 --inference libtorch --batch 1
ev base-1000 --task tasks/pick-n-pack.toml --model models/base --seed 1000
echo "main job done"
models=(models/default models/single-head)
draws=()
for d in runs/draws/must-s1-kb-drop runs/draws/must-s2-kb-drop runs/draws/single-s1-kb; do
    [ -f "$d/model.toml" ] && draws+=("$d")
done
OUT_PREFIX=remeasure-compare bash scripts/compare.sh "${models[@]}" "${draws[@]}" > "$o/compare.txt"
SEEDS="11000 12000" OUT_PREFIX=remeasure-fresh bash scripts/compare.sh "${models[@]}" "${draws[@]}" \
    > "$o/fresh.txt"
echo "draws done"
for s in 1000 3000 11000 12000; do
    SEED=$s bash scripts/disturbances.sh > "$o/disturb-$s.txt" 2>&1
done
for s in 1000 3000; do
    SEED=$s bash scripts/robustness.sh > "$o/robust-$s.txt" 2>&1
done
SEED=1000 LEVELS="none flip=0.01 realistic" EVAL_ARGS="--inference libtorch --batch 1" \
    bash scripts/robustness.sh > "$o/robust-lt-1000.txt" 2>&1
echo "disturbances and camera noise done"
# regress exits 1 when a skill fails its floor: that is a figure, not an error here.
r() {
    local name=$1
    shift
    $m regress --model models/default --episodes 40 "$@" --out "$o/$name" > "$o/$name.txt" 2>&1 \
        || echo "$name: exit $?"
}
r regress
r regress-lt --inference libtorch --batch 1
r regress-starts --starts tasks/handovers/shipped-default.jsonl
r regress-against --against models/base
echo "regress done"
if [ -f out/open-loop/must/model.toml ]; then
    for s in 1000 3000 11000 12000; do
        ev open-loop-$s --task tasks/pick-n-pack.toml --model out/open-loop/must \
            --model out/open-loop/single-head --seed $s
    done
fi
for s in 7000 1000 3000 11000 12000; do
    $m eval --task tasks/multi-sequence.toml --policy model --model models/multi-sequence \
        --model models/multi-sequence-single-head --episodes-per-goal 20 --seed $s --videos 0 --plots 0 --out "$o/multi-sequence-$s" \
        > "$o/multi-sequence-$s.txt" 2>&1
done
echo "all done: $o"
