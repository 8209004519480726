#!/usr/bin/env bash
# Refine a trained model on 1 000 knock-back redos (`must finetune`, the backbone frozen):
# pick-n-pack demonstrations in which the world puts the flipped object back on the
# picking-tote wall and the expert flips it again. The 2 000-episode training set shows each
# kind of disturbance in about 500 episodes. MuST refines flip alone (its head and its row of
# the progress head, every other head untouched); the single-head baseline, which has one
# head for every skill, refines that head on every step of the same data. On MuST this lifted
# knock-back from 30/40 and 30/39 to 33/38 and 33/38 on the tuning seeds (7000, 5000) and
# pre-flipped from 35/40 to 39/40, undisturbed 40/40 both (docs/experiments.md,
# "Disturbances"). scripts/train-default.sh runs it on both models before the expansion.
# MODEL is the model folder (replaced in place once the refined one is complete).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
model="${MODEL:-models/base}"
data=data/pick-n-pack-1000p-knock-back
if [ ! -f "$data/dataset.json" ]; then
    rm -rf "$data"
    ./target/release/must collect --task tasks/pick-n-pack.toml --episodes 1000 --seed 11 \
        --disturb knock-back --disturb-rate 1 --out "$data"
fi
rm -rf "$model.refined"
if grep -q '^policy = "single-head"' "$model/model.toml"; then
    ./target/release/must finetune --model "$model" --skill all --data "$data" \
        --steps 12000 --lr 3e-3 --out "$model.refined"
else
    ./target/release/must finetune --model "$model" --skill flip --with-progress --data "$data" \
        --steps 12000 --lr 3e-3 --out "$model.refined"
fi
rm -rf "$model.old"
mv "$model" "$model.old"
mv "$model.refined" "$model"
rm -rf "$model.old"
