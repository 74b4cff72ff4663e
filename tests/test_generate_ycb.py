"""The YCB scene generator: the catalogue's rules, every committed instance obeying every scene rule (object 0 hidden
behind object 1 by rendering, for a few scenes), determinism against the committed file, bounded named failures, and
``jaxrecon generate --ycb``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import sims.generate_ycb as gy
from experiments.cli import main as cli_main
from sims.generate import FLOOR_CLEARANCE_M, MIN_GAP_M, GenerationError, PlacementRegion, hidden_by_rendering
from sims.generate_ycb import (
    YCB_TIMEOUTS_S,
    YcbRules,
    catalogue,
    footprint_extents,
    generate_ycb_instance,
    generate_ycb_instance_set,
    hull_hides,
    parse_ycb_scenario,
    wrap_angle,
)
from sims.instances import Instance, check_scene, load_instances, object_distance, parse_instances
from sims.meshes import load_mesh

REPO = Path(__file__).resolve().parents[1]
COMMITTED = REPO / "benchmarks" / "ycb_instances.json"
RULES = YcbRules()
#: The catalogue the module docstring documents.
DOCUMENTED = [
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle",
    "010_potted_meat_can", "013_apple", "017_orange", "025_mug", "036_wood_block", "053_mini_soccer_ball",
    "054_softball", "055_baseball", *(f"065-{c}_cups" for c in "efghij"),
]  # fmt: skip


@pytest.fixture(scope="module")
def committed():
    return load_instances(COMMITTED)


def _height(o) -> float:
    return 2 * o.half_height


def _model_name(o) -> str:
    return o.mesh.removeprefix("ycb:")


# ----------------------------------------------------------------------------- the catalogue


def test_the_catalogue_keeps_the_documented_models_and_drops_the_others_with_their_reasons():
    models, dropped = catalogue()
    assert [m.name for m in models] == DOCUMENTED
    for m in models:
        assert RULES.min_height_m <= m.height <= RULES.max_height_m
    reasons = dict(dropped)
    assert set(reasons) | set(DOCUMENTED) == set(gy.CANDIDATES) and not set(reasons) & set(DOCUMENTED)
    for name, why in reasons.items():
        h = load_mesh(f"ycb:{name}").height
        assert name in gy.__doc__  # every dropped model is listed in the module docstring
        assert ("too short" in why) == (h < RULES.min_height_m) and ("too tall" in why) == (h > RULES.max_height_m)
    assert "too tall" in reasons["019_pitcher_base"] and "too tall" in reasons["021_bleach_cleanser"]


def test_yaw_rules_of_the_cracker_box_the_mug_and_a_uniform_model():
    by_name = {m.name: m for m in catalogue()[0]}
    box = by_name["003_cracker_box"]
    # Lying on its side, 21.3 cm along y: it fits the 21.5 cm width only within a few degrees of yaw 0 or pi.
    assert box.yaw_centres == (0.0, math.pi) and math.radians(0.5) < box.yaw_half_range < math.radians(5)
    ext = footprint_extents(box.shape, np.array([box.yaw_half_range, box.yaw_half_range + math.radians(1)]))
    assert ext[0, 1] <= RULES.max_width_m < ext[1, 1]
    mug = by_name["025_mug"]
    assert mug.yaw_centres == (wrap_angle(-mug.shape.handle_yaw),) and mug.yaw_half_range == pytest.approx(
        math.radians(15)
    )
    assert by_name["006_mustard_bottle"].yaw_half_range == pytest.approx(math.pi)


def test_the_limits_are_named_parameters_that_drop_models():
    _, dropped = catalogue(gy.CANDIDATES, YcbRules(max_width_m=0.20, max_depth_m=0.11))
    reasons = dict(dropped)
    assert "21.3 cm wide along y > 20.0 cm" in reasons["003_cracker_box"]
    assert "handle to the back" in reasons["025_mug"] and "deep along x > 11.0 cm" in reasons["025_mug"]
    assert "013_apple" not in reasons


# ----------------------------------------------------------------------------- the committed file


def test_the_committed_file_holds_ten_instances_of_each_scenario_with_their_timeouts(committed):
    assert committed.names() == [f"ycb-{n}-{i}" for n in (5, 8, 11) for i in range(1, 11)]
    for ins in committed:
        n = int(ins.name.split("-")[1])
        assert ins.scenario == ins.scenario_name == f"ycb-{n}" and ins.n_objects == n and ins.level == 0
        assert committed.timeout_for(ins) == YCB_TIMEOUTS_S[ins.scenario]
        assert ins.extra["hidden_object"] == 0
    assert committed.timeouts_s == {"ycb-5": 250, "ycb-8": 450, "ycb-11": 700}
    assert committed.meta["generator"]["seed"] == 1
    assert committed.meta["command"].startswith("jaxrecon generate --ycb --seed 1 --scenarios ycb-5,ycb-8,ycb-11")
    # The file round-trips through the parser.
    again = parse_instances(json.loads(json.dumps(committed.to_json())))
    assert [i.to_json() for i in again] == [i.to_json() for i in committed]


def test_every_committed_instance_obeys_every_rule(committed):
    kept = {m.name: m for m in catalogue()[0]}
    region = PlacementRegion.for_shelf(committed.shelf)
    depth = committed.shelf.inner_size[0]
    for ins in committed:
        names = [_model_name(o) for o in ins.objects]
        assert len(set(names)) == len(names), ins.name  # no model twice
        for o, name in zip(ins.objects, names):
            assert name in kept, (ins.name, name)
            h = _height(o)
            assert RULES.min_height_m <= h <= RULES.max_height_m
            assert o.position[2] - h / 2 == pytest.approx(FLOOR_CLEARANCE_M, abs=1e-6)  # 1 mm above the floor
            d, w = footprint_extents(o.mesh_shape(), np.array([o.yaw]))[0]
            assert d <= RULES.max_depth_m + 1e-9 and w <= RULES.max_width_m + 1e-9, (ins.name, name)
            assert region.contains(o), (ins.name, name)
            shape = o.mesh_shape()
            if shape.handle_yaw is not None:  # handle to the back, within 15 degrees of +x
                assert abs(wrap_angle(shape.handle_yaw + o.yaw)) <= math.radians(15) + 1e-6, (ins.name, name)
            if name == "003_cracker_box":
                off = abs(wrap_angle(o.yaw))
                assert min(off, math.pi - off) <= math.radians(5), ins.name
        check_scene(ins, committed.shelf, min_gap_m=MIN_GAP_M)  # inside the shelf, 1.5 cm apart
        gaps = [object_distance(a, b) for k, a in enumerate(ins.objects) for b in ins.objects[k + 1 :]]
        assert min(gaps) >= MIN_GAP_M - 1e-6
        o0, o1 = ins.objects[:2]
        assert _height(o0) <= RULES.max_hidden_height_m and o0.position[0] > depth / 2, ins.name
        assert _height(o1) > _height(o0) and hull_hides(o1, o0, committed.camera), ins.name


@pytest.mark.parametrize("name", ["ycb-5-1", "ycb-8-9", "ycb-11-1"])
def test_object_0_is_hidden_by_object_1_when_rendered(committed, name):
    ins = committed.get(name)
    shelf, camera = committed.shelf, committed.camera

    def alone(objects):
        return Instance(name="r", n_objects=len(objects), level=0, objects=tuple(objects))

    assert 0 in hidden_by_rendering(ins, shelf, camera)
    assert 0 in hidden_by_rendering(alone(ins.objects[:2]), shelf, camera)  # object 1 does the hiding
    assert 0 not in hidden_by_rendering(alone(ins.objects[:1]), shelf, camera)  # not the shelf or the robot


def test_the_same_seed_regenerates_the_committed_instance_and_another_seed_differs(committed):
    one = generate_ycb_instance_set(1, scenarios=["ycb-5"], per_scenario=1)
    assert one.instances[0].to_json() == committed.get("ycb-5-1").to_json()
    assert json.dumps(one.to_json()) == json.dumps(
        generate_ycb_instance_set(1, scenarios="ycb-5", per_scenario=1).to_json()
    )
    other = generate_ycb_instance_set(2, scenarios=["ycb-5"], per_scenario=1)
    assert other.instances[0].to_json()["objects"] != one.instances[0].to_json()["objects"]


# ----------------------------------------------------------------------------- failures


def test_impossible_requests_are_named_generation_errors():
    with pytest.raises(GenerationError) as e:
        generate_ycb_instance(0, 40)
    assert e.value.scenario == "ycb-40" and "holds 19 models" in e.value.reason
    with pytest.raises(GenerationError, match="holds 3 models"):
        generate_ycb_instance(0, 5, candidates=("013_apple", "017_orange", "003_cracker_box"))
    with pytest.raises(GenerationError, match="at most 14 cm tall"):
        generate_ycb_instance(0, 2, candidates=("003_cracker_box", "004_sugar_box", "006_mustard_bottle"))
    narrow = PlacementRegion(low=(0.0, -0.1), high=(0.26, 0.1))
    with pytest.raises(GenerationError, match="area bound"):
        generate_ycb_instance(0, 11, region=narrow)


def test_attempt_bounds_end_the_search():
    with pytest.raises(GenerationError) as e:
        generate_ycb_instance(0, 11, "packed", max_object_attempts=1, max_instance_attempts=2)
    assert "scenario ycb-11" in str(e.value) and "2 attempts" in str(e.value)
    assert "could not place" in e.value.reason or "hiding place" in e.value.reason


def test_bad_arguments():
    with pytest.raises(ValueError):
        generate_ycb_instance(0, 1)
    for bad in ("5-1", "ycb-x", "ycb-1"):
        with pytest.raises(ValueError, match="ycb-n"):
            parse_ycb_scenario(bad)
    with pytest.raises(ValueError, match="repeat"):
        generate_ycb_instance_set(0, scenarios=["ycb-5", "ycb-5"], per_scenario=1)


def test_the_generate_command_writes_ycb_instances(tmp_path, capsys):
    out = tmp_path / "ycb.json"
    args = ["generate", "--ycb", "--seed", "1", "--scenarios", "ycb-5", "--per-scenario", "1", "--out", str(out)]
    assert cli_main(args) == 0
    assert "wrote 1 instances" in capsys.readouterr().out
    loaded = load_instances(out)
    assert loaded.instances[0].to_json() == load_instances(COMMITTED).get("ycb-5-1").to_json()
    assert loaded.meta["command"] == f"jaxrecon generate --ycb --seed 1 --scenarios ycb-5 --per-scenario 1 --out {out}"
