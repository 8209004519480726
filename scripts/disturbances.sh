#!/usr/bin/env bash
# Disturbances of the main job (`eval --disturb`): pick-n-pack, 4 goals × 10 episodes, every
# episode disturbed by one kind, MuST beside the single-head baseline on the same episodes,
# held-out seeds (SEED, default 1000). Prints one markdown table: per kind, the episodes the
# disturbance reached and those completed (Wilson 95% interval), how often ProGSS redid the
# skill called on (skipped it, for pre-flipped), and the two-sided Fisher p of the two
# completions. Each kind's report is in out/disturbances/seedSEED-KIND.
#   bash scripts/disturbances.sh          # about 2 minutes on two cores
#   MODELS="runs/x/base runs/x/single-head" KINDS="knock-back drop" bash scripts/disturbances.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
seed="${SEED:-1000}"
kinds="${KINDS:-knock-back pre-flipped drop nudge}"
read -r must_model single_model <<< "${MODELS:-models/default models/single-head}"
row() { "$MUST_PYTHON" -c '
import json, sys
r = json.load(open(sys.argv[1])); b = r["baselines"][0]
def cell(x):
    d = x["disturbed"]; lo, hi = d["interval"]
    return "%d/%d (%.0f%%, %.0f–%.0f%%)" % (d["completed"], d["episodes"], 100 * d["completed"] / max(d["episodes"], 1), 100 * lo, 100 * hi)
print("%s | %s | %d/%d | %.3f" % (cell(r), cell(b), r["disturbed"]["responded"], r["disturbed"]["episodes"], r["comparisons"][0]["disturbed_p"]["all"]))' "$1"; }
echo "| \`--disturb\`, seed $seed | MuST ($must_model) | single-head ($single_model) | ProGSS redid (skipped) it | p |"
echo "| --- | --- | --- | --- | --- |"
for kind in $kinds; do
    out="out/disturbances/seed$seed-$kind"
    rm -rf "$out"
    ./target/release/must eval --task tasks/pick-n-pack.toml --policy model \
        --model "$must_model" --model "$single_model" --episodes-per-goal 10 \
        --seed "$seed" --disturb "$kind" --videos 0 --plots 0 --out "$out" > /dev/null
    echo "| \`$kind\` | $(row "$out/report.json") |"
done
