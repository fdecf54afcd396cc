#!/usr/bin/env bash
# README command 1: set up (once), build, and run the main job on synthetic data.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# The launcher `cuqds` and the libtorch engine it starts for `run`.
cargo build --release --quiet -p cuqds -p cuqds-engine --bins
# Two training groups at a time (of the three; libtorch's threads are shared out so
# that jobs x threads stays within the cores), unless the arguments choose: the results
# are the same for any --jobs (tests/integration/harness.rs); on 2 cores the run takes
# 0.71 of the time with one job (median of 3 each: 23.1 s against 32.5 s).
jobs=(--jobs 2)
for a in "$@"; do
  case "$a" in --jobs | --jobs=*) jobs=() ;; esac
done
exec target/release/cuqds run configs/quickstart.yaml "${jobs[@]}" "$@"
