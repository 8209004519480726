#!/usr/bin/env bash
# Score models on the tuning seeds (5000 and 6000, 10 episodes per goal each, a chunk every
# 10 steps): the 80 episodes every recipe in docs/experiments.md is compared on. Never the
# main job's seeds. Usage: scripts/tune.sh MODEL_DIR... (extra eval flags via EVAL_FLAGS).
# Reports go to out/tune-<model>-<seed>/.
set -euo pipefail
SEEDS="5000 6000" OUT_PREFIX=tune exec bash "$(dirname "$0")/compare.sh" "$@"
