"""The report (``jaxrecon report``) from a hand-written trials.jsonl: Table 1's values (computed by hand here),
Fig. 5's PNGs (matplotlib and the Pillow fallback) and the latency table; the paper's numbers match paper.txt."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from experiments.report import FIG5, PAPER_TABLE1, ReportError, write_report
from experiments.trial import TRIAL_FIELDS
from jaxrecon.algorithms import TIMING_KEYS

COLLISION = {"step": 3, "motion": 0, "label": "grasp", "bodies": ["tool", "obj1"], "geoms": ["tool_cup", "obj1"],
             "depth_m": 0.004, "kind": "robot"}  # fmt: skip


def record(instance, algorithm, seed, success, wall_s, actions, occluded, perception=(0.0, 0), reason="", hits=()):
    """A trial record; motion planning takes 1 s in 1 call in every trial, perception ``(seconds, calls)``."""
    timings = {k: 0.0 for k in TIMING_KEYS} | {"perception": perception[0], "motion_planning": 1.0}
    calls = {k: 0 for k in TIMING_KEYS} | {"perception": perception[1], "motion_planning": 1}
    r = {"instance": instance, "algorithm": algorithm, "seed": seed, "success": success, "n_objects": 5,
         "n_reconstructed": 5 if success else 3, "actions": actions, "wall_s": wall_s, "timings_s": timings,
         "calls": calls, "remaining_occluded_m3": occluded, "ground_truth_collisions": list(hits),
         "failure_reason": reason, "versions": {"python": "3.11"}}  # fmt: skip
    assert tuple(r) == TRIAL_FIELDS
    return r


RECORDS = [
    # ours: 5-1 two of three (one killed at its timeout), 8-2 one of one.
    record("5-1-1", "ours", 0, True, 100.0, 5, 0.0, perception=(0.2, 2)),
    record("5-1-2", "ours", 0, True, 140.0, 6, 0.0, perception=(0.4, 4)),
    record("5-1-3", "ours", 0, False, 262.0, 4, None, reason="timeout: killed after 262.0 s (limit 250 s)"),
    record("8-2-1", "ours", 0, True, 300.0, 9, 1e-6, perception=(0.6, 6)),
    # random: 5-1 one of two (the other collided), 8-2 none of one (gave up).
    record("5-1-1", "random", 0, True, 120.0, 7, 2e-5),
    record("5-1-1", "random", 1, False, 90.0, 3, 3e-5, reason="1 ground-truth collision(s)", hits=[COLLISION]),
    record("8-2-1", "random", 0, False, 80.0, 2, 5e-5, reason="the algorithm reported failure"),
]


@pytest.fixture()
def sweep_dir(tmp_path):
    folder = tmp_path / "sweep"
    folder.mkdir()
    lines = [json.dumps(r) for r in RECORDS]
    (folder / "trials.jsonl").write_text("\n".join(lines) + "\n" + '{"instance": "5-1-1", "alg')  # + a torn line
    return folder


def test_table1_values_are_the_success_rates_beside_the_papers(sweep_dir, tmp_path):
    out = tmp_path / "report"
    paths = write_report(sweep_dir, out)
    table = {(r["algorithm"], r["scenario"]): r for r in csv.DictReader(open(paths["table1.csv"]))}
    assert sorted(table) == [("ours", "5-1"), ("ours", "8-2"), ("random", "5-1"), ("random", "8-2")]
    expected = {  # (trials, successes, rate %, paper %, timeouts, collisions, incomplete)
        ("ours", "5-1"): (3, 2, 200 / 3, 100, 1, 0, 0),
        ("ours", "8-2"): (1, 1, 100.0, 100, 0, 0, 0),
        ("random", "5-1"): (2, 1, 50.0, 68, 0, 1, 0),
        ("random", "8-2"): (1, 0, 0.0, 16, 0, 0, 1),
    }
    for key, (n, ok, rate, paper, timeouts, collisions, incomplete) in expected.items():
        row = table[key]
        assert int(row["trials"]) == n and int(row["successes"]) == ok, row
        assert float(row["success_rate_pct"]) == pytest.approx(rate, abs=0.01)
        assert float(row["paper_success_rate_pct"]) == paper
        assert (int(row["timeouts"]), int(row["collisions"]), int(row["incomplete"])) == (
            timeouts,
            collisions,
            incomplete,
        )
    md = paths["table1.md"].read_text()
    assert "| algorithm | 5-1 | 8-2 |" in md
    assert "| random | 50% (68%) | 0% (16%) |" in md
    assert "| ours | 66.7% (100%) | 100% (100%) |" in md
    assert md.index("| random |") < md.index("| ours |")  # the paper's order


def test_latency_table_has_calls_and_mean_time_per_call(sweep_dir, tmp_path):
    paths = write_report(sweep_dir, tmp_path)
    rows = {(r["algorithm"], r["component"]): r for r in csv.DictReader(open(paths["latency.csv"]))}
    perception = rows[("ours", "perception")]  # 0.2 + 0.4 + 0 + 0.6 s over 2 + 4 + 0 + 6 calls
    assert int(perception["calls"]) == 12 and float(perception["mean_s_per_call"]) == pytest.approx(0.1)
    assert float(perception["paper_mean_s_per_call"]) == 0.18
    planning = rows[("ours", "motion_planning")]  # 1 s in 1 call in each of 4 trials, of 802 s wall in all
    assert int(planning["calls"]) == 4 and float(planning["mean_s_per_call"]) == pytest.approx(1.0)
    assert float(planning["share_of_wall_pct"]) == pytest.approx(100 * 4 / 802, abs=0.05)
    assert rows[("random", "ik")]["mean_s_per_call"] == ""  # never called
    md = paths["latency.md"].read_text()
    assert "## ours" in md and "| perception | 12 | 3.00 | 1.20 | 0.100 |" in md


@pytest.mark.parametrize("backend", ["matplotlib", "pillow"])
def test_fig5_box_plots_are_written(sweep_dir, tmp_path, backend):
    (sweep_dir / "sweep.json").write_text(json.dumps({"timeouts_s": {"5-1": 250.0, "8-2": 400.0}}))
    paths = write_report(sweep_dir, tmp_path, backend=backend)
    for name, *_ in FIG5:
        image = np.asarray(Image.open(paths[name]).convert("RGB"))
        assert image.shape[0] > 200 and image.shape[1] > 300
        assert image.std() > 5, f"{name} is blank"
    time_plot = np.asarray(Image.open(paths["fig5_time.png"]).convert("RGB")).astype(int)
    red = (time_plot[..., 0] > 200) & (time_plot[..., 1] < 60) & (time_plot[..., 2] < 60)
    assert red.sum() > 50, "no red timeout line"


def test_report_command_writes_into_the_sweep_folder_and_names_a_missing_one(sweep_dir, tmp_path):
    command = [sys.executable, "-m", "experiments", "report"]
    result = subprocess.run([*command, str(sweep_dir)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    for name in ("table1.md", "table1.csv", "latency.md", "latency.csv", "fig5_time.png"):
        assert (sweep_dir / name).is_file()
    result = subprocess.run([*command, str(tmp_path / "nowhere")], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "nowhere" in result.stderr
    with pytest.raises(ReportError, match="trials.jsonl"):
        write_report(tmp_path)


def test_the_papers_table1_is_transcribed_from_the_paper(paper_path):
    text = (paper_path.parents[1] / "paper.txt").read_text()
    header = re.search(r"^Algo\t(.+)$", text, re.M).group(1).split("\t")
    for algorithm, numbers in PAPER_TABLE1.items():
        line = re.search(rf"^{algorithm}\t(.+)$", text, re.M).group(1).split("\t")
        paper = {s: int(re.sub(r"\D", "", v)) for s, v in zip(header, line)}
        assert paper == numbers, algorithm


def test_ycb_scenarios_are_columns_after_the_papers_in_order(tmp_path):
    from experiments.report import load_sweep, scenario_key, table1, table1_markdown

    assert sorted(["ycb-11", "11-3", "ycb-5", "5-1", "ycb-8"], key=scenario_key) == [
        "5-1",
        "11-3",
        "ycb-5",
        "ycb-8",
        "ycb-11",
    ]
    folder = tmp_path / "sweep"
    folder.mkdir()
    names = ["ycb-11-2", "ycb-5-1", "5-1-1", "ycb-8-3", "ycb-5-2"]
    lines = [json.dumps(record(n, "ours", 0, n != "ycb-5-2", 100.0, 5, 0.0)) for n in names]
    (folder / "trials.jsonl").write_text("\n".join(lines) + "\n")
    records, scenarios, _ = load_sweep(folder)  # without sweep.json: the name less its index
    rows = table1(records, scenarios)
    assert [(r["scenario"], r["trials"], r["successes"]) for r in rows] == [
        ("5-1", 1, 1),
        ("ycb-5", 2, 1),
        ("ycb-8", 1, 1),
        ("ycb-11", 1, 1),
    ]
    assert (
        rows[1]["paper_success_rate_pct"] == PAPER_TABLE1["ours"]["ycb-5"] and rows[3]["paper_success_rate_pct"] is None
    )
    assert "| 5-1 | ycb-5 | ycb-8 | ycb-11 |" in table1_markdown(rows)
