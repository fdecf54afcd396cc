#!/usr/bin/env bash
# Idempotent setup shared by the README's two commands: a project-local virtualenv
# with the exact PyTorch that tch 0.26 needs, and the `.venv/torch` link that
# `.cargo/config.toml` points LIBTORCH at. Safe to run any number of times.
set -euo pipefail
cd "$(dirname "$0")/.."

TORCH_VERSION="2.13.0"
# The installer setup uses for torch (pip is the fallback).
UV_VERSION="0.13.15"
VENV=".venv"
PY="${PYTHON:-python3}"

# Both checks read the installed package's metadata and location without importing
# torch: an import takes 5-10 s on 2 cores, and every README command runs this script.
# The library check below and the build itself catch a broken install.
have_torch() {
  [ -x "$VENV/bin/python" ] &&
    [ "$("$VENV/bin/python" -c 'import importlib.metadata as m; print(m.version("torch").split("+")[0])' 2>/dev/null)" = "$TORCH_VERSION" ]
}

if ! have_torch; then
  echo "[setup] creating $VENV with torch==$TORCH_VERSION (one time, ~30 s to 2 minutes, ~4.7 GB)" >&2
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  # uv (a PyPI package, ~20 MB) fetches and unpacks torch's ~20 wheels in parallel:
  # 22 s against pip's 63 s on the 2-core machine (docs/build.md). --no-cache leaves no
  # second copy of the 4.7 GB behind; --native-tls trusts the system's certificates
  # (pip's). Where uv cannot install (no uv wheel, an index that only pip's own
  # configuration names), pip does it as before. Neither writes .pyc files at install
  # time (Python writes those of the modules it imports when it first does).
  if ! { "$VENV/bin/pip" install --quiet --disable-pip-version-check "uv==$UV_VERSION" 2>/dev/null &&
    "$VENV/bin/uv" pip install --quiet --no-cache --native-tls --python "$VENV/bin/python" \
      "torch==$TORCH_VERSION"; }; then
    echo "[setup] uv could not install torch; installing with pip" >&2
    "$VENV/bin/pip" install --quiet --disable-pip-version-check --no-compile "torch==$TORCH_VERSION"
  fi
  have_torch || { echo "[setup] torch $TORCH_VERSION did not install into $VENV" >&2; exit 1; }
fi

torch_dir="$("$VENV/bin/python" -c 'import importlib.util as u, os; print(os.path.dirname(u.find_spec("torch").origin))' 2>/dev/null)"
if [ "$(readlink "$VENV/torch" 2>/dev/null)" != "$torch_dir" ]; then
  ln -sfn "$torch_dir" "$VENV/torch"
fi
[ -f "$VENV/torch/lib/libtorch_cpu.so" ] || { echo "[setup] $VENV/torch/lib/libtorch_cpu.so is missing" >&2; exit 1; }
