"""The instance generator: deterministic, valid, distributed as in the paper (section 7.1),
object 0 hidden behind object 1 by rendering, bounded failure, and the ``generate`` command."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from sims.generate import (
    CLASS_NAMES,
    FLOOR_CLEARANCE_M,
    HEIGHTS_M,
    LEVEL_FRACTIONS,
    MIN_GAP_M,
    SCENARIOS,
    SIZE_CLASSES,
    GenerationError,
    PlacementRegion,
    class_counts,
    generate_instance,
    generate_instance_set,
    sample_objects,
    size_class,
)
from sims.instances import (
    ShelfSpec,
    check_scene,
    load_instances,
    object_bounds,
    object_distance,
    save_instances,
)
from sims.occluders import occludes
from sims.world import World

REPO = Path(__file__).resolve().parents[1]
SEED = 3


@pytest.fixture(scope="module")
def generated():
    """Two instances of each of the paper's nine scenarios."""
    return generate_instance_set(seed=SEED, scenarios=list(SCENARIOS), per_scenario=2)


def _dump(instances) -> str:
    return json.dumps(instances.to_json(), sort_keys=True)


def _height(o) -> float:
    return 2 * o.half_height


# ----------------------------------------------------------------------------- determinism


def test_same_seed_same_output_and_streams_per_instance(generated):
    # A subset of scenarios reproduces the same instances: each has its own random stream.
    again = generate_instance_set(seed=SEED, scenarios=["11-3", "5-2"], per_scenario=1)
    assert [i.to_json() for i in again] == [generated.get("11-3-1").to_json(), generated.get("5-2-1").to_json()]
    one = generate_instance_set(seed=SEED, scenarios=["8-1"], per_scenario=2)
    assert _dump(one) == _dump(generate_instance_set(seed=SEED, scenarios=["8-1"], per_scenario=2))


def test_different_seed_different_output(generated):
    other = generate_instance_set(seed=SEED + 1, scenarios=["5-1", "8-3"], per_scenario=1)
    for ins in other:
        assert ins.to_json()["objects"] != generated.get(ins.name).to_json()["objects"]


def test_generate_instance_is_deterministic_from_a_seed_or_generator():
    a = generate_instance(7, 5, 2, "a")
    b = generate_instance(np.random.default_rng(7), 5, 2, "a")
    assert a.to_json() == b.to_json()
    assert generate_instance(8, 5, 2, "a").to_json() != a.to_json()


# ----------------------------------------------------------------------------- validity


def test_round_trip_through_json(generated, tmp_path):
    path = tmp_path / "generated.json"
    save_instances(generated, path)
    loaded = load_instances(path)
    assert loaded == generated
    assert _dump(loaded) == _dump(generated)
    assert loaded.names() == [f"{s}-{i}" for s in SCENARIOS for i in (1, 2)]
    for ins in loaded:
        assert ins.extra == {"index": int(ins.name.split("-")[2]), "hidden_object": 0}
        assert ins.scenario == ins.name.rsplit("-", 1)[0]
    assert loaded.meta["generator"]["seed"] == SEED
    assert loaded.timeout_for(loaded.get("11-3-2")) == 700


def test_scene_constraints(generated):
    region = PlacementRegion()
    for ins in generated:
        assert len(ins.objects) == ins.n_objects
        check_scene(ins, generated.shelf, min_gap_m=MIN_GAP_M)
        for o in ins.objects:
            lo, hi = object_bounds(o)
            assert lo[0] >= -1e-9 and hi[0] <= 0.26 + 1e-9 and max(-lo[1], hi[1]) <= 0.37 + 1e-9
            assert lo[2] == pytest.approx(FLOOR_CLEARANCE_M, abs=1e-9)  # 1 mm above the floor
            assert o.position[2] == pytest.approx(_height(o) / 2 + 0.001, abs=1e-12)
            assert o.yaw == 0.0
            assert region.contains(o)
        for i, a in enumerate(ins.objects):
            for b in ins.objects[i + 1 :]:
                assert object_distance(a, b) >= MIN_GAP_M - 1e-9


def test_sizes_and_heights(generated):
    widths = {w for ws in SIZE_CLASSES.values() for w in ws}
    for ins in generated:
        for o in ins.objects:
            assert any(abs(_height(o) - h) < 1e-12 for h in HEIGHTS_M)
            if o.shape == "box":
                assert o.size[0] in widths and o.size[1] in widths
            else:
                assert 2 * o.radius in widths
            assert size_class(o) is not None  # x and y from the same class


# ----------------------------------------------------------------------------- object 0 hidden


def test_object_0_is_hidden_by_rendering(generated):
    for ins in generated:
        world = World(ins, generated.shelf, generated.camera)
        try:
            assert 0 in world.truth.hidden_objects(), ins.name
        finally:
            world.close()


def test_object_1_alone_hides_object_0(generated):
    for ins in list(generated)[::3]:
        pair = dataclasses.replace(ins, n_objects=2, objects=ins.objects[:2])
        assert occludes(ins.objects[1], ins.objects[0], generated.camera)
        assert _height(ins.objects[0]) < _height(ins.objects[1])
        world = World(pair, generated.shelf, generated.camera)
        try:
            visible = world.truth.visible_pixels()
        finally:
            world.close()
        assert visible[0] == 0 and visible[1] > 0, (ins.name, visible)


def test_yaw_option():
    ins = generate_instance(11, 8, 3, "yawed", yaw_range_rad=0.6)
    boxes = [o for o in ins.objects if o.shape == "box"]
    assert boxes and any(abs(o.yaw) > 1e-3 for o in boxes) and all(abs(o.yaw) <= 0.6 for o in boxes)
    check_scene(ins, ShelfSpec(), min_gap_m=MIN_GAP_M)
    world = World(ins)
    try:
        assert 0 in world.truth.hidden_objects()
    finally:
        world.close()


# ----------------------------------------------------------------------------- the distribution


def test_class_quotas_match_the_paper():
    quotas = {(n, k): class_counts(n, LEVEL_FRACTIONS[k]) for n in (5, 8, 11) for k in (1, 2, 3)}
    assert quotas == {
        (5, 1): (5, 0, 0),
        (5, 2): (3, 2, 0),
        (5, 3): (1, 3, 1),
        (8, 1): (8, 0, 0),
        (8, 2): (5, 2, 1),
        (8, 3): (2, 4, 2),
        (11, 1): (11, 0, 0),
        (11, 2): (7, 3, 1),
        (11, 3): (3, 5, 3),
    }
    assert class_counts(40, (0, 0, 1)) == (0, 0, 40)
    assert class_counts(10, (0.25, 0.5, 0.25)) == (3, 5, 2)  # ties go to the smaller class


def test_size_class_mix_per_level(generated):
    rng = np.random.default_rng(0)
    for level in (1, 2, 3):
        pooled = Counter()
        for n in (5, 8, 11):
            for _ in range(50):
                objs = sample_objects(rng, n, level)
                counts = Counter(size_class(o) for o in objs)
                assert tuple(counts[c] for c in CLASS_NAMES) == class_counts(n, LEVEL_FRACTIONS[level])
                pooled.update(counts)
        total = sum(pooled.values())
        fractions = np.array([pooled[c] / total for c in CLASS_NAMES])
        np.testing.assert_allclose(fractions, LEVEL_FRACTIONS[level], atol=0.03)
    for ins in generated:
        counts = Counter(size_class(o) for o in ins.objects)
        assert tuple(counts[c] for c in CLASS_NAMES) == class_counts(ins.n_objects, LEVEL_FRACTIONS[ins.level])
        if ins.level == 1:
            assert set(counts) == {"small"}
        if ins.level == 3:
            assert counts["large"] >= 1 and counts["medium"] >= 1


def test_shapes_widths_and_heights_are_uniform():
    rng = np.random.default_rng(1)
    objs = [o for _ in range(400) for o in sample_objects(rng, 8, 3)]
    shapes = Counter(o.shape for o in objs)
    assert abs(shapes["box"] / len(objs) - 0.5) < 0.03
    heights = Counter(round(_height(o), 6) for o in objs)
    assert set(heights) == set(HEIGHTS_M)
    assert all(abs(c / len(objs) - 1 / 3) < 0.03 for c in heights.values())
    boxes = [o for o in objs if o.shape == "box" and size_class(o) == "small"]
    assert {tuple(o.size[:2]) for o in boxes} == {(0.04, 0.04), (0.04, 0.05), (0.05, 0.04), (0.05, 0.05)}
    cylinders = {o.radius for o in objs if o.shape == "cylinder"}
    assert cylinders == {w / 2 for ws in SIZE_CLASSES.values() for w in ws}


def test_generated_shapes_are_mixed(generated):
    shapes = Counter(o.shape for ins in generated for o in ins.objects)
    assert 0.35 < shapes["box"] / sum(shapes.values()) < 0.65


# ----------------------------------------------------------------------------- bounded failure


def test_too_many_large_objects_fail_at_once():
    # The area bound refuses before any sampling (its message says "cannot fit").
    with pytest.raises(GenerationError) as info:
        generate_instance(0, 40, 3, "crowded", class_fractions=(0.0, 0.0, 1.0))
    err = info.value
    assert err.scenario == "40-3" and err.name == "crowded"
    assert "scenario 40-3" in str(err) and "cannot fit" in str(err)
    assert isinstance(err, RuntimeError)


def test_attempt_bounds_end_the_search():
    # 12 large objects pass the area bound but do not fit by random placement.
    with pytest.raises(GenerationError) as info:
        generate_instance(
            0, 12, 3, "packed", class_fractions=(0.0, 0.0, 1.0), max_object_attempts=100, max_instance_attempts=3
        )
    assert "scenario 12-3" in str(info.value) and "3 attempts" in str(info.value)
    assert "could not place" in info.value.reason


def test_bad_arguments():
    with pytest.raises(ValueError):
        generate_instance(0, 1, 1)
    with pytest.raises(ValueError):
        generate_instance(0, 5, 4)
    with pytest.raises(ValueError):
        generate_instance_set(0, scenarios=["5-x"], per_scenario=1)
    with pytest.raises(ValueError):
        generate_instance_set(-1, scenarios=["5-1"], per_scenario=1)
    with pytest.raises(ValueError):
        generate_instance_set(0, scenarios=["5-1"], per_scenario=0)


# ----------------------------------------------------------------------------- command line


def test_generate_command(tmp_path):
    out = tmp_path / "tmp.json"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments",
            "generate",
            "--seed",
            "1",
            "--scenarios",
            "5-1",
            "--per-scenario",
            "2",
            "--out",
            str(out),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "wrote 2 instances" in result.stdout
    loaded = load_instances(out)
    assert loaded.names() == ["5-1-1", "5-1-2"]
    assert _dump(loaded) == _dump(generate_instance_set(seed=1, scenarios=["5-1"], per_scenario=2))
