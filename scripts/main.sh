#!/usr/bin/env bash
# Set up (or refresh) the virtual environment, then run the main job: `jaxrecon demo`, one trial of ours on
# instance 5-1-1 (about 1.5 minutes on 2 CPU cores the first time, under one after) that prints one line per
# action and writes out/demo/ summary.json (the trial record), demo.mp4 (the camera's video) and
# reconstruction.png.
# Arguments are passed to `jaxrecon demo` (e.g. --instance 5-2-3 --seed 1 --out out/x --rerun out/x/run.rrd).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
bash "$root/scripts/setup.sh"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
# Compiled JAX programs are kept in out/jax-cache, so later runs skip most compilation (a later --jax-cache wins).
exec "${JAXRECON_VENV:-$root/.venv}/bin/jaxrecon" demo --jax-cache "$root/out/jax-cache" "$@"
