"""The command line: the demo renders an instance and writes its pictures."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
from PIL import Image


def run_demo(paper_path, instance: str, out) -> subprocess.CompletedProcess:
    """``python -m experiments demo`` on one paper instance, bounded in time."""
    command = [sys.executable, "-m", "experiments", "demo", "--instances", str(paper_path), "--instance", instance]
    return subprocess.run([*command, "--out", str(out)], capture_output=True, text=True, timeout=120)


def test_demo_writes_rgb_depth_and_segmentation(tmp_path, paper_path):
    out = tmp_path / "demo"
    result = run_demo(paper_path, "5-1-1", out)
    assert result.returncode == 0, result.stderr
    for name in ("camera_rgb.png", "camera_depth.png", "camera_seg.png"):
        image = np.asarray(Image.open(out / name))
        assert image.shape[:2] == (320, 320)
        assert image.std() > 5, f"{name} is flat"
    arrays = np.load(out / "camera.npz")
    assert arrays["depth_m"].shape == (320, 320) and arrays["seg"].dtype == np.int32
    summary = json.loads((out / "summary.json").read_text())
    assert summary["instance"] == "5-1-1"
    assert summary["hidden_objects"] == [i for i, v in enumerate(summary["visible_pixels"]) if v == 0]
    assert 0 in summary["hidden_objects"]


def test_demo_names_an_unknown_instance(tmp_path, paper_path):
    result = run_demo(paper_path, "9-9-9", tmp_path)
    assert result.returncode == 2
    assert "9-9-9" in result.stderr
