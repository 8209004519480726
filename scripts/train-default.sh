#!/usr/bin/env bash
# Reproduce the shipped models from scratch: collect the demonstrations, then train MuST
# (models/default) and the single-head baseline (models/single-head) on the same data, side
# by side on one thread each. Fixed seeds; about 25 minutes on two CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
steps="${STEPS:-6000}"
rm -rf data/pick-n-pack-160
./target/release/must collect --task tasks/pick-n-pack.toml --episodes 160 --seed 1 --out data/pick-n-pack-160
train() {
    rm -rf "$2" "$2.ckpt"
    ./target/release/must train --data data/pick-n-pack-160 --out "$2" --policy "$1" \
        --steps "$steps" --batch-size 64 --lr 3e-3 --seed 0 --threads 1 > "$2.log" 2>&1
    rm -rf "$2.ckpt"
}
mkdir -p models
train must models/default &
train single-head models/single-head &
wait
tail -n 2 models/default.log models/single-head.log
