#!/usr/bin/env bash
# Compare trained models on all 160 episodes the figures in docs/experiments.md use: the main job's seed
# (1000), seed 3000, and the tuning seeds (5000, 6000), 10 episodes per goal corner each, a
# new chunk every 10 steps. One draw of a recipe is within about ±4 of 40 of another draw
# (docs/experiments.md, "Training draws"), so compare recipes on all 160, and choose settings on the
# tuning seeds alone (`scripts/tune.sh`).
#
#   bash scripts/compare.sh MODEL_DIR...      (extra eval flags in EVAL_FLAGS)
#
# Reports go to out/compare-<model>-<seed>/ (<model> is the path with `/` as `_`).
# `scripts/tune.sh` is this on the tuning seeds alone (SEEDS, OUT_PREFIX).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
[ $# -ge 1 ] || { echo "usage: $(basename "$0") MODEL_DIR..." >&2; exit 2; }
seeds="${SEEDS:-1000 3000 5000 6000}"
prefix="${OUT_PREFIX:-compare}"
episodes=$(( $(echo $seeds | wc -w) * 40 ))
printf '%-32s' model
for seed in $seeds; do printf ' %8s' "$seed"; done
printf ' %8s\n' total
for model in "$@"; do
    [ -f "$model/model.toml" ] || { echo "$model: no model.toml there" >&2; exit 2; }
    name=$(echo "$model" | tr '/' '_')
    printf '%-32s' "$model"
    total=0
    for seed in $seeds; do
        out="out/$prefix-$name-$seed"
        rm -rf "$out"
        # shellcheck disable=SC2086
        ./target/release/must eval --task tasks/pick-n-pack.toml --policy model --model "$model" \
            --episodes-per-goal 10 --seed "$seed" --infer-every 10 ${EVAL_FLAGS:-} --out "$out" \
            > "$out.log" 2>&1 || { echo; echo "eval failed, see $out.log" >&2; exit 1; }
        done_here=$(python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sum(e['completed'] for e in r['episode_results']))" "$out/report.json")
        total=$((total + done_here))
        printf ' %5s/40' "$done_here"
    done
    printf ' %4s/%s\n' "$total" "$episodes"
done
