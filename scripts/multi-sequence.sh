#!/usr/bin/env bash
# Multi-sequence pick-n-pack (paper §V-C, Table IV): the recipe of models/multi-sequence.
# 1. Collect 3 000 expert demonstrations of tasks/multi-sequence.toml (each episode's region
#    and ordering drawn from its seed) and 1 500 more of its pick-first ordering alone
#    (tasks/multi-sequence-pick-first.toml); join the 3 000 with the shipped pick-n-pack
#    demonstrations and train MuST from scratch on both.
# 2. Give flip, pick and pack progress outputs of their own (`finetune --own-progress`, each
#    head refined with it) on the 3 000: the shared head's rows read a box flipped down in the
#    packing tote as done while it still leans.
# 3. Refine flip and then pack, head and own output, on the 3 000 joined with the 1 500
#    pick-first ones: the learned flip in the packing tote and the pack of a standing box are
#    what pick first lost on.
# 4. Give it the map of the demonstrated sequences (Alg. 1).
# 5. The baseline given the same: a single head trained on the same joined data, its one head
#    refined on the 3 000 and the 1 500 pick-first ones.
# 6. Evaluate both on the same episodes: the tuning seed 7000 and the held-out seeds 1000,
#    3000, 11000, 12000 (20 episodes a goal each).
# About 70 min on two cores (each training 20 min, MuST's five refinements 18 min, the single
# head's 3 min). OUT is the model folder (default runs/multi-sequence; the baseline goes to
# OUT-single-head); the shipped ones are models/multi-sequence and
# models/multi-sequence-single-head.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
must=./target/release/must
out="${OUT:-runs/multi-sequence}"
ms=data/multi-sequence-3000p
pf=data/ms-pick-first-1500p
[ -f data/pick-n-pack-2000p-disturbed/dataset.json ] || $must collect --task tasks/pick-n-pack.toml \
    --episodes 2000 --seed 1 --disturb knock-back,pre-flipped,drop,drop,nudge,nudge \
    --disturb-rate 1 --out data/pick-n-pack-2000p-disturbed
[ -f $ms/dataset.json ] || $must collect --task tasks/multi-sequence.toml --episodes 3000 \
    --seed 22 --out $ms
[ -f $pf/dataset.json ] || $must collect --task tasks/multi-sequence-pick-first.toml \
    --episodes 1500 --seed 23 --out $pf
single="$out-single-head"
rm -rf data/pick-n-pack+multi-sequence data/ms-3000p+pf1500 "$out" "$out".* "$single" "$single".*
$must join --out data/pick-n-pack+multi-sequence data/pick-n-pack-2000p-disturbed $ms
$must join --out data/ms-3000p+pf1500 $ms $pf
$must train --data data/pick-n-pack+multi-sequence --out "$out.scratch" --policy must --threads 2
rm -rf "$out.scratch.ckpt"
# One at a time, each on the model the one before made.
from="$out.scratch"
step() { # NAME, then finetune's flags
    local name="$1"; shift
    $must finetune --model "$from" --out "$out.$name" --steps 12000 --lr 3e-3 "$@"
    rm -rf "$from"
    from="$out.$name"
}
for skill in flip pick pack; do
    step "own-$skill" --skill "$skill" --own-progress --data $ms
done
step refine-flip --skill flip --with-progress --data data/ms-3000p+pf1500
step refine-pack --skill pack --with-progress --data data/ms-3000p+pf1500
mv "$from" "$out"
$must map-sequences --model "$out" --data $ms
$must train --data data/pick-n-pack+multi-sequence --out "$single.scratch" --policy single-head \
    --threads 2
rm -rf "$single.scratch.ckpt"
$must finetune --model "$single.scratch" --skill all --data data/ms-3000p+pf1500 --steps 12000 \
    --lr 3e-3 --out "$single"
rm -rf "$single.scratch"
for seed in 7000 1000 3000 11000 12000; do
    rm -rf "out/multi-sequence-$(basename "$out")-$seed"
    $must eval --task tasks/multi-sequence.toml --policy model --model "$out" --model "$single" \
        --episodes-per-goal 20 --seed $seed --videos 0 --plots 0 \
        --out "out/multi-sequence-$(basename "$out")-$seed"
done
rm -rf "out/pick-n-pack-$(basename "$out")"
$must eval --task tasks/pick-n-pack.toml --policy model --model "$out" --model models/default \
    --episodes-per-goal 10 --seed 1000 --out "out/pick-n-pack-$(basename "$out")"
