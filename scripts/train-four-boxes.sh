#!/usr/bin/env bash
# The recipe of issue 35 under trial (not shipped yet: docs/experiments.md, "Four boxes and
# goal images"): demonstrations of the four training boxes (the paper's Table III; the
# bottles stay unseen), a model with the goal-image path trained on both goal modes (half of
# each batch's rows see the goal image, half the instruction), 2 000 episodes and 20 000
# steps. Then both goal modes on held-out seeds, per object. Fixed seeds; TRAIN_SEED picks
# the training draw, POLICIES what to train (default: MuST and the single-head baseline).
# The best of these models so far (docs/experiments.md) was collected with push's expert
# aiming 4 cm past the walls (`AIM_GAP = -0.04` in skills/push/src/lib.rs, commit 137f4a3;
# the shipped models' data used 1.5 cm, which this tree keeps), and is expanded with center
# by `must expand ... --progress-lr 5e-4`.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
episodes="${EPISODES:-2000}"
steps="${STEPS:-20000}"
seed="${TRAIN_SEED:-0}"
objects=cracker-box,liquid-box,long-box,oil-tin
models="${MODELS:-out/four-boxes}"
data=data/pick-n-pack-4box-${episodes}p
policies="${POLICIES:-must single-head}"
mkdir -p "$models"
start=$(date +%s)
[ -f "$data/dataset.json" ] || ./target/release/must collect --task tasks/pick-n-pack.toml \
    --objects "$objects" --episodes "$episodes" --seed 1 --out "$data"
echo "collection: $(( $(date +%s) - start )) s"
trained=()
for policy in $policies; do
    out="$models/$policy-s$seed"
    rm -rf "$out" "$out.ckpt"
    start=$(date +%s)
    ./target/release/must train --data "$data" --out "$out" --policy "$policy" --threads 2 \
        --steps "$steps" --seed "$seed" --goal-image-rate 0.5 > "$out.log" 2>&1
    rm -rf "$out.ckpt"
    echo "$policy: $(( $(date +%s) - start )) s of training"
    trained+=(--model "$out")
done
for mode in language image; do
    rm -rf "$models/eval-$mode-s$seed"
    ./target/release/must eval --task tasks/pick-n-pack.toml --policy model "${trained[@]}" \
        --objects "$objects,bottle-1,bottle-2" --goal-mode "$mode" --episodes-per-goal 10 \
        --seed 3000 --out "$models/eval-$mode-s$seed" --videos 0 --plots 0
done
