#!/usr/bin/env bash
# The build without libtorch: `must` without its `train` feature and the shipped skill
# plugins, into target/light/ (the `light` profile: release, stripped). It downloads no
# torch and compiles no C++. Every command but train, expand, finetune and bench-model is
# there, on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --locked --profile light -p must --no-default-features \
    -p must-skill-flip -p must-skill-pick -p must-skill-pack -p must-skill-push \
    -p must-skill-center "$@"
