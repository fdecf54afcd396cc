#!/usr/bin/env bash
# Rerun the uncertainty-quality study of docs/uq-study.md (issue 12): the four
# configs/uq-study*.yaml, three seeds each, into results/<config name>/. Each run's
# tables (mean ± std over seeds) are in results/<name>/tables.md. About 15 minutes
# on 2 cores (ETH/UCY is the longest); trained models are cached, so a re-run is fast.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
cargo build --release --quiet -p cuqds -p cuqds-engine --bins
for c in uq-study uq-study-joint uq-study-eth-ucy uq-study-argoverse1; do
  echo "[uq-study] $c" >&2
  target/release/cuqds run "configs/$c.yaml" --quiet > /dev/null
  echo "  tables: results/$c/tables.md" >&2
done
