"""The sweep runner (``jaxrecon run``) with fast fake algorithms: exact record fields, resume, timeouts enforced
by killing the worker, failures of raising and dying algorithms, ground-truth collisions fail a trial, torn lines.

The fakes live in a module written under a temporary folder and are named "fakealgo:FUNCTION"; the command line
runs in a subprocess whose PYTHONPATH holds that folder, so its spawned workers import them too. Ray is not
installed here: the Ray engine runs against a fake ``ray`` module, and its absence is a clear error.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap

import pytest

from experiments.run import RunError, TrialsFileError, plan_trials, read_trials, select_instances
from experiments.trial import ACCURACY_FIELDS, TRIAL_FIELDS, VERSION_PACKAGES
from jaxrecon.algorithms import TIMING_KEYS

#: Timeout scale of the tests: the paper's 250 s for 5 objects become 2 s.
SCALE = 0.008

FAKES = textwrap.dedent(
    '''
    """Fake algorithms for tests/test_run.py."""
    import os
    import time

    import numpy as np

    from jaxrecon.algorithms import TIMING_KEYS, AlgorithmResult
    from jaxrecon.env import Motion


    def _result(success=True, n=5, actions=2):
        return AlgorithmResult(success, n, actions, {k: 0.25 for k in TIMING_KEYS}, {k: 2 for k in TIMING_KEYS}, 1e-4)


    def ok(env, *, seed, n_objects=None, deadline_s=None, log=None):
        log(f"reconstruct 0 (seed {seed}, n_objects {n_objects})")
        log("reconstruct 1")
        print("a line on stdout")
        return _result(n=n_objects)


    def cpus(env, *, seed, n_objects=None, deadline_s=None, log=None):
        log("cpus " + ",".join(str(c) for c in sorted(os.sched_getaffinity(0))))
        time.sleep(1.0)  # both workers busy at once
        return _result()


    def sleepy(env, *, seed, n_objects=None, deadline_s=None, log=None):
        log("reconstruct(0): ok [0.10 s]")
        log("reconstruct(1): failed: something [0.10 s]")
        time.sleep(120)  # ignores its deadline: the runner must kill it
        return _result()


    class _SlowToRead:
        """A result whose final belief takes 3 s to read (a slow accuracy): past the kill deadline (2 s + 1.1 s)."""

        def __init__(self, result):
            self._result = result

        def __getattr__(self, name):
            return getattr(self._result, name)

        @property
        def belief(self):
            time.sleep(3.0)
            return None


    def slowfinish(env, *, seed, n_objects=None, deadline_s=None, log=None):
        log("reconstruct(0): ok [1.00 s]")
        time.sleep(1.0)  # returns well within its 2 s
        return _SlowToRead(_result(n=n_objects))


    def broken(env, *, seed, n_objects=None, deadline_s=None, log=None):
        raise RuntimeError("boom")


    def die(env, *, seed, n_objects=None, deadline_s=None, log=None):
        os._exit(7)


    def crash(env, *, seed, n_objects=None, deadline_s=None, log=None):
        """Drive the tool through the shelf floor, then claim success."""
        from sims.kinematics import solve_tool_ik

        for target in ([0.05, 0.0, 0.1], [0.1, 0.3, 0.02], [0.2, 0.3, 0.1]):
            q = solve_tool_ik(env.model, np.array(target), np.array([1.0, 0.0, 0.0]), q0=np.atleast_2d(env.q),
                              restarts=10, collision_free=False)
            if q is not None:
                break
        env.execute(Motion(np.array([env.q, q]), label="into the shelf"))
        log("crash")
        return _result(actions=1)
    '''
)


@pytest.fixture(scope="module")
def fakes(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fakes")
    (folder / "fakealgo.py").write_text(FAKES)
    return folder


def jaxrecon(fakes, *args, timeout=120, path=()) -> subprocess.CompletedProcess:
    """``python -m experiments ARGS`` with the fakes (and the folders ``path``) importable, in the command and in
    its workers."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([*map(str, path), str(fakes), *filter(None, [env.get("PYTHONPATH")])])
    command = [sys.executable, "-m", "experiments", *map(str, args)]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env)


def rows(out) -> list[dict]:
    return [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def sweep(fakes, paper_path, tmp_path_factory):
    """One sweep of every fake on instance 5-1-1 on two workers: {algorithm function: record}."""
    out = tmp_path_factory.mktemp("sweep")
    algorithms = ",".join(f"fakealgo:{f}" for f in ("sleepy", "ok", "broken", "die", "crash", "slowfinish"))
    result = jaxrecon(fakes, "run", "--algorithms", algorithms, "--instances", paper_path, "--select", "5-1-1",
                      "--seed", 3, "--workers", 2, "--timeout-scale", SCALE, "--out", out)  # fmt: skip
    assert result.returncode == 0, result.stderr
    return out, {r["algorithm"].split(":")[1]: r for r in rows(out)}, result


def test_records_have_exactly_the_designed_fields(sweep):
    _, records, result = sweep
    assert sorted(records) == ["broken", "crash", "die", "ok", "sleepy", "slowfinish"]
    for r in records.values():
        assert tuple(r) == TRIAL_FIELDS
        assert tuple(r["timings_s"]) == TIMING_KEYS and tuple(r["calls"]) == TIMING_KEYS
        assert set(r["versions"]) == {"python", *VERSION_PACKAGES}
        assert r["instance"] == "5-1-1" and r["seed"] == 3 and r["n_objects"] == 5
        # No fake returns a belief: no accuracy, and the reason.
        assert r["accuracy"] is None and r["mean_iou"] is None and r["mean_chamfer_m"] is None
        assert r["accuracy_error"].startswith("no final belief"), r["accuracy_error"]
    assert "ETA" in result.stderr


def test_a_good_trial_succeeds_with_the_algorithms_numbers(sweep):
    out, records, _ = sweep
    r = records["ok"]
    assert r["success"] and r["failure_reason"] == "" and r["ground_truth_collisions"] == []
    assert r["n_reconstructed"] == 5 and r["actions"] == 2  # n_objects was given to a non-"ours" algorithm
    assert r["timings_s"]["perception"] == 0.25 and r["calls"]["ik"] == 2 and r["remaining_occluded_m3"] == 1e-4
    log = (out / "logs" / "5-1-1__fakealgo_ok__3.log").read_text()
    assert "action: reconstruct 0 (seed 3, n_objects 5)" in log and "a line on stdout" in log


def test_a_trial_past_its_timeout_is_killed_and_recorded_and_the_sweep_goes_on(sweep):
    _, records, _ = sweep
    r = records["sleepy"]
    assert not r["success"] and r["failure_reason"].startswith("timeout"), r["failure_reason"]
    assert r["wall_s"] >= 250 * SCALE and r["actions"] == 2
    assert r["n_reconstructed"] == 1  # read from its log: the successful reconstruct lines
    assert "timeout" in r["accuracy_error"]
    assert len(records) == 6  # the other trials ran


def test_a_trial_that_ended_in_time_is_not_killed_while_its_record_is_made(sweep):
    r = sweep[1]["slowfinish"]  # its final belief took 3 s to read after it returned at 1 s; the kill was due at 3.1 s
    assert r["success"] and r["failure_reason"] == "", r["failure_reason"]
    assert 1.0 <= r["wall_s"] < 2.0 and r["n_reconstructed"] == 5


def test_an_algorithm_that_raises_or_dies_is_a_failure(sweep):
    out, records, _ = sweep
    r = records["broken"]
    assert not r["success"] and "RuntimeError: boom" in r["failure_reason"]
    assert "Traceback" in (out / "logs" / "5-1-1__fakealgo_broken__3.log").read_text()
    r = records["die"]
    assert not r["success"] and "exit code 7" in r["failure_reason"]


def test_ground_truth_collisions_fail_a_trial_the_algorithm_called_a_success(sweep):
    r = sweep[1]["crash"]
    assert r["ground_truth_collisions"], r
    assert not r["success"] and "ground-truth collision" in r["failure_reason"]
    c = r["ground_truth_collisions"][0]
    assert c["label"] == "into the shelf" and c["depth_m"] > 0 and len(c["geoms"]) == 2


def test_resume_skips_finished_trials_and_ignores_a_torn_last_line(fakes, paper_path, tmp_path):
    out = tmp_path / "out"
    args = ["run", "--algorithms", "fakealgo:ok", "--instances", paper_path, "--select", "5-1-1,5-1-2"]
    args += ["--timeout-scale", SCALE, "--out", out]
    first = jaxrecon(fakes, *args, "--trials", 1)
    assert first.returncode == 0, first.stderr
    assert len(rows(out)) == 2
    with open(out / "trials.jsonl", "a") as f:
        f.write('{"instance": "5-1-1", "algorithm": "fakealgo:ok", "se')  # a sweep killed mid-write
    again = jaxrecon(fakes, *args, "--trials", 1)
    assert again.returncode == 0, again.stderr
    assert "torn" in again.stderr and "0 trials run" in again.stdout
    assert len(rows(out)) == 2  # the torn line is gone, every line parses
    more = jaxrecon(fakes, *args, "--trials", 2)
    assert more.returncode == 0, more.stderr
    records = rows(out)
    assert "2 trials run" in more.stdout and len(records) == 4
    assert sorted((r["instance"], r["seed"]) for r in records) == [("5-1-1", 0), ("5-1-1", 1), ("5-1-2", 0),
                                                                   ("5-1-2", 1)]  # fmt: skip


@pytest.mark.parametrize(
    "args, named",
    [
        (["--algorithms", "ours", "--instances", "no-such-file.json"], "no-such-file.json"),
        (["--algorithms", "ours,nonesuch"], "nonesuch"),
        (["--algorithms", "no_such_module:run"], "no_such_module"),
        (["--algorithms", "ours", "--select", "5-1-1,9-9"], "9-9"),
    ],
)
def test_bad_input_is_named_with_exit_code_2(fakes, paper_path, tmp_path, args, named):
    if "--instances" not in args:
        args = [*args, "--instances", paper_path]
    result = jaxrecon(fakes, "run", *args, "--out", tmp_path / "out")
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert named in result.stderr


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_ray_is_optional_and_its_absence_is_a_clear_error(fakes, paper_path, tmp_path):
    result = jaxrecon(fakes, "run", "--algorithms", "fakealgo:ok", "--instances", paper_path, "--select", "5-1-1",
                      "--ray", "auto", "--out", tmp_path / "out")  # fmt: skip
    assert result.returncode == 2 and "jaxrecon[ray]" in result.stderr


#: A stand-in for the few Ray calls the engine makes: tasks run at once, in the calling process.
FAKE_RAY = textwrap.dedent(
    '''
    """A fake ray for tests/test_run.py."""
    _results = {}
    calls = []


    def init(address=None):
        calls.append(("init", address))


    def remote(**options):
        def wrap(fn):
            class Task:
                def remote(self, *args):
                    ref = object()
                    _results[ref] = fn(*args)
                    return ref

            return Task()

        return wrap


    def wait(refs, num_returns=1, timeout=None):
        return refs[:num_returns], refs[num_returns:]


    def get(ref):
        return _results.pop(ref)
    '''
)


def test_the_ray_engine_gives_the_same_records(fakes, paper_path, tmp_path):
    """Through a fake ``ray`` (the real one is not installed here): the engine's wiring, timeout and log."""
    (tmp_path / "fake_ray").mkdir()
    (tmp_path / "fake_ray" / "ray.py").write_text(FAKE_RAY)
    out = tmp_path / "out"
    result = jaxrecon(fakes, "run", "--algorithms", "fakealgo:ok,fakealgo:sleepy", "--instances", paper_path,
                      "--select", "5-1-1", "--timeout-scale", SCALE, "--ray", "auto", "--out", out,
                      path=[tmp_path / "fake_ray"])  # fmt: skip
    assert result.returncode == 0, result.stderr
    records = {r["algorithm"]: r for r in rows(out)}
    assert all(tuple(r) == TRIAL_FIELDS for r in records.values())
    assert records["fakealgo:ok"]["success"] and records["fakealgo:sleepy"]["failure_reason"].startswith("timeout")
    assert "action: reconstruct 0" in (out / "logs" / "5-1-1__fakealgo_ok__0.log").read_text()


def test_read_trials_cuts_a_torn_tail_and_names_a_corrupt_line(tmp_path):
    good = {k: 0 for k in TRIAL_FIELDS} | {"instance": "5-1-1", "algorithm": "ours", "seed": 0}
    old = {k: v for k, v in good.items() if k not in ACCURACY_FIELDS}  # an older sweep's record
    path = tmp_path / "old.jsonl"
    path.write_text(json.dumps(old) + "\n")
    assert read_trials(path) == [old]
    path.write_text(json.dumps({k: v for k, v in good.items() if k != "wall_s"}) + "\n")
    with pytest.raises(TrialsFileError, match="wall_s"):
        read_trials(path)
    path = tmp_path / "trials.jsonl"
    path.write_text(json.dumps(good) + "\n" + '{"instance": "5-1')
    assert read_trials(path) == [good] and path.read_text().endswith('"5-1')  # reading alone changes nothing
    assert read_trials(path, repair=True) == [good] and path.read_text() == json.dumps(good) + "\n"
    path.write_text(json.dumps(good))  # a complete last record without its newline is kept
    assert read_trials(path, repair=True) == [good] and path.read_text().endswith("}\n")
    path.write_text("not json\n" + json.dumps(good) + "\n")
    with pytest.raises(TrialsFileError, match="line 1"):
        read_trials(path)


def test_plan_seeds_timeouts_and_selection(paper):
    instances = select_instances(paper.instances, "5-1,8-2-3")
    assert [i.name for i in instances] == [f"5-1-{k}" for k in range(1, 11)] + ["8-2-3"]
    specs = plan_trials(paper, instances, ["ours", "random"], trials=3, seed=10, timeout_scale=0.5)
    assert len(specs) == 11 * 2 * 3
    assert [s.seed for s in specs[:3]] == [10, 11, 12] and specs[0].timeout_s == 125.0
    assert {s.timeout_s for s in specs if s.instance.name == "8-2-3"} == {200.0}
    with pytest.raises(RunError, match="7-7"):
        select_instances(paper.instances, "7-7")


def test_ycb_scenarios_select_and_time_their_instances():
    from pathlib import Path

    from experiments.run import scenario_of
    from sims.instances import load_instances

    ycb = load_instances(Path(__file__).resolve().parents[1] / "benchmarks" / "ycb_instances.json")
    instances = select_instances(ycb.instances, "ycb-5,ycb-11-3")
    assert [i.name for i in instances] == [f"ycb-5-{k}" for k in range(1, 11)] + ["ycb-11-3"]
    assert [i.name for i in select_instances(ycb.instances, "ycb-11")] == [f"ycb-11-{k}" for k in range(1, 11)]
    specs = plan_trials(ycb, instances, ["ours"], trials=1, seed=0)
    assert {s.timeout_s for s in specs if s.instance.name.startswith("ycb-5-")} == {250.0}
    assert {s.timeout_s for s in specs if s.instance.name == "ycb-11-3"} == {700.0}
    assert {scenario_of(i) for i in ycb.instances} == {"ycb-5", "ycb-8", "ycb-11"}
    with pytest.raises(RunError, match="ycb-1"):
        select_instances(ycb.instances, "ycb-1")


@pytest.mark.parametrize("pin", [True, False])
def test_local_workers_each_get_their_own_cpu_unless_told_not_to(fakes, paper_path, tmp_path, pin):
    from experiments.run import worker_cpus

    mine = sorted(os.sched_getaffinity(0))
    assert worker_cpus(1) == [None] and worker_cpus(len(mine) + 1) == [None] * (len(mine) + 1)
    assert worker_cpus(2, pin=False) == [None, None]
    args = ["run", "--algorithms", "fakealgo:cpus", "--instances", paper_path, "--select", "5-1-1,5-1-2"]
    args += ["--workers", 2, "--out", tmp_path] + ([] if pin else ["--no-pin"])
    result = jaxrecon(fakes, *args)
    assert result.returncode == 0, result.stderr
    seen = []
    for name in ("5-1-1", "5-1-2"):
        log = (tmp_path / "logs" / f"{name}__fakealgo_cpus__0.log").read_text()
        seen.append(log.split("action: cpus ")[1].split()[0])
    if pin and len(mine) >= 2:
        assert sorted(seen) == sorted(f"{c}" for c in mine[:2])  # one CPU each, different
    else:
        assert seen == [",".join(map(str, mine))] * 2
