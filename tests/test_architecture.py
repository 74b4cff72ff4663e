"""Knowledge flows one way: the robot's mind (jaxrecon) never imports the world (sims)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def forbidden_imports(package_dir: Path, forbidden: tuple[str, ...]) -> list[str]:
    """Every import of a forbidden top-level package in a source tree, as 'file:line: module'."""
    hits = []
    for path in sorted(package_dir.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                if name.split(".")[0] in forbidden:
                    hits.append(f"{path.relative_to(package_dir.parent)}:{node.lineno}: {name}")
    return hits


def test_jaxrecon_imports_neither_sims_nor_experiments():
    assert forbidden_imports(REPO / "jaxrecon", ("sims", "experiments")) == []


def test_sims_does_not_import_experiments():
    assert forbidden_imports(REPO / "sims", ("experiments",)) == []


def test_the_scan_finds_a_violation(tmp_path):
    pkg = tmp_path / "mind"
    pkg.mkdir()
    (pkg / "leak.py").write_text("import numpy\nfrom sims.world import World\n")
    assert forbidden_imports(pkg, ("sims",)) == ["mind/leak.py:2: sims.world"]


def test_import_linter_contracts_hold():
    exe = Path(sys.executable).with_name("lint-imports")
    if not exe.exists():
        pytest.fail("import-linter is part of the test extra; install the project with [test]")
    result = subprocess.run(
        [str(exe), "--config", str(REPO / "pyproject.toml")], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 kept, 0 broken" in result.stdout


def test_ruff_finds_nothing():
    exe = Path(sys.executable).with_name("ruff")
    if not exe.exists():
        pytest.fail("ruff is part of the test extra; install the project with [test]")
    result = subprocess.run(
        [str(exe), "check", "--no-cache", str(REPO)], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stdout + result.stderr
