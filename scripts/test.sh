#!/usr/bin/env bash
# Set up (or refresh) the virtual environment, then run the test suite on the CPU.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bash "$root/scripts/setup.sh"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
cd "$root"
exec "${JAXRECON_VENV:-$root/.venv}/bin/python" -m pytest "$@"
