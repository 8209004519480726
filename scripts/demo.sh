#!/usr/bin/env bash
# Build the light `must` (no libtorch: scripts/light-build.sh) and run the main job: the
# shipped MuST model and the single-head baseline do language-conditioned pick-n-pack with
# the long box in the cell, 4 goal corners x 10 episodes on the same seeds, with the
# closed-loop settings each model was shipped with (a new chunk every 10 steps, from its
# model.toml), and the paper's table is printed. The time each part took comes last.
set -euo pipefail
cd "$(dirname "$0")/.."
now() { date +%s.%N; }
t0=$(now)
cargo fetch --locked --quiet
t1=$(now)
bash scripts/light-build.sh
t2=$(now)
./target/light/must skills --model models/default
# The main job's folder is this script's to rewrite (eval refuses an earlier run's folder),
# unless the run is to continue it.
case " $* " in *" --resume "*) ;; *) rm -rf out/model-eval-10 ;; esac
./target/light/must eval --task tasks/pick-n-pack.toml --policy model \
    --model models/default --model models/single-head \
    --episodes-per-goal 10 --seed 1000 --out out/model-eval-10 "$@"
t3=$(now)
awk -v a="$t0" -v b="$t1" -v c="$t2" -v d="$t3" 'BEGIN {
    printf "demo: %.0f s in all: crates %.0f s, build %.0f s, run %.0f s\n", d - a, b - a, c - b, d - c
}' >&2
