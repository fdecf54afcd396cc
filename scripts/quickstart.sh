#!/usr/bin/env bash
# README command 1: set up (once), build, and run the main job on synthetic data.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release --quiet --bin cuqds
exec target/release/cuqds run configs/quickstart.yaml "$@"
