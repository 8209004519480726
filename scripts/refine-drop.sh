#!/usr/bin/env bash
# Refine MuST's pick progress on drops (`must finetune --progress-only`, the backbone and
# every head frozen): pick's row of the shared progress head learns on 1 000 pick-n-pack
# demonstrations in which the cup lets go of the box mid-carry and the expert picks it again,
# joined with 1 000 that start with the box already flat (so that the row keeps its reading
# of a pick from a pre-flipped start). After a drop the shipped row read ρ_pick 0.85–0.95, so
# ProGSS passed by the dropped box or handed back and forth; refined, drop went from 139/160
# to 150/160 over seeds 11000, 12000, 1000 and 3000 (65/80 to 75/80 on the two fresh ones),
# the other kinds and the undisturbed job within a few episodes (docs/experiments.md,
# "Disturbances"). Refining the head as well (`--with-progress`) took drop to 148/160 and
# pre-flipped down to 154/160; the single head given the same data gained nothing, so it is
# not refined. scripts/train-default.sh runs this on models/base after refine-knock-back.sh.
# MODEL is the model folder (replaced in place once the refined one is complete).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
model="${MODEL:-models/base}"
must=./target/release/must
collect() {
    if [ ! -f "$2/dataset.json" ]; then
        rm -rf "$2"
        $must collect --task tasks/pick-n-pack.toml --episodes 1000 --seed "$1" \
            --disturb "$3" --disturb-rate 1 --out "$2"
    fi
}
collect 12 data/pick-n-pack-1000p-drop drop
collect 14 data/pick-n-pack-1000p-preflipped pre-flipped
data=data/pnp-drop+preflipped
if [ ! -f "$data/dataset.json" ]; then
    rm -rf "$data"
    $must join --out "$data" data/pick-n-pack-1000p-drop data/pick-n-pack-1000p-preflipped
fi
rm -rf "$model.refined"
$must finetune --model "$model" --skill pick --progress-only --data "$data" \
    --steps 12000 --lr 3e-3 --out "$model.refined"
rm -rf "$model.old"
mv "$model" "$model.old"
mv "$model.refined" "$model"
rm -rf "$model.old"
