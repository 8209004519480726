#!/usr/bin/env bash
# The four-box, both-goal recipe of issue 35, under trial (not shipped yet: docs/experiments.md,
# "Four boxes and goal images"). It is scripts/train-default.sh on the four training boxes
# (cracker box, liquid box, long box, oil tin; the bottles stay unseen, the paper's Table III):
# 4 000 demonstrations (1 000 a box), each recorded a second time disturbed; MuST and the
# single head trained on both goal modes (half of each batch's rows see the goal image, half
# the instruction) for 20 000 steps; MuST's flip, pick and push then each given a progress
# output of its own (`finetune --own-progress`) on 1 000 four-box redos, half knock-back,
# half drop (docs/experiments.md: drop 67/80 and knock-back 74/79 held out, against 48/76
# and 58/76 with flip's shared row refined on knock-backs, for training seed 0; seed 1 gave
# drop 43/78: what holds over draws is still open), the single head's one head
# refined on the same redos; center added to MuST by `must expand`; then both goal modes on
# held-out seeds, per object.
#
# The candidate measured (runs/4box/ on the development VM) was collected with push's
# expert aiming 4 cm past the corner walls (`AIM_GAP = -0.04` in skills/push/src/lib.rs,
# commit 137f4a3); this tree's push aims 1.5 cm, as the shipped models' data did, so set it
# there for the collection to reproduce that data. About 55 min of training on two cores,
# collection 3 min (over issue 35's 30 minutes). TRAIN_SEED picks the training draw,
# POLICIES what to train (default: MuST and the single head), MODELS where they go.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
must=./target/release/must
seed="${TRAIN_SEED:-0}"
objects=cracker-box,liquid-box,long-box,oil-tin
models="${MODELS:-runs/4box}"
data=data/pick-n-pack-4box-4000p-disturbed
redos=data/pick-n-pack-4box-1000p-kb-drop
policies="${POLICIES:-must single-head}"
mkdir -p "$models"
start=$(date +%s)
[ -f "$data/dataset.json" ] || $must collect --task tasks/pick-n-pack.toml --objects "$objects" \
    --episodes 4000 --seed 1 --disturb knock-back,pre-flipped,drop,drop,nudge,nudge \
    --disturb-rate 1 --out "$data"
[ -f "$redos/dataset.json" ] || $must collect --task tasks/pick-n-pack.toml \
    --objects "$objects" --episodes 1000 --seed 13 --disturb knock-back,drop --disturb-rate 1 \
    --out "$redos"
echo "collection: $(( $(date +%s) - start )) s"
trained=()
for policy in $policies; do
    out="$models/$policy-s$seed"
    rm -rf "$out" "$out.ckpt" "$out.refined"
    start=$(date +%s)
    $must train --data "$data" --out "$out" --policy "$policy" --threads 2 --steps 20000 \
        --seed "$seed" --goal-image-rate 0.5 > "$out.log" 2>&1
    rm -rf "$out.ckpt"
    if [ "$policy" = must ]; then
        # One at a time, each on the model the one before made: flip's, pick's and push's
        # progress read from outputs of their own, each head refined on the same redos.
        from="$out"
        for skill in flip pick push; do
            rm -rf "$out.$skill"
            $must finetune --model "$from" --skill "$skill" --own-progress --data "$redos" \
                --steps 12000 --lr 3e-3 --out "$out.$skill"
            [ "$from" = "$out" ] || rm -rf "$from"
            from="$out.$skill"
        done
        mv "$from" "$out.refined"
    else
        # The baseline given what MuST's skills were given: its one head on the same redos.
        $must finetune --model "$out" --skill all --data "$redos" \
            --steps 12000 --lr 3e-3 --out "$out.refined"
    fi
    rm -rf "$out"
    mv "$out.refined" "$out"
    echo "$policy: $(( $(date +%s) - start )) s of training and refinement"
    trained+=(--model "$out")
done
case " $policies " in
    *" must "*)
        rm -rf "$models/default-s$seed"
        $must expand --model "$models/must-s$seed" --skill center --task tasks/center-n-pack.toml \
            --out "$models/default-s$seed"
        ;;
esac
for seed_eval in 1000 3000; do
    for mode in language image; do
        out="$models/eval-$mode-s$seed-$seed_eval"
        rm -rf "$out"
        $must eval --task tasks/pick-n-pack.toml --policy model "${trained[@]}" \
            --objects "$objects,bottle-1,bottle-2" --goal-mode "$mode" --episodes-per-goal 10 \
            --seed "$seed_eval" --out "$out" --videos 0 --plots 0
    done
done
