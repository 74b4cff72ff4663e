"""The suction arm: inverse kinematics, reachability of the shelf, collisions, camera clearance.

Checks are made with MuJoCo directly (forward kinematics, ``mj_geomDistance``,
``mj_collision``) rather than through :mod:`sims.kinematics`, so that the module is tested
and not trusted.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from jaxrecon.env import SEG_ROBOT, Observation
from sims.instances import InstanceSet, load_instances
from sims.kinematics import (
    RobotContact,
    joint_limits,
    robot_collisions,
    solve_tool_ik,
    tcp_pose,
)
from sims.scene import ARM_JOINTS, Q_HOME, build_mjcf
from sims.world import World

PAPER_INSTANCES = Path(__file__).parents[1].parent / "shared" / "benchmarks" / "paper_instances.json"
INTO_SHELF = np.array([1.0, 0.0, 0.0])
TOL_POS_M = 1e-4
TOL_ANGLE_RAD = 1e-3
# Where the front faces of objects can be: 13 x 36 x 6 = 2,808 targets.
GRID_X = np.round(np.arange(13) * 0.02, 6)
GRID_Y = np.round(-0.35 + np.arange(36) * 0.02, 6)
GRID_Z = np.array([0.04, 0.06, 0.08, 0.10, 0.12, 0.13])


@pytest.fixture(scope="module")
def paper() -> InstanceSet:
    return load_instances(PAPER_INSTANCES)


@pytest.fixture(scope="module")
def model(paper: InstanceSet) -> mujoco.MjModel:
    """The paper's shelf and camera with the robot, no objects."""
    return mujoco.MjModel.from_xml_string(build_mjcf(None, shelf=paper.shelf, camera=paper.camera))


def _arm_qadr(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.jnt_qposadr[model.joint(j).id] for j in ARM_JOINTS])


def _robot_and_shelf_geoms(model: mujoco.MjModel) -> tuple[list[int], list[int]]:
    robot_bodies = {model.body(f"link{i}").id for i in range(8)} | {model.body("tool").id}
    robot = [g for g in range(model.ngeom) if model.geom_bodyid[g] in robot_bodies]
    shelf = [g for g in range(model.ngeom) if model.geom(g).name.startswith("shelf_")]
    return robot, shelf


def _problems(
    model: mujoco.MjModel, data: mujoco.MjData, q: np.ndarray, pos: np.ndarray, axis: np.ndarray
) -> list[str]:
    """Everything wrong with ``q`` as a solution for (pos, axis), checked with MuJoCo directly."""
    lo, hi = model.jnt_range[[model.joint(j).id for j in ARM_JOINTS]].T
    out = []
    if q.shape != (7,) or np.any(q < lo) or np.any(q > hi):
        out.append(f"outside the joint limits: {q}")
    data.qpos[_arm_qadr(model)] = q
    mujoco.mj_kinematics(model, data)
    site = model.site("tcp").id
    err = np.linalg.norm(data.site_xpos[site] - pos)
    ang = np.arccos(np.clip(data.site_xmat[site].reshape(3, 3)[:, 2] @ axis, -1.0, 1.0))
    if err > TOL_POS_M or ang > TOL_ANGLE_RAD:
        out.append(f"tcp off by {err * 1000:.3f} mm, {ang:.2e} rad")
    robot, shelf = _robot_and_shelf_geoms(model)
    fromto = np.zeros(6)
    for g in robot:
        for s in shelf:
            dist = mujoco.mj_geomDistance(model, data, g, s, 0.01, fromto)
            if dist < 0:
                out.append(f"{model.geom(g).name} penetrates {model.geom(s).name} by {-dist * 1000:.1f} mm")
    mujoco.mj_collision(model, data)
    rset = set(robot)
    for c in data.contact[: data.ncon]:
        if c.dist < 0 and c.geom[0] in rset and c.geom[1] in rset:
            out.append(f"self-contact {model.geom(c.geom[0]).name}/{model.geom(c.geom[1]).name}")
    return out


# ----------------------------------------------------------------------------- reachability


def test_every_front_face_target_is_reachable_horizontally_and_collision_free(model: mujoco.MjModel) -> None:
    """All 2,808 grid targets: tool horizontal into the shelf, in tolerance and limits, no contact."""
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    solutions: dict[tuple[int, int, int], np.ndarray] = {}
    failures: list[tuple[float, float, float]] = []
    t0 = time.perf_counter()
    last = Q_HOME
    # Boustrophedon order, so that each target has a solved neighbour to start from.
    for iz in range(len(GRID_Z)):
        ys = range(len(GRID_Y)) if iz % 2 == 0 else reversed(range(len(GRID_Y)))
        for n, iy in enumerate(ys):
            xs = range(len(GRID_X)) if n % 2 == 0 else reversed(range(len(GRID_X)))
            for ix in xs:
                near = [(ix - 1, iy, iz), (ix + 1, iy, iz), (ix, iy - 1, iz), (ix, iy + 1, iz), (ix, iy, iz - 1)]
                seeds = [solutions[k] for k in near if k in solutions] or [last]
                target = np.array([GRID_X[ix], GRID_Y[iy], GRID_Z[iz]])
                q = solve_tool_ik(
                    model,
                    target,
                    INTO_SHELF,
                    np.array(seeds),
                    tol_pos_m=TOL_POS_M,
                    tol_angle_rad=TOL_ANGLE_RAD,
                    restarts=30,
                    rng=rng,
                    collision_free=True,
                )
                if q is None:
                    failures.append(tuple(target))
                    continue
                problems = _problems(model, data, q, target, INTO_SHELF)
                assert not problems, f"target {target}: {problems}"
                solutions[(ix, iy, iz)] = last = q
    elapsed = time.perf_counter() - t0
    total = len(GRID_X) * len(GRID_Y) * len(GRID_Z)
    assert total == 2808
    assert not failures, f"{len(solutions)}/{total} reachable in {elapsed:.1f} s; unreachable: {failures[:20]}"


# ----------------------------------------------------------------------------- IK


@pytest.mark.parametrize(
    "target, axis",
    [
        ((0.10, 0.0, 0.08), (1.0, 0.0, 0.0)),
        ((0.02, -0.30, 0.12), (1.0, 0.0, 0.0)),
        ((-0.10, 0.20, 0.05), (0.6, 0.0, -0.8)),
        ((-0.20, -0.10, -0.05), (0.0, 0.0, -1.0)),
    ],
)
def test_ik_round_trip(model: mujoco.MjModel, target, axis) -> None:
    target, axis = np.array(target), np.array(axis)
    q = solve_tool_ik(model, target, axis, Q_HOME, rng=np.random.default_rng(1))
    assert q is not None and q.shape == (7,)
    lo, hi = joint_limits(model)
    assert np.all(q >= lo) and np.all(q <= hi)
    T = tcp_pose(model, q)
    assert np.linalg.norm(T[:3, 3] - target) <= TOL_POS_M
    assert np.arccos(np.clip(T[:3, 2] @ axis, -1, 1)) <= TOL_ANGLE_RAD
    # The same through raw MuJoCo.
    data = mujoco.MjData(model)
    data.qpos[_arm_qadr(model)] = q
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(data.site("tcp").xpos, T[:3, 3], atol=1e-12)


def test_ik_leaves_roll_free_and_accepts_several_seeds(model: mujoco.MjModel) -> None:
    """Seeds that differ only in the last joint (roll about the tool axis) give different valid solutions."""
    target = np.array([0.10, 0.05, 0.10])
    q_a = solve_tool_ik(model, target, INTO_SHELF, Q_HOME, restarts=30)
    assert q_a is not None
    seed = q_a.copy()
    seed[6] = q_a[6] - 1.0 if q_a[6] > 0 else q_a[6] + 1.0
    q_b = solve_tool_ik(model, target, INTO_SHELF, np.stack([seed, Q_HOME]))
    assert q_b is not None
    assert abs(q_b[6] - q_a[6]) > 0.5  # the roll stayed where the seed put it
    for q in (q_a, q_b):
        T = tcp_pose(model, q)
        assert np.linalg.norm(T[:3, 3] - target) <= TOL_POS_M and T[:3, 2] @ INTO_SHELF > np.cos(TOL_ANGLE_RAD)


def test_unreachable_target_returns_none_within_its_iteration_bound(model, monkeypatch) -> None:
    calls = 0
    kinematics = mujoco.mj_kinematics

    def counting(m, d):
        nonlocal calls
        calls += 1
        kinematics(m, d)

    monkeypatch.setattr(mujoco, "mj_kinematics", counting)
    max_iters, restarts = 40, 5
    q = solve_tool_ik(
        model, [2.0, 0.0, 0.0], INTO_SHELF, Q_HOME, max_iters=max_iters, restarts=restarts, rng=np.random.default_rng(3)
    )
    assert q is None
    assert 0 < calls <= (1 + restarts) * max_iters


def test_collision_free_ik_refuses_a_target_whose_cup_is_in_the_floor(model: mujoco.MjModel) -> None:
    target = np.array([0.10, 0.0, 0.005])  # the cup (radius 18 mm) necessarily cuts into the floor
    q = solve_tool_ik(model, target, INTO_SHELF, Q_HOME, restarts=30)
    assert q is not None, "reachable when collisions are ignored"
    contacts = robot_collisions(model, mujoco.MjData(model), q)
    assert any(c.kind == "shelf" and c.geom1 == "tool_cup" and c.geom2 == "shelf_floor" for c in contacts)
    assert solve_tool_ik(model, target, INTO_SHELF, Q_HOME, restarts=3, collision_free=True) is None


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"target_pos": [0.1, 0.0], "target_axis": [1, 0, 0]}, "target_pos"),
        ({"target_pos": [0.1, 0.0, np.nan], "target_axis": [1, 0, 0]}, "target_pos"),
        ({"target_pos": [0.1, 0.0, 0.1], "target_axis": [[1, 0, 0]]}, "target_axis"),
        ({"target_pos": [0.1, 0.0, 0.1], "target_axis": [0, 0, 0]}, "target_axis"),
        ({"target_pos": [0.1, 0.0, 0.1], "target_axis": [1, 0, 0], "q0": np.zeros(6)}, "q0"),
        ({"target_pos": [0.1, 0.0, 0.1], "target_axis": [1, 0, 0], "q0": np.zeros((2, 2, 7))}, "q0"),
        ({"target_pos": [0.1, 0.0, 0.1], "target_axis": [1, 0, 0], "tol_pos_m": 0.0}, "tol_pos_m"),
    ],
)
def test_ik_rejects_malformed_arguments(model: mujoco.MjModel, kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        solve_tool_ik(model, **kwargs)


# ----------------------------------------------------------------------------- collisions


def test_home_is_free_of_shelf_and_self_contacts(model: mujoco.MjModel, paper: InstanceSet) -> None:
    data = mujoco.MjData(model)
    assert robot_collisions(model, data, Q_HOME) == []
    T_home = tcp_pose(model, Q_HOME)
    assert _problems(model, data, Q_HOME, T_home[:3, 3], T_home[:3, 2]) == []
    world = World(paper.instances[0], shelf=paper.shelf, camera=paper.camera)
    robot_geoms = {world.model.geom(g).name for g in _robot_and_shelf_geoms(world.model)[0]}
    touching = [c for c in world.truth.contacts(min_depth_m=0.0) if c[0] in robot_geoms or c[1] in robot_geoms]
    assert touching == []


def test_robot_collisions_reports_self_contacts_but_honours_the_excludes(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    # Joint 6 at its lower limit folds the hand onto the forearm.
    q = Q_HOME.copy()
    q[5] = joint_limits(model)[0][5]
    contacts = robot_collisions(model, data, q)
    assert all(isinstance(c, RobotContact) and c.dist_m < 0 for c in contacts)
    assert any(c.kind == "self" and {c.geom1, c.geom2} == {"link5_c0", "link7_c0"} for c in contacts)
    # Base and shoulder overlap at every configuration, but that pair is excluded.
    rng = np.random.default_rng(5)
    lo, hi = joint_limits(model)
    g0, g1 = model.geom("link0_c1").id, model.geom("link1_c0").id
    for _ in range(50):
        q = rng.uniform(lo, hi)
        names = {frozenset((c.geom1, c.geom2)) for c in robot_collisions(model, data, q)}
        assert frozenset(("link0_c1", "link1_c0")) not in names
        assert mujoco.mj_geomDistance(model, data, g0, g1, 0.1, np.zeros(6)) < 0


def test_robot_collisions_rejects_a_wrong_shape(model: mujoco.MjModel) -> None:
    with pytest.raises(ValueError, match="q"):
        robot_collisions(model, mujoco.MjData(model), np.zeros(6))


# ----------------------------------------------------------------------------- camera clearance


def _interior_pixels(obs: Observation, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels whose ray (from the camera centre through the pixel centre) crosses the box."""
    K, T = obs.camera.intrinsics, obs.camera.T_world_cam
    v, u = np.mgrid[0 : K.height, 0 : K.width].astype(np.float64)
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1) @ T[:3, :3].T
    origin = T[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (low - origin) / rays, (high - origin) / rays
    t_in = np.nanmax(np.minimum(t1, t2), axis=-1)
    t_out = np.nanmin(np.maximum(t1, t2), axis=-1)
    return t_out > np.maximum(t_in, 0.0)


@pytest.fixture(scope="module")
def world(paper: InstanceSet):
    w = World(paper.instances[0], shelf=paper.shelf, camera=paper.camera)
    yield w
    w.close()


def test_home_pose_covers_no_pixel_of_the_shelf_interior(world: World) -> None:
    world.truth.set_configuration(Q_HOME)
    obs = world.observe()
    assert obs.seg.shape == (world.camera_spec.height, world.camera_spec.width)
    interior = _interior_pixels(obs, world.shelf.interior_low, world.shelf.interior_high)
    # The mask is the shelf opening: a sizeable part of the image, and every object pixel lies in it.
    assert 0.05 * interior.size < interior.sum() < 0.5 * interior.size
    objects = obs.seg >= 0
    assert objects.any() and not np.any(objects & ~interior)
    robot_inside = int(np.sum(interior & (obs.seg == SEG_ROBOT)))
    assert robot_inside == 0, f"the robot at home covers {robot_inside} pixels of the shelf interior"


def test_tool_inside_the_shelf_does_cover_interior_pixels(world: World, model: mujoco.MjModel) -> None:
    q = solve_tool_ik(model, [0.05, 0.0, 0.10], INTO_SHELF, Q_HOME, collision_free=True)
    assert q is not None
    try:
        world.truth.set_configuration(q)
        obs = world.observe()
    finally:
        world.truth.set_configuration(Q_HOME)
    interior = _interior_pixels(obs, world.shelf.interior_low, world.shelf.interior_high)
    assert np.sum(interior & (obs.seg == SEG_ROBOT)) > 20


def test_full_orientation_target_fixes_the_roll():
    """With ``target_rot`` the solver also fixes the roll about the tool axis (a 6-D target)."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(None))
    axis = np.array([1.0, 0.0, 0.0])
    for roll in (0.0, 0.7, -2.0):
        x = np.array([0.0, np.cos(roll), np.sin(roll)])
        rot = np.column_stack([x, np.cross(axis, x), axis])
        q = solve_tool_ik(model, np.array([0.1, 0.05, 0.08]), axis, q0=Q_HOME, target_rot=rot, restarts=30)
        assert q is not None
        T = tcp_pose(model, q)
        np.testing.assert_allclose(T[:3, 3], [0.1, 0.05, 0.08], atol=2e-4)
        assert np.arccos(np.clip((np.trace(T[:3, :3].T @ rot) - 1) / 2, -1, 1)) < 2e-3
    with pytest.raises(ValueError, match="target_rot"):
        solve_tool_ik(model, np.zeros(3), axis, target_rot=np.eye(3))
