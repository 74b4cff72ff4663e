"""The belief collision checker: the distance field against brute force, shelf and belief hits, the
suction approach exemption, a held object, and conservativeness against ground-truth contacts."""

from __future__ import annotations

import dataclasses
import logging
import time

import jax
import numpy as np
import pytest

from jaxrecon.env import Motion, ShapeError, SuctionEvent
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.perception.update import grasp_offset, perceive
from jaxrecon.planning import distance
from jaxrecon.planning.collision import BeliefCollisionChecker
from sims.instances import Instance, ObjectSpec
from sims.kinematics import solve_tool_ik
from sims.world import World

INTO_SHELF = np.array([1.0, 0.0, 0.0])
BOX0 = ObjectSpec("box", (0.15, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))
BOX1 = ObjectSpec("box", (0.15, 0.15, 0.061), 0.0, size=(0.06, 0.06, 0.12))
FRONT0_X = 0.125


def ik(world: World, pos, q0=None, rot=None, free=True, axis=INTO_SHELF, restarts=30, accept=None):
    seeds = np.atleast_2d(world.q if q0 is None else q0)
    return solve_tool_ik(
        world.model,
        np.asarray(pos, float),
        axis,
        q0=seeds,
        restarts=restarts,
        target_rot=rot,
        collision_free=free,
        accept=accept,
    )


def line(world: World, q_start, start, end, spacing_m=0.01, free=True) -> np.ndarray:
    """Joint waypoints whose tcp follows the straight segment start -> end without turning."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    x = world.tcp_pose(q_start)[:3, 0]
    x = x - (x @ INTO_SHELF) * INTO_SHELF
    x /= np.linalg.norm(x)
    rot = np.column_stack([x, np.cross(INTO_SHELF, x), INTO_SHELF])
    n = max(1, int(np.ceil(np.linalg.norm(end - start) / spacing_m)))
    path, q = [np.asarray(q_start, float)], np.asarray(q_start, float)
    for t in np.linspace(0, 1, n + 1)[1:]:
        q = ik(world, start + t * (end - start), q0=q, rot=rot, free=free)
        assert q is not None
        path.append(q)
    return np.array(path)


def travel(world: World, q_from, pos) -> np.ndarray:
    pos = np.asarray(pos, float)
    front = np.array([-0.08, pos[1], pos[2]])
    q_front = ik(world, front, q0=q_from)
    return np.vstack([[q_from], line(world, q_front, front, pos)])


@pytest.fixture()
def boxes(paper):
    instance = Instance(name="two-boxes", n_objects=2, level=1, objects=(BOX0, BOX1))
    w = World(instance, paper.shelf, paper.camera)
    yield w
    w.close()


def first_belief(world: World):
    return perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())


def add_object_cubes(monkeypatch, slot: int, cubes: list) -> None:
    """Pretend ``slot``'s volume fills the workspace cubes ``cubes`` ((ix, iy, iz) each; the list may change
    between updates) as well: its cover marks them and the exact stage's boxes fill them whole."""
    from jaxrecon.perception import volumes
    from jaxrecon.planning import obstacle_boxes

    real_cover, real_parts = volumes.plausible_in_workspace, obstacle_boxes.ObjectBoxes.parts

    def cover(b, exact=True):
        out = np.array(real_cover(b, exact))
        for c in cubes:
            out[(slot, *c)] = True
        return out

    def parts(self, models, masks, slots):
        out = real_parts(self, models, masks, slots)
        if cubes and slot in [int(s) for s in slots]:
            ws, ijk = self.workspace, np.asarray(cubes)
            lo = np.asarray(ws.origin_m) + ijk * ws.voxel_m
            out = out + [(np.ravel_multi_index(ijk.T, ws.shape), lo, lo + ws.voxel_m)]
        return out

    monkeypatch.setattr(volumes, "plausible_in_workspace", cover)
    monkeypatch.setattr(obstacle_boxes.ObjectBoxes, "parts", parts)


def test_distance_field_matches_brute_force():
    rng = np.random.default_rng(0)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (9, 11, 7))
    mask = rng.random(grid.shape) < 0.02
    field = distance.build(mask, grid, pad=3, cap_m=0.2)
    lo, hi = grid.centres_np()[mask] - 0.005, grid.centres_np()[mask] + 0.005
    pts = rng.uniform(-0.04, 0.14, (400, 3))
    true = np.min(
        np.linalg.norm(np.maximum(np.maximum(lo[None] - pts[:, None], pts[:, None] - hi[None]), 0), axis=-1), 1
    )
    got = np.asarray(distance.lower_bound(field, pts.astype(np.float32)))
    finite = np.isfinite(got)
    assert finite.sum() > 100 and np.all(got[finite] <= true[finite] + 1e-5)  # a lower bound everywhere
    inside = np.all((pts > -0.03) & (pts < np.array(grid.high_m) + 0.03), axis=1)
    assert np.all(true[~finite] >= 0.03 - 1e-6)  # beyond the padded grid: far away
    assert np.median(true[inside] - got[inside]) < 0.01  # and not much lower
    centres = field.grid.centres_np()[3:-3, 3:-3, 3:-3][mask]
    np.testing.assert_allclose(np.asarray(distance.lower_bound(field, centres.astype(np.float32))), 0, atol=1e-6)


def test_field_cache_returns_the_field_of_an_equal_mask_and_only_that():
    rng = np.random.default_rng(3)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.01, (9, 11, 7))
    mask = rng.random(grid.shape) < 0.05
    cache = distance.FieldCache(size=2)
    f = cache.build(mask, grid, 3, 0.1)
    np.testing.assert_array_equal(np.asarray(f.dist_m), np.asarray(distance.build(mask, grid, 3, 0.1).dist_m))
    assert cache.build(mask.copy(), grid, 3, 0.1) is f and (cache.hits, cache.misses) == (1, 1)
    other = mask.copy()
    other[4, 5, 3] = ~other[4, 5, 3]  # one voxel differs
    g = cache.build(other, grid, 3, 0.1)
    assert g is not f
    np.testing.assert_array_equal(np.asarray(g.dist_m), np.asarray(distance.build(other, grid, 3, 0.1).dist_m))
    assert cache.build(mask, grid, 2, 0.1) is not f and cache.build(mask, grid, 3, 0.05) is not f  # pad, cap
    assert len(cache) == 2 and cache.build(mask, grid, 3, 0.1) is not f  # f was evicted (least recent first)
    assert cache.derived(g, "n", lambda x: 7) == 7 and cache.derived(g, "n", lambda x: 8) == 8  # g evicted too
    h = cache.build(mask, grid, 3, 0.1)
    assert cache.derived(h, "n", lambda x: 7) == 7 and cache.derived(h, "n", lambda x: 8) == 7  # kept with h
    none = distance.FieldCache(size=0)
    assert none.build(mask, grid, 3, 0.1) is not none.build(mask, grid, 3, 0.1) and len(none) == 0
    with pytest.raises(ValueError, match="size"):
        distance.FieldCache(size=-1)


def test_cached_fields_give_the_same_checks_as_fresh_ones(boxes):
    world = boxes
    belief = first_belief(world)
    cached = BeliefCollisionChecker(world.robot, world.shelf)
    fresh = BeliefCollisionChecker(world.robot, world.shelf, field_cache=0)
    rng = np.random.default_rng(5)
    lo, hi = np.asarray(world.robot.q_low), np.asarray(world.robot.q_high)
    qs = np.vstack([world.q, rng.uniform(lo, hi, (200, len(lo)))])
    for kw in ({}, {"ignore_slot": 0}, {}, {"ignore_slot": 0}):  # the last two: every field from the cache
        a, b = cached.update(belief, **kw).check(qs), fresh.update(belief, **kw).check(qs)
        for part in ("free", "shelf_or_self", "belief", "held"):
            np.testing.assert_array_equal(getattr(a, part), getattr(b, part), err_msg=f"{kw} {part}")
        assert [cached.is_free_fast(q) for q in qs[:40]] == [fresh.is_free_fast(q) for q in qs[:40]]
    assert cached.fields.hits >= 3 and fresh.fields.hits == 0
    assert not a.free.all() and a.free.any()  # the configurations test both outcomes


def test_home_free_shelf_and_object_hits_and_the_suction_exemption(boxes):
    world = boxes
    belief = first_belief(world)
    checker = BeliefCollisionChecker(world.robot, world.shelf).update(belief)
    assert checker.is_free(world.robot.q_home)
    # The tool driven into the back wall: the shelf part.
    q_wall = ik(world, [0.33, -0.2, 0.2], free=False)
    r = checker.check(q_wall[None])
    assert r.shelf_or_self[0] and not r.free[0]
    # The tcp inside box 0 : the belief part.
    q_in = ik(world, [0.15, 0.0, 0.046], free=True)
    r = checker.check(q_in[None])
    assert r.belief[0] and not r.free[0]
    # Touching box 0's front face: refused, unless box 0 is the target; deep inside it always refused.
    # 8 cm before the face, an arm posture the belief checker finds free (not every IK solution is: some
    # put the elbow into the shelf); the touching pose continues from it, as an approach would.
    q_before = ik(world, [FRONT0_X - 0.08, 0.0, 0.046], accept=lambda q: bool(checker.check(q[None]).free[0]))
    assert q_before is not None
    q_touch = ik(world, [FRONT0_X - 0.0005, 0.0, 0.046], q0=q_before)
    assert checker.check(q_before[None]).free[0]
    assert checker.check(q_touch[None]).belief[0]
    checker.update(belief, ignore_slot=0)
    assert checker.is_free(q_touch) and checker.is_free(q_before)
    q_deep = ik(world, [FRONT0_X + 0.06, 0.0, 0.046])
    assert checker.check(q_deep[None]).belief[0]
    # Bad shapes.
    with pytest.raises(ShapeError, match="qs"):
        checker.check(np.zeros((3, 6)))
    with pytest.raises(ShapeError, match="q:"):
        checker.is_free(np.zeros(8))
    with pytest.raises(ShapeError, match="T_tcp_grid"):
        checker.update(belief, held_slot=0)
    with pytest.raises(ShapeError, match="ignore_slot"):
        checker.update(belief, ignore_slot=99)


def test_the_cup_zone_is_exempt_only_from_other_objects_voxels_behind_the_targets_observed_front(boxes, monkeypatch):
    """A voxel of another object 5 mm behind box 0's face, inside its face's width, is no obstacle for the cup
    touching the face (box 0 lies between, :func:`footprint.behind_front`); one straddling the box's side still is,
    and with the exemption starting above the box nothing is exempt."""
    world = boxes
    belief = first_belief(world)
    extra = []
    add_object_cubes(monkeypatch, 1, extra)
    checker = BeliefCollisionChecker(world.robot, world.shelf).update(belief, ignore_slot=0)
    strict = BeliefCollisionChecker(world.robot, world.shelf, behind_above_m=1.0)
    ok = lambda q: bool(checker.update(belief, ignore_slot=0).check(q[None]).free[0])  # noqa: E731
    q_before = ik(world, [FRONT0_X - 0.08, 0.015, 0.046], accept=ok)
    q_touch = ik(world, [FRONT0_X - 0.0005, 0.015, 0.046], q0=q_before)
    assert ok(q_touch)
    extra[:] = [(13, 41, 4)]  # x 0.13-0.14 (the face: 0.125), y 0.01-0.02 (the box: +-0.025), z 0.04-0.05
    assert ok(q_touch)
    assert not strict.update(belief, ignore_slot=0).check(q_touch[None]).free[0]
    assert not checker.update(belief).check(q_touch[None]).free[0]  # not a target: the cup meets the box
    extra[:] = [(13, 42, 4)]  # y 0.02-0.03: past the box's side at 0.025
    assert not ok(q_touch)
    with pytest.raises(ShapeError, match="cup_behind_held"):
        checker.update(belief, cup_behind_held=True)


def reconstruct(world: World, belief, i: int):
    """Turn object i in front of the camera (ground-truth teleports, as a robot would) and put it back."""
    T_start = world.truth.object_poses()[i]
    offset = np.linalg.inv(T_start) @ np.asarray(belief.models.T_world_grid[i], np.float64)
    for j in range(6):
        yaw, tilt = 2 * np.pi * j / 6, (0.35 if j % 2 else -0.35)
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        Ry = np.array([[np.cos(tilt), 0, np.sin(tilt)], [0, 1, 0], [-np.sin(tilt), 0, np.cos(tilt)]])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = Ry @ Rz @ T_start[:3, :3], [-0.25, 0.0, 0.16]
        world.truth.set_object_pose(i, T)
        obs = dataclasses.replace(world.observe(), held_object=i)
        belief = perceive(belief, obs, T_world_grid_held=T @ offset)
    world.truth.set_object_pose(i, T_start)
    return perceive(belief, dataclasses.replace(world.observe(), held_object=i), T_world_grid_held=T_start @ offset)


def grasp_front_box(world: World):
    """Sense object 0 all round, then attach it at its front face: (belief, touch position, T_tcp_grid)."""
    belief = reconstruct(world, first_belief(world), 0)
    touch = [FRONT0_X - 0.0005, 0.0, 0.046]
    approach = travel(world, world.q, touch)
    world.execute(Motion(approach, events=(SuctionEvent(len(approach) - 1, "attach", 0),), label="grasp"))
    return belief, touch, grasp_offset(belief, 0, world.tcp_pose())


def test_a_held_object_pushed_into_the_wall_is_reported(boxes):
    world = boxes
    belief, touch, T_tcp_grid = grasp_front_box(world)
    # Lift clear of the floor (the conservative volume's bottom voxels straddle it), then pull out.
    up = [touch[0], 0.0, 0.066]
    out = line(world, world.q, touch, up)
    out = np.vstack([out, line(world, out[-1], up, [-0.10, 0.0, 0.066])[1:]])
    world.execute(Motion(out, label="extract"))
    assert world.audit.collisions == []
    checker = BeliefCollisionChecker(world.robot, world.shelf)
    checker.update(belief, held_slot=0, T_tcp_grid=T_tcp_grid)
    r = checker.check(out)
    assert r.free[-1] and r.held[0], r  # at the grasp the volume meets the floor
    # The held volume into the side wall, and into the floor.
    q_side = ik(world, [0.06, 0.37, 0.066], q0=out[-1])
    q_floor = ik(world, [0.06, 0.0, 0.035], q0=out[-1])
    for q in (q_side, q_floor):
        r = checker.check(q[None])
        assert r.held[0] and not r.shelf_or_self[0], r


def robot_contacts(world: World) -> list:
    """Ground-truth contacts (any depth) of a robot geom with anything, itself included."""
    robot = ("link", "tool_")
    return [c for c in world.truth.contacts(min_depth_m=0.0) if c[0].startswith(robot) or c[1].startswith(robot)]


def test_accepted_configurations_are_free_in_ground_truth(paper):
    rng = np.random.default_rng(1)
    with World(paper.get("8-1-1"), paper.shelf, paper.camera) as world:
        belief = first_belief(world)
        checker = BeliefCollisionChecker(world.robot, world.shelf).update(belief)
        random_qs = rng.uniform(world.q_low, world.q_high, (300, 7))
        near = []
        seed = world.robot.q_home
        lo, hi = world.shelf.interior_low, world.shelf.interior_high
        while len(near) < 300:
            pos = rng.uniform([-0.15, lo[1] + 0.05, 0.02], [0.15, hi[1] - 0.05, hi[2] - 0.02])
            axis = INTO_SHELF + rng.normal(0, 0.25, 3)
            q = ik(world, pos, q0=seed, free=False, axis=axis / np.linalg.norm(axis), restarts=3)
            if q is not None:
                near.append(q)
                seed = q
        near = np.array(near)
        timings = {}
        for B in (1, 256):
            checker.check(near[:B])
            ts = []
            for _ in range(15):
                t = time.perf_counter()
                checker.check(near[:B])
                ts.append(time.perf_counter() - t)
            timings[B] = 1e6 * np.median(ts) / B
        counts = {}
        for name, qs in (("random", random_qs), ("near", near)):
            report = checker.check(qs)
            accepted = np.flatnonzero(report.free)
            for i in accepted:
                world.truth.set_configuration(qs[i])
                hits = robot_contacts(world)
                assert not hits, f"{name} configuration {i} accepted but in contact: {hits}"
            counts[name] = len(accepted)
        print(f"accepted: {counts} of 300 each; us/config: B=1 {timings[1]:.0f}, B=256 {timings[256]:.1f}")
    assert counts["near"] > 60 and counts["random"] > 30


def test_check_compiles_once_per_batch_size(boxes, caplog):
    world = boxes
    belief = first_belief(world)
    qs = np.random.default_rng(4).uniform(world.q_low, world.q_high, (600, 7))
    checker = BeliefCollisionChecker(world.robot, world.shelf)
    held = [int(s) for s in np.flatnonzero(np.asarray(belief.status.revealed))]
    assert len(held) == 2

    def use(sizes, slot, ignore_boxes=()):
        held = dict(held_slot=slot, T_tcp_grid=np.eye(4), held_ignore_boxes=ignore_boxes)
        for kw in ({}, dict(ignore_slot=slot), held):
            checker.update(belief, **kw)
            for B in sizes:
                checker.check(qs[:B])
            checker.is_free_fast(qs[0])

    use([1, 5, 17, 65, 300], held[0])  # every padded batch size, one held object
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        jax.jit(lambda x: x + 1)(np.float32(1))  # a new function: compiles (the log works)
        n_fresh = sum("Compiling" in r.getMessage() for r in caplog.records)
        # Other batch sizes, another held object (other voxel count), shelf boxes left out of the held check.
        use([2, 3, 9, 40, 200, 600], held[1], ignore_boxes=(0, 2))
    compiles = [r.getMessage()[:80] for r in caplog.records if "Compiling" in r.getMessage()]
    assert n_fresh >= 1 and len(compiles) == n_fresh, compiles


def test_cup_behind_held_exempts_the_cup_from_voxels_behind_the_held_objects_front(boxes, monkeypatch):
    """Holding box 0 at its rest pose: a voxel of another object 5 mm behind its face blocks the cup at the touch,
    unless ``cup_behind_held`` (a lift or pull of the held object) names the held object's shelter."""
    world = boxes
    belief, _, T_tcp_grid = grasp_front_box(world)
    add_object_cubes(monkeypatch, 1, [(13, 40, 4)])  # x 0.13-0.14 (the face: 0.125), y 0-0.01, z 0.04-0.05
    checker = BeliefCollisionChecker(world.robot, world.shelf)
    everything = np.ones(belief.config.workspace.shape, bool)
    kw = dict(held_slot=0, T_tcp_grid=T_tcp_grid, held_exempt=everything, held_ignore_boxes=(0,))  # 0: the floor
    r = checker.update(belief, **kw).check(world.q[None])
    assert r.belief[0] and not r.held[0] and not r.shelf_or_self[0]
    r = checker.update(belief, cup_behind_held=True, **kw).check(world.q[None])
    assert r.free[0]


def test_held_exemptions_remove_only_what_they_name(boxes):
    """``held_ignore_boxes`` drops the named shelf boxes from the held part only; ``held_exempt`` drops belief
    obstacles from the held part only: the shelf boxes and the robot stay checked."""
    world = boxes
    belief, touch, T_tcp_grid = grasp_front_box(world)
    q_side = ik(world, [0.06, 0.37, 0.066], q0=world.q)  # held volume into the +y wall (shelf box 2)
    q_floor = ik(world, [0.06, 0.0, 0.035], q0=world.q)  # held volume into the floor (shelf box 0)
    qs = np.stack([q_side, q_floor])
    checker = BeliefCollisionChecker(world.robot, world.shelf)
    everything = np.ones(belief.config.workspace.shape, bool)
    for kw, want in (
        (dict(), [True, True]),
        (dict(held_exempt=everything), [True, True]),
        (dict(held_ignore_boxes=(0,)), [True, False]),
        (dict(held_ignore_boxes=(2,)), [True, True]),  # beside the wall the volume also meets unseen space
        (dict(held_ignore_boxes=(2,), held_exempt=everything), [False, True]),
        (dict(held_ignore_boxes=(0, 2), held_exempt=everything), [False, False]),
    ):
        checker.update(belief, held_slot=0, T_tcp_grid=T_tcp_grid, **kw)
        r = checker.check(qs)
        assert list(r.held) == want, (kw, r)
        assert not r.shelf_or_self.any()
        for q, free in zip(qs, r.free):
            assert free or not checker.is_free_fast(q), kw  # the fast path never calls free what check does not
    with pytest.raises(ShapeError, match="held_ignore_boxes"):
        checker.update(belief, held_slot=0, T_tcp_grid=T_tcp_grid, held_ignore_boxes=(7,))
    with pytest.raises(ShapeError, match="held_exempt"):
        checker.update(belief, held_exempt=everything)
