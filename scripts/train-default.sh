#!/usr/bin/env bash
# Reproduce the shipped models from scratch: collect the demonstrations, then train MuST
# (models/default) and the single-head baseline (models/single-head) on the same data.
# Fixed seeds; about 20 minutes on two CPU cores.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
cargo build --release --workspace
steps="${STEPS:-8000}"
rm -rf data/pick-n-pack-160
./target/release/must collect --task tasks/pick-n-pack.toml --episodes 160 --seed 1 --out data/pick-n-pack-160
for policy in must single-head; do
    out=models/default
    [ "$policy" = single-head ] && out=models/single-head
    rm -rf "$out" "$out.ckpt"
    ./target/release/must train --data data/pick-n-pack-160 --out "$out" --policy "$policy" \
        --steps "$steps" --batch-size 64 --lr 3e-3 --seed 0
    rm -rf "$out.ckpt"
done
