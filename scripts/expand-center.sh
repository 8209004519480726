#!/usr/bin/env bash
# Build the shipped MuST (models/default): the four-skill model trained by
# scripts/train-default.sh (models/base) expanded with the fifth skill, center, by
# `must expand` at its defaults (400 expert episodes of tasks/center-n-pack.toml from seed 0,
# 6000 steps of the new head and progress output, the backbone frozen). Then check it:
# center-n-pack and pick-n-pack on held-out seeds, and every skill's regression suite.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
base="${BASE:-models/base}"
out="${OUT:-models/default}"
rm -rf "$out"
./target/release/must expand --model "$base" --skill center --task tasks/center-n-pack.toml \
    --out "$out" --seed "${SEED:-0}"
rm -rf out/center-n-pack out/regress
./target/release/must eval --task tasks/center-n-pack.toml --policy model --model "$out" \
    --episodes-per-goal 10 --seed 1000 --out out/center-n-pack
./target/release/must regress --model "$out" --out out/regress
