#!/usr/bin/env bash
# The test of the GPU bundle (issue 22). Not part of `cargo test`: it needs the second
# venv (.venv-gpu, torch 2.11.0) that scripts/gpu-bundle.sh makes. Run:
#
#   bash scripts/gpu/test.sh            # builds the bundle (minutes), then tests it
#   bash scripts/gpu/test.sh --no-build # tests gpu-bundle/ as it is
#   bash scripts/gpu/test.sh --judge    # only the judge (compare.py), a second, no venv
#
# What it asserts: compare.py passes metrics within tolerance and fails them outside,
# and fails a CUDA run that trained on the CPU; the bundle is at most 60 MiB, its
# binaries have no RUNPATH and need libtorch_cuda.so (so CUDA works where the image has
# a GPU); the dry run (the venv's python3 first on PATH, as on the image, no GPU) passes
# every CPU leg and prints "no GPU: skipped" for each of the three CUDA legs, and leaves
# at most 8 files (what a device call brings back) with a gpu-check.json; with a python3
# whose torch is another version the bundle refuses to run. Ends "N passed, N failed".
set -uo pipefail
cd "$(dirname "$0")/../.."
ROOT="$PWD"
BUNDLE="${CUQDS_GPU_BUNDLE:-gpu-bundle}"
VENV="${CUQDS_GPU_VENV:-.venv-gpu}"
T="$(mktemp -d -t cuqds-gpu-test.XXXXXX)"
pass=0
fail=0
ok() {
  if [ "$1" = 0 ]; then pass=$((pass + 1)); echo "ok: $2"; else fail=$((fail + 1)); echo "FAILED: $2"; fi
}
finish() {
  echo "$pass passed, $fail failed"
  [ "$fail" = 0 ] && rm -rf "$T"
  [ "$fail" = 0 ]
  exit $?
}
# The dry run is on the 2-core development machine, often shared: wider limits per
# leg than on the GPU machine's 16 cores (run.sh's CUQDS_GPU_CHECK_SLOWER).
export CUQDS_GPU_CHECK_SLOWER="${CUQDS_GPU_CHECK_SLOWER:-4}"
export CUQDS_GPU_CHECK_SECONDS="${CUQDS_GPU_CHECK_SECONDS:-3000}"

# --- the judge, on made-up runs ---
fake_run() { # DIR DEVICE MIN_ADE_1 CR
  mkdir -p "$1/training/000"
  printf '[{"cell": "000", "axes": {}, "metrics": {"min_ade_1": %s, "cr": %s}}]\n' "$3" "$4" >"$1/summary.json"
  printf '{"device": "%s", "samples_per_second": 1000.0, "seconds": 2.0, "best_epoch": 1}\n' "$2" >"$1/training/000/train.json"
}
judge() { python3 scripts/gpu/compare.py "$@" >"$T/judge.out" 2>&1; }
fake_run "$T/cpu" cpu 2.00 0.90
fake_run "$T/near" cuda:0 2.05 0.91
fake_run "$T/far" cuda:0 2.30 0.91
fake_run "$T/oncpu" cpu 2.00 0.90
SPECS="min_ade_1:0.05:0 cr:0:0.02"
# shellcheck disable=SC2086
judge run "$T/rec" c cuda "$T/near" --device cuda --against "$T/cpu" $SPECS
ok $? "a CUDA run within tolerance passes: $(cat "$T/judge.out")"
# shellcheck disable=SC2086
judge run "$T/rec" c cuda "$T/far" --device cuda --against "$T/cpu" $SPECS
[ $? = 1 ] && grep -q "^FAIL c cuda: cell 000 min_ade_1: cpu 2, cuda 2.3" "$T/judge.out"
ok $? "a CUDA run outside tolerance fails: $(cat "$T/judge.out")"
# shellcheck disable=SC2086
judge run "$T/rec" c cuda "$T/oncpu" --device cuda --against "$T/cpu" $SPECS
[ $? = 1 ] && grep -q "expected cuda" "$T/judge.out"
ok $? "a 'CUDA' run that trained on the CPU fails: $(cat "$T/judge.out")"
echo '{"cpu_ms": 12.5, "cuda_ms": 1.5, "max_rel_diff": 3e-5}' >"$T/v.json"
judge json "$T/rec" v cuda "$T/v.json" --max max_rel_diff=1e-6
[ $? = 1 ] && grep -q "max_rel_diff = 3e-05 (at most 1e-6)" "$T/judge.out"
ok $? "a variance difference over its limit fails: $(cat "$T/judge.out")"
judge report "$T/rec" "$T/report.json"
[ $? = 1 ] && grep -q "gpu-check: FAIL" "$T/judge.out" &&
  python3 -c "import json,sys; d=json.load(open(sys.argv[1])); assert (d['passed'], d['failed']) == (1, 3), d" "$T/report.json"
ok $? "the report counts 1 passed, 3 failed and says FAIL"
[ "${1:-}" = --judge ] && finish

# --- the bundle ---
if [ "${1:-}" != --no-build ]; then
  bash scripts/gpu-bundle.sh >"$T/build.log" 2>&1
  ok $? "scripts/gpu-bundle.sh builds the bundle ($(tail -n 1 "$T/build.log"))"
fi
[ -x "$VENV/bin/python3" ] && [ -f "$BUNDLE/run.sh" ] || {
  echo "FAILED: no $VENV or no $BUNDLE/run.sh: run bash scripts/gpu-bundle.sh first"
  fail=$((fail + 1))
  finish
}
size=$(du -sb "$BUNDLE" | cut -f1)
[ "$size" -le $((60 * 1048576)) ]
ok $? "the bundle is $size bytes, at most 60 MiB"
for b in "$BUNDLE"/bin/*; do
  [ -z "$("$VENV/bin/patchelf" --print-rpath "$b")" ]
  ok $? "$(basename "$b") has no RUNPATH"
done
"$VENV/bin/patchelf" --print-needed "$BUNDLE/bin/cuqds-engine" | grep -qx libtorch_cuda.so
ok $? "cuqds-engine needs libtorch_cuda.so"

# The dry run: the venv's python3 first on PATH, as on the image.
PATH="$ROOT/$VENV/bin:$PATH" CUQDS_GPU_CHECK_OUT="$T/out" CUQDS_GPU_CHECK_WORK="$T/work" OUT='' bash "$BUNDLE/run.sh" >"$T/dry.log" 2>&1
rc=$?
cat "$T/dry.log"
has_gpu=$("$VENV/bin/python3" -W ignore -c 'import torch; print(int(torch.cuda.is_available()))')
[ "$rc" = 0 ] && tail -n 1 "$T/dry.log" | grep -qx "gpu-check: PASS"
ok $? "the dry run passes (exit status $rc)"
if [ "$has_gpu" = 0 ]; then
  [ "$(grep -c '^SKIP .* cuda: no GPU: skipped$' "$T/dry.log")" = 3 ]
  ok $? "each of the 3 CUDA legs says no GPU: skipped"
  python3 -c "
import json, sys
d = json.load(open(sys.argv[1]))
legs = {(r['check'], r['leg']): r['status'] for r in d['records']}
want = {(c, l): s for c in ('mlp_gpr', 'gpr_variance', 'torch_export') for l, s in (('cpu', 'PASS'), ('cuda', 'SKIP'))}
assert legs == want, legs
assert d['records'][0]['training']['samples_per_second'] > 0, d['records'][0]
" "$T/out/gpu-check.json"
  ok $? "gpu-check.json has the 3 CPU legs passed (with samples/s) and the 3 CUDA legs skipped"
fi
n=$(find "$T/out" -type f | wc -l)
[ "$n" -le 8 ] && [ -z "$(find "$T/out" -mindepth 2)" ]
ok $? "$n files in the output folder, no subfolder (a device call brings back 8)"

# Another torch version: the bundle must refuse, naming both versions.
if [ -x /work/main/.venv/bin/python3 ] || [ -x .venv/bin/python3 ]; then
  other=.venv/bin
  [ -x "$other/python3" ] || other=/work/main/.venv/bin
  PATH="$(cd "$other" && pwd):$PATH" CUQDS_GPU_CHECK_OUT="$T/out2" CUQDS_GPU_CHECK_WORK="$T/work2" OUT='' bash "$BUNDLE/run.sh" >"$T/wrong.log" 2>&1
  [ $? = 1 ] && grep -q "the bundle is linked against libtorch 2.11.0" "$T/wrong.log"
  ok $? "with another torch the bundle refuses: $(head -n 1 "$T/wrong.log")"
fi
finish
