#!/usr/bin/env bash
# Rebuild the shipped models from scratch: collect the demonstrations (the four training
# boxes, the paper's Table III; the bottles stay unseen; DART-style perturbed, so that they
# show recoveries), train the four-skill MuST (models/base) on both cores, then the
# single-head baseline (models/single-head) on the same data for the same steps, then
# expand models/base with the fifth skill into models/default (scripts/expand-center.sh).
# Fixed seeds. Each prints its time; README, "Training", has the split.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
# Every command below runs at its defaults, which are the shipped recipe: DART-style
# perturbed demonstrations (collect --perturb 0.6), 20 000 steps of batch 64 at a peak rate
# of 3e-3, a chunk's first steps weighted most in the loss (--chunk-decay 20), half of each
# batch's rows given their goal as the goal image and half as the instruction
# (--goal-image-rate 0.5), so that one model takes either (docs/experiments.md). EPISODES
# and POLICIES only pick what to (re)make.
# --threads 2 is not tuning: results are reproducible for a seed and a thread count, and
# the shipped models were trained on two (each batch cut into two data-parallel shares).
objects=cracker-box,liquid-box,long-box,oil-tin
episodes="${EPISODES:-2000}"
# POLICIES=must trains MuST alone (e.g. to try a recipe before the baseline).
policies="${POLICIES:-must single-head}"
data=data/pick-n-pack-4box-${episodes}p
models="${MODELS:-models}"
rm -rf "$data"
start=$(date +%s)
./target/release/must collect --task tasks/pick-n-pack.toml --objects "$objects" \
    --episodes "$episodes" --seed 1 --out "$data"
echo "collection: $(( $(date +%s) - start )) s"
start=$(date +%s)
train() {
    rm -rf "$2" "$2.ckpt"
    ./target/release/must train --data "$data" --out "$2" --policy "$1" --threads 2 > "$2.log" 2>&1
    rm -rf "$2.ckpt"
    echo "$1: $(( $(date +%s) - start )) s of training"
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
