#!/usr/bin/env bash
# Camera robustness of the shipped models: the main job's command (pick-n-pack, 4 goals ×
# 10, a chunk every 10 steps as shipped) under each level of camera noise, MuST beside the
# single-head baseline, on held-out seeds (SEED, default 1000: never used in training or
# tuning). Prints one markdown table; each level's reports are in out/robustness/LEVEL.
#   bash scripts/robustness.sh            # about 80 s on two cores
#   SEED=3000 LEVELS="none realistic" bash scripts/robustness.sh
#   EVAL_ARGS="--inference libtorch --batch 1" bash scripts/robustness.sh   # libtorch, one episode at a time
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
seed="${SEED:-1000}"
levels="${LEVELS:-none height=1.6,dropout=0.01 height=4.7,dropout=0.03 height=9.4,dropout=0.05 flip=0.001 flip=0.005 flip=0.01 height=4.7,dropout=0.03,flip=0.005 edge=1 shift=1 realistic}"
rate() { "$MUST_PYTHON" -c 'import json,sys; r=json.load(open(sys.argv[1])); b=r["baselines"][0]; print("%d/%d (%.1f%%) | %d/%d (%.1f%%)" % (round(r["task_completion"]*r["episodes"]), r["episodes"], 100*r["task_completion"], round(b["task_completion"]*b["episodes"]), b["episodes"], 100*b["task_completion"]))' "$1"; }
echo "| camera (\`--camera-noise\`), seed $seed | MuST | single-head |"
echo "| --- | --- | --- |"
for level in $levels; do
    out="out/robustness/seed$seed-$level${EVAL_ARGS:+-$(printf %s "$EVAL_ARGS" | tr -c 'a-z0-9' -)}"
    rm -rf "$out"
    ./target/release/must eval --task tasks/pick-n-pack.toml --policy model \
        --model models/default --model models/single-head --episodes-per-goal 10 \
        --seed "$seed" --camera-noise "$level" --videos 0 --plots 0 ${EVAL_ARGS:-} --out "$out" > /dev/null
    echo "| \`$level\` | $(rate "$out/report.json") |"
done
