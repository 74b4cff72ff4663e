"""The report of a sweep: Table 1, Fig. 5, the per-component latency table (paper section 7.2) and the accuracy.

``jaxrecon report DIR [--out DIR]`` reads ``DIR/trials.jsonl`` (and ``DIR/sweep.json`` for each instance's scenario
and the timeouts, when there) and writes to the out folder (default DIR):

* ``table1.md``, ``table1.csv``: success rate per algorithm x scenario, the paper's Table 1 beside ours, and the
  failures by cause;
* ``fig5_time.png``, ``fig5_actions.png``, ``fig5_occlusion.png``: box plots per scenario and algorithm of the
  trial time (s, the timeout as a red line), the number of actions and the remaining occluded volume (cm^3);
  drawn with matplotlib when it can be imported, else with Pillow;
* ``latency.md``, ``latency.csv``: calls and mean seconds per call by component (the paper's per-call means beside);
* ``accuracy.md``, ``accuracy.csv``: the reconstructions' mean voxel IoU and Chamfer distance (mm) against the ground
  truth per algorithm x scenario x shape class (box/cylinder, mesh), over the objects of the records that carry
  them (:mod:`experiments.accuracy`; killed trials and older sweeps' records have none and are not counted).
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from experiments.run import SWEEP_FILE, TRIALS_FILE, read_trials
from experiments.trial import timing_keys

#: Table 1 of the paper: success rate (%) by algorithm and scenario.
PAPER_TABLE1 = {
    "random": {"5-1": 68, "5-2": 68, "5-3": 54, "8-1": 26, "8-2": 16, "8-3": 16, "11-1": 0, "11-2": 2, "11-3": 8,
               "ycb-5": 46, "ycb-8": 10},
    "greedy": {"5-1": 86, "5-2": 68, "5-3": 70, "8-1": 38, "8-2": 40, "8-3": 36, "11-1": 22, "11-2": 14, "11-3": 24,
               "ycb-5": 84, "ycb-8": 46},
    "ours": {"5-1": 100, "5-2": 100, "5-3": 100, "8-1": 100, "8-2": 100, "8-3": 94, "11-1": 100, "11-2": 100,
             "11-3": 98, "ycb-5": 96, "ycb-8": 90},
}  # fmt: skip
#: The paper's mean seconds per call (section 7.2) of the components it reports.
PAPER_SECONDS_PER_CALL = {"perception": 0.18, "motion_planning": 0.86, "pose_generation": 0.78}
#: Algorithms in the paper's order (others follow, sorted).
PAPER_ALGORITHMS = ("random", "greedy", "ours")
#: Box colours per algorithm slot, RGB 0-255.
COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194))
#: Fig. 5's panels: (file name, record field, y label, scale from the record's unit).
FIG5 = (
    ("fig5_time.png", "wall_s", "time (s)", 1.0),
    ("fig5_actions.png", "actions", "number of actions", 1.0),
    ("fig5_occlusion.png", "remaining_occluded_m3", "remaining occluded volume (cm³)", 1e6),
)
#: The accuracy table's shape classes, by object shape.
SHAPE_CLASSES = {"box": "box/cylinder", "cylinder": "box/cylinder", "mesh": "mesh"}
#: The accuracy table's columns (also the CSV's header when no record carries accuracy).
ACCURACY_COLUMNS = ("algorithm", "scenario", "shape_class", "trials", "objects", "mean_iou", "mean_iou_volume",
                    "objects_with_surface", "mean_chamfer_mm")  # fmt: skip


class ReportError(ValueError):
    """A sweep folder without trials (the message names it)."""


# ----------------------------------------------------------------------------- reading


def scenario_key(scenario: str) -> tuple:
    """Sort key of ``"n-k"`` and ``"ycb-n"`` scenarios: by (ycb last, n, k)."""
    parts = scenario.split("-")
    try:
        if parts[0] == "ycb":
            return (1, int(parts[1]), 0, scenario)
        return (0, int(parts[0]), int(parts[1]), scenario)
    except (IndexError, ValueError):
        return (2, 0, 0, scenario)


def algorithm_order(names) -> list[str]:
    """The paper's algorithms first (random, greedy, ours), then the others sorted."""
    names = set(names)
    return [a for a in PAPER_ALGORITHMS if a in names] + sorted(names - set(PAPER_ALGORITHMS))


def load_sweep(folder: str | Path) -> tuple[list[dict], dict[str, str], dict[str, float]]:
    """(records, instance -> scenario, scenario -> timeout s) of a sweep folder. Without ``sweep.json`` the scenario
    is the instance name without its last ``-index`` ("5-1-3" -> "5-1") and there are no timeouts.

    Raises:
      ReportError: no ``trials.jsonl`` or no record in it.
    """
    folder = Path(folder)
    path = folder / TRIALS_FILE
    if not path.is_file():
        raise ReportError(f"no {TRIALS_FILE} in {folder}")
    records = read_trials(path)
    if not records:
        raise ReportError(f"{path} holds no trial")
    meta = json.loads((folder / SWEEP_FILE).read_text()) if (folder / SWEEP_FILE).is_file() else {}
    scenarios = dict(meta.get("scenarios", {}))
    for r in records:
        scenarios.setdefault(r["instance"], r["instance"].rsplit("-", 1)[0])
    return records, scenarios, {k: float(v) for k, v in meta.get("timeouts_s", {}).items()}


def _pct(value: float | None) -> str:
    if value is None:
        return "—"
    return f"{value:.0f}%" if abs(value - round(value)) < 0.05 else f"{value:.1f}%"


def failure_cause(record: dict) -> str:
    """ "ok", "collision", "timeout", "error" (the algorithm raised, its worker died) or "incomplete"."""
    if record["success"]:
        return "ok"
    if record["ground_truth_collisions"]:
        return "collision"
    reason = record["failure_reason"]
    if reason.startswith("timeout") or reason.startswith("setup timeout"):
        return "timeout"
    if "Error" in reason.split(":")[0] or reason.startswith(
        ("setup:", "worker process died", "ray:", "record timeout")
    ):
        return "error"
    return "incomplete"


# ----------------------------------------------------------------------------- Table 1


def table1(records: list[dict], scenarios: dict[str, str]) -> list[dict]:
    """Rows ``{algorithm, scenario, trials, successes, success_rate_pct, paper_success_rate_pct, timeouts,
    collisions, errors, incomplete}`` per algorithm x scenario present, in the paper's order."""
    groups = defaultdict(list)
    for r in records:
        groups[(r["algorithm"], scenarios[r["instance"]])].append(r)
    rows = []
    for algorithm in algorithm_order(a for a, _ in groups):
        for scenario in sorted({s for a, s in groups if a == algorithm}, key=scenario_key):
            group = groups[(algorithm, scenario)]
            causes = [failure_cause(r) for r in group]
            successes = causes.count("ok")
            rows.append(
                {
                    "algorithm": algorithm,
                    "scenario": scenario,
                    "trials": len(group),
                    "successes": successes,
                    "success_rate_pct": round(100.0 * successes / len(group), 2),
                    "paper_success_rate_pct": PAPER_TABLE1.get(algorithm, {}).get(scenario),
                    "timeouts": causes.count("timeout"),
                    "collisions": causes.count("collision"),
                    "errors": causes.count("error"),
                    "incomplete": causes.count("incomplete"),
                }
            )
    return rows


def table1_markdown(rows: list[dict]) -> str:
    """Table 1 as markdown: one row per algorithm, "ours (paper)" per scenario; then the failures by cause."""
    scenarios = sorted({r["scenario"] for r in rows}, key=scenario_key)
    algorithms = algorithm_order(r["algorithm"] for r in rows)
    cell = {(r["algorithm"], r["scenario"]): r for r in rows}
    counts = sorted({r["trials"] for r in rows})
    lines = [
        "# Table 1: success rate by scenario",
        "",
        "Each cell: this run's success rate (the paper's in parentheses). A success is every object reconstructed,",
        "zero ground-truth collisions and within the scenario's timeout. Trials per cell: "
        + (f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}–{counts[-1]}")
        + ".",
        "",
        "| algorithm | " + " | ".join(scenarios) + " |",
        "|---|" + "---:|" * len(scenarios),
    ]
    for a in algorithms:
        cells = []
        for s in scenarios:
            r = cell.get((a, s))
            cells.append("" if r is None else f"{_pct(r['success_rate_pct'])} ({_pct(r['paper_success_rate_pct'])})")
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    lines += ["", "## Failures by cause (trials)", "", "| algorithm | scenario | trials | ok | timeout | collision | "
              "error | incomplete |", "|---|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['algorithm']} | {r['scenario']} | {r['trials']} | {r['successes']} | {r['timeouts']} | "
            f"{r['collisions']} | {r['errors']} | {r['incomplete']} |"
        )
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- latency


def latency(records: list[dict]) -> list[dict]:
    """Rows ``{algorithm, component, calls, total_s, mean_s_per_call, calls_per_trial, share_of_wall_pct,
    paper_mean_s_per_call}`` per algorithm x component (:func:`experiments.trial.timing_keys`), summed over trials."""
    rows = []
    by_algorithm = defaultdict(list)
    for r in records:
        by_algorithm[r["algorithm"]].append(r)
    for algorithm in algorithm_order(by_algorithm):
        group = by_algorithm[algorithm]
        wall = sum(float(r["wall_s"]) for r in group)
        for k in timing_keys():
            calls = sum(int(r["calls"].get(k, 0)) for r in group)
            total = sum(float(r["timings_s"].get(k, 0.0)) for r in group)
            rows.append(
                {
                    "algorithm": algorithm,
                    "component": k,
                    "calls": calls,
                    "total_s": round(total, 4),
                    "mean_s_per_call": round(total / calls, 4) if calls else None,
                    "calls_per_trial": round(calls / len(group), 2),
                    "share_of_wall_pct": round(100.0 * total / wall, 1) if wall > 0 else None,
                    "paper_mean_s_per_call": PAPER_SECONDS_PER_CALL.get(k),
                }
            )
    return rows


def latency_markdown(rows: list[dict]) -> str:
    """The latency table as markdown, one section per algorithm."""

    def num(v, fmt):
        return "—" if v is None else format(v, fmt)

    lines = ["# Latency by component", "", "Summed over all trials; the paper's per-call means (section 7.2) beside."]
    for algorithm in algorithm_order(r["algorithm"] for r in rows):
        lines += ["", f"## {algorithm}", "", "| component | calls | calls per trial | total (s) | mean per call (s) | "
                  "share of wall time | paper, mean per call (s) |", "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
        for r in (r for r in rows if r["algorithm"] == algorithm):
            share = "—" if r["share_of_wall_pct"] is None else f"{r['share_of_wall_pct']:.1f}%"
            lines.append(
                f"| {r['component']} | {r['calls']} | {r['calls_per_trial']:.2f} | {r['total_s']:.2f} | "
                f"{num(r['mean_s_per_call'], '.3f')} | {share} | {num(r['paper_mean_s_per_call'], '.2f')} |"
            )
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- accuracy


def accuracy_table(records: list[dict], scenarios: dict[str, str]) -> list[dict]:
    """Rows ``{algorithm, scenario, shape_class, trials, objects, mean_iou, mean_iou_volume, objects_with_surface,
    mean_chamfer_mm}``
    per algorithm x scenario x shape class (:data:`SHAPE_CLASSES`) present, in the paper's order: the means over
    every object of that class in the records that carry ``accuracy`` (a list; records without one are skipped),
    of its ``iou`` and ``iou_volume`` (``objects``: those with a model) and of its ``chamfer_m`` in mm
    (``objects_with_surface``).
    ``trials``: the records with an object of the class. Means are None when no object has a value."""
    groups = defaultdict(lambda: {"trials": 0, "iou": [], "iou_volume": [], "chamfer_mm": []})
    for r in records:
        if not isinstance(r.get("accuracy"), list):
            continue
        seen = set()
        for obj in r["accuracy"]:
            key = (r["algorithm"], scenarios[r["instance"]], SHAPE_CLASSES.get(obj.get("shape"), str(obj.get("shape"))))
            g = groups[key]
            if key not in seen:
                seen.add(key)
                g["trials"] += 1
            if obj.get("iou") is not None:
                g["iou"].append(float(obj["iou"]))
            if obj.get("iou_volume") is not None:
                g["iou_volume"].append(float(obj["iou_volume"]))
            if obj.get("chamfer_m") is not None:
                g["chamfer_mm"].append(1e3 * float(obj["chamfer_m"]))
    rows = []
    classes = list(dict.fromkeys(SHAPE_CLASSES.values()))

    def class_key(c: str) -> tuple:
        return (classes.index(c) if c in classes else len(classes), c)

    for algorithm in algorithm_order(a for a, _, _ in groups):
        for scenario in sorted({s for a, s, _ in groups if a == algorithm}, key=scenario_key):
            for shape_class in sorted({c for a, s, c in groups if (a, s) == (algorithm, scenario)}, key=class_key):
                g = groups[(algorithm, scenario, shape_class)]
                rows.append(
                    {
                        "algorithm": algorithm,
                        "scenario": scenario,
                        "shape_class": shape_class,
                        "trials": g["trials"],
                        "objects": len(g["iou"]),
                        "mean_iou": round(float(np.mean(g["iou"])), 4) if g["iou"] else None,
                        "mean_iou_volume": round(float(np.mean(g["iou_volume"])), 4) if g["iou_volume"] else None,
                        "objects_with_surface": len(g["chamfer_mm"]),
                        "mean_chamfer_mm": round(float(np.mean(g["chamfer_mm"])), 3) if g["chamfer_mm"] else None,
                    }
                )
    return rows


def accuracy_markdown(rows: list[dict], records: list[dict]) -> str:
    """The accuracy table as markdown (``records``: all of the sweep's, to say how many carry no accuracy)."""
    without = sum(1 for r in records if not isinstance(r.get("accuracy"), list))
    lines = [
        "# Reconstruction accuracy",
        "",
        "Each object's model at the end of its trial against the true object at its final pose (a mesh: its model's",
        "own solid): the voxel IoU (5 mm lattice) of the TSDF's inside (the plausible volume where never observed)",
        "and, beside it, of the plausible volume alone (the planner's conservative model), and the Chamfer distance",
        "of its TSDF surface to the true surface (mm).",
        "Means over the objects of every trial that carries accuracy (IoU: objects with a model; Chamfer: objects",
        f"with a TSDF surface). Trials without accuracy (killed, or recorded before it existed): {without} of "
        f"{len(records)}.",
        "",
    ]
    if not rows:
        return "\n".join(lines + ["No trial record carries accuracy."]) + "\n"

    def num(v, fmt):
        return "—" if v is None else format(v, fmt)

    lines += ["| algorithm | scenario | shapes | trials | objects | mean IoU | mean IoU (volume) | "
              "objects with surface | mean Chamfer (mm) |", "|---|---|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for r in rows:
        lines.append(
            f"| {r['algorithm']} | {r['scenario']} | {r['shape_class']} | {r['trials']} | {r['objects']} | "
            f"{num(r['mean_iou'], '.3f')} | {num(r['mean_iou_volume'], '.3f')} | {r['objects_with_surface']} | "
            f"{num(r['mean_chamfer_mm'], '.2f')} |"
        )
    return "\n".join(lines) + "\n"


def write_csv(rows: list[dict], path: Path, fieldnames=None) -> None:
    """Rows (dicts with the same keys) as CSV; None as an empty cell. ``fieldnames``: the header (default: the
    first row's keys; needed for no rows)."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fieldnames or rows[0]))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: "" if v is None else v for k, v in r.items()})


# ----------------------------------------------------------------------------- Fig. 5


def fig5_groups(records, scenarios, field: str, scale: float = 1.0) -> tuple[list[str], list[str], dict]:
    """(scenarios, algorithms, {(scenario, algorithm): values}) of one record field times ``scale`` (None skipped)."""
    values = defaultdict(list)
    for r in records:
        if r[field] is not None:
            values[(scenarios[r["instance"]], r["algorithm"])].append(float(r[field]) * scale)
    names = sorted({scenarios[r["instance"]] for r in records}, key=scenario_key)
    return names, algorithm_order(r["algorithm"] for r in records), dict(values)


def _plot_matplotlib(path, names, algorithms, values, ylabel, hlines) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    fig = Figure(figsize=(max(4.0, 1.1 * len(names) * max(1, len(algorithms)) ** 0.5 + 1.5), 3.6), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    n = len(algorithms)
    width = 0.8 / n
    for j, a in enumerate(algorithms):
        colour = tuple(c / 255 for c in COLOURS[j % len(COLOURS)])
        xs = [i - 0.4 + width * (j + 0.5) for i, s in enumerate(names) if values.get((s, a))]
        data = [values[(s, a)] for s in names if values.get((s, a))]
        if data:
            parts = ax.boxplot(data, positions=xs, widths=width * 0.85, patch_artist=True, manage_ticks=False)
            for box in parts["boxes"]:
                box.set(facecolor=colour, alpha=0.8)
            for median in parts["medians"]:
                median.set(color="black")
    for i, s in enumerate(names):
        if s in hlines:
            ax.hlines(hlines[s], i - 0.45, i + 0.45, colors="red", linewidth=1.5)
    ax.set_xticks(range(len(names)), names)
    ax.set_xlim(-0.6, len(names) - 0.4)
    ax.set_xlabel("scenario")
    ax.set_ylabel(ylabel)
    ax.legend(handles=[Patch(color=tuple(c / 255 for c in COLOURS[j % len(COLOURS)]), label=a)
                       for j, a in enumerate(algorithms)], fontsize=8)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path)


def _box_stats(v: list[float]) -> tuple[float, float, float, float, float, list[float]]:
    """(low whisker, q1, median, q3, high whisker, outliers), whiskers at 1.5 IQR (as matplotlib's)."""
    a = np.sort(np.asarray(v, float))
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    iqr = q3 - q1
    inside = a[(a >= q1 - 1.5 * iqr) & (a <= q3 + 1.5 * iqr)]
    return (
        float(inside.min()),
        float(q1),
        float(med),
        float(q3),
        float(inside.max()),
        [float(x) for x in a if x < inside.min() or x > inside.max()],
    )


def _plot_pillow(path, names, algorithms, values, ylabel, hlines) -> None:
    from PIL import Image, ImageDraw

    w = max(480, 70 * len(names) * max(1, len(algorithms)) // 2 + 140)
    h, left, right, top, bottom = 420, 70, 20, 20 + 14 * len(algorithms), 50
    img = Image.new("RGB", (w, h), "white")
    draw = ImageDraw.Draw(img)
    every = [x for v in values.values() for x in v] + [hlines[s] for s in names if s in hlines]
    lo, hi = (min(every), max(every)) if every else (0.0, 1.0)
    lo, hi = min(lo, 0.0), hi if hi > lo else lo + 1.0
    hi += 0.05 * (hi - lo)

    def y(v: float) -> float:
        return top + (h - top - bottom) * (1.0 - (v - lo) / (hi - lo))

    draw.line([(left, top), (left, h - bottom), (w - right, h - bottom)], fill="black")
    for t in np.linspace(lo, hi, 6):
        draw.line([(left - 4, y(t)), (left, y(t))], fill="black")
        draw.text((4, y(t) - 6), f"{t:.3g}", fill="black")
    draw.text((4, 2), ylabel.replace("³", "^3"), fill="black")  # the default bitmap font is ASCII
    slot = (w - left - right) / max(1, len(names))
    for i, s in enumerate(names):
        x0 = left + slot * i
        draw.text((x0 + slot / 2 - 3 * len(s), h - bottom + 8), s, fill="black")
        if s in hlines:
            draw.line([(x0 + 4, y(hlines[s])), (x0 + slot - 4, y(hlines[s]))], fill=(220, 0, 0), width=2)
        bw = 0.8 * slot / max(1, len(algorithms))
        for j, a in enumerate(algorithms):
            if not values.get((s, a)):
                continue
            lw, q1, med, q3, hw, out = _box_stats(values[(s, a)])
            cx = x0 + 0.1 * slot + bw * (j + 0.5)
            colour = COLOURS[j % len(COLOURS)]
            draw.line([(cx, y(lw)), (cx, y(q1))], fill="black")
            draw.line([(cx, y(q3)), (cx, y(hw))], fill="black")
            draw.rectangle([cx - 0.4 * bw, y(q3), cx + 0.4 * bw, y(q1)], fill=colour, outline="black")
            draw.line([(cx - 0.4 * bw, y(med)), (cx + 0.4 * bw, y(med))], fill="black", width=2)
            for o in out:
                draw.ellipse([cx - 2, y(o) - 2, cx + 2, y(o) + 2], outline="black")
    for j, a in enumerate(algorithms):
        draw.rectangle([w - right - 120, 4 + 14 * j, w - right - 110, 14 + 14 * j], fill=COLOURS[j % len(COLOURS)])
        draw.text((w - right - 104, 3 + 14 * j), a, fill="black")
    img.save(path)


def fig5(records, scenarios, timeouts, out: Path, backend: str = "auto") -> dict[str, Path]:
    """Write Fig. 5's three box plots to ``out``; ``backend``: "matplotlib", "pillow" or "auto" (matplotlib when
    importable). Returns {file name: path}."""
    if backend == "auto":
        try:
            import matplotlib  # noqa: F401

            backend = "matplotlib"
        except ImportError:
            backend = "pillow"
    plot = {"matplotlib": _plot_matplotlib, "pillow": _plot_pillow}.get(backend)
    if plot is None:
        raise ValueError(f"backend must be 'auto', 'matplotlib' or 'pillow', got {backend!r}")
    paths = {}
    for name, field, ylabel, scale in FIG5:
        names, algorithms, values = fig5_groups(records, scenarios, field, scale)
        hlines = {s: t for s, t in timeouts.items() if s in names and math.isfinite(t)} if field == "wall_s" else {}
        plot(out / name, names, algorithms, values, ylabel, hlines)
        paths[name] = out / name
    return paths


# ----------------------------------------------------------------------------- all of it


def write_report(folder: str | Path, out: str | Path | None = None, backend: str = "auto") -> dict[str, Path]:
    """Write Table 1 (md, csv), Fig. 5 (3 PNG), the latency table (md, csv) and the accuracy table (md, csv) of the
    sweep in ``folder`` to ``out`` (default ``folder``). Returns {file name: path}.

    Raises:
      ReportError: no trials in ``folder``.
    """
    records, scenarios, timeouts = load_sweep(folder)
    out = Path(out) if out is not None else Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    rows = table1(records, scenarios)
    paths = {"table1.md": out / "table1.md", "table1.csv": out / "table1.csv"}
    paths["table1.md"].write_text(table1_markdown(rows))
    write_csv(rows, paths["table1.csv"])
    lat = latency(records)
    paths["latency.md"], paths["latency.csv"] = out / "latency.md", out / "latency.csv"
    paths["latency.md"].write_text(latency_markdown(lat))
    write_csv(lat, paths["latency.csv"])
    acc = accuracy_table(records, scenarios)
    paths["accuracy.md"], paths["accuracy.csv"] = out / "accuracy.md", out / "accuracy.csv"
    paths["accuracy.md"].write_text(accuracy_markdown(acc, records))
    write_csv(acc, paths["accuracy.csv"], fieldnames=ACCURACY_COLUMNS)
    paths.update(fig5(records, scenarios, timeouts, out, backend=backend))
    return paths
