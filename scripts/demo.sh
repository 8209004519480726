#!/usr/bin/env bash
# Set up (libtorch, once), build, and run the main job: the shipped MuST model and the
# single-head baseline do language-conditioned pick-n-pack with the long box in the cell,
# 4 goal corners x 10 episodes on the same seeds, with the closed-loop settings each model
# was shipped with (a new chunk every 10 steps, from its model.toml), and the paper's table
# is printed.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
./target/release/must skills --model models/default
# The main job's folder is this script's to rewrite (eval refuses an earlier run's folder),
# unless the run is to continue it.
case " $* " in *" --resume "*) ;; *) rm -rf out/model-eval-10 ;; esac
./target/release/must eval --task tasks/pick-n-pack.toml --policy model \
    --model models/default --model models/single-head \
    --episodes-per-goal 10 --seed 1000 --out out/model-eval-10 "$@"
