"""``jaxrecon demo``: one trial of an algorithm (ours by default) on one instance (5-1-1 by default), shown.

The trial runs through :func:`experiments.trial.run_trial` in this process, under its scenario's timeout from the
instance file, so ``summary.json`` is exactly its trial record (:data:`experiments.trial.TRIAL_FIELDS`: success
needs the algorithm's success, zero ground-truth collisions and the timeout kept). While it runs the demo prints
one line per action with the seconds since the trial's clock started, and (through
:class:`experiments.trial.TrialHooks`):

* records the camera's view of the robot at work (:class:`experiments.video.FrameRecorder`, a frame every few
  execution steps, inside the trial's clock: about 8 ms a frame) and writes ``demo.mp4`` (or ``demo.gif``
  without ffmpeg);
* keeps the algorithm's final belief (when its ``run`` takes a planning context ``ctx``, as ours does, the demo
  makes it with ``Planner.create(env, seed=seed)``, the documented default, and keeps it) and draws its object
  models beside the true objects in ``reconstruction.png``; for an algorithm without ``ctx`` the picture shows
  one final view's belief instead;
* with ``rerun_path``, writes a rerun recording (:mod:`experiments.rerun_log`, the ``rerun`` extra).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import time
from collections.abc import Callable
from pathlib import Path

from experiments.trial import TrialHooks, TrialSpec, run_trial

DEFAULT_INSTANCE = "5-1-1"
DEFAULT_ALGORITHM = "ours"
DEFAULT_OUT = Path("out") / "demo"
SUMMARY_FILE = "summary.json"
VIDEO_FILE = "demo.mp4"
PICTURE_FILE = "reconstruction.png"


@dataclasses.dataclass
class DemoResult:
    """What a demo did: the trial ``record`` (also in ``summary.json``) and the ``files`` written by kind
    ("summary", "video", "reconstruction", "rerun")."""

    record: dict
    files: dict[str, Path]

    @property
    def success(self) -> bool:
        return bool(self.record["success"])


class TapEnv:
    """An :class:`jaxrecon.env.Environment` that is ``env`` but hands each observation taken after the robot
    moved to ``on_observe(obs)`` and each executed motion to ``on_execute(path, (steps_before, steps_after))``
    (the world's step counts; on a refused motion, the path up to where it stopped)."""

    def __init__(self, env, on_observe: Callable | None = None, on_execute: Callable | None = None):
        self._env = env
        self._on_observe, self._on_execute = on_observe, on_execute
        self._moved = True

    def __getattr__(self, name):  # camera, shelf, robot, and anything else of the world
        return getattr(self._env, name)

    def observe(self, rgb: bool = False):
        obs = self._env.observe(rgb=rgb)
        if self._moved and self._on_observe is not None:
            self._on_observe(obs)
        self._moved = False
        return obs

    def execute(self, motion):
        before = self._env.audit.steps
        end = len(motion.path)
        try:
            return self._env.execute(motion)
        except Exception as e:
            end = (getattr(e, "waypoint", None) or 0) + 1
            raise
        finally:
            self._moved = True
            if self._on_execute is not None and self._env.audit.steps > before:
                self._on_execute(motion.path[:end], (before, self._env.audit.steps))


class _Guarded:
    """Calls into an optional logger; the first exception is printed and switches it off (a broken recording
    never fails the trial)."""

    def __init__(self, logger, echo):
        self.logger, self._echo = logger, echo

    def __call__(self, method: str, *args) -> None:
        if self.logger is None:
            return
        try:
            getattr(self.logger, method)(*args)
        except Exception as e:
            self._echo(f"warning: rerun recording stopped: {type(e).__name__}: {e}")
            self.logger = None


def takes_ctx(fn) -> bool:
    """Whether an algorithm's ``run`` accepts a planning context ``ctx``."""
    try:
        return "ctx" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def single_view_belief(world):
    """A belief from one observation of ``world`` as it is now (for algorithms that do not expose theirs)."""
    from jaxrecon.perception import PerceptionConfig, init_belief, perceive

    return perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())


def load_instance(instances, name: str):
    """(instance set, instance): ``instances`` is an :class:`sims.instances.InstanceSet`, an instance file or
    ``generated:SEED``."""
    from experiments.run import load_instance_set

    instance_set = load_instance_set(str(instances)) if isinstance(instances, (str, Path)) else instances
    return instance_set, instance_set.get(name)


def run_demo(
    instances,
    instance: str = DEFAULT_INSTANCE,
    algorithm: str = DEFAULT_ALGORITHM,
    seed: int = 0,
    out: str | Path = DEFAULT_OUT,
    video: bool = True,
    rerun_path: str | Path | None = None,
    timeout_s: float | None = None,
    echo: Callable[[str], None] = print,
    every_n_steps: int = 4,
    max_frames: int | None = None,
) -> DemoResult:
    """Run the demo (see the module docs) and write its files to ``out``.

    Args:
      instances: an instance file, ``generated:SEED`` or an :class:`sims.instances.InstanceSet`.
      instance: the instance's name.
      algorithm: a name of ``jaxrecon.algorithms.ALGORITHMS`` or "module:function".
      seed: the trial's seed.
      out: output folder.
      video: record and write the video.
      rerun_path: also write a rerun recording there (needs rerun-sdk).
      timeout_s: the trial's timeout (default: the instance's scenario timeout from the instance file).
      echo: receives every line the demo prints.
      every_n_steps, max_frames: the video's frame interval (execution steps) and most frames.

    Raises:
      KeyError: an unknown instance. experiments.run.RunError: a missing instance file or an unknown algorithm.
      experiments.rerun_log.RerunMissing: ``rerun_path`` without the rerun SDK (checked before the trial).
    """
    from experiments.run import check_algorithms
    from experiments.video import DEFAULT_MAX_FRAMES, FrameRecorder, write_video

    instance_set, inst = load_instance(instances, instance)
    check_algorithms([algorithm])
    timeout_s = instance_set.timeout_for(inst) if timeout_s is None else float(timeout_s)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    logger = None
    if rerun_path is not None:
        from experiments.rerun_log import RerunLogger

        Path(rerun_path).parent.mkdir(parents=True, exist_ok=True)
        logger = RerunLogger(rerun_path)
    rr = _Guarded(logger, echo)
    recorder = FrameRecorder(every_n_steps, max_frames or DEFAULT_MAX_FRAMES) if video else None
    state: dict = {"t0": None, "ctx": None, "belief": None, "truth": None, "from_ctx": False}

    def elapsed() -> float:
        return 0.0 if state["t0"] is None else time.perf_counter() - state["t0"]

    def on_world(world) -> None:
        hidden = world.truth.hidden_objects()
        echo(f"{inst.name}: {inst.n_objects} objects (level {inst.level}), hidden from the camera at the start: "
             f"{hidden or 'none'}; {algorithm}, seed {seed}, timeout {timeout_s:g} s")  # fmt: skip
        rr("start", world)
        if recorder is not None:
            recorder.attach(world)

    def on_start() -> None:
        state["t0"] = time.perf_counter()
        rr("clock_started")

    def wrap(fn):
        def run(env, **kw):
            if logger is not None:
                env = TapEnv(env, on_observe=lambda obs: rr("observation", obs),
                             on_execute=lambda path, steps: rr("motion", path, steps))  # fmt: skip
            if not takes_ctx(fn):
                return fn(env, **kw)
            from jaxrecon.planning.primitives import Planner

            state["ctx"] = Planner.create(env, seed=kw.get("seed", 0))
            return fn(env, ctx=state["ctx"], **kw)

        return run

    def on_action(line: str) -> None:
        echo(f"[{elapsed():6.1f} s] {line}")
        rr("text", line)
        if state["ctx"] is not None and rr.logger is not None:
            rr("belief", state["ctx"].belief)

    def on_end(world) -> None:
        if recorder is not None:
            recorder.detach()
        state["truth"] = world.truth.objects()
        if state["ctx"] is not None:
            state["belief"], state["from_ctx"] = state["ctx"].belief, True
        else:
            state["belief"] = single_view_belief(world)
        rr("finish", world)
        rr("belief", state["belief"])

    spec = TrialSpec(inst, instance_set.shelf, instance_set.camera, algorithm, int(seed), timeout_s)
    hooks = TrialHooks(algorithm=wrap, on_world=on_world, on_action=on_action, on_end=on_end)
    try:
        record = run_trial(spec, on_start=on_start, hooks=hooks)
    finally:
        if rr.logger is not None:
            rr("close")
    files["summary"] = out / SUMMARY_FILE
    files["summary"].write_text(json.dumps(record, indent=1) + "\n")
    if recorder is not None and len(recorder):
        written = write_video(recorder, out / VIDEO_FILE)
        files["video"] = written.path
        if written.note:
            echo(f"note: {written.note}")
    if state["belief"] is not None:
        source = "the algorithm's final belief" if state["from_ctx"] else "one final view (the algorithm keeps no ctx)"
        title = f"{inst.name}, {algorithm}, seed {seed}: object models from {source}"
        files["reconstruction"] = _picture(state["belief"], state["truth"], out / PICTURE_FILE, title)
    if logger is not None:
        files["rerun"] = Path(rerun_path)
    _report(record, recorder, files, echo)
    return DemoResult(record, files)


def _picture(belief, truth, path: Path, title: str) -> Path:
    from experiments.reconstruction import save_reconstruction_picture

    return save_reconstruction_picture(belief, truth, path, title=title)


def accuracy_line(record: dict) -> str:
    """The record's reconstruction accuracy in one line: mean IoU and Chamfer (mm) and the objects they cover, or
    why there is none."""
    acc = record.get("accuracy")
    if not isinstance(acc, list):
        return f"none ({record.get('accuracy_error') or 'not in the record'})"
    n_iou = sum(1 for r in acc if r.get("iou") is not None)
    n_surface = sum(1 for r in acc if r.get("chamfer_m") is not None)
    iou, chamfer = record.get("mean_iou"), record.get("mean_chamfer_m")
    iou_text = "—" if iou is None else f"{iou:.3f}"
    chamfer_text = "—" if chamfer is None else f"{1e3 * chamfer:.2f} mm"
    return (f"mean IoU {iou_text} ({n_iou} of {len(acc)} objects modelled), "
            f"mean Chamfer {chamfer_text} ({n_surface} with a TSDF surface)")  # fmt: skip


def _report(record: dict, recorder, files: dict[str, Path], echo) -> None:
    """The demo's closing lines: the outcome and the files written."""
    n_rec = record["n_reconstructed"]
    collisions = record["ground_truth_collisions"]
    outcome = "success" if record["success"] else "failure"
    n_text = "?" if n_rec is None else n_rec
    echo(
        f"{outcome}: {n_text}/{record['n_objects']} objects reconstructed, {record['actions']} actions, "
        f"{record['wall_s']:.1f} s, {len(collisions)} ground-truth collisions"
    )
    if record["failure_reason"]:
        echo(f"  why: {record['failure_reason']}")
    echo(f"  accuracy: {accuracy_line(record)}")
    if recorder is not None:
        echo(f"  video: {len(recorder)} frames kept of {recorder.rendered} rendered")
    for kind, path in files.items():
        echo(f"  wrote {kind}: {path}")
