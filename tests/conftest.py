"""Shared fixtures: the paper's instance file, read from the shared folder beside the repo."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

PAPER_INSTANCES = Path(__file__).resolve().parents[1].parent / "shared" / "benchmarks" / "paper_instances.json"


@pytest.fixture(scope="session")
def paper_path() -> Path:
    if not PAPER_INSTANCES.exists():
        pytest.fail(f"the paper's instance file is missing: {PAPER_INSTANCES}")
    return PAPER_INSTANCES


@pytest.fixture(scope="session")
def paper(paper_path):
    from sims.instances import load_instances

    return load_instances(paper_path)
