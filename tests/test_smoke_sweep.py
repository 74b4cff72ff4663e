"""A smoke sweep of the real algorithms: 2 paper instances x (ours, random, greedy), short timeouts, 2 workers.

What it checks is what every sweep must hold, whatever the outcome of a trial within its short timeout: one record
per trial with the designed fields, zero ground-truth collisions in every trial, and a report over them.
"""

from __future__ import annotations

import json

import pytest

from experiments.report import write_report
from experiments.run import run_sweep
from experiments.trial import TRIAL_FIELDS, kill_grace_s

ALGORITHMS = ("ours", "random", "greedy")
INSTANCES = "5-1-1,5-1-3"
TIMEOUT_SCALE = 0.24  # the 5-object timeout of 250 s becomes 60 s


@pytest.fixture(scope="module")
def smoke(paper_path, tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    summary = run_sweep(
        list(ALGORITHMS), str(paper_path), out, select=INSTANCES, workers=2, timeout_scale=TIMEOUT_SCALE
    )
    records = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    return out, summary, records


def test_every_trial_has_one_record_with_the_designed_fields(smoke):
    _, summary, records = smoke
    assert summary["planned"] == summary["ran"] == 6
    keys = sorted((r["instance"], r["algorithm"]) for r in records)
    assert keys == sorted((i, a) for i in INSTANCES.split(",") for a in ALGORITHMS)
    for r in records:
        assert tuple(r) == TRIAL_FIELDS
        assert r["wall_s"] <= 60.0 + kill_grace_s(60.0) + 5.0, r  # killed past the timeout and its grace
        assert r["success"] == (r["failure_reason"] == ""), r


def test_no_trial_touches_anything_it_must_not(smoke):
    _, _, records = smoke
    for r in records:
        assert r["ground_truth_collisions"] == [], (r["instance"], r["algorithm"], r["ground_truth_collisions"][:2])


def test_the_report_covers_every_algorithm(smoke, tmp_path):
    out, _, _ = smoke
    paths = write_report(out, tmp_path)
    table = paths["table1.md"].read_text()
    for a in ALGORITHMS:
        assert a in table
