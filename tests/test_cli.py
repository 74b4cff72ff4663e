"""The command line: bad input to the demo is named with exit code 2 (the demo itself: tests/test_demo.py)."""

from __future__ import annotations

import os
import subprocess
import sys

from experiments.cli import build_parser


def run_demo(paper_path, *args: str, out) -> subprocess.CompletedProcess:
    """``python -m experiments demo`` on the paper's instances, bounded in time."""
    command = [sys.executable, "-m", "experiments", "demo", "--instances", str(paper_path), *args]
    return subprocess.run([*command, "--out", str(out)], capture_output=True, text=True, timeout=120)


def test_demo_options_and_defaults():
    args = build_parser().parse_args(["demo"])
    assert (args.instance, args.algorithm, args.seed, args.out) == ("5-1-1", "ours", 0, "out/demo")
    assert args.instances is None and args.no_video is False and args.rerun is None
    args = build_parser().parse_args(["demo", "--no-video", "--rerun", "r.rrd", "--seed", "4", "--instance", "8-3-2"])
    assert (args.no_video, args.rerun, args.seed, args.instance) == (True, "r.rrd", 4, "8-3-2")


def test_demo_names_an_unknown_instance(tmp_path, paper_path):
    result = run_demo(paper_path, "--instance", "9-9-9", out=tmp_path)
    assert result.returncode == 2
    assert "9-9-9" in result.stderr
    assert not (tmp_path / "summary.json").exists()


def test_demo_names_an_unknown_algorithm_and_a_missing_instance_file(tmp_path, paper_path):
    result = run_demo(paper_path, "--algorithm", "nosuch", out=tmp_path)
    assert result.returncode == 2 and "nosuch" in result.stderr
    result = run_demo(tmp_path / "missing.json", out=tmp_path)
    assert result.returncode == 2 and "missing.json" in result.stderr


CACHE_PROGRAM = """
import sys
from experiments.cli import use_jax_cache
use_jax_cache(sys.argv[1])
import jax, jax.numpy as jnp
f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) @ x.T, axis=0))
f(jnp.ones((96, 96))).block_until_ready()
"""


def test_the_jax_cache_keeps_compiled_programs_across_processes(tmp_path):
    args = build_parser().parse_args(["run", "--algorithms", "ours", "--out", "o", "--jax-cache", "c"])
    assert args.jax_cache == "c" and build_parser().parse_args(["demo"]).jax_cache is None
    assert build_parser().parse_args(["demo", "--jax-cache", "d"]).jax_cache == "d"
    cache = tmp_path / "jax-cache"

    def entries() -> dict:
        return {p.name: p.stat().st_mtime_ns for p in cache.rglob("*") if p.is_file()}

    def compile_once() -> dict:
        # Every program is kept (no minimum compile time): which small programs pass a timed threshold depends on load.
        env = {**os.environ, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
        command = [sys.executable, "-c", CACHE_PROGRAM, str(cache)]
        r = subprocess.run(command, capture_output=True, text=True, timeout=120, env=env)
        assert r.returncode == 0, r.stderr
        return entries()

    first = compile_once()
    assert any(name.startswith("jit__lambda") for name in first)
    assert compile_once() == first  # written by the first process, found (not written again) by the second
