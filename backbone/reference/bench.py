"""The PyTorch (eager) side of `scripts/bench-model.sh`: the same measurements as
`must bench-model`, on the reference implementation, with the same shapes and threads.

usage: bench.py MODEL_DIR [--threads 2] [--iters 300] [--train-steps 40] [--batch-size 64]
"""

import argparse
import json
import time

import torch

import must_ref


def synthetic(cfg, b):
    img = lambda: torch.randint(0, 4, (b, 2, cfg["image_height"], cfg["image_width"]), dtype=torch.uint8)
    return img(), img(), torch.randn(b, cfg["proprio_dim"]), torch.randint(0, 10, (b, cfg["goal_tokens"]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=300)
    ap.add_argument("--train-steps", type=int, default=40)
    ap.add_argument("--batch-size", type=int, default=64)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    # The Rust side flushes denormals to zero (backbone::flush_denormals); so does this one.
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    cfg, meta, w = must_ref.load(a.model)
    one = synthetic(cfg, 1)
    with torch.no_grad():
        for _ in range(20):
            must_ref.forward(cfg, meta, w, *one)
        times = []
        for _ in range(a.iters):
            t = time.perf_counter()
            _, _, chunks = must_ref.forward(cfg, meta, w, *one)
            next(iter(chunks.values()))[0, 0, 0].item()
            times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    pct = lambda p: times[round((len(times) - 1) * p)]

    # Training: backbone, one head, progress head, L1 losses, backward, Adam.
    head = next(iter(meta["heads"]))
    trained = {k: v.clone().requires_grad_(True) for k, v in w.items()
               if k.startswith("backbone.") or k.startswith("progress.") or k.startswith(f"heads.{head}.")}
    ww = dict(w)
    ww.update(trained)
    opt = torch.optim.Adam(trained.values(), lr=1e-4)
    batch = synthetic(cfg, a.batch_size)
    target = torch.randn(a.batch_size, cfg["chunk_len"], cfg["action_dim"])
    labels = torch.rand(a.batch_size, len(meta["skills"]))

    def step():
        r = must_ref.backbone(cfg, ww, *batch)
        out = must_ref.head_chunk(cfg, ww, head, r)
        loss = (out - target).abs().mean()
        if meta["policy"] == "must":
            prog = torch.sigmoid(must_ref.linear(ww, "progress.out.", must_ref.pool(ww, "progress.pool.", r, cfg["heads"])))
            loss = loss + (prog - labels).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item()

    for _ in range(3):
        step()
    t = time.perf_counter()
    for _ in range(a.train_steps):
        step()
    sps = a.train_steps * a.batch_size / (time.perf_counter() - t)
    print(json.dumps({"impl": "pytorch-eager", "p50_ms": round(pct(0.5), 4), "p99_ms": round(pct(0.99), 4),
                      "train_samples_per_sec": round(sps, 1), "threads": a.threads}))


if __name__ == "__main__":
    main()
