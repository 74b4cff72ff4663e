"""Instance files: the paper's 90 instances load, files round-trip, and every kind of bad input
raises an InstanceError naming the instance, the object and the field. Also the object
clearance against a brute-force oracle."""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from sims.instances import (
    InstanceError,
    ObjectSpec,
    load_instances,
    object_distance,
    save_instances,
)

# The conftest's `paper_path` fixture reads this very path; kept here for the reader.
PAPER_INSTANCES = Path(__file__).resolve().parents[1].parent / "shared" / "benchmarks" / "paper_instances.json"


@pytest.fixture(scope="module")
def paper_doc(paper_path) -> dict:
    """The paper's file, decoded (each test mutates a deep copy)."""
    return json.loads(paper_path.read_text())


def _write(tmp_path: Path, doc, name: str = "bad.json") -> Path:
    """Write ``doc`` as JSON (or, given ``Text``, verbatim) and return the path."""
    path = tmp_path / name
    path.write_text(doc.text if isinstance(doc, Text) else json.dumps(doc))
    return path


@dataclasses.dataclass(frozen=True)
class Text:
    """File content to write verbatim rather than as JSON."""

    text: str


def _load_error(tmp_path: Path, doc) -> InstanceError:
    with pytest.raises(InstanceError) as info:
        load_instances(_write(tmp_path, doc))
    return info.value


def _assert_names(err: InstanceError, instance, object_index, field, *words: str) -> None:
    """The error's attributes and message name the instance, object and field (and ``words``)."""
    assert (err.instance, err.object_index, err.field) == (instance, object_index, field), str(err)
    message = str(err)
    if instance is not None:
        assert f"instance {instance!r}" in message
    if object_index is not None:
        assert f"object {object_index}" in message
    if field is not None:
        assert f"field {field!r}" in message
    for w in words:
        assert w in message, (w, message)


def _first(instance: dict, shape: str) -> int:
    return next(k for k, o in enumerate(instance["objects"]) if o["shape"] == shape)


# ----------------------------------------------------------------------------- the paper's file


def test_paper_file_is_the_one_beside_the_repo(paper_path):
    assert paper_path == PAPER_INSTANCES


def test_all_90_paper_instances_load(paper, paper_doc):
    assert len(paper) == 90
    scenarios = Counter(i.scenario for i in paper)
    assert scenarios == {f"{n}-{k}": 10 for n in (5, 8, 11) for k in (1, 2, 3)}
    for ins, raw in zip(paper, paper_doc["instances"]):
        n, k, idx = (int(p) for p in ins.name.split("-"))
        assert (ins.n_objects, ins.level) == (n, k)
        assert len(ins.objects) == n == raw["n_objects"] == len(raw["objects"])
        assert ins.extra["index"] == idx and ins.extra["hidden_object"] == 0
        assert {o.shape for o in ins.objects} <= {"box", "cylinder"}
    assert len(set(paper.names())) == 90
    assert paper.shelf.inner_size == (0.3, 0.8, 0.3)
    assert paper.camera.position == (-0.76, 0.0, 0.3)
    assert paper.timeout_for(paper.get("8-3-1")) == 450
    assert paper.timeout_for(paper.get("5-2-1")) == 250


def test_save_load_round_trip(paper, tmp_path):
    path = tmp_path / "copy.json"
    save_instances(paper, path)
    again = load_instances(path)
    assert again == paper
    # Fields excluded from equality survive too.
    assert again.meta == paper.meta
    assert [i.extra for i in again] == [i.extra for i in paper]
    assert again.to_json() == paper.to_json()
    assert not (tmp_path / "copy.json.tmp").exists()


# ----------------------------------------------------------------------------- object fields


def test_unknown_shape(paper_doc, tmp_path):
    doc = copy.deepcopy(paper_doc)
    doc["instances"][3]["objects"][2]["shape"] = "sphere"
    _assert_names(_load_error(tmp_path, doc), "5-1-4", 2, "shape", "unknown shape", "sphere")


@pytest.mark.parametrize("bad", [0.0, -0.04])
def test_non_positive_box_size(paper_doc, tmp_path, bad):
    doc = copy.deepcopy(paper_doc)
    ins = doc["instances"][10]
    k = _first(ins, "box")
    ins["objects"][k]["size"][1] = bad
    _assert_names(_load_error(tmp_path, doc), ins["name"], k, "size", "positive")


@pytest.mark.parametrize("key", ["radius", "height"])
def test_non_positive_cylinder_dimension(paper_doc, tmp_path, key):
    doc = copy.deepcopy(paper_doc)
    ins = doc["instances"][20]
    k = _first(ins, "cylinder")
    ins["objects"][k][key] = -0.01
    _assert_names(_load_error(tmp_path, doc), ins["name"], k, key, "positive")


@pytest.mark.parametrize("shape,key", [("box", "size"), ("cylinder", "radius"), ("box", "position")])
def test_nan_values(paper_doc, tmp_path, shape, key):
    doc = copy.deepcopy(paper_doc)
    ins = doc["instances"][45]
    k = _first(ins, shape)
    if key == "radius":
        ins["objects"][k][key] = float("nan")
    else:
        ins["objects"][k][key][0] = float("nan")
    path = _write(tmp_path, doc)
    assert "NaN" in path.read_text()  # Python's json writes (and reads) the NaN literal
    _assert_names(_load_error(tmp_path, doc), ins["name"], k, key, "finite")


@pytest.mark.parametrize(
    "shape,key",
    [
        ("box", "position"),
        ("cylinder", "position"),
        ("box", "size"),
        ("cylinder", "radius"),
        ("cylinder", "height"),
        ("box", "shape"),
    ],
)
def test_missing_object_key(paper_doc, tmp_path, shape, key):
    doc = copy.deepcopy(paper_doc)
    ins = doc["instances"][77]
    k = _first(ins, shape)
    del ins["objects"][k][key]
    _assert_names(_load_error(tmp_path, doc), ins["name"], k, key, "missing key")


def test_missing_objects(paper_doc, tmp_path):
    doc = copy.deepcopy(paper_doc)
    del doc["instances"][60]["objects"]
    _assert_names(_load_error(tmp_path, doc), "11-1-1", None, "objects", "missing key")


def test_empty_objects_and_wrong_count(paper_doc, tmp_path):
    doc = copy.deepcopy(paper_doc)
    doc["instances"][0]["objects"] = []
    _assert_names(_load_error(tmp_path, doc), "5-1-1", None, "objects")
    doc = copy.deepcopy(paper_doc)
    doc["instances"][0]["objects"].pop()
    _assert_names(_load_error(tmp_path, doc), "5-1-1", None, "n_objects", "says 5 objects but lists 4")


def test_wrong_vector_length(paper_doc, tmp_path):
    doc = copy.deepcopy(paper_doc)
    doc["instances"][1]["objects"][1]["position"] = [0.1, 0.0]
    _assert_names(_load_error(tmp_path, doc), "5-1-2", 1, "position", "list of 3")


# ----------------------------------------------------------------------------- placement in the shelf


def _height(o: dict) -> float:
    return o["size"][2] if o["shape"] == "box" else o["height"]


@pytest.mark.parametrize(
    "axis,value,words",
    [
        (0, 0.295, "along x"),  # beyond the back wall (interior depth 0.30 m)
        (0, -0.001, "along x"),  # sticks out of the opening
        (1, 0.39, "along y"),  # through the left wall (half width 0.40 m)
        (1, -0.385, "along y"),  # through the right wall
        (2, 0.27, "along z"),  # through the top (interior height 0.30 m)
    ],
)
def test_object_outside_the_shelf(paper_doc, tmp_path, axis, value, words):
    doc = copy.deepcopy(paper_doc)
    ins = doc["instances"][30]
    o = ins["objects"][3]
    o["position"][axis] = value
    _assert_names(_load_error(tmp_path, doc), ins["name"], 3, "position", "outside the shelf interior", words)


def test_object_through_the_floor(paper_doc, tmp_path):
    doc = copy.deepcopy(paper_doc)
    ins = doc["instances"][50]
    o = ins["objects"][4]
    o["position"][2] = _height(o) / 2 - 0.002
    _assert_names(_load_error(tmp_path, doc), ins["name"], 4, "position", "floor")


def _box(x, y, sx, sy, yaw=0.0, h=0.09) -> dict:
    return {"shape": "box", "size": [sx, sy, h], "position": [x, y, h / 2 + 0.001], "yaw": yaw}


def _cyl(x, y, r, h=0.12) -> dict:
    return {"shape": "cylinder", "radius": r, "height": h, "position": [x, y, h / 2 + 0.001], "yaw": 0.0}


def _with_objects(paper_doc, objects: list[dict]) -> dict:
    """The paper's file with instance 8-2-5 replaced by ``objects`` (after two far-away fillers)."""
    doc = copy.deepcopy(paper_doc)
    ins = next(i for i in doc["instances"] if i["name"] == "8-2-5")
    ins["objects"] = [_cyl(0.05, -0.33, 0.02), _cyl(0.05, 0.33, 0.02), *objects]
    ins["n_objects"] = len(ins["objects"])
    return doc


_S = math.sqrt(0.5)
# A 10 x 2 cm box along x, and one turned 45 deg above it. The turned box's lowest corner lies
# 6 cm * sqrt(1/2) below its centre, within the first box's x range: it reaches below the first
# box's top (y = 1 cm) only because of the yaw.
_LOW_CORNER = (0.05 + 0.01) * _S
INTERSECTING = {
    "box-box-yaw": [_box(0.10, 0.0, 0.10, 0.02), _box(0.10, 0.01 + _LOW_CORNER - 0.004, 0.10, 0.02, math.pi / 4)],
    "box-box": [_box(0.10, 0.0, 0.06, 0.06), _box(0.10, 0.059, 0.04, 0.06)],
    "box-cylinder": [_box(0.10, 0.0, 0.06, 0.06), _cyl(0.10 + 0.03 + 0.025 - 0.002, 0.01, 0.025)],
    "cylinder-box-corner": [_cyl(0.13 + 0.016, 0.03 + 0.016, 0.025), _box(0.10, 0.0, 0.06, 0.06)],
    "cylinder-cylinder": [_cyl(0.10, 0.0, 0.025), _cyl(0.10 + 0.049 * _S, 0.049 * _S, 0.025)],
}
# Pairs that clear each other by the given gap (metres) though their axis-aligned bounds
# overlap (all but the last): they must load.
NEAR_MISSES = {
    "box-box-yaw": (
        [_box(0.10, 0.0, 0.10, 0.02), _box(0.10, 0.01 + _LOW_CORNER + 0.001, 0.10, 0.02, math.pi / 4)],
        0.001,
    ),
    "box-cylinder-corner": ([_box(0.10, 0.0, 0.06, 0.06), _cyl(0.13 + 0.026 * _S, 0.03 + 0.026 * _S, 0.025)], 0.001),
    "cylinder-cylinder": ([_cyl(0.10, 0.0, 0.025), _cyl(0.10 + 0.051 * _S, 0.051 * _S, 0.025)], 0.001),
    "box-box-yaw-0": (
        [_box(0.10, 0.0, 0.10, 0.02), _box(0.10, 0.01 + _LOW_CORNER - 0.004, 0.10, 0.02)],
        _LOW_CORNER - 0.004 - 0.01,
    ),
}


@pytest.mark.parametrize("case", sorted(INTERSECTING))
def test_intersecting_objects(paper_doc, tmp_path, case):
    err = _load_error(tmp_path, _with_objects(paper_doc, INTERSECTING[case]))
    _assert_names(err, "8-2-5", 2, "position", "intersects object 3")
    overlap_mm = float(re.search(r"overlap ([0-9.]+) mm", str(err)).group(1))
    assert overlap_mm >= 0.5


@pytest.mark.parametrize("case", sorted(NEAR_MISSES))
def test_near_misses_load(paper_doc, tmp_path, case):
    objects, gap_m = NEAR_MISSES[case]
    loaded = load_instances(_write(tmp_path, _with_objects(paper_doc, objects)))
    a, b = loaded.get("8-2-5").objects[2:]
    assert object_distance(a, b) == pytest.approx(gap_m, abs=1e-9)


# ----------------------------------------------------------------------------- file level


def test_not_json(tmp_path):
    for text in ("this is not JSON {", '{"format": "shelf-instances/1", "instances": [}'):
        err = _load_error(tmp_path, Text(text))
        _assert_names(err, None, None, None, "not valid JSON", "bad.json")


def test_binary_garbage(tmp_path):
    path = tmp_path / "binary.json"
    path.write_bytes(b"\xff\xfe\x00\x81 not text")
    with pytest.raises(InstanceError) as info:
        load_instances(path)
    _assert_names(info.value, None, None, None, "binary.json")


def test_missing_file(tmp_path):
    with pytest.raises(InstanceError, match="cannot read"):
        load_instances(tmp_path / "nope.json")


@pytest.mark.parametrize(
    "mutate,field,words",
    [
        (lambda d: d["instances"], None, "expected a JSON object at the top level"),
        (lambda d: "a string", None, "expected a JSON object at the top level"),
        (lambda d: {**d, "format": "shelf-instances/2"}, "format", "unsupported format"),
        (lambda d: {k: v for k, v in d.items() if k != "instances"}, "instances", "missing key"),
        (lambda d: {k: v for k, v in d.items() if k != "shelf"}, "shelf", "missing key"),
        (lambda d: {**d, "instances": {"5-1-1": d["instances"][0]}}, "instances", "expected a list"),
    ],
)
def test_wrong_top_level(paper_doc, tmp_path, mutate, field, words):
    err = _load_error(tmp_path, mutate(copy.deepcopy(paper_doc)))
    _assert_names(err, None, None, field, words)


def test_duplicate_names(paper_doc, tmp_path):
    doc = copy.deepcopy(paper_doc)
    doc["instances"][1]["name"] = "5-1-1"
    _assert_names(_load_error(tmp_path, doc), None, None, "name", "duplicate", "5-1-1")


def test_a_named_scenario_is_kept_written_and_keys_the_timeout(paper_doc, tmp_path):
    doc = copy.deepcopy(paper_doc)
    doc["instances"][0]["scenario"] = "ycb-5"
    doc["timeouts_s"]["ycb-5"] = 123
    loaded = load_instances(_write(tmp_path, doc, "named.json"))
    first, second = loaded.instances[:2]
    assert (first.scenario, first.scenario_name, second.scenario, second.scenario_name) == (
        "ycb-5",
        "ycb-5",
        "5-1",
        None,
    )
    assert "scenario" not in first.extra and loaded.timeout_for(first) == 123 and loaded.timeout_for(second) == 250
    assert first.to_json()["scenario"] == "ycb-5" and "scenario" not in second.to_json()
    path = tmp_path / "again.json"
    save_instances(loaded, path)
    assert load_instances(path).instances[0].scenario == "ycb-5"
    for bad in ("ycb 5", "a,b", "", 5, None):
        doc["instances"][0]["scenario"] = bad
        if bad is None:
            assert load_instances(_write(tmp_path, doc)).instances[0].scenario == "5-1"
            continue
        _assert_names(_load_error(tmp_path, doc), "5-1-1", None, "scenario", "scenario name")


# ----------------------------------------------------------------------------- object_distance oracle


def _boundary(o: ObjectSpec, k: int) -> tuple[np.ndarray, float]:
    """k points evenly spaced along the footprint's outline (k, 2), and their spacing, metres."""
    t = (np.arange(k) + 0.5) / k
    if o.shape == "cylinder":
        a = 2 * math.pi * t
        pts = o.radius * np.stack([np.cos(a), np.sin(a)], axis=1)
        spacing = 2 * math.pi * o.radius / k
    else:
        hx, hy = o.size[0] / 2, o.size[1] / 2
        corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy], [hx, hy]])
        seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
        s = t * seg.sum()
        edge = np.minimum(np.searchsorted(np.cumsum(seg), s, side="right"), 3)
        frac = (s - np.r_[0, np.cumsum(seg)][edge]) / seg[edge]
        pts = corners[edge] + frac[:, None] * (corners[edge + 1] - corners[edge])
        c, sn = math.cos(o.yaw), math.sin(o.yaw)
        pts = pts @ np.array([[c, sn], [-sn, c]])
        spacing = seg.sum() / k
    return pts + np.array(o.position[:2]), spacing


def _inside(o: ObjectSpec, pts: np.ndarray) -> np.ndarray:
    rel = pts - np.array(o.position[:2])
    if o.shape == "cylinder":
        return np.linalg.norm(rel, axis=1) < o.radius
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    local = rel @ np.array([[c, -s], [s, c]])
    return (np.abs(local[:, 0]) < o.size[0] / 2) & (np.abs(local[:, 1]) < o.size[1] / 2)


def _random_object(rng: np.random.Generator) -> ObjectSpec:
    xy = rng.uniform(0.0, 0.12, size=2)
    h = rng.choice([0.09, 0.12, 0.15])
    if rng.random() < 0.5:
        size = (*rng.uniform(0.01, 0.11, size=2), h)
        return ObjectSpec("box", (xy[0], xy[1], h / 2), float(rng.uniform(-math.pi, math.pi)), size=size)
    return ObjectSpec("cylinder", (xy[0], xy[1], h / 2), 0.0, radius=float(rng.uniform(0.005, 0.055)), height=h)


def test_object_distance_matches_a_brute_force_oracle():
    rng = np.random.default_rng(20220524)
    kinds = Counter()
    for _ in range(200):
        a, b = _random_object(rng), _random_object(rng)
        pa, ha = _boundary(a, 500)
        pb, hb = _boundary(b, 500)
        h = ha + hb
        sampled = float(np.sqrt(((pa[:, None, :] - pb[None, :, :]) ** 2).sum(-1)).min())
        overlap = bool(_inside(b, pa).any() or _inside(a, pb).any())
        d = object_distance(a, b)
        assert d == pytest.approx(object_distance(b, a), abs=1e-12)
        if overlap:
            kinds["overlap"] += 1
            assert d < 0, (a, b, d)
        elif sampled > 2 * h:
            kinds["apart"] += 1
            # The true distance is at most the sampled one, and at most a sample spacing below it.
            assert sampled - h - 1e-12 <= d <= sampled + 1e-12, (a, b, d, sampled)
        else:
            kinds["touching"] += 1
            assert d < 3 * h
    assert kinds["overlap"] > 40 and kinds["apart"] > 40, kinds


def test_object_distance_of_vertically_separated_objects():
    low = ObjectSpec("cylinder", (0.1, 0.0, 0.05), radius=0.02, height=0.1)
    high = ObjectSpec("box", (0.1 + 0.02 + 0.03 + 0.015, 0.0, 0.1 + 0.04 + 0.05), size=(0.06, 0.06, 0.1))
    assert object_distance(low, high) == pytest.approx(math.hypot(0.04, 0.015))
    above = dataclasses.replace(high, position=(0.1, 0.0, 0.1 + 0.04 + 0.05))
    assert object_distance(low, above) == pytest.approx(0.04)
