#!/usr/bin/env bash
# Reproduce the shipped models from scratch: collect the demonstrations (DART-style
# perturbed, so that they show recoveries), train the four-skill MuST (models/base) on both
# cores, then the single-head baseline (models/single-head) on the same data for the same
# steps, then expand models/base with the fifth skill into models/default
# (scripts/expand-center.sh). Fixed seeds. MuST alone, collection included, takes under 30
# minutes on two CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
steps="${STEPS:-15000}"
episodes="${EPISODES:-1000}"
# --chunk-decay 20: a chunk's first steps, the ones the closed loop runs, weigh most in the
# loss (MuST on the same data, tuning seeds: 51/80 with it and 35/80 without for seed 0,
# 38/80 and 37/80 for seed 1; docs/experiments.md).
# The cell (must-cell/5) stops the tool where a held object meets a tote wall, turns it
# square there, and push aims past the walls (docs/experiments.md, "The wall stop" and "Squaring at the wall").
# World-change redos (collect --redo) are off for the shipped models: with 0.5 MuST did worse
# in all three cells it was tried in (docs/experiments.md).
redo="${REDO:-0}"
# POLICIES=must trains MuST alone (e.g. to try a recipe before the baseline).
policies="${POLICIES:-must single-head}"
# Each recipe of the data has its own folder, so trying one never deletes the shipped data.
data=data/pick-n-pack-${episodes}p$( [ "$redo" = 0 ] || echo "-redo$redo" )
models="${MODELS:-models}"
rm -rf "$data"
start=$(date +%s)
./target/release/must collect --task tasks/pick-n-pack.toml --episodes "$episodes" --seed 1 \
    --perturb 0.6 --perturb-offset 0.03 --redo "$redo" --out "$data"
train() {
    rm -rf "$2" "$2.ckpt"
    ./target/release/must train --data "$data" --out "$2" --policy "$1" \
        --steps "$steps" --batch-size 64 --lr 3e-3 --seed 0 --threads 2 --chunk-decay 20 \
        > "$2.log" 2>&1
    rm -rf "$2.ckpt"
    echo "$1: $(( $(date +%s) - start )) s since the collection began"
}
mkdir -p "$models"
for policy in $policies; do
    case "$policy" in
        must) train must "$models/base" ;;
        single-head) train single-head "$models/single-head" ;;
        *) echo "unknown policy in POLICIES: $policy" >&2; exit 2 ;;
    esac
    tail -n 2 "$models/$( [ "$policy" = must ] && echo base || echo single-head ).log"
    start=$(date +%s)
done
# The shipped MuST is the four-skill model with center added on its frozen backbone.
case " $policies " in
    *" must "*) BASE="$models/base" OUT="$models/default" bash scripts/expand-center.sh ;;
esac
