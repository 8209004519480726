#!/usr/bin/env bash
# The Rust model against the PyTorch reference on the same checkpoint, shapes and threads,
# in one run: inference latency (p50/p99) at batch 1, 16 and 64, and training samples/s at
# batch 64, for Rust, PyTorch eager and PyTorch compiled (torch.compile: inference in mode
# "max-autotune-no-cudagraphs", training in the default mode; the compile time is printed
# apart and is in none of the per-call figures). Rust's inference is timed under both of its
# engines: plain Rust (backbone::native, what eval and regress run on a CPU; its figures are
# "rust"'s) and libtorch through tch; Rust's training is libtorch's (the batch in one
# data-parallel share per thread, as `must train` runs it). Training is timed in ROUNDS (5)
# alternating rounds, Rust then PyTorch eager and compiled, and each side's median is
# reported: on a shared machine a slow minute then falls on every side. Takes about 5
# minutes, most of it compiling.
# usage: scripts/bench-model.sh [--json] [MODEL_DIR]   (default: models/default)
# With --json the last line is one JSON object: {"rust": {...}, "pytorch_eager": {...},
# "pytorch_compiled": {...}}, each with p50_ms, p99_ms (batch 1), train_samples_per_sec and
# inference (per batch size) and train_rounds (every round's samples/s); "rust" also has
# engine, libtorch_inference and train_replicas.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
json=
if [ "${1:-}" = --json ]; then
    json=1
    shift
fi
model="${1:-models/default}"
cargo build --release -p must >/dev/null 2>&1 || cargo build --release -p must
rust=$(./target/release/must bench-model --model "$model" --threads 2 --batches 1,16,64 --json)
# A fresh inductor cache: the compile time is what a user's first run pays.
cache=$(mktemp -d)
trap 'rm -rf "$cache"' EXIT
# Training is timed in ROUNDS alternating rounds (Rust, then PyTorch eager and compiled), the
# median of each reported: a shared machine's slow minutes fall on every side.
rounds="${ROUNDS:-5}"
coproc PY { cd backbone/reference && TORCHINDUCTOR_CACHE_DIR="$cache" exec "$MUST_PYTHON" bench.py "../../$model" --threads 2 --batches 1,16,64 --train-rounds "$rounds" --wait 2>/dev/null; }
trained=()
# The waiting PyTorch process's CPU time (user + system, in clock ticks) while each Rust round
# runs: were its OpenMP threads spinning rather than asleep, Rust's rounds would be timed on
# less than the whole machine (measured: 0 ticks a round, docs/experiments.md).
ticks() { awk '{print $14 + $15}' "/proc/$PY_PID/stat"; }
peer=()
for _ in $(seq "$rounds"); do
    read -r _ <&"${PY[0]}"
    before=$(ticks)
    trained+=("$(./target/release/must bench-model --model "$model" --threads 2 --training-only --json)")
    peer+=($(( $(ticks) - before )))
    echo go >&"${PY[1]}"
done
echo "the waiting PyTorch process's CPU during Rust's rounds (clock ticks of $(getconf CLK_TCK)/s): ${peer[*]}" >&2
read -r py <&"${PY[0]}"
"$MUST_PYTHON" - "$rust" "$py" "$json" "${trained[@]}" <<'PY'
import json, statistics, sys
r, p, as_json = json.loads(sys.argv[1]), json.loads(sys.argv[2]), sys.argv[3]
r["train_rounds"] = [json.loads(t)["train_samples_per_sec"] for t in sys.argv[4:]]
r["train_samples_per_sec"] = statistics.median(r["train_rounds"])
eager, compiled = p["pytorch_eager"], p["pytorch_compiled"]
lt = r["libtorch_inference"]
print(f"{'':24}{'rust':>14}{'rust (tch)':>14}{'pytorch eager':>16}{'pytorch compiled':>18}{'compiled/rust':>15}{'eager/rust':>12}")
for b in r["inference"]:
    for q in ("p50_ms", "p99_ms"):
        rv, tv = r["inference"][b][q], lt[b][q]
        ev, cv = eager["inference"][b][q], compiled["inference"][b][q]
        print(f"{'batch ' + b + ' ' + q.replace('_ms', ''):24}{rv:>11.3f} ms{tv:>11.3f} ms{ev:>13.3f} ms{cv:>15.3f} ms{cv / rv:>14.2f}x{ev / rv:>11.2f}x")
rt, et, ct = r["train_samples_per_sec"], eager["train_samples_per_sec"], compiled["train_samples_per_sec"]
print(f"{'training, samples/s':24}{rt:>14.0f}{'(the same)':>14}{et:>16.0f}{ct:>18.0f}{rt / ct:>14.2f}x{rt / et:>11.2f}x")
print(f"{'training rounds':24}" + "   ".join(f"{k} {' '.join(f'{x:.0f}' for x in d['train_rounds'])}" for k, d in (("rust", r), ("eager", eager), ("compiled", compiled))) + " (alternating; medians above)")
print(f"(rust: {r['engine']} inference, libtorch training in {r['train_replicas']} data-parallel shares, {r['threads']} threads; ratios for training are rust/pytorch, for inference pytorch/rust: above 1 means rust is faster)")
c = compiled["compile_s"]
print(f"torch.compile took {c['inference']:.0f} s for the three inference shapes and {c['training']:.0f} s for training (cold cache)")
if as_json:
    keep = lambda d: {k: d[k] for k in ("p50_ms", "p99_ms", "train_samples_per_sec", "train_rounds", "inference", "engine", "libtorch_inference", "train_replicas") if k in d}
    out = {"rust": keep(r), "pytorch_eager": keep(eager), "pytorch_compiled": keep(compiled)}
    out["pytorch_compiled"]["compile_s"] = c
    out["threads"] = r["threads"]
    print(json.dumps(out))
PY
