#!/usr/bin/env bash
# Builds gpu-bundle/ (git-ignored, at most 60 MiB): the GPU check, ready to carry to a
# GPU machine that has PyTorch 2.11.0 in its python3 and no Rust (issue 22; the lent
# machines' image). docs/models.md ("The GPU check") says why and what it checks.
#
# cuqds itself is built against torch 2.13.0 with tch 0.26 (the one supported build).
# The bundle is a second build of the same sources against torch 2.11.0 with tch 0.24
# (torch-sys 0.24 pins exactly 2.11.0, the GPU image's version):
#
#   1. a second git-ignored venv, .venv-gpu (CUQDS_GPU_VENV), with torch==2.11.0 (the
#      PyPI wheel, CUDA 13.0 like the image's, ~4.6 GB once) and patchelf;
#   2. a copy of the working tree in target/gpu-bundle-src whose workspace pins tch and
#      torch-sys to 0.24.0, with its own Cargo.lock (main's, with those two moved);
#   3. its own target dir, target/gpu-bundle-target, seeded from target/release the
#      first time so that arrow, parquet and the rest are not compiled again;
#   4. gpu-bundle/: cuqds, cuqds-engine and the gpr_variance example, stripped and
#      without their RUNPATH (run.sh sets LD_LIBRARY_PATH to the image's torch/lib),
#      with scripts/gpu/ (run.sh, the configs, compare.py) and scripts/export_model.py.
#
# Run it here (2 cores: the first build takes tens of minutes, later ones a few); then
# on the GPU machine: bash gpu-bundle/run.sh (scripts/gpu-check.sh does both).
# Environment: CUQDS_GPU_VENV (default .venv-gpu), CUQDS_GPU_BUNDLE (default gpu-bundle).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"

TORCH_VERSION="2.11.0"
TCH_VERSION="0.24.0"
MAX_MIB=60
VENV="${CUQDS_GPU_VENV:-.venv-gpu}"
BUNDLE="${CUQDS_GPU_BUNDLE:-gpu-bundle}"
SRC="$ROOT/target/gpu-bundle-src"
export CARGO_TARGET_DIR="$ROOT/target/gpu-bundle-target"
say() { echo "[gpu-bundle] $*" >&2; }

# 1. The venv with the image's torch.
have_torch() {
  [ -x "$VENV/bin/python" ] &&
    [ "$("$VENV/bin/python" -c 'import torch; print(torch.__version__.split("+")[0])' 2>/dev/null)" = "$TORCH_VERSION" ]
}
if ! have_torch; then
  say "creating $VENV with torch==$TORCH_VERSION (one time, ~4.6 GB)"
  [ -x "$VENV/bin/python" ] || "${PYTHON:-python3}" -m venv "$VENV"
  "$VENV/bin/pip" install --quiet --disable-pip-version-check "torch==$TORCH_VERSION"
  have_torch || { say "torch $TORCH_VERSION did not install into $VENV"; exit 1; }
fi
[ -x "$VENV/bin/patchelf" ] || "$VENV/bin/pip" install --quiet --disable-pip-version-check patchelf
TORCH_DIR="$("$VENV/bin/python" -W ignore -c 'import os, torch; print(os.path.dirname(torch.__file__))')"
[ -f "$TORCH_DIR/lib/libtorch_cuda.so" ] || {
  say "$TORCH_DIR/lib has no libtorch_cuda.so: a CPU-only wheel would give a bundle without CUDA"
  exit 1
}

# 2. The source copy: the working tree as it is (tracked and untracked-not-ignored
# files, with their mtimes, so that an unchanged crate is not rebuilt), tch pinned.
say "copying the sources to ${SRC#"$ROOT"/}"
rm -rf "$SRC"
mkdir -p "$SRC"
git ls-files -z --cached --others --exclude-standard |
  while IFS= read -r -d '' f; do [ -e "$f" ] && printf '%s\0' "$f"; done |
  tar --null -T - -cf - | tar -xf - -C "$SRC"
sed -i -e "s/^tch = \"[^\"]*\"$/tch = \"=$TCH_VERSION\"/" \
  -e "s/^torch-sys = \"[^\"]*\"$/torch-sys = \"=$TCH_VERSION\"/" "$SRC/Cargo.toml"
for c in tch torch-sys; do
  grep -qx "$c = \"=$TCH_VERSION\"" "$SRC/Cargo.toml" ||
    { say "could not pin $c in the copy's Cargo.toml (is it still \`$c = \"…\"\` in [workspace.dependencies]?)"; exit 1; }
done

# 3. Build, with the target dir seeded once from the main build.
if [ ! -d "$CARGO_TARGET_DIR/release" ] && [ -d target/release/deps ]; then
  say "seeding ${CARGO_TARGET_DIR#"$ROOT"/} from target/release (deps, build scripts' outputs)"
  mkdir -p "$CARGO_TARGET_DIR/release"
  for d in deps build .fingerprint; do cp -a "target/release/$d" "$CARGO_TARGET_DIR/release/"; done
fi
export LIBTORCH="$TORCH_DIR" LIBTORCH_CXX11_ABI=1
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-1}"
# This machine has no GPU, so build.rs would leave libtorch_cuda unlinked; the bundle
# is for a GPU machine and must link it.
export CUQDS_LINK_CUDA=1
unset LIBTORCH_USE_PYTORCH LIBTORCH_BYPASS_VERSION_CHECK
say "cargo build --release (cuqds, cuqds-engine, example gpr_variance) against torch $TORCH_VERSION, tch $TCH_VERSION"
(cd "$SRC" && cargo build --release --quiet -p cuqds -p cuqds-engine --bins \
  --example gpr_variance)
for c in tch torch-sys; do
  v=$(grep -A1 -x "name = \"$c\"" "$SRC/Cargo.lock" | sed -n 's/^version = "\(.*\)"/\1/p')
  [ "$v" = "$TCH_VERSION" ] || { say "the copy's Cargo.lock has $c $v, not $TCH_VERSION"; exit 1; }
done

LD_LIBRARY_PATH="$TORCH_DIR/lib" "$VENV/bin/patchelf" --print-needed "$CARGO_TARGET_DIR/release/cuqds-engine" |
  grep -qx libtorch_cuda.so || { say "the bundle's cuqds-engine does not link libtorch_cuda.so"; exit 1; }

# 4. The bundle.
rm -rf "$BUNDLE"
mkdir -p "$BUNDLE/bin"
rel="$CARGO_TARGET_DIR/release"
cp "$rel/cuqds" "$rel/cuqds-engine" "$rel/examples/gpr_variance" "$BUNDLE/bin/"
for b in "$BUNDLE"/bin/*; do
  strip "$b"
  "$VENV/bin/patchelf" --remove-rpath "$b"
done
cp scripts/gpu/run.sh scripts/gpu/compare.py scripts/gpu/*.yaml "$BUNDLE/"
cp scripts/export_model.py "$BUNDLE/"
echo "$TORCH_VERSION" >"$BUNDLE/torch-version"
{
  echo "cuqds GPU check bundle (scripts/gpu-bundle.sh); run: bash $BUNDLE/run.sh"
  echo "commit: $(git rev-parse HEAD)$(git diff --quiet HEAD -- . 2>/dev/null || echo ' + uncommitted changes')"
  echo "built: $(date -u +%Y-%m-%dT%H:%M:%SZ) on $(uname -m)"
  echo "torch: $TORCH_VERSION (needed at run time: python3's torch, same version), tch $TCH_VERSION"
  echo "needs: $(LD_LIBRARY_PATH="$TORCH_DIR/lib" "$VENV/bin/patchelf" --print-needed "$BUNDLE/bin/cuqds-engine" | grep -E 'torch|c10' | tr '\n' ' ')"
} >"$BUNDLE/MANIFEST"
size=$(du -sb "$BUNDLE" | cut -f1)
mib=$(((size + 1048575) / 1048576))
if [ "$mib" -gt "$MAX_MIB" ]; then
  say "$BUNDLE is $mib MiB, over the $MAX_MIB MiB limit"
  exit 1
fi
echo "gpu-bundle: wrote $BUNDLE/ ($mib MiB, $size bytes): bash $BUNDLE/run.sh on the GPU machine"
