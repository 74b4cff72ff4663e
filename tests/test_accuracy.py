"""Reconstruction accuracy against the ground truth (experiments.accuracy): the TSDF's zero-crossing vertices of an
analytic sphere, the true surface samples, the voxel IoU and the Chamfer distance on shapes whose values are known,
real beliefs after one view (paper instance 5-1-1, and YCB meshes), and the trial record's accuracy fields."""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from experiments.accuracy import (
    ACCURACY_KEYS,
    chamfer,
    in_mask,
    lattice,
    mask_bounds,
    object_accuracy,
    tsdf_occupancy,
    voxel_iou,
    zero_crossings,
)
from experiments.trial import TRIAL_FIELDS, TrialHooks, TrialSpec, run_trial
from jaxrecon.algorithms import AlgorithmResult
from jaxrecon.perception import PerceptionConfig, init_belief, perceive
from jaxrecon.perception.grid import VoxelGrid
from sims.geometry import points_inside, surface_points
from sims.instances import Instance, ObjectSpec
from sims.world import World

GRID = VoxelGrid((-0.12, -0.12, -0.12), 0.006, (40, 40, 40))


def pose(yaw: float, t) -> np.ndarray:
    """(4, 4) rotation about +z by ``yaw`` and translation ``t``."""
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def sphere_points(n: int, radius: float, centre) -> np.ndarray:
    """(n, 3) evenly spread points on a sphere (Fibonacci)."""
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    a = math.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z**2)
    return np.asarray(centre) + radius * np.stack([r * np.cos(a), r * np.sin(a), z], -1)


def test_the_zero_crossings_of_a_sphere_lie_on_it_and_cover_its_observed_part():
    centre, radius, trunc = np.array([0.004, -0.002, 0.001]), 0.05, 0.012
    c = GRID.centres_np()
    sdf = np.linalg.norm(c - centre, axis=-1) - radius
    tsdf = np.clip(sdf / trunc, -1, 1)
    weight = np.where(c[..., 0] < 0.02, 1.0, 0.0)  # the part x >= 2 cm never observed
    v = zero_crossings(tsdf, weight, GRID)
    # A patch of area A with normal n crosses (|nx| + |ny| + |nz|) A / voxel^2 >= A / voxel^2 grid edges.
    observed_area = 2 * math.pi * radius * (radius + 0.02 - centre[0])
    assert observed_area / GRID.voxel_m**2 <= len(v) <= math.sqrt(3) * observed_area / GRID.voxel_m**2
    off = np.abs(np.linalg.norm(v - centre, axis=1) - radius)
    assert off.max() < 0.1 * GRID.voxel_m, off.max()
    assert v[:, 0].max() < 0.02  # an edge with an unobserved end gives no vertex
    on = sphere_points(4000, radius, centre)
    seen = on[on[:, 0] < 0.02 - GRID.voxel_m]
    gap = cKDTree(v).query(seen)[0]
    assert gap.max() < 0.75 * GRID.voxel_m, gap.max()
    # Any scale of the signed distance gives the same vertices; no sign change, none.
    assert np.allclose(zero_crossings(tsdf * 0.5, weight, GRID), v)
    assert len(zero_crossings(np.ones(GRID.shape), np.ones(GRID.shape), GRID)) == 0


@pytest.mark.parametrize(
    "obj",
    [
        ObjectSpec("box", (0, 0, 0), size=(0.06, 0.04, 0.12)),
        ObjectSpec("cylinder", (0, 0, 0), radius=0.03, height=0.09),
    ],
    ids=["box", "cylinder"],
)
def test_surface_points_lie_on_the_surface_evenly_on_every_face(obj):
    spacing, T = 0.002, pose(0.7, [0.3, -0.1, 0.05])
    p = surface_points(obj, T, spacing)
    local = (p - T[:3, 3]) @ T[:3, :3]
    if obj.shape == "box":
        half = np.asarray(obj.size) / 2
        excess = np.abs(local) / half
        assert np.allclose(excess.max(1), 1.0) and np.all(excess <= 1 + 1e-9)  # on a face, inside the others
        area = 2 * (half[0] * half[1] + half[1] * half[2] + half[0] * half[2]) * 4
        faces = [np.count_nonzero(np.isclose(local[:, a], s * half[a])) for a in range(3) for s in (-1, 1)]
        assert np.allclose(faces, [area_face / spacing**2 for area_face in
                                   np.repeat([4 * half[1] * half[2], 4 * half[0] * half[2], 4 * half[0] * half[1]], 2)],
                           rtol=0.15)  # fmt: skip
    else:
        r, hz = np.hypot(local[:, 0], local[:, 1]), np.abs(local[:, 2])
        side, cap = np.isclose(r, obj.radius), np.isclose(hz, obj.height / 2)
        assert np.all(side | cap) and np.all(r <= obj.radius + 1e-9) and np.all(hz <= obj.height / 2 + 1e-9)
        area = 2 * math.pi * obj.radius * obj.height + 2 * math.pi * obj.radius**2
        assert np.count_nonzero(cap & (local[:, 2] > 0)) == np.count_nonzero(cap & (local[:, 2] < 0)) > 100
    assert 0.97 * area / spacing**2 <= len(p) <= 1.3 * area / spacing**2
    # Every point of the surface lies near a sample: points of a finer sampling are within one spacing.
    fine = surface_points(obj, T, spacing / 3)
    assert chamfer(fine, p)["accuracy_m"] < 0.5 * spacing
    assert cKDTree(p).query(fine)[0].max() < spacing


def test_surface_points_of_a_mesh_are_its_samples_posed():
    obj = ObjectSpec("mesh", (0, 0, 0), mesh="ycb:025_mug")
    T = pose(1.1, [0.2, 0.1, 0.05])
    p = surface_points(obj, T, 0.002)
    local = obj.mesh_shape().surface_samples(0.002)
    assert np.allclose(p, local @ T[:3, :3].T + T[:3, 3])
    assert np.all(points_inside(obj, T, p, pad_m=0.002))  # the visual surface lies within the collision hull


def test_voxel_iou_of_the_truth_itself_is_one_and_of_a_shifted_copy_known():
    # A box whose faces lie on voxel boundaries of a grid posed like it (rotated): its voxel mask is exact.
    obj = ObjectSpec("box", (0, 0, 0), size=(0.06, 0.048, 0.084))
    T_world_grid = pose(0.4, [0.3, 0.1, 0.2])
    T_world_obj = T_world_grid.copy()
    centres = GRID.centres_np() @ T_world_grid[:3, :3].T + T_world_grid[:3, 3]
    mask = points_inside(obj, T_world_obj, centres)
    assert np.count_nonzero(mask) == 10 * 8 * 14
    assert voxel_iou(obj, T_world_obj, mask, GRID, T_world_grid) > 0.97
    for k in (1, 2, 4):  # shifted by k voxels along the box's 6 cm x: IoU (L - s) / (L + s)
        s = k * GRID.voxel_m
        iou = voxel_iou(obj, T_world_obj, np.roll(mask, k, axis=0), GRID, T_world_grid)
        assert iou == pytest.approx((0.06 - s) / (0.06 + s), abs=0.03), k
    assert voxel_iou(obj, T_world_obj, np.zeros(GRID.shape, bool), GRID, T_world_grid) == 0.0
    # The mask's bounds hold its voxels; a point is in the mask through inv(T_world_grid).
    lo, hi = mask_bounds(mask, GRID, T_world_grid)
    assert np.all(centres[mask] >= lo) and np.all(centres[mask] <= hi)
    assert np.array_equal(in_mask(centres.reshape(-1, 3), mask, GRID, T_world_grid), mask.ravel())
    assert mask_bounds(np.zeros(GRID.shape, bool), GRID, T_world_grid) is None


def test_the_tsdf_inside_resolves_a_surface_between_voxel_centres_and_falls_back_to_the_mask_where_unseen():
    """A cylinder's truncated signed distance on the 6 mm grid, all observed: the trilinear inside's IoU with the
    cylinder is above 0.95 and above its centre-sampled voxel mask's; with the upper half never observed
    (weight 0) the inside there is the mask's (an all-True mask: the whole upper half of the lattice inside)."""
    obj = ObjectSpec("cylinder", (0, 0, 0), radius=0.031, height=0.083)
    T_world_grid = pose(0.3, [0.2, -0.1, 0.1])
    T_world_obj = pose(0.3, [0.2013, -0.0987, 0.1021])  # off the voxel centres
    centres = GRID.centres_np() @ T_world_grid[:3, :3].T + T_world_grid[:3, 3]
    local = (centres - T_world_obj[:3, 3]) @ T_world_obj[:3, :3]
    sdf = np.maximum(np.hypot(local[..., 0], local[..., 1]) - obj.radius, np.abs(local[..., 2]) - obj.height / 2)
    tsdf = np.clip(sdf / 0.006, -1.0, 1.0)
    seen = np.ones(GRID.shape)
    mask = points_inside(obj, T_world_obj, centres)
    refined = voxel_iou(obj, T_world_obj, mask, GRID, T_world_grid, tsdf=tsdf, weight=seen)
    plain = voxel_iou(obj, T_world_obj, mask, GRID, T_world_grid)
    assert refined > 0.95 and refined > plain + 0.02, (refined, plain)
    p = lattice(*[b + d for b, d in zip(mask_bounds(mask, GRID, T_world_grid), (-0.01, 0.01))])
    upper = np.zeros(GRID.shape, bool)
    upper[:, :, 20:] = True
    got = tsdf_occupancy(p, tsdf, np.where(upper, 0.0, 1.0), np.ones(GRID.shape, bool), GRID, T_world_grid)
    z_grid = ((p - T_world_grid[:3, 3]) @ T_world_grid[:3, :3])[:, 2]
    assert np.all(got[z_grid > 0.003])  # next to an unseen voxel: the (all-True) mask
    low = z_grid < -0.006
    assert np.array_equal(got[low], tsdf_occupancy(p, tsdf, seen, mask, GRID, T_world_grid)[low])


def test_the_lattice_is_anchored_at_the_worlds_origin():
    p = lattice(np.array([0.0012, -0.013, 0.1]), np.array([0.02, 0.0, 0.1001]), 0.005)
    k = p / 0.005 - 0.5
    assert np.allclose(k, np.round(k))  # cell centres of the world's 5 mm lattice
    assert p[:, 0].min() == pytest.approx(0.0025) and p[:, 0].max() == pytest.approx(0.0175)
    assert len(np.unique(p[:, 2])) == 1


def box_surface_distance(points: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(N,) exact distance of points (N, 3) to the surface of the box ``[-half, half]``, metres."""
    q = np.abs(points) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return np.where(np.all(q <= 0, axis=1), -q.max(axis=1), outside)


def test_chamfer_of_identical_surfaces_is_small_and_grows_with_a_known_shift():
    half = np.array([0.03, 0.03, 0.03])
    cube = ObjectSpec("box", (0, 0, 0), size=tuple(2 * half))
    a = surface_points(cube, np.eye(4), 0.002)
    b = surface_points(cube, np.eye(4), 0.003)  # another sampling of the same surface
    same = chamfer(a, b)
    assert same["chamfer_m"] < 0.001 and chamfer(a, a)["chamfer_m"] == 0.0
    last = same["chamfer_m"]
    for d in (0.003, 0.006, 0.012):
        shift = np.array([d, 0.0, 0.0])
        got = chamfer(b + shift, a)
        # The exact mean distances to the continuous surfaces; samples 2 mm (3 mm) apart add at most ~1 mm (1.5 mm).
        accuracy = box_surface_distance(b + shift, half).mean()
        completeness = box_surface_distance(a - shift, half).mean()
        assert accuracy <= got["accuracy_m"] <= accuracy + 0.001, d
        assert completeness <= got["completeness_m"] <= completeness + 0.0015, d
        assert accuracy == pytest.approx(d / 3, rel=0.15)  # to first order: the two faces across the shift, d away
        assert got["chamfer_m"] == pytest.approx(0.5 * (got["accuracy_m"] + got["completeness_m"]))
        assert got["chamfer_m"] > last
        last = got["chamfer_m"]
    assert chamfer(a, np.zeros((0, 3))) is None


def one_view(world):
    config = PerceptionConfig.for_shelf(world.shelf, camera=world.camera)
    return perceive(init_belief(config), world.observe())


def check_records(rows, world):
    """Every visible object has a model with 0 < iou <= 1 within what its volumes allow, and a finite Chamfer."""
    visible = world.truth.visible_pixels()
    assert [r["object"] for r in rows] == list(range(len(world.instance.objects)))
    for r in rows:
        assert tuple(r) == ACCURACY_KEYS
        if visible[r["object"]] == 0:
            continue
        assert r["status"] in ("partial", "revealed", "reconstructed"), r
        assert 0 < r["iou"] <= 1, r
        small, big = sorted([r["volume_m3"], r["true_volume_m3"]])
        assert r["iou"] <= small / big + 0.05, r  # IoU <= min / max of the two volumes
        assert math.isfinite(r["chamfer_m"]) and 0 < r["chamfer_m"] < 0.05, r
        assert r["accuracy_m"] < 0.004, r  # the TSDF's surface lies on the seen faces
        assert r["completeness_m"] > r["accuracy_m"], r  # one view shows part of the surface
    json.dumps(rows)


def test_a_real_belief_after_one_view_of_5_1_1(paper):
    world = World(paper.get("5-1-1"), paper.shelf, paper.camera)
    try:
        belief = one_view(world)
        rows = object_accuracy(belief, world)
        check_records(rows, world)
        hidden = world.truth.hidden_objects()
        assert hidden == [0]
        assert all(rows[0][k] is None for k in ("status", "iou", "chamfer_m", "volume_m3"))  # never seen: no slot
        assert rows[0]["true_volume_m3"] == pytest.approx(float(np.prod(world.instance.objects[0].size)))
        t0 = time.perf_counter()
        again = object_accuracy(belief, world)
        assert again == rows and time.perf_counter() - t0 < 2.0
    finally:
        world.close()


def test_a_real_belief_of_ycb_meshes(paper):
    objs = []
    for name, xy, yaw in (("003_cracker_box", (0.2, 0.02), 0.0), ("006_mustard_bottle", (0.06, 0.0), 0.3),
                          ("025_mug", (0.1, 0.2), 0.0)):  # fmt: skip
        o = ObjectSpec("mesh", (*xy, 0.0), yaw, mesh=f"ycb:{name}")
        objs.append(dataclasses.replace(o, position=(*xy, o.half_height)))
    world = World(Instance("ycb-three", 3, 0, tuple(objs)), paper.shelf, paper.camera)
    try:
        rows = object_accuracy(one_view(world), world)
        check_records(rows, world)
        assert [r["mesh"] for r in rows] == [o.mesh for o in objs] and all(r["shape"] == "mesh" for r in rows)
    finally:
        world.close()


# ----------------------------------------------------------------------------- the trial record


class SlowBelief:
    """A result whose final belief takes ``delay_s`` to read (a slow accuracy) and may be ``belief``."""

    def __init__(self, result, belief, delay_s: float):
        self._result, self._belief, self._delay_s = result, belief, delay_s

    def __getattr__(self, name):
        return getattr(self._result, name)

    @property
    def belief(self):
        time.sleep(self._delay_s)
        return self._belief


def fake_run(belief_of, delay_s: float = 0.0):
    """An algorithm that senses once and returns success with ``belief_of(belief)`` as its final belief."""

    def run(env, *, seed, n_objects=None, deadline_s=None, log=None):
        b = one_view(env)
        log("sensed")
        r = AlgorithmResult(True, 0, 0, {}, {}, 0.0, belief=belief_of(b))
        return SlowBelief(r, r.belief, delay_s) if delay_s else r

    return run


@pytest.fixture(scope="module")
def spec(paper):
    return TrialSpec(paper.get("5-1-1"), paper.shelf, paper.camera, "ours", 0, 60.0)


def test_a_trial_record_carries_the_accuracy_of_the_final_belief(spec):
    record = run_trial(spec, hooks=TrialHooks(algorithm=lambda fn: fake_run(lambda b: b)))
    assert tuple(record) == TRIAL_FIELDS and record["success"], record["failure_reason"]
    acc = record["accuracy"]
    assert record["accuracy_error"] == "" and [r["object"] for r in acc] == [0, 1, 2, 3, 4]
    ious = [r["iou"] for r in acc if r["iou"] is not None]
    chamfers = [r["chamfer_m"] for r in acc if r["chamfer_m"] is not None]
    assert len(ious) == 4 and record["mean_iou"] == pytest.approx(np.mean(ious), abs=1e-4)
    assert len(chamfers) == 4 and record["mean_chamfer_m"] == pytest.approx(np.mean(chamfers), abs=1e-6)
    assert 0 < record["mean_iou"] < 1 and 0 < record["mean_chamfer_m"] < 0.05
    json.dumps(record)


def test_the_accuracy_is_outside_the_trials_clock(spec):
    hooks = TrialHooks(algorithm=lambda fn: fake_run(lambda b: None, delay_s=1.5))
    record = run_trial(spec, hooks=hooks)
    assert record["success"] and record["wall_s"] < 1.5, record["wall_s"]  # the slow read came after the clock


def test_a_failed_accuracy_keeps_the_record(spec):
    record = run_trial(spec, hooks=TrialHooks(algorithm=lambda fn: fake_run(lambda b: "not a belief")))
    assert tuple(record) == TRIAL_FIELDS and record["success"]
    assert record["accuracy"] is None and record["mean_iou"] is None and record["mean_chamfer_m"] is None
    assert record["accuracy_error"].startswith("accuracy failed: AttributeError")
    record = run_trial(spec, hooks=TrialHooks(algorithm=lambda fn: fake_run(lambda b: None)))
    assert record["success"] and record["accuracy"] is None and "no final belief" in record["accuracy_error"]

    def broken(env, **kw):
        raise RuntimeError("boom")

    record = run_trial(spec, hooks=TrialHooks(algorithm=lambda fn: broken))
    assert not record["success"] and record["accuracy"] is None and "no final belief" in record["accuracy_error"]
