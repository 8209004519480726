"""Compare the PyTorch reference with outputs the Rust model wrote.

usage: parity.py MODEL_DIR IO_FILE [TOLERANCE]
IO_FILE holds the inputs (pick, pack, proprio, goal, and goal_image for a model with it) and the Rust outputs (readouts,
progress, chunk.<head>). Prints the largest absolute difference; exits 1 above tolerance.
"""

import sys

import torch
from safetensors.torch import load_file

import must_ref


def main():
    model_dir, io_file = sys.argv[1], sys.argv[2]
    tol = float(sys.argv[3]) if len(sys.argv) > 3 else 1e-4
    torch.set_num_threads(1)
    cfg, meta, w = must_ref.load(model_dir)
    io = load_file(io_file)
    with torch.no_grad():
        r, progress, chunks = must_ref.forward(cfg, meta, w, io["pick"], io["pack"], io["proprio"], io["goal"], io.get("goal_image"))
    diffs = {"readouts": (r - io["readouts"]).abs().max().item()}
    if progress is not None:
        diffs["progress"] = (progress - io["progress"]).abs().max().item()
    for name, chunk in chunks.items():
        diffs[f"chunk.{name}"] = (chunk - io[f"chunk.{name}"]).abs().max().item()
    worst = max(diffs.values())
    print(" ".join(f"{k}={v:.2e}" for k, v in diffs.items()), f"max={worst:.2e}")
    sys.exit(0 if worst <= tol else 1)


if __name__ == "__main__":
    main()
