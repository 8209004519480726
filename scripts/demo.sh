#!/usr/bin/env bash
# Set up (libtorch, once), build, and run the main job: the plugins' scripted experts do the
# paper's pick-n-pack task in the cell, 4 goal corners x 10 episodes, and print the table.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
./target/release/must skills
./target/release/must eval --task tasks/pick-n-pack.toml --policy expert \
    --episodes-per-goal 10 --seed 1000 --out out/expert-eval "$@"
