#!/usr/bin/env bash
# Score models on the tuning seeds (5000 and 6000, 10 episodes per goal each, a chunk every
# 10 steps): the 80 episodes every recipe in the README's tables is compared on. Never the
# main job's seeds. Usage: scripts/tune.sh MODEL_DIR... (extra eval flags via EVAL_FLAGS).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
[ $# -ge 1 ] || { echo "usage: scripts/tune.sh MODEL_DIR..." >&2; exit 2; }
for model in "$@"; do
    name=$(basename "$model")
    total=0
    for seed in 5000 6000; do
        out="out/tune-$name-$seed"
        # shellcheck disable=SC2086
        ./target/release/must eval --task tasks/pick-n-pack.toml --policy model --model "$model" \
            --episodes-per-goal 10 --seed "$seed" --infer-every 10 ${EVAL_FLAGS:-} --out "$out" \
            > "$out.log" 2>&1
        done_here=$(python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sum(e['completed'] for e in r['episode_results']))" "$out/report.json")
        total=$((total + done_here))
        echo "$model seed $seed: $done_here/40"
    done
    echo "$model: $total/80"
done
