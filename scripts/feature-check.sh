#!/usr/bin/env bash
# The test build must not recompile a dependency that the main build compiled: every
# crate shared by the two dependency graphs must resolve with the same features.
# Prints the crates whose features differ and exits 1 if there are any.
set -euo pipefail
cd "$(dirname "$0")/.."
tree() { cargo tree --workspace --locked -e "$1" -f '{p} [{f}]' --prefix none 2>/dev/null | sed 's/ (\*)$//' | sort -u; }
bins=$(tree normal,build)
tests=$(tree normal,build,dev)
# Crates present in both graphs but with another feature set in the test graph.
diff=$(comm -13 <(echo "$bins") <(echo "$tests") | while read -r name version rest; do
  if echo "$bins" | grep -q "^$name $version "; then echo "$name $version: test build $rest"; fi
done)
if [ -n "$diff" ]; then
  echo "feature-check: the test build resolves other features than the main build:" >&2
  echo "$diff" >&2
  exit 1
fi
echo "feature-check: the main and the test build share every dependency's features"
