#!/usr/bin/env bash
# Set up (libtorch, once), build both builds, and run every test of the workspace, optimized.
set -euo pipefail
cd "$(dirname "$0")/.."
# The light build (no libtorch) first, which tests/tests/integration/light_build.rs checks against the
# full one; in the release profile, so that the full build reuses its dependencies.
bash scripts/light-build.sh --release
source scripts/env.sh
# The plugin tests load the built cdylibs and run the `must` binary: build them all first
# (the test targets are nextest's to build, once).
cargo build --release --workspace
if cargo nextest --version >/dev/null 2>&1; then
    # --status-level skip: tests that do not apply here (the CUDA ones) are named as skipped.
    cargo nextest run --release --workspace --no-fail-fast --status-level skip "$@"
else
    cargo test --release --workspace --no-fail-fast "$@"
fi
