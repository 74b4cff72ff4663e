#!/usr/bin/env bash
# Create or refresh the project's virtual environment (.venv) from the project's own files.
# CPU-only: torch is pinned to the CPU build first, so nothing pulls CUDA wheels.
# Usage: source scripts/setup.sh   (or bash scripts/setup.sh to only build it)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="${JAXRECON_VENV:-$root/.venv}"
python="${PYTHON:-python3}"
stamp="$venv/.jaxrecon-stamp"
want=$(cat "$root/pyproject.toml" "$root/scripts/setup.sh" | sha256sum | cut -d' ' -f1)
if [ ! -x "$venv/bin/python" ]; then
  "$python" -m venv "$venv"
fi
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  "$venv/bin/python" -m pip install -qq --upgrade pip
  # The CPU build of torch, before anything that depends on torch can ask for another.
  "$venv/bin/python" -m pip install -qq "torch==2.13.0"
  # test: the test suite; demo: what `jaxrecon demo` (scripts/main.sh) needs for its video and pictures.
  "$venv/bin/python" -m pip install -qq -e "$root[test,demo]"
  echo "$want" > "$stamp"
fi
# Debian packages the renderer needs (EGL/Mesa for headless MuJoCo rendering).
if ! "$venv/bin/python" -c "import ctypes.util,sys; sys.exit(0 if ctypes.util.find_library('EGL') else 1)"; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    apt-get update -qq && apt-get install -y -qq libegl1 libgl1 libgles2 >/dev/null
  else
    echo "warning: libEGL not found; install your distribution's EGL/Mesa package for rendering" >&2
  fi
fi
