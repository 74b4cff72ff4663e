#!/usr/bin/env bash
# Set up (or refresh) the virtual environment, then run the main job: `jaxrecon demo`.
# Arguments are passed to `jaxrecon demo` (e.g. --instance 5-2-3 --out out/demo).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bash "$root/scripts/setup.sh"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec "${JAXRECON_VENV:-$root/.venv}/bin/jaxrecon" demo "$@"
