#!/usr/bin/env bash
# The build without libtorch: `must` without its `train` feature and the shipped skill
# plugins, into target/light/. It downloads no torch and compiles no C++. Every command but
# train, expand, finetune and bench-model is there, on the CPU.
#
# By default in the `light` profile (release code, stripped, the cold crates unoptimised:
# Cargo.toml), the quickest to build from nothing. With --release, in the release profile
# instead, whose dependencies a full build then reuses (workspace-hack/ gives them the same
# features in both builds), copied to target/light/ and stripped: scripts/test.sh builds
# both builds that way.
set -euo pipefail
cd "$(dirname "$0")/.."
packages=(-p must --no-default-features -p must-skill-flip -p must-skill-pick
    -p must-skill-pack -p must-skill-push -p must-skill-center)
if [ "${1:-}" = "--release" ]; then
    shift
    cargo build --locked --release "${packages[@]}" "$@"
    mkdir -p target/light
    # Written aside and renamed: a test never finds half a binary.
    cp target/release/must target/light/.must.partial
    strip target/light/.must.partial
    mv target/light/.must.partial target/light/must
    for lib in target/release/libmust_skill_*.so; do
        cp "$lib" "target/light/.$(basename "$lib").partial"
        mv "target/light/.$(basename "$lib").partial" "target/light/$(basename "$lib")"
    done
else
    cargo build --locked --profile light "${packages[@]}" "$@"
fi
