"""One trial: an algorithm on one instance with one seed, under its scenario's timeout, and its record.

A trial builds a :class:`sims.world.World`, runs ``jaxrecon.algorithms.get(algorithm)`` in it with the deadline
``start + timeout_s`` (``time.perf_counter()`` seconds, absolute; the clock starts once the world is built), reads
the world's ground-truth audit, measures the algorithm's final belief against the ground truth
(:func:`experiments.accuracy.object_accuracy`, outside the trial's clock) and closes the world. Its record (one line
of ``trials.jsonl``) has exactly the fields of :data:`TRIAL_FIELDS`; records of older sweeps lack the
:data:`ACCURACY_FIELDS`. A trial succeeds when the algorithm reports success, the world recorded zero ground-truth
collisions and it ended within its timeout; the accuracy does not enter that rule.

The timeout is enforced from outside: :class:`TrialWorker` runs trials in a separate process (spawned, so no JAX or
MuJoCo state is forked) and the sweep kills that process when a trial runs past ``timeout_s + kill_grace_s(...)``;
the trial is then recorded as a timeout and a fresh worker takes the next trial. Once the algorithm has returned
(the worker says so) that deadline no longer applies if :data:`FINISH_TIMEOUT_S` from then is later: what follows
(the accuracy, closing the world) cannot get a trial killed that ended in time. :func:`run_isolated` runs one trial
that way (the Ray engine's task).
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import multiprocessing
import multiprocessing.connection
import os
import platform
import re
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

from sims.instances import CameraSpec, Instance, ShelfSpec

#: The fields of a trial record, in order (DESIGN.md).
TRIAL_FIELDS = (
    "instance",
    "algorithm",
    "seed",
    "success",
    "n_objects",
    "n_reconstructed",
    "actions",
    "wall_s",
    "timings_s",
    "calls",
    "remaining_occluded_m3",
    "ground_truth_collisions",
    "failure_reason",
    "accuracy",
    "mean_iou",
    "mean_chamfer_m",
    "accuracy_error",
    "versions",
)
#: The fields that older sweeps' records lack (the reconstruction's accuracy): a record needs the others.
ACCURACY_FIELDS = ("accuracy", "mean_iou", "mean_chamfer_m", "accuracy_error")
#: The fields every record has, whatever its age.
REQUIRED_FIELDS = tuple(k for k in TRIAL_FIELDS if k not in ACCURACY_FIELDS)
#: Distributions whose versions a record carries (plus "python").
VERSION_PACKAGES = ("jaxrecon", "jax", "mujoco", "ompl", "numpy")
#: A worker gets this long to start and build the world before the trial's clock starts, seconds.
SETUP_TIMEOUT_S = 300.0
#: A worker gets this long to send a trial's record once its algorithm returned (the accuracy takes well under
#: a second, closing the world less), seconds; it is killed at the later of this and the trial's own deadline.
FINISH_TIMEOUT_S = 60.0
#: Prefix of the action lines in a trial's log (the rest of the log is the trial's stdout and stderr).
ACTION_PREFIX = "action: "


def timing_keys() -> tuple[str, ...]:
    """The component keys of ``timings_s`` and ``calls`` (``jaxrecon.algorithms.TIMING_KEYS``)."""
    from jaxrecon.algorithms import TIMING_KEYS

    return TIMING_KEYS


def kill_grace_s(timeout_s: float) -> float:
    """Seconds past ``timeout_s`` before a trial's worker is killed: the algorithm checks its deadline only
    between actions, so it gets 1 s + 5 % to return its own (partial) result first."""
    return 1.0 + 0.05 * float(timeout_s)


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    """What to run: ``algorithm`` (a name of ``jaxrecon.algorithms.ALGORITHMS`` or "module:function") on
    ``instance`` with ``seed``, ``timeout_s`` seconds; one line per action goes to ``log_path`` (None: nowhere)."""

    instance: Instance
    shelf: ShelfSpec
    camera: CameraSpec
    algorithm: str
    seed: int
    timeout_s: float
    log_path: str | None = None

    @property
    def key(self) -> tuple[str, str, int]:
        """(instance name, algorithm, seed): what identifies a trial in ``trials.jsonl``."""
        return (self.instance.name, self.algorithm, int(self.seed))


@dataclasses.dataclass
class TrialHooks:
    """Optional callbacks into a trial that :func:`run_trial` runs in this process (the demo's); they observe the
    trial and change none of the record's rules. Exceptions they raise propagate, except from ``on_world`` (a
    setup failure), ``algorithm`` and ``on_action`` (called inside the algorithm: a failure of the algorithm).

    Attributes:
      algorithm: called with the algorithm's ``run`` function; returns the function to call instead (e.g. one
        that keeps the algorithm's state, or hands it a wrapped world). None: the algorithm as it is.
      on_world: called with the world once it is built, before the trial's clock starts.
      on_action: called with each action line as the algorithm logs it.
      on_end: called with the world after the algorithm returned or raised, before the world is closed.
    """

    algorithm: Callable[[Callable], Callable] | None = None
    on_world: Callable[[object], None] | None = None
    on_action: Callable[[str], None] | None = None
    on_end: Callable[[object], None] | None = None


def record_key(record: dict) -> tuple[str, str, int]:
    """The :attr:`TrialSpec.key` of a record."""
    return (str(record["instance"]), str(record["algorithm"]), int(record["seed"]))


def log_name(key: tuple[str, str, int]) -> str:
    """A file name for a trial's log: ``<instance>__<algorithm>__<seed>.log`` with unsafe characters replaced."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", f"{key[0]}__{key[1]}__{key[2]}") + ".log"


def versions() -> dict[str, str]:
    """Versions of python and of :data:`VERSION_PACKAGES` ("" for a missing one), read without importing them."""
    out = {"python": platform.python_version()}
    for name in VERSION_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = ""
    return out


def make_record(
    spec: TrialSpec,
    *,
    algorithm_success: bool,
    n_reconstructed: int | None,
    actions: int,
    wall_s: float,
    timings_s: dict | None = None,
    calls: dict | None = None,
    remaining_occluded_m3: float | None = None,
    collisions: list[dict] | None = None,
    failure_reason: str = "",
    versions_: dict | None = None,
    accuracy: list[dict] | None = None,
    accuracy_error: str = "",
) -> dict:
    """A trial record (:data:`TRIAL_FIELDS`) judged by the benchmark's rule.

    ``success`` = ``algorithm_success`` and no ground-truth collision and ``wall_s <= spec.timeout_s``;
    ``failure_reason`` joins the causes ("" on success): the algorithm's reason, the collisions, "timeout ...".
    Unknown values (a killed or crashed trial) are None; missing timing keys are 0. Units: seconds, m^3.

    ``accuracy``: the per-object list of :func:`experiments.accuracy.object_accuracy`, or None with the reason in
    ``accuracy_error`` ("" when there is a list); ``mean_iou`` and ``mean_chamfer_m`` (metres) are the means over
    the objects that have a value (:func:`accuracy_means`).
    """
    keys = timing_keys()
    timings_s, calls, collisions = timings_s or {}, calls or {}, list(collisions or [])
    timed_out = wall_s > spec.timeout_s
    reasons = [failure_reason] if failure_reason else []
    if not algorithm_success and not reasons:
        reasons.append("the algorithm reported failure")
    if collisions:
        c = collisions[0]
        reasons.append(
            f"{len(collisions)} ground-truth collision(s) (first: {c['kind']} {c['geoms'][0]}-{c['geoms'][1]} "
            f"{1e3 * c['depth_m']:.1f} mm deep in motion {c['motion']} {c['label']!r})"
        )
    if timed_out and not any(r.startswith("timeout") for r in reasons):
        reasons.insert(0, f"timeout: {wall_s:.1f} s > {spec.timeout_s:g} s")
    success = bool(algorithm_success) and not collisions and not timed_out
    return {
        "instance": spec.instance.name,
        "algorithm": spec.algorithm,
        "seed": int(spec.seed),
        "success": success,
        "n_objects": int(spec.instance.n_objects),
        "n_reconstructed": None if n_reconstructed is None else int(n_reconstructed),
        "actions": int(actions),
        "wall_s": round(float(wall_s), 4),
        "timings_s": {k: float(timings_s.get(k, 0.0)) for k in keys},
        "calls": {k: int(calls.get(k, 0)) for k in keys},
        "remaining_occluded_m3": None if remaining_occluded_m3 is None else float(remaining_occluded_m3),
        "ground_truth_collisions": collisions,
        "failure_reason": "" if success else "; ".join(reasons),
        "accuracy": None if accuracy is None else list(accuracy),
        **accuracy_means(accuracy),
        "accuracy_error": "" if accuracy is not None else (accuracy_error or "not computed"),
        "versions": versions_ if versions_ is not None else versions(),
    }


def accuracy_means(accuracy: list[dict] | None) -> dict[str, float | None]:
    """``{mean_iou, mean_chamfer_m}`` of per-object accuracy records: the means of ``iou`` and ``chamfer_m``
    (metres) over the objects that have one (an object without a model, or without TSDF surface, has None);
    None when no object has one."""
    out = {}
    for key, name, digits in (("iou", "mean_iou", 4), ("chamfer_m", "mean_chamfer_m", 6)):
        values = [float(r[key]) for r in accuracy or () if r.get(key) is not None]
        out[name] = round(sum(values) / len(values), digits) if values else None
    return out


def trial_accuracy(result, world) -> tuple[list[dict] | None, str]:
    """(per-object accuracy, "") of an algorithm's result's final belief (``result.belief``) in ``world`` (still
    open), or (None, why not): no belief, or the measurement failed (never raises)."""
    try:
        belief = getattr(result, "belief", None)
        if belief is None:
            return None, "no final belief: the algorithm returned none"
        from experiments.accuracy import object_accuracy

        return object_accuracy(belief, world), ""
    except Exception as e:  # noqa: BLE001 - the record must survive any failure of the measurement
        return None, f"accuracy failed: {_describe(e)}"[:300]


def _describe(exc: BaseException) -> str:
    """``"Type: message [at file:line in function]"`` of an exception's innermost frame."""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" [at {Path(frames[-1].filename).name}:{frames[-1].lineno} in {frames[-1].name}]" if frames else ""
    return f"{type(exc).__name__}: {exc}{where}"


#: An action line of a reconstruction that succeeded (``jaxrecon.algorithms.monotone.action_line``).
_RECONSTRUCTED_LINE = re.compile(rb"^" + re.escape(ACTION_PREFIX.encode()) + rb"reconstruct\(\d+\): ok\b")


def _log_counts(path: str | None) -> tuple[int, int]:
    """(action lines, successful ``reconstruct(i)`` lines) in a log file; (0, 0) when it does not exist. What a
    killed trial's record keeps of its progress."""
    if not path or not os.path.exists(path):
        return 0, 0
    with open(path, "rb") as f:
        lines = [line for line in f if line.startswith(ACTION_PREFIX.encode())]
    return len(lines), sum(1 for line in lines if _RECONSTRUCTED_LINE.match(line))


def run_trial(
    spec: TrialSpec,
    on_start=None,
    versions_: dict | None = None,
    hooks: TrialHooks | None = None,
    on_stop=None,
) -> dict:
    """Run one trial in this process and return its record (no hard timeout here: see :class:`TrialWorker`).

    An algorithm that raises (or cannot be imported, or a world that cannot be built) gives a failed record with
    the exception in ``failure_reason``; nothing is raised. ``on_start()`` is called when the trial's clock starts,
    ``on_stop()`` when it stops (the algorithm returned or raised; then come the audit, ``hooks.on_end``, the
    accuracy of the final belief, :func:`trial_accuracy`, and closing the world); ``hooks`` (:class:`TrialHooks`)
    observe the trial.
    """
    from jaxrecon.algorithms import get
    from sims.world import World

    vers = versions_ if versions_ is not None else versions()
    log_file = open(spec.log_path, "a", buffering=1) if spec.log_path else None
    actions = [0]
    hooks = hooks or TrialHooks()

    def log(line: str) -> None:
        actions[0] += 1
        if log_file is not None:
            log_file.write(ACTION_PREFIX + str(line).rstrip("\n") + "\n")
        if hooks.on_action is not None:
            hooks.on_action(str(line).rstrip("\n"))

    start = None
    try:
        try:
            algorithm = get(spec.algorithm)
            world = World(spec.instance, spec.shelf, spec.camera)
            if hooks.on_world is not None:
                hooks.on_world(world)
        except Exception as e:
            return make_record(
                spec, algorithm_success=False, n_reconstructed=None, actions=0, wall_s=0.0,
                failure_reason=f"setup: {_describe(e)}", versions_=vers, accuracy_error="no trial: setup failed",
            )  # fmt: skip
        try:
            n_objects = spec.instance.n_objects if spec.algorithm != "ours" else None
            if on_start is not None:
                on_start()
            start = time.perf_counter()
            result, error = None, ""
            try:
                if hooks.algorithm is not None:
                    algorithm = hooks.algorithm(algorithm)
                result = algorithm(
                    world, seed=int(spec.seed), n_objects=n_objects, deadline_s=start + spec.timeout_s, log=log
                )
            except Exception as e:
                error = _describe(e)
                if log_file is not None:
                    log_file.write("# " + traceback.format_exc().replace("\n", "\n# ") + "\n")
            wall_s = time.perf_counter() - start
            if on_stop is not None:
                on_stop()
            collisions = [c.to_json() for c in world.audit.collisions]
            if hooks.on_end is not None:
                hooks.on_end(world)
            accuracy, accuracy_error = trial_accuracy(result, world) if not error else (None, "")
        finally:
            world.close()
        if not error:
            try:
                return make_record(
                    spec,
                    algorithm_success=bool(result.success),
                    n_reconstructed=result.n_reconstructed,
                    actions=result.actions,
                    wall_s=wall_s,
                    timings_s=result.timings_s,
                    calls=result.calls,
                    remaining_occluded_m3=result.remaining_occluded_m3,
                    collisions=collisions,
                    failure_reason=str(result.failure_reason or ""),
                    versions_=vers,
                    accuracy=accuracy,
                    accuracy_error=accuracy_error,
                )
            except (AttributeError, TypeError, ValueError) as e:
                error = f"the algorithm returned {type(result).__name__}, not a valid AlgorithmResult ({_describe(e)})"
        return make_record(
            spec, algorithm_success=False, n_reconstructed=None, actions=actions[0], wall_s=wall_s,
            collisions=collisions, failure_reason=error, versions_=vers, accuracy_error="no final belief: "
            "the algorithm failed",
        )  # fmt: skip
    finally:
        if log_file is not None:
            log_file.close()


# ----------------------------------------------------------------------------- the worker process


def _watch_parent(parent_pid: int) -> None:
    """Exit this worker when its parent (the sweep) is gone, even in the middle of a trial."""
    while True:
        time.sleep(1.0)
        if os.getppid() != parent_pid:
            os._exit(3)


def _worker_main(conn, parent_pid: int, cpus: frozenset | None = None) -> None:
    """A worker's loop: receive a :class:`TrialSpec` (None: stop), send ``("started",)`` when its clock starts,
    ``("stopped",)`` when it stops and ``("done", record)`` at the end. The trial's stdout and stderr (C libraries
    included) go to its log file. ``cpus``: run on these CPUs only (set before JAX, XLA or torch size their thread
    pools)."""
    if cpus:
        os.sched_setaffinity(0, cpus)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    import sims.world  # noqa: F401  (warm the imports before the first trial)

    vers = versions()
    while True:
        try:
            spec = conn.recv()
        except EOFError:
            return
        if spec is None:
            return
        saved = None
        if spec.log_path:
            sys.stdout.flush(), sys.stderr.flush()
            saved = (os.dup(1), os.dup(2))
            fd = os.open(spec.log_path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            os.dup2(fd, 1), os.dup2(fd, 2), os.close(fd)
        try:
            record = run_trial(
                spec,
                on_start=lambda: conn.send(("started",)),
                on_stop=lambda: conn.send(("stopped",)),
                versions_=vers,
            )
        finally:
            if saved is not None:
                sys.stdout.flush(), sys.stderr.flush()
                os.dup2(saved[0], 1), os.dup2(saved[1], 2)
                os.close(saved[0]), os.close(saved[1])
        conn.send(("done", record))


class TrialWorker:
    """A worker process that runs one trial at a time and is killed (then replaced) when a trial overruns.

    Use: :meth:`submit` a spec, wait on :meth:`waitables` (``multiprocessing.connection.wait``), then call
    :meth:`poll`, which returns the record once the trial is over (finished, killed past its deadline, or its
    process died) and None otherwise.

    Args:
      context: a multiprocessing context (default: "spawn").
      setup_timeout_s: seconds a worker may take to start and build the world before the trial's clock starts.
      cpus: optional set of CPU indices the worker process runs on (``os.sched_setaffinity``); None: all.
      finish_timeout_s: seconds a worker may take to send the record once the algorithm returned (the trial is
        killed at the later of this and its own deadline).
    """

    def __init__(
        self,
        context=None,
        setup_timeout_s: float = SETUP_TIMEOUT_S,
        cpus=None,
        finish_timeout_s: float = FINISH_TIMEOUT_S,
    ):
        self._cpus = frozenset(int(c) for c in cpus) if cpus else None
        self._ctx = context or multiprocessing.get_context("spawn")
        self._setup_timeout_s = float(setup_timeout_s)
        self._finish_timeout_s = float(finish_timeout_s)
        self._process = None
        self._conn = None
        self.spec: TrialSpec | None = None
        self._submitted = 0.0
        self._started: float | None = None
        self._stopped: float | None = None

    @property
    def busy(self) -> bool:
        return self.spec is not None

    def _spawn(self) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        self._process = self._ctx.Process(target=_worker_main, args=(child, os.getpid(), self._cpus), daemon=True)
        self._process.start()
        child.close()
        self._conn = parent

    def submit(self, spec: TrialSpec) -> None:
        """Start ``spec`` (the worker process is started first if there is none)."""
        if self.busy:
            raise RuntimeError(f"worker busy with {self.spec.key}, cannot take {spec.key}")
        if self._process is None or not self._process.is_alive():
            self._kill()
            self._spawn()
        self._conn.send(spec)
        self.spec, self._submitted, self._started, self._stopped = spec, time.monotonic(), None, None

    def waitables(self) -> list:
        """The pipe and the process sentinel to wait on while busy."""
        return [self._conn, self._process.sentinel] if self.busy else []

    @property
    def deadline(self) -> float:
        """``time.monotonic()`` at which the running trial is killed: ``setup_timeout_s`` after it was submitted
        until its clock starts, then ``timeout_s + kill_grace_s`` after that, or, once the algorithm returned,
        ``finish_timeout_s`` after that if later."""
        if self._started is None:
            return self._submitted + self._setup_timeout_s
        deadline = self._started + self.spec.timeout_s + kill_grace_s(self.spec.timeout_s)
        if self._stopped is not None:
            deadline = max(deadline, self._stopped + self._finish_timeout_s)
        return deadline

    def poll(self) -> dict | None:
        """The running trial's record if it is over (finished, overran and killed, or crashed), else None."""
        if not self.busy:
            return None
        try:
            while self._conn.poll():
                message = self._conn.recv()
                if message[0] == "started":
                    self._started = time.monotonic()
                elif message[0] == "stopped":
                    self._stopped = time.monotonic()
                elif message[0] == "done":
                    self.spec = None
                    return message[1]
        except (EOFError, OSError):
            pass
        if not self._process.is_alive():
            return self._lost(f"worker process died (exit code {self._process.exitcode})")
        if time.monotonic() >= self.deadline:
            if self._started is None:
                return self._lost(f"setup timeout: the world was not ready after {self._setup_timeout_s:g} s")
            if self._stopped is not None:
                return self._lost(
                    f"record timeout: no record {self._finish_timeout_s:g} s after the algorithm returned"
                )
            elapsed = time.monotonic() - self._started
            return self._lost(f"timeout: killed after {elapsed:.1f} s (limit {self.spec.timeout_s:g} s)")
        return None

    def _lost(self, reason: str) -> dict:
        """Kill the worker and record its trial as failed with ``reason``."""
        spec, started, stopped = self.spec, self._started, self._stopped
        self._kill()
        wall_s = 0.0 if started is None else (stopped if stopped is not None else time.monotonic()) - started
        self.spec = None
        actions, reconstructed = _log_counts(spec.log_path)
        return make_record(
            spec, algorithm_success=False, n_reconstructed=reconstructed if spec.log_path else None,
            actions=actions, wall_s=wall_s, failure_reason=reason, accuracy_error=f"no final belief: {reason}"[:300],
        )  # fmt: skip

    def _kill(self) -> None:
        if self._process is not None:
            if self._process.is_alive():
                self._process.kill()
            self._process.join(10)
        if self._conn is not None:
            self._conn.close()
        self._process, self._conn = None, None

    def close(self) -> None:
        """Stop the worker (killed if it is running a trial)."""
        if self._process is not None and not self.busy and self._process.is_alive():
            try:
                self._conn.send(None)
                self._process.join(5)
            except (OSError, BrokenPipeError):
                pass
        self._kill()
        self.spec = None


def run_isolated(spec: TrialSpec, setup_timeout_s: float = SETUP_TIMEOUT_S) -> dict:
    """Run one trial in a fresh worker process with its timeout enforced; return its record."""
    worker = TrialWorker(setup_timeout_s=setup_timeout_s)
    try:
        worker.submit(spec)
        while True:
            record = worker.poll()
            if record is not None:
                return record
            timeout = max(0.0, min(1.0, worker.deadline - time.monotonic()))
            multiprocessing.connection.wait(worker.waitables(), timeout=timeout)
    finally:
        worker.close()


def run_isolated_with_log(spec: TrialSpec) -> tuple[dict, str]:
    """:func:`run_isolated` with the log in a temporary file on this machine: (record, log text). For the Ray
    engine, whose workers may not see the sweep's output folder."""
    with tempfile.TemporaryDirectory(prefix="jaxrecon-trial-") as tmp:
        path = os.path.join(tmp, "trial.log")
        record = run_isolated(dataclasses.replace(spec, log_path=path))
        text = Path(path).read_text(errors="replace") if os.path.exists(path) else ""
    return record, text
