#!/usr/bin/env bash
# The paper's Tables II and III for the shipped pair: MuST and the single-head baseline on
# every object (the four training boxes and the two unseen bottles), under each goal mode
# (the instruction, then the goal image), on held-out seeds (5 episodes a goal and object
# at seed 3000 unless EPISODES and SEED say otherwise). Reports in out/objects-<mode>.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
objects=cracker-box,liquid-box,long-box,oil-tin,bottle-1,bottle-2
for mode in language image; do
    out="out/objects-$mode"
    rm -rf "$out"
    ./target/release/must eval --task tasks/pick-n-pack.toml --policy model \
        --model models/default --model models/single-head --objects "$objects" \
        --goal-mode "$mode" --episodes-per-goal "${EPISODES:-5}" --seed "${SEED:-3000}" \
        --videos 0 --plots 0 --out "$out"
done
./target/release/must compare out/objects-language/report.json out/objects-image/report.json
