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

from experiments.report import ACCURACY_COLUMNS, FIG5, PAPER_TABLE1, ReportError, write_report
from experiments.trial import REQUIRED_FIELDS, TRIAL_FIELDS, accuracy_means
from jaxrecon.algorithms import TIMING_KEYS

COLLISION = {"step": 3, "motion": 0, "label": "grasp", "bodies": ["tool", "obj1"], "geoms": ["tool_cup", "obj1"],
             "depth_m": 0.004, "kind": "robot"}  # fmt: skip


def record(instance, algorithm, seed, success, wall_s, actions, occluded, perception=(0.0, 0), reason="", hits=(),
           accuracy=None):  # fmt: skip
    """A trial record; motion planning takes 1 s in 1 call in every trial, perception ``(seconds, calls)``. Without
    ``accuracy`` (per-object rows) it is an older sweep's record, without the accuracy fields."""
    timings = {k: 0.0 for k in TIMING_KEYS} | {"perception": perception[0], "motion_planning": 1.0}
    calls = {k: 0 for k in TIMING_KEYS} | {"perception": perception[1], "motion_planning": 1}
    r = {"instance": instance, "algorithm": algorithm, "seed": seed, "success": success, "n_objects": 5,
         "n_reconstructed": 5 if success else 3, "actions": actions, "wall_s": wall_s, "timings_s": timings,
         "calls": calls, "remaining_occluded_m3": occluded, "ground_truth_collisions": list(hits),
         "failure_reason": reason, "versions": {"python": "3.11"}}  # fmt: skip
    if accuracy is None:
        assert tuple(r) == REQUIRED_FIELDS
        return r
    versions = r.pop("versions")
    r.update(accuracy=accuracy, **accuracy_means(accuracy), accuracy_error="", versions=versions)
    assert tuple(r) == TRIAL_FIELDS
    return r


def obj(shape, iou, chamfer_m):
    """One object's accuracy row (the fields the report reads); its plausible volume's IoU is ``iou - 0.1``."""
    return {"object": 0, "shape": shape, "mesh": "ycb:025_mug" if shape == "mesh" else None, "status": "revealed",
            "iou": iou, "iou_volume": None if iou is None else iou - 0.1, "chamfer_m": chamfer_m,
            "accuracy_m": chamfer_m, "completeness_m": chamfer_m,
            "volume_m3": 1e-4, "true_volume_m3": 1e-4}  # fmt: skip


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


def test_an_older_sweep_reports_that_no_record_carries_accuracy(sweep_dir, tmp_path):
    paths = write_report(sweep_dir, tmp_path)
    assert "No trial record carries accuracy" in paths["accuracy.md"].read_text()
    assert "7 of 7" in paths["accuracy.md"].read_text()
    with open(paths["accuracy.csv"]) as f:
        assert list(csv.reader(f)) == [list(ACCURACY_COLUMNS)]


def test_the_accuracy_table_means_iou_and_chamfer_per_scenario_algorithm_and_shape_class(tmp_path):
    folder = tmp_path / "sweep"
    folder.mkdir()
    records = RECORDS + [  # the older records (no accuracy) beside new ones
        record("5-1-4", "ours", 0, True, 90.0, 5, 0.0, accuracy=[obj("box", 0.8, 0.002), obj("cylinder", 0.6, 0.004),
                                                                  obj("box", None, None)]),
        record("5-1-5", "ours", 0, True, 95.0, 5, 0.0, accuracy=[obj("box", 0.7, None), obj("mesh", 0.5, 0.006)]),
        record("5-1-4", "random", 0, False, 80.0, 2, 0.0, accuracy=[obj("box", 0.3, 0.010)]),
        record("ycb-5-1", "ours", 0, True, 90.0, 5, 0.0, accuracy=[obj("mesh", 0.4, 0.008), obj("mesh", 0.6, 0.004)]),
    ]  # fmt: skip
    (folder / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    (folder / "sweep.json").write_text(json.dumps({"scenarios": {"ycb-5-1": "ycb-5"}}))
    assert records[-4]["mean_iou"] == pytest.approx(0.7) and records[-4]["mean_chamfer_m"] == pytest.approx(0.003)
    paths = write_report(folder, tmp_path / "report")
    with open(paths["accuracy.csv"]) as f:
        rows = list(csv.DictReader(f))
    table = {(r["algorithm"], r["scenario"], r["shape_class"]): r for r in rows}
    assert list(table) == [("random", "5-1", "box/cylinder"), ("ours", "5-1", "box/cylinder"), ("ours", "5-1", "mesh"),
                           ("ours", "ycb-5", "mesh")]  # fmt: skip
    expected = {  # (trials, objects, mean IoU, objects with surface, mean Chamfer mm)
        ("ours", "5-1", "box/cylinder"): (2, 3, (0.8 + 0.6 + 0.7) / 3, 2, 3.0),
        ("ours", "5-1", "mesh"): (1, 1, 0.5, 1, 6.0),
        ("ours", "ycb-5", "mesh"): (1, 2, 0.5, 2, 6.0),
        ("random", "5-1", "box/cylinder"): (1, 1, 0.3, 1, 10.0),
    }
    for key, (trials, n, iou, n_surface, chamfer_mm) in expected.items():
        row = table[key]
        assert (int(row["trials"]), int(row["objects"]), int(row["objects_with_surface"])) == (trials, n, n_surface)
        assert float(row["mean_iou"]) == pytest.approx(iou, abs=1e-4)
        assert float(row["mean_iou_volume"]) == pytest.approx(iou - 0.1, abs=1e-4)
        assert float(row["mean_chamfer_mm"]) == pytest.approx(chamfer_mm, abs=1e-3)
    md = paths["accuracy.md"].read_text()
    assert "| ours | 5-1 | box/cylinder | 2 | 3 | 0.700 | 0.600 | 2 | 3.00 |" in md
    assert "| ours | ycb-5 | mesh | 1 | 2 | 0.500 | 0.400 | 2 | 6.00 |" in md
    assert "7 of 11" in md  # the older records carry none
    table1 = {(r["algorithm"], r["scenario"]): r for r in csv.DictReader(open(paths["table1.csv"]))}
    assert int(table1[("ours", "5-1")]["trials"]) == 5  # the other tables count every record


def test_report_command_writes_into_the_sweep_folder_and_names_a_missing_one(sweep_dir, tmp_path):
    command = [sys.executable, "-m", "experiments", "report"]
    result = subprocess.run([*command, str(sweep_dir)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    for name in (
        "table1.md",
        "table1.csv",
        "latency.md",
        "latency.csv",
        "fig5_time.png",
        "accuracy.md",
        "accuracy.csv",
    ):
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
