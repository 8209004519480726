#!/usr/bin/env bash
# Inference latency (batch 1, p50/p99) and training samples/s of the Rust model against the
# PyTorch reference on the same checkpoint, shapes and threads, in one run.
# usage: scripts/bench-model.sh [MODEL_DIR]   (default: models/default)
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
model="${1:-models/default}"
cargo build --release -p must >/dev/null 2>&1 || cargo build --release -p must
rust=$(./target/release/must bench-model --model "$model" --threads 2 --json)
py=$(cd backbone/reference && "$MUST_PYTHON" bench.py "../../$model" --threads 2)
echo "rust:    $rust"
echo "pytorch: $py"
"$MUST_PYTHON" - "$rust" "$py" <<'PY'
import json, sys
r, p = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print(f"inference p50: rust {r['p50_ms']:.3f} ms, pytorch {p['p50_ms']:.3f} ms -> pytorch/rust = {p['p50_ms']/r['p50_ms']:.2f}x")
print(f"inference p99: rust {r['p99_ms']:.3f} ms, pytorch {p['p99_ms']:.3f} ms -> pytorch/rust = {p['p99_ms']/r['p99_ms']:.2f}x")
print(f"training: rust {r['train_samples_per_sec']:.0f} samples/s, pytorch {p['train_samples_per_sec']:.0f} -> rust/pytorch = {r['train_samples_per_sec']/p['train_samples_per_sec']:.2f}x")
PY
