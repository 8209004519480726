#!/usr/bin/env bash
# The candidate recipe under trial for disturbances (docs/experiments.md, "Disturbances"):
# the shipped recipe's 1000 demonstrations (seed 1), each also recorded disturbed from the
# disturbance on (`collect --disturb ... --disturb-rate 1`: one of the four kinds drawn per
# episode), then MuST and the single head trained at `must train`'s defaults on both cores
# (MuST 31 min on two AMD cores; the single head took 45 min beside other work). Then: MODELS="$out/base $out/single-head" bash scripts/disturbances.sh
#   OUT=runs/disturbed POLICIES=must bash scripts/train-disturbed.sh
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
out="${OUT:-runs/disturbed}"
policies="${POLICIES:-must single-head}"
data=data/pick-n-pack-1000p-disturbed
rm -rf "$data"
./target/release/must collect --task tasks/pick-n-pack.toml --episodes 1000 --seed 1 \
    --disturb knock-back,pre-flipped,drop,nudge --disturb-rate 1 --out "$data"
mkdir -p "$out"
for policy in $policies; do
    dir="$out/$( [ "$policy" = must ] && echo base || echo single-head )"
    rm -rf "$dir" "$dir.ckpt"
    ./target/release/must train --data "$data" --out "$dir" --policy "$policy" --threads 2 > "$dir.log" 2>&1
    rm -rf "$dir.ckpt"
    tail -n 2 "$dir.log"
done
