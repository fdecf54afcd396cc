#!/usr/bin/env bash
# README command 2: set up (once), build, and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# Two cores: keep libtorch from oversubscribing while cargo runs tests in parallel.
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
cargo test --release --workspace "$@"
