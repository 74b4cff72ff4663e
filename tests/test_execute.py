"""Execution with the ground-truth audit: collisions with a wall and an object are recorded, a
free path records none; suction attach/detach rules; malformed motions are refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from jaxrecon.env import Motion, SuctionEvent
from sims.instances import Instance, ObjectSpec
from sims.kinematics import solve_tool_ik
from sims.world import (
    MAX_JOINT_STEP_RAD,
    MAX_TCP_STEP_M,
    AttachError,
    DetachError,
    MotionError,
    World,
)

INTO_SHELF = np.array([1.0, 0.0, 0.0])
# Two boxes: 0 in the middle (front face at x = 0.125), 1 to its left.
BOX0 = ObjectSpec("box", (0.15, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))
BOX1 = ObjectSpec("box", (0.15, 0.15, 0.061), 0.0, size=(0.06, 0.06, 0.12))
FRONT0_X = 0.125


@pytest.fixture()
def world(paper):
    instance = Instance(name="two-boxes", n_objects=2, level=1, objects=(BOX0, BOX1))
    w = World(instance, paper.shelf, paper.camera)
    yield w
    w.close()


def ik(world: World, pos, q0=None, rot=None, free=True) -> np.ndarray:
    """A configuration with the tcp at ``pos`` pointing into the shelf (with orientation ``rot``
    when given); ``free``: also free of shelf and self contacts."""
    seeds = np.atleast_2d(world.q if q0 is None else q0)
    q = solve_tool_ik(
        world.model, np.asarray(pos, float), INTO_SHELF, q0=seeds, restarts=30, target_rot=rot, collision_free=free
    )
    assert q is not None, f"no IK solution for tcp at {pos}"
    return q


def line(world: World, q_start, start, end, spacing_m=0.01, free=True) -> np.ndarray:
    """Joint waypoints whose tcp follows the straight segment start -> end without turning."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    x = world.tcp_pose(q_start)[:3, 0]
    x = x - (x @ INTO_SHELF) * INTO_SHELF
    x /= np.linalg.norm(x)
    rot = np.column_stack([x, np.cross(INTO_SHELF, x), INTO_SHELF])  # the current roll, axis exact
    n = max(1, math.ceil(np.linalg.norm(end - start) / spacing_m))
    path, q = [np.asarray(q_start, float)], np.asarray(q_start, float)
    for t in np.linspace(0, 1, n + 1)[1:]:
        q = ik(world, start + t * (end - start), q0=q, rot=rot, free=free)
        path.append(q)
    return np.array(path)


def travel(world: World, q_from, pos) -> np.ndarray:
    """A collision-free approach: joint-space move to a point in front of the opening at the
    target's height, then a straight line to ``pos``."""
    pos = np.asarray(pos, float)
    front = np.array([-0.08, pos[1], pos[2]])
    q_front = ik(world, front, q0=q_from)
    return np.vstack([[q_from], line(world, q_front, front, pos)])


def test_free_path_records_no_collision_and_respects_step_bounds(world):
    path = travel(world, world.q, [0.05, 0.0, 0.05])
    result = world.execute(Motion(path, label="approach"))
    assert result.completed and result.steps > 0
    assert world.audit.collisions == []
    np.testing.assert_allclose(world.tcp_pose()[:3, 3], [0.05, 0.0, 0.05], atol=1e-3)
    # Every interpolation step of the motion stays within 1 degree per joint and 1 cm of tcp.
    q_prev = path[0]
    for qa, qb in zip(path[:-1], path[1:]):
        for q in world.interpolate(qa, qb):
            assert np.max(np.abs(q - q_prev)) <= MAX_JOINT_STEP_RAD + 1e-12
            step = np.linalg.norm(world.tcp_pose(q)[:3, 3] - world.tcp_pose(q_prev)[:3, 3])
            assert step <= MAX_TCP_STEP_M + 1e-12
            q_prev = q
    back = world.execute(Motion(path[::-1], label="retreat"))
    assert back.completed and world.audit.collisions == []
    assert world.audit.steps == result.steps + back.steps


def test_path_into_the_back_wall_is_recorded(world):
    y, z = -0.2, 0.2
    path = travel(world, world.q, [0.25, y, z])
    path = np.vstack([path, line(world, path[-1], [0.25, y, z], [0.33, y, z], free=False)[1:]])
    world.execute(Motion(path, label="into the wall"))
    hits = [c for c in world.audit.collisions if "shelf_back" in c.geoms]
    assert hits, world.audit.collisions
    assert all(c.kind == "robot" and c.label == "into the wall" for c in hits)
    assert max(c.depth_m for c in hits) > 0.02
    assert all(c.bodies[0] == "tool" for c in hits)


def test_path_into_an_object_is_recorded(world):
    path = travel(world, world.q, [FRONT0_X - 0.05, 0.0, 0.046])
    path = np.vstack(
        [path, line(world, path[-1], [FRONT0_X - 0.05, 0.0, 0.046], [FRONT0_X + 0.02, 0.0, 0.046], free=False)[1:]]
    )
    world.execute(Motion(path, label="push"))
    hits = [c for c in world.audit.collisions if c.bodies[1] == "obj0"]
    assert hits and all(c.kind == "robot" for c in hits)
    assert 0.015 < max(c.depth_m for c in hits) < 0.03
    assert not [c for c in world.audit.collisions if c.bodies[1] != "obj0"]


def test_extract_and_place_back_without_collision(world):
    start = world.truth.object_poses()[0].copy()
    touch = [FRONT0_X - 0.0005, 0.0, 0.046]
    approach = travel(world, world.q, touch)
    world.execute(Motion(approach, events=(SuctionEvent(len(approach) - 1, "attach", 0),), label="grasp"))
    assert world.held == 0
    out = line(world, world.q, touch, [-0.10, 0.0, 0.046])
    world.execute(Motion(out, label="extract"))
    moved = world.truth.object_poses()[0]
    np.testing.assert_allclose(moved[:3, 3], start[:3, 3] + [-0.10 - touch[0], 0, 0], atol=1e-3)
    np.testing.assert_allclose(moved[:3, :3], start[:3, :3], atol=1e-3)
    assert world.observe().held_object == 0
    # Out of the shelf the object would fall: detaching there is refused and nothing changes.
    with pytest.raises(DetachError, match="shelf floor"):
        world.execute(Motion(world.q[None], events=(SuctionEvent(0, "detach"),)))
    assert world.held == 0
    back = out[::-1]
    world.execute(Motion(back, events=(SuctionEvent(len(back) - 1, "detach"),), label="place back"))
    assert world.held is None
    np.testing.assert_allclose(world.truth.object_poses()[0], start, atol=1e-3)
    assert world.audit.collisions == []


def test_attach_needs_an_object_surface_at_the_cup(world):
    near = travel(world, world.q, [FRONT0_X - 0.02, 0.0, 0.046])
    with pytest.raises(AttachError, match="no object surface within 5 mm"):
        world.execute(Motion(near, events=(SuctionEvent(len(near) - 1, "attach"),)))
    assert world.held is None
    touch = line(world, world.q, [FRONT0_X - 0.02, 0.0, 0.046], [FRONT0_X - 0.003, 0.0, 0.046])
    with pytest.raises(AttachError, match="expected object 1"):
        world.execute(Motion(touch, events=(SuctionEvent(len(touch) - 1, "attach", 1),)))
    world.execute(Motion(world.q[None], events=(SuctionEvent(0, "attach", 0),)))
    assert world.held == 0
    with pytest.raises(AttachError, match="already holding"):
        world.execute(Motion(world.q[None], events=(SuctionEvent(0, "attach"),)))


def test_detach_refuses_floating_and_intersecting_placements(world):
    touch = [FRONT0_X - 0.0005, 0.0, 0.046]
    approach = travel(world, world.q, touch)
    world.execute(Motion(approach, events=(SuctionEvent(len(approach) - 1, "attach", 0),)))
    lift = line(world, world.q, touch, [touch[0], 0.0, 0.066])
    world.execute(Motion(lift))
    with pytest.raises(DetachError, match="float 21"):
        world.execute(Motion(world.q[None], events=(SuctionEvent(0, "detach"),)))
    # Carried sideways into box 1: the audit records the held object's collision, detach is refused.
    side = line(world, world.q, [touch[0], 0.0, 0.066], [touch[0], 0.11, 0.066])
    world.execute(Motion(side))
    down = line(world, world.q, [touch[0], 0.11, 0.066], [touch[0], 0.11, 0.046])
    world.execute(Motion(down))
    held_hits = [c for c in world.audit.collisions if c.kind == "held"]
    assert held_hits and {c.bodies for c in held_hits} == {("obj0", "obj1")}
    with pytest.raises(DetachError, match="intersect obj1"):
        world.execute(Motion(world.q[None], events=(SuctionEvent(0, "detach"),)))
    assert world.held == 0


@pytest.mark.parametrize(
    "path, message",
    [
        (np.zeros((3, 6)), "expected shape"),
        (np.full((2, 7), np.nan), "non-finite"),
        (np.array([[0.085, -0.535, 0.675, -2.710, 0.161, 2.827, 0.132], [0, 0, 0, 0.5, 0, 0, 0]]), "outside"),
        (np.zeros((1, 7)) + [0, 0, 0, -1.0, 0, 1.0, 0], "starts"),
    ],
)
def test_malformed_motions_are_refused_before_moving(world, path, message):
    q = world.q
    with pytest.raises(MotionError, match=message):
        world.execute(Motion(path))
    np.testing.assert_array_equal(world.q, q)
    assert world.audit.steps == 0


def test_events_outside_the_path_are_refused(world):
    with pytest.raises(MotionError, match="index 3"):
        world.execute(Motion(world.q[None], events=(SuctionEvent(3, "attach"),)))
    with pytest.raises(MotionError, match="unknown kind"):
        world.execute(Motion(world.q[None], events=(SuctionEvent(0, "grab"),)))
