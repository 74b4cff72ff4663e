"""The demo (``jaxrecon demo``, experiments/demo.py): a trial record in summary.json, the camera's video of the robot
at work, the picture of the reconstruction and the optional rerun recording; the world's frame hook.

Ours runs once, on a hand-made instance of one visible box (about a minute, most of it JIT compilation); the other
cases use a scripted algorithm (module "fakedemo", written to a temporary folder) that waves the arm twice.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
import warnings

import imageio.v2 as imageio
import numpy as np
import pytest
from PIL import Image

from experiments.demo import run_demo
from experiments.rerun_log import INSTALL_HINT, RerunMissing, voxel_mesh
from experiments.trial import TRIAL_FIELDS
from experiments.video import FrameRecorder, write_video
from jaxrecon.env import Motion
from sims.instances import Instance, ObjectSpec, save_instances, with_instances
from sims.world import World

FAKE = textwrap.dedent(
    '''
    """A scripted algorithm for tests/test_demo.py: turns the base joint and back, one action each."""
    import numpy as np

    from jaxrecon.algorithms import TIMING_KEYS, AlgorithmResult
    from jaxrecon.env import Motion


    def wave(env, *, seed, n_objects=None, deadline_s=None, log=None):
        q0 = np.asarray(env.observe().q)
        q1 = q0 + np.array([0.4, 0, 0, 0, 0, 0, 0])
        for k, (a, b) in enumerate([(q0, q1), (q1, q0)]):
            r = env.execute(Motion(path=np.linspace(a, b, 10), label=f"wave {k}"))
            log(f"wave {k}: {r.steps} steps")
        return AlgorithmResult(True, 0, 2, {k: 0.0 for k in TIMING_KEYS}, {k: 0 for k in TIMING_KEYS}, 0.0)
    '''
)
#: One box of 5-1-1 (its object 2), alone and in view.
EASY = Instance("easy-1", 1, 1, (ObjectSpec("box", (0.14388, 0.26389, 0.046), 0.0, size=(0.05, 0.04, 0.09)),))


@pytest.fixture()
def fake(tmp_path, monkeypatch):
    """The folder holding the fake algorithm's module, importable in this process."""
    folder = tmp_path / "fakes"
    folder.mkdir()
    (folder / "fakedemo.py").write_text(FAKE)
    monkeypatch.syspath_prepend(str(folder))
    return folder


def wave(world: World, dq: float = 0.3) -> None:
    q0 = world.q
    q1 = q0 + np.array([dq, 0, 0, 0, 0, 0, 0])
    world.execute(Motion(path=np.stack([q0, q1, q0])))


@pytest.fixture(autouse=True)
def _quiet_fork():
    """imageio-ffmpeg runs ffmpeg (a fork-exec), which JAX warns of."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        yield


def video_size(path) -> tuple[tuple[int, int], int]:
    """((width, height), frames) of a video file."""
    reader = imageio.get_reader(path)
    try:
        return tuple(reader.get_meta_data()["size"]), reader.count_frames()
    finally:
        reader.close()


def test_the_world_renders_frames_only_when_asked(paper):
    frames: list[tuple[np.ndarray, int]] = []
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        wave(world)
        assert frames == [] and world.audit.steps > 0  # off by default
        world.record_frames(lambda rgb, step: frames.append((rgb, step)), every_n_steps=5)
        before = world.audit.steps
        wave(world)
        steps = list(range(before + 1, world.audit.steps + 1))
        assert [s for _, s in frames] == [s for s in steps if s % 5 == 0]
        assert all(rgb.shape == (320, 320, 3) and rgb.dtype == np.uint8 for rgb, _ in frames)
        assert frames[0][0].std() > 5
        world.record_frames(None)
        n = len(frames)
        wave(world)
        assert len(frames) == n and world.audit.collisions == []
        with pytest.raises(ValueError):
            world.record_frames(lambda rgb, step: None, every_n_steps=0)


def test_the_recorder_keeps_at_most_max_frames_evenly_spaced(paper):
    recorder = FrameRecorder(every_n_steps=1, max_frames=8)
    with World(paper.get("5-1-1"), paper.shelf, paper.camera) as world:
        recorder.attach(world)
        wave(world)
        recorder.detach()
        detached_at = world.audit.steps
        wave(world)  # detached: no more frames
    steps = recorder.steps
    assert 2 <= len(recorder) <= 8 and recorder.every_n_steps > 1
    assert steps[0] == 0 and steps[-1] == detached_at
    assert len(set(np.diff(steps[:-1]))) == 1  # evenly spaced (the last frame is the detach's)
    assert recorder.rendered > len(recorder)
    frame = next(recorder.frames())
    assert frame.shape == (320, 320, 3) and frame.dtype == np.uint8


def test_write_video_gives_an_mp4_or_says_why_it_wrote_a_gif(tmp_path, monkeypatch):
    recorder = FrameRecorder()
    for k in range(12):
        frame = np.zeros((96, 160, 3), np.uint8)
        frame[:, 10 * k : 10 * k + 10] = 255
        recorder.add(frame, k)
    mp4 = write_video(recorder, tmp_path / "v.mp4")
    assert mp4.format == "mp4" and mp4.note == ""
    assert video_size(mp4.path) == ((160, 96), 12)
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as if the demo extra were not installed
    gif = write_video(recorder, tmp_path / "w.mp4")
    assert gif.format == "gif" and gif.path == tmp_path / "w.gif" and "jaxrecon[demo]" in gif.note
    with Image.open(gif.path) as image:
        assert image.size == (160, 96) and image.n_frames == 12


def test_voxel_mesh_has_the_boundary_faces_only():
    mask = np.zeros((4, 4, 4), bool)
    mask[1:3, 1, 1] = True  # two voxels side by side: 10 outer faces
    v, f, n = voxel_mesh(mask, (0.0, 0.0, 0.0), 0.01)
    assert v.shape == (40, 3) and f.shape == (20, 3) and n.shape == (40, 3)
    assert v.min(0) == pytest.approx([0.01, 0.01, 0.01]) and v.max(0) == pytest.approx([0.03, 0.02, 0.02])
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    outward = np.einsum("ij,ij->i", np.cross(b - a, c - a), n[f[:, 0]])
    assert np.all(outward > 0)  # counter-clockwise seen from outside


def test_the_demo_command_with_a_scripted_algorithm(tmp_path, paper_path, fake):
    out = tmp_path / "demo"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(fake), os.environ.get("PYTHONPATH", "")]))
    command = [sys.executable, "-m", "experiments", "demo", "--instances", str(paper_path), "--algorithm"]
    result = subprocess.run(
        [*command, "fakedemo:wave", "--seed", "3", "--out", str(out)], capture_output=True, text=True, env=env,
        timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith("5-1-1: 5 objects") and "hidden from the camera at the start: [0]" in lines[0]
    actions = [line for line in lines if line.startswith("[") and " s] wave " in line]
    assert len(actions) == 2 and actions[0].endswith("wave 0: 27 steps")
    summary = json.loads((out / "summary.json").read_text())
    assert tuple(summary) == TRIAL_FIELDS
    assert summary["instance"] == "5-1-1" and summary["algorithm"] == "fakedemo:wave" and summary["seed"] == 3
    assert summary["success"] is True and summary["ground_truth_collisions"] == [] and summary["actions"] == 2
    size, frames = video_size(out / "demo.mp4")
    assert size == (320, 320) and frames >= 2 + 54 // 4
    with Image.open(out / "reconstruction.png") as image:
        assert image.size[0] > 600 and np.asarray(image.convert("L")).std() > 5
    assert f"wrote video: {out / 'demo.mp4'}" in result.stdout


def test_no_video_and_a_failed_trial(tmp_path, paper, fake):
    lines: list[str] = []
    result = run_demo(paper, algorithm="fakedemo:wave", out=tmp_path, video=False, timeout_s=0.0, echo=lines.append)
    assert not (tmp_path / "demo.mp4").exists() and "video" not in result.files
    assert (tmp_path / "reconstruction.png").exists()
    record = json.loads((tmp_path / "summary.json").read_text())
    assert record == result.record and tuple(record) == TRIAL_FIELDS
    assert record["success"] is False and record["failure_reason"].startswith("timeout")
    assert any(line.startswith("failure: 0/5 objects reconstructed") for line in lines)


def test_ours_on_an_easy_instance(tmp_path, paper):
    path = tmp_path / "easy.json"
    save_instances(dataclasses.replace(with_instances(paper, [EASY]), timeouts_s={"1": 200}), path)
    lines: list[str] = []
    result = run_demo(path, instance="easy-1", out=tmp_path / "out", echo=lines.append)
    record = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert tuple(record) == TRIAL_FIELDS and record == result.record
    assert isinstance(record["success"], bool) and isinstance(record["ground_truth_collisions"], list)
    assert record["algorithm"] == "ours" and record["n_objects"] == 1 and record["actions"] >= 1
    assert record["success"], (record["failure_reason"], lines)
    assert record["n_reconstructed"] == 1 and record["ground_truth_collisions"] == []
    assert any(line.startswith("[") and "s] reconstruct(0): ok" in line for line in lines), lines
    size, frames = video_size(result.files["video"])
    assert size == (320, 320) and frames > 10
    assert result.files["reconstruction"].stat().st_size > 10_000


def test_rerun_recording(tmp_path, paper, fake):
    pytest.importorskip("rerun", reason="rerun-sdk (the optional 'rerun' extra) is not installed")
    path = tmp_path / "run.rrd"
    result = run_demo(paper, algorithm="fakedemo:wave", out=tmp_path, video=False, rerun_path=path, echo=print)
    assert result.files["rerun"] == path and path.stat().st_size > 50_000
    data = path.read_bytes()
    assert data.startswith(b"RRF2")  # a rerun recording; its chunks' metadata name the entities
    for entity in (b"/world/camera/image/depth", b"/world/voxels/occluded", b"/robot/q", b"/world/tcp_path/1"):
        assert entity in data, entity


def test_rerun_missing_is_a_clear_error_before_the_trial(tmp_path, paper_path, monkeypatch, capsys):
    from experiments.cli import main

    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    with pytest.raises(RerunMissing, match=INSTALL_HINT.replace("[", r"\[").replace("]", r"\]")):
        run_demo(paper_path, out=tmp_path / "a", rerun_path=tmp_path / "a.rrd")
    assert not (tmp_path / "a" / "summary.json").exists()
    code = main(["demo", "--instances", str(paper_path), "--out", str(tmp_path / "b"), "--rerun", "x.rrd"])
    assert code == 2 and "pip install 'jaxrecon[rerun]'" in capsys.readouterr().err
