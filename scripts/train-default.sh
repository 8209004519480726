#!/usr/bin/env bash
# Rebuild the shipped models from scratch (since the stems' fixed features changed, a close
# copy rather than byte for byte: README, "Speed"): collect the demonstrations (DART-style
# perturbed, so that they show recoveries), train the four-skill MuST (models/base) on both
# cores, then the single-head baseline (models/single-head) on the same data for the same
# steps, then expand models/base with the fifth skill into models/default
# (scripts/expand-center.sh). Fixed seeds. MuST alone, collection included, takes under 30
# minutes on two CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
# Every command below runs at its defaults, which are the shipped recipe: DART-style
# perturbed demonstrations (collect --perturb 0.6), 15 000 steps of batch 64 at a peak rate
# of 3e-3, a chunk's first steps weighted most in the loss (--chunk-decay 20: MuST on the
# same data, tuning seeds, 51/80 with it and 35/80 without for seed 0, 38/80 and 37/80 for
# seed 1; docs/experiments.md). EPISODES and POLICIES only pick what to (re)make.
# --threads 2 is not tuning: results are reproducible for a seed and a thread count, and
# the shipped models were trained on two (as one model over two libtorch threads; this build
# cuts each batch into two data-parallel shares, the same gradient rounded differently, so
# it gives a close copy of them).
episodes="${EPISODES:-1000}"
# POLICIES=must trains MuST alone (e.g. to try a recipe before the baseline).
policies="${POLICIES:-must single-head}"
data=data/pick-n-pack-${episodes}p
models="${MODELS:-models}"
rm -rf "$data"
start=$(date +%s)
./target/release/must collect --task tasks/pick-n-pack.toml --episodes "$episodes" --seed 1 --out "$data"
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
# The shipped MuST is the four-skill model with center added on its frozen backbone.
case " $policies " in
    *" must "*) BASE="$models/base" OUT="$models/default" bash scripts/expand-center.sh ;;
esac
