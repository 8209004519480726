#!/usr/bin/env bash
# Rebuild the shipped models from scratch, by the commands that made them: collect the
# demonstrations (DART-style perturbed, so that they show recoveries, and each also recorded
# disturbed from a drawn disturbance on, so that ProGSS and the heads learn to redo and skip
# skills), train the four-skill MuST (models/base) on both cores, then the single-head
# baseline (models/single-head) on the same data for the same steps, refine both on
# knock-back redos (scripts/refine-knock-back.sh), refine MuST's pick progress on drops
# (scripts/refine-drop.sh), then expand
# models/base with the fifth skill into models/default (scripts/expand-center.sh). Fixed
# seeds.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
# Every command below runs at its defaults, which are the shipped recipe, but for what the
# collection is given: 2 000 episodes, each also recorded disturbed (`--disturb-rate 1`: one
# kind drawn per episode, drop and nudge named twice, so drawn twice as often: a learned
# pick must find a dropped box wherever it fell, a learned push redo a corner it had
# reached; docs/experiments.md, "Disturbances"). DART-style perturbed demonstrations
# (collect --perturb 0.6), 15 000 steps of batch 64 at a peak rate of 3e-3, a chunk's first
# steps weighted most in the loss (--chunk-decay 20: MuST on the same data, tuning seeds,
# 51/80 with it and 35/80 without for seed 0, 38/80 and 37/80 for seed 1;
# docs/experiments.md). EPISODES and POLICIES only pick what to (re)make.
# --threads 2 is not tuning: results are reproducible for a seed and a thread count, and
# the shipped models were trained on two (two data-parallel shares of each batch).
episodes="${EPISODES:-2000}"
# POLICIES=must trains MuST alone (e.g. to try a recipe before the baseline).
policies="${POLICIES:-must single-head}"
data=data/pick-n-pack-${episodes}p-disturbed
models="${MODELS:-models}"
rm -rf "$data"
start=$(date +%s)
./target/release/must collect --task tasks/pick-n-pack.toml --episodes "$episodes" --seed 1 \
    --disturb knock-back,pre-flipped,drop,drop,nudge,nudge --disturb-rate 1 --out "$data"
train() {
    rm -rf "$2" "$2.ckpt"
    ./target/release/must train --data "$data" --out "$2" --policy "$1" --threads 2 > "$2.log" 2>&1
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
# Both are then refined on 1 000 knock-back redos (MuST's flip alone; the single head's one
# head on every step of them): scripts/refine-knock-back.sh.
for policy in $policies; do
    MODEL="$models/$( [ "$policy" = must ] && echo base || echo single-head )" \
        bash scripts/refine-knock-back.sh
done
# MuST's pick row of the progress head is then refined on drops and pre-flipped starts, its
# head kept (the single head, given the same data, gained nothing): scripts/refine-drop.sh.
case " $policies " in
    *" must "*) MODEL="$models/base" bash scripts/refine-drop.sh ;;
esac
# The shipped MuST is the four-skill model with center added on its frozen backbone.
case " $policies " in
    *" must "*) BASE="$models/base" OUT="$models/default" bash scripts/expand-center.sh ;;
esac
