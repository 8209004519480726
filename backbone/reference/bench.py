"""The PyTorch side of `scripts/bench-model.sh`: the same measurements as `must bench-model`,
on the reference implementation, with the same shapes and threads, eager and compiled.

Compiled means `torch.compile` as a user after speed would run it: inference in
`mode="max-autotune-no-cudagraphs"` (one compilation per batch size, the shapes are static),
training in the default mode (the forward pass and losses compiled, backward through the
compiled graph, Adam as eager). Compile time is timed apart, never in the per-call figures.

usage: bench.py MODEL_DIR [--threads 2] [--iters 300] [--train-steps 40] [--batch-size 64]
                          [--batches 1,16,64] [--no-compile] [--train-rounds 1] [--wait]
Prints one JSON line: {"pytorch_eager": {...}, "pytorch_compiled": {...}}.
"""

import argparse
import json
import statistics
import sys
import time

import torch

import must_ref


def synthetic(cfg, b):
    img = lambda: torch.randint(0, 4, (b, 2, cfg["image_height"], cfg["image_width"]), dtype=torch.uint8)
    return img(), img(), torch.randn(b, cfg["proprio_dim"]), torch.randint(0, 10, (b, cfg["goal_tokens"]))


def pct(times, p):
    return times[round((len(times) - 1) * p)]


def time_inference(fn, inputs, iters):
    """p50 and p99 of one call in ms, after a warm-up; the first output element is read so
    that the work is done before the clock stops."""
    with torch.no_grad():
        for _ in range(20):
            fn(*inputs)
        times = []
        for _ in range(iters):
            t = time.perf_counter()
            _, _, chunks = fn(*inputs)
            next(iter(chunks.values()))[0, 0, 0].item()
            times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    return pct(times, 0.5), pct(times, 0.99)


def trainer(cfg, meta, w, batch_size, compiled):
    """One MuST training step (backbone, one head, progress head, L1 losses, backward, Adam),
    as `must bench-model` times it; returns (step, seconds spent compiling)."""
    head = next(iter(meta["heads"]))
    trained = {k: v.clone().requires_grad_(True) for k, v in w.items()
               if k.startswith("backbone.") or k.startswith("progress.") or k.startswith(f"heads.{head}.")}
    ww = dict(w)
    ww.update(trained)
    opt = torch.optim.Adam(trained.values(), lr=1e-4)
    batch = synthetic(cfg, batch_size)
    target = torch.randn(batch_size, cfg["chunk_len"], cfg["action_dim"])
    must = meta["policy"] == "must"
    # The core progress head's outputs (a skill added by `must expand` has its own).
    n = ww["progress.out.weight"].shape[0] if must else 1
    labels = torch.rand(batch_size, n)

    def loss_of(pick, pack, proprio, goal, target, labels):
        r = must_ref.backbone(cfg, ww, pick, pack, proprio, goal)[:, -cfg["readouts"]:]
        out = must_ref.head_chunk(cfg, ww, head, r)
        loss = (out - target).abs().mean()
        if must:
            prog = torch.sigmoid(must_ref.linear(ww, "progress.out.", must_ref.pool(ww, "progress.pool.", r, cfg["heads"])))
            loss = loss + (prog - labels).abs().mean()
        return loss

    loss_fn = torch.compile(loss_of) if compiled else loss_of

    def step():
        loss = loss_fn(*batch, target, labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item()

    t = time.perf_counter()
    step()
    compile_s = time.perf_counter() - t if compiled else 0.0
    return step, compile_s


def time_training(step, steps, batch_size):
    for _ in range(3):
        step()
    t = time.perf_counter()
    for _ in range(steps):
        step()
    return steps * batch_size / (time.perf_counter() - t)


def measure(cfg, meta, w, a, compiled):
    forward = lambda *x: must_ref.forward(cfg, meta, w, *x)
    inference = {}
    compile_s = 0.0
    for b in a.batches:
        inputs = synthetic(cfg, b)
        fn = forward
        if compiled:
            # A fresh compilation per batch size: what a user with fixed shapes gets.
            fn = torch.compile(forward, mode="max-autotune-no-cudagraphs", dynamic=False)
            t = time.perf_counter()
            with torch.no_grad():
                fn(*inputs)
            compile_s += time.perf_counter() - t
        p50, p99 = time_inference(fn, inputs, a.iters if b == 1 else max(a.iters // 4, 20))
        inference[str(b)] = {"p50_ms": round(p50, 4), "p99_ms": round(p99, 4),
                             "samples_per_sec": round(b / p50 * 1e3, 1)}
    step, train_compile_s = trainer(cfg, meta, w, a.batch_size, compiled)
    first = inference[str(a.batches[0])]
    out = {"p50_ms": first["p50_ms"], "p99_ms": first["p99_ms"], "inference": inference, "threads": a.threads}
    if compiled:
        out["compile_s"] = {"inference": round(compile_s, 1), "training": round(train_compile_s, 1)}
    return out, step


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--train-steps", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--batches", default="1,16,64", help="inference batch sizes, the first one reported as p50_ms")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--train-rounds", type=int, default=1, help="training timed this many times; the median is reported")
    ap.add_argument("--wait", action="store_true", help="before each training round, print {\"ready\": N} and wait for a line on stdin")
    a = ap.parse_args()
    a.batches = [int(b) for b in a.batches.split(",")]
    torch.set_num_threads(a.threads)
    # The Rust side flushes denormals to zero (backbone::flush_denormals); so does this one.
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    cfg, meta, w = must_ref.load(a.model)
    result, steps = {}, {}
    result["pytorch_eager"], steps["pytorch_eager"] = measure(cfg, meta, w, a, compiled=False)
    if not a.no_compile:
        torch.manual_seed(0)
        result["pytorch_compiled"], steps["pytorch_compiled"] = measure(cfg, meta, w, a, compiled=True)
    # Training is timed in rounds (eager, then compiled, in each); with --wait each round
    # waits for a line on stdin after saying it is ready, so that the caller can run its own
    # rounds in between and a slow minute of a shared machine falls on both sides.
    rounds = {k: [] for k in steps}
    for r in range(a.train_rounds):
        if a.wait:
            print(json.dumps({"ready": r}), flush=True)
            if not sys.stdin.readline():
                break
        for k, step in steps.items():
            rounds[k].append(round(time_training(step, a.train_steps, a.batch_size), 1))
    for k, sps in rounds.items():
        result[k]["train_samples_per_sec"] = statistics.median(sps)
        result[k]["train_rounds"] = sps
    print(json.dumps(result))


if __name__ == "__main__":
    main()
