"""Sweeps: algorithms x instances x seeds, resumable, on a local process pool or on Ray.

``jaxrecon run --algorithms A,B --instances FILE|generated:SEED [--select NAMES|SCENARIOS] --trials K --seed S
--workers N [--ray ADDRESS] --out DIR [--timeout-scale F]``

Trial ``k`` (0-based) of an algorithm on an instance has seed ``S + k`` and the timeout of the instance's scenario
(the instance file's ``timeouts_s``) times ``F``. Records go to ``DIR/trials.jsonl``, one JSON line per trial,
appended with one write, flushed and fsynced: a killed sweep loses no finished trial, and a rerun skips the trials
already there (a torn last line from a kill is cut off). ``DIR/sweep.json`` keeps each instance's scenario and
the timeouts (for the report); ``DIR/logs/`` one log per trial (its actions, stdout and stderr).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import multiprocessing
import multiprocessing.connection
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from experiments.trial import REQUIRED_FIELDS, TrialSpec, TrialWorker, log_name, record_key

TRIALS_FILE = "trials.jsonl"
SWEEP_FILE = "sweep.json"
LOG_DIR = "logs"


class RunError(ValueError):
    """Bad input to a sweep (a missing file, an unknown algorithm, a selection that matches nothing, ...)."""


class TrialsFileError(ValueError):
    """A ``trials.jsonl`` line that is not a trial record (other than a torn last line); names the line."""


# ----------------------------------------------------------------------------- the trials file


def read_trials(path: str | Path, repair: bool = False) -> list[dict]:
    """The records of a ``trials.jsonl`` (missing file: none).

    A torn last line (no final newline and not a complete record, as a kill mid-write leaves it) is ignored;
    with ``repair`` it is also cut off the file, so that appends start on a fresh line.

    Raises:
      TrialsFileError: any other line is not a JSON object with the record's fields (the message names it; the
        accuracy fields, :data:`experiments.trial.ACCURACY_FIELDS`, may be missing: older sweeps lack them).
    """
    path = Path(path)
    if not path.exists():
        return []
    data = path.read_bytes()
    lines = data.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        records.append(_parse_line(line, path, number))
    if tail.strip():
        try:
            records.append(_parse_line(tail, path, len(lines) + 1))
            if repair:
                with open(path, "ab") as f:
                    f.write(b"\n")
                    f.flush()
                    os.fsync(f.fileno())
        except TrialsFileError:
            print(f"jaxrecon: ignoring a torn last line of {path} ({len(tail)} bytes)", file=sys.stderr)
            if repair:
                with open(path, "r+b") as f:
                    f.truncate(len(data) - len(tail))
                    os.fsync(f.fileno())
    return records


def _parse_line(line: bytes, path: Path, number: int) -> dict:
    try:
        record = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrialsFileError(f"{path}, line {number}: not JSON ({e})") from None
    if not isinstance(record, dict) or any(k not in record for k in REQUIRED_FIELDS):  # older sweeps: no accuracy
        missing = [k for k in REQUIRED_FIELDS if not isinstance(record, dict) or k not in record]
        raise TrialsFileError(f"{path}, line {number}: not a trial record (missing {missing})")
    return record


class TrialsFile:
    """Appends records to a ``trials.jsonl``: one ``os.write`` of one line each, then fsync."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        new = not self.path.exists()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        if new:
            dir_fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)

    def append(self, record: dict) -> None:
        data = (json.dumps(record, separators=(",", ":")) + "\n").encode()
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view) :]
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "TrialsFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ----------------------------------------------------------------------------- planning a sweep


def scenario_of(instance) -> str:
    """The instance's named scenario (its file's ``"scenario"``, e.g. ``"ycb-5"``); else ``"ycb-n"`` for an instance
    of YCB meshes, else ``"n-k"`` (Table 1's columns)."""
    if instance.scenario_name:
        return instance.scenario_name
    if instance.objects and all(o.shape == "mesh" and str(o.mesh).startswith("ycb:") for o in instance.objects):
        return f"ycb-{instance.n_objects}"
    return instance.scenario


def load_instance_set(source: str):
    """An instance file, or ``"generated:SEED"``: the paper's nine scenarios, 10 instances each, from that seed."""
    from sims.instances import load_instances

    if source.startswith("generated:"):
        from sims.generate import generate_instance_set

        seed = source.partition(":")[2]
        try:
            return generate_instance_set(seed=int(seed))
        except ValueError:
            raise RunError(f"--instances {source!r}: expected generated:SEED with an integer SEED") from None
    if not Path(source).is_file():
        raise RunError(f"instance file {source} not found")
    return load_instances(source)


def check_algorithms(names: Sequence[str]) -> list[str]:
    """The algorithm names, each a key of ``jaxrecon.algorithms.ALGORITHMS`` or an importable "module:function"
    (checked without importing it).

    Raises:
      RunError: an empty list or an unknown name (named).
    """
    from jaxrecon.algorithms import ALGORITHMS

    names = [n.strip() for n in names if n.strip()]
    if not names:
        raise RunError("--algorithms: no algorithm given")
    for name in names:
        spec = ALGORITHMS.get(name, name)
        module, sep, attr = spec.partition(":")
        if not sep or not module or not attr:
            raise RunError(f"unknown algorithm {name!r}: expected one of {sorted(ALGORITHMS)} or 'module:function'")
        try:
            found = importlib.util.find_spec(module) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            raise RunError(f"algorithm {name!r}: module {module!r} not found")
    if len(set(names)) != len(names):
        raise RunError(f"--algorithms: repeated names in {names}")
    return names


def select_instances(instances, select: str | None) -> list:
    """Instances whose name or scenario is in the comma-separated ``select`` (None or "": all), in file order.

    Raises:
      RunError: a name or scenario that matches no instance (named).
    """
    if not select:
        return list(instances)
    tokens = [t.strip() for t in select.split(",") if t.strip()]
    unmatched = [t for t in tokens if not any(t in (i.name, i.scenario, scenario_of(i)) for i in instances)]
    if unmatched or not tokens:
        raise RunError(f"--select: no instance named or of scenario {unmatched or select!r}")
    return [i for i in instances if {i.name, i.scenario, scenario_of(i)} & set(tokens)]


def plan_trials(
    instance_set, instances, algorithms, trials: int, seed: int, timeout_scale: float = 1.0, log_dir=None
) -> list[TrialSpec]:
    """Every (instance, algorithm, trial k) as a :class:`TrialSpec` with seed ``seed + k`` and the scenario's
    timeout times ``timeout_scale``, seconds; logs in ``log_dir`` (None: no logs)."""
    if trials < 1:
        raise RunError(f"--trials must be at least 1, got {trials}")
    if not timeout_scale > 0:
        raise RunError(f"--timeout-scale must be positive, got {timeout_scale}")
    specs = []
    for instance in instances:
        try:
            timeout_s = instance_set.timeout_for(instance) * timeout_scale
        except KeyError as e:
            raise RunError(f"instance {instance.name!r}: {e.args[0]}") from None
        for algorithm in algorithms:
            for k in range(trials):
                spec = TrialSpec(instance, instance_set.shelf, instance_set.camera, algorithm, seed + k, timeout_s)
                if log_dir is not None:
                    spec = dataclasses.replace(spec, log_path=str(Path(log_dir) / log_name(spec.key)))
                specs.append(spec)
    return specs


# ----------------------------------------------------------------------------- engines


def worker_cpus(workers: int, pin: bool = True) -> list[frozenset | None]:
    """The CPUs of each of ``workers`` local workers: with ``pin`` and more than one worker, one CPU of this
    process's own each (``os.sched_getaffinity``), so that concurrent trials do not contend for the cores (each
    runs as on a one-core machine) as long as there are enough; otherwise None each (all CPUs)."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if not pin or workers < 2 or len(cpus) < workers:
        return [None] * workers
    return [frozenset({cpus[k]}) for k in range(workers)]


def run_local(
    specs: Sequence[TrialSpec], workers: int, on_record: Callable[[dict], None], pin: bool = True, **worker_kw
) -> None:
    """Run ``specs`` on ``workers`` worker processes, calling ``on_record(record)`` as each trial ends (in this
    process). A worker whose trial overruns is killed and replaced; the others go on. ``pin``: each worker on
    its own CPU (:func:`worker_cpus`)."""
    if workers < 1:
        raise RunError(f"--workers must be at least 1, got {workers}")
    pending = list(reversed(specs))
    context = multiprocessing.get_context("spawn")
    n = min(workers, len(specs))
    pool = [TrialWorker(context, cpus=c, **worker_kw) for c in worker_cpus(n, pin)]
    try:
        for worker in pool:
            worker.submit(pending.pop())
        while any(w.busy for w in pool):
            busy = [w for w in pool if w.busy]
            wait_s = max(0.0, min(1.0, min(w.deadline for w in busy) - time.monotonic()))
            multiprocessing.connection.wait([x for w in busy for x in w.waitables()], timeout=wait_s)
            for worker in busy:
                record = worker.poll()
                if record is not None:
                    on_record(record)
                    if pending:
                        worker.submit(pending.pop())
            on_record(None)  # a tick, for the progress bar
    finally:
        for worker in pool:
            worker.close()


def run_ray(specs: Sequence[TrialSpec], address: str, on_record: Callable[[dict | None], None]) -> None:
    """Run ``specs`` as Ray tasks (one CPU each) on the cluster at ``address`` ("auto", "ray://host:10001", ...).

    Each task runs its trial in a fresh process on its node with the same timeout enforcement as the local pool,
    so the records are the same; the trial's log comes back with its record. Every node needs this package
    installed (``pip install 'jaxrecon[ray]'``).
    """
    try:
        import ray
    except ImportError:
        raise RunError("--ray needs the 'ray' package (pip install 'jaxrecon[ray]')") from None
    from experiments.trial import make_record, run_isolated_with_log

    ray.init(address=address)
    task = ray.remote(num_cpus=1, max_retries=0)(run_isolated_with_log)
    refs = {task.remote(dataclasses.replace(s, log_path=None)): s for s in specs}
    while refs:
        done, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
        for ref in done:
            spec = refs.pop(ref)
            try:
                record, text = ray.get(ref)
            except Exception as e:  # a lost node or task: the trial failed, the sweep goes on
                record, text = make_record(spec, algorithm_success=False, n_reconstructed=None, actions=0,
                                           wall_s=0.0, failure_reason=f"ray: {type(e).__name__}: {e}"), ""  # fmt: skip
            if spec.log_path and text:
                Path(spec.log_path).write_text(text)
            on_record(record)
        on_record(None)


# ----------------------------------------------------------------------------- progress


def _hms(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """A progress bar with ETA on ``stream`` (default stderr): redrawn in place on a terminal, one line per
    finished trial otherwise."""

    def __init__(self, total: int, stream=None, width: int = 24):
        self.total, self.done, self.ok = total, 0, 0
        self.stream = stream or sys.stderr
        self.width = width
        self.t0 = time.monotonic()
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_draw = 0.0

    def update(self, record: dict | None) -> None:
        """Count a finished trial's record (None: only refresh the clock)."""
        if record is not None:
            self.done += 1
            self.ok += bool(record["success"])
        now = time.monotonic()
        if record is None and (not self._tty or now - self._last_draw < 1.0):
            return
        self._last_draw = now
        elapsed = now - self.t0
        eta = _hms(elapsed / self.done * (self.total - self.done)) if self.done else "?"
        filled = int(self.width * self.done / max(self.total, 1))
        line = (
            f"[{'#' * filled}{'-' * (self.width - filled)}] {self.done}/{self.total} trials, {self.ok} ok, "
            f"elapsed {_hms(elapsed)}, ETA {eta}"
        )
        if record is not None:
            line += f"  last: {record['instance']} {record['algorithm']} seed {record['seed']}"
            line += " ok" if record["success"] else f" failed ({record['failure_reason'][:60]})"
        if self._tty:
            self.stream.write("\r\x1b[K" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._tty:
            self.stream.write("\n")
            self.stream.flush()


# ----------------------------------------------------------------------------- the sweep


def _write_sweep_json(out: Path, instance_set, instances, source: str, timeout_scale: float) -> None:
    """Merge this sweep's instance -> scenario map and (scaled) timeouts into ``out/sweep.json``."""
    path = out / SWEEP_FILE
    meta = json.loads(path.read_text()) if path.exists() else {}
    if meta and meta.get("timeout_scale", 1.0) != timeout_scale:
        print(
            f"jaxrecon: warning: {path} was written with --timeout-scale {meta.get('timeout_scale')}, "
            f"this run uses {timeout_scale}; trials already recorded keep their old timeouts",
            file=sys.stderr,
        )
    scenarios = dict(meta.get("scenarios", {}))
    timeouts = dict(meta.get("timeouts_s", {}))
    for instance in instances:
        scenarios[instance.name] = scenario_of(instance)
        timeouts[scenario_of(instance)] = instance_set.timeout_for(instance) * timeout_scale
    meta.update({"instances": source, "timeout_scale": timeout_scale, "scenarios": scenarios, "timeouts_s": timeouts})
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=1) + "\n")
    os.replace(tmp, path)


def run_sweep(
    algorithms: Sequence[str],
    instances_source: str,
    out: str | Path,
    *,
    select: str | None = None,
    trials: int = 1,
    seed: int = 0,
    workers: int = 1,
    ray_address: str | None = None,
    timeout_scale: float = 1.0,
    progress_stream=None,
    pin: bool = True,
) -> dict:
    """Run (or resume) a sweep; return ``{"planned", "skipped", "ran", "succeeded", "trials_file"}``. ``pin``: local
    workers each on their own CPU (:func:`worker_cpus`).

    Raises:
      RunError: bad input (named). TrialsFileError: a corrupt ``trials.jsonl`` in ``out``.
    """
    algorithms = check_algorithms(algorithms)
    if ray_address and importlib.util.find_spec("ray") is None:
        raise RunError("--ray needs the 'ray' package (pip install 'jaxrecon[ray]')")
    instance_set = load_instance_set(instances_source)
    instances = select_instances(instance_set.instances, select)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / LOG_DIR).mkdir(exist_ok=True)
    specs = plan_trials(instance_set, instances, algorithms, trials, seed, timeout_scale, log_dir=out / LOG_DIR)
    done = {record_key(r) for r in read_trials(out / TRIALS_FILE, repair=True)}
    todo = [s for s in specs if s.key not in done]
    _write_sweep_json(out, instance_set, instances, instances_source, timeout_scale)
    summary = {"planned": len(specs), "skipped": len(specs) - len(todo), "ran": 0, "succeeded": 0}
    summary["trials_file"] = str(out / TRIALS_FILE)
    if not todo:
        return summary
    for spec in todo:  # a rerun of a trial starts a fresh log
        if spec.log_path and os.path.exists(spec.log_path):
            os.remove(spec.log_path)
    progress = Progress(len(todo), stream=progress_stream)
    with TrialsFile(out / TRIALS_FILE) as trials_file:

        def on_record(record: dict | None) -> None:
            if record is not None:
                trials_file.append(record)
                summary["ran"] += 1
                summary["succeeded"] += bool(record["success"])
            progress.update(record)

        try:
            if ray_address:
                run_ray(todo, ray_address, on_record)
            else:
                run_local(todo, workers, on_record, pin=pin)
        finally:
            progress.close()
    return summary
