"""Batched straight tcp lines by differential IK (jaxrecon.planning.lines), checked against MuJoCo on the robot's
own MJCF and against the per-waypoint acceptance rules (1 mm, 1 degree, joint limits, 5 degree jumps)."""

from __future__ import annotations

import dataclasses
import math

import jax
import mujoco
import numpy as np
import pytest

from jaxrecon.env import RobotInfo, ShapeError
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.planning import lines
from jaxrecon.planning.collision import BeliefCollisionChecker
from jaxrecon.planning.kinematics import POS_TOL_M, ROT_TOL_RAD, RobotKinematics
from jaxrecon.planning.lines import LineResult, LineTracker, chain_fk, chain_jacobian, read_chain
from jaxrecon.planning.motion import MotionPlanner
from sims.scene import RobotPlacement
from sims.world import World

# Tool horizontal, pointing into the shelf: tcp z = +x world, tcp y = +y world, tcp x = -z world.
R_INTO_SHELF = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
MAX_JUMP = math.radians(5.0)


def pose(p, R=R_INTO_SHELF) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


@pytest.fixture(scope="module")
def robot(paper) -> RobotInfo:
    return World(paper.instances[0], shelf=paper.shelf, camera=paper.camera).robot


@pytest.fixture(scope="module")
def kin(robot) -> RobotKinematics:
    return RobotKinematics(robot)


@pytest.fixture(scope="module")
def tracker(kin) -> LineTracker:
    return kin.lines


@pytest.fixture(scope="module")
def extraction(kin):
    """(T0, T1, starts (B, 7)): a 20 cm pull-out line in front of the shelf and IK solutions of its start."""
    T0, T1 = pose([0.05, 0.0, 0.07]), pose([-0.15, 0.0, 0.07])
    seeds = np.random.default_rng(0).uniform(kin.q_low, kin.q_high, (48, 7))
    ik = kin.ik(np.repeat(T0[None], len(seeds), 0), q_seed=seeds, restarts=0, max_iterations=200)
    assert ik.ok.sum() >= 8
    return T0, T1, ik.q[ik.ok]


def mujoco_tcp(robot: RobotInfo, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's world tcp poses (B, 4, 4) and site Jacobians (B, 6, 7) (linear; angular) for configurations (B, 7)."""
    model = mujoco.MjModel.from_xml_string(robot.mjcf)
    data = mujoco.MjData(model)
    qadr = [model.joint(j).qposadr[0] for j in robot.joint_names]
    dadr = [model.joint(j).dofadr[0] for j in robot.joint_names]
    site = model.site("tcp").id
    T, J = np.tile(np.eye(4), (len(q), 1, 1)), np.zeros((len(q), 6, 7))
    jp, jr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for i, qi in enumerate(q):
        data.qpos[qadr] = qi
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jp, jr, site)
        T[i, :3, :3], T[i, :3, 3] = data.site_xmat[site].reshape(3, 3), data.site_xpos[site]
        J[i] = np.concatenate([jp[:, dadr], jr[:, dadr]])
    return T, J


def angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    c = (np.trace(np.swapaxes(R_a, -1, -2) @ R_b, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def check_accepted(robot: RobotInfo, q0: np.ndarray, res: LineResult) -> None:
    """The result's invariants, and every accepted waypoint by MuJoCo FK: within the tolerances and limits, and
    within the jump limit of its predecessor."""
    B, K = res.ok.shape
    assert res.q.shape == (B, K, 7) and res.targets.shape == (B, K, 4, 4)
    assert np.all(np.diff(res.ok.astype(int), axis=1) <= 0)  # once failed, failed to the end
    assert np.array_equal(np.isnan(res.q).any(-1), ~res.ok) and np.array_equal(res.n_ok, res.ok.sum(1))
    q = res.q[res.ok]
    assert np.all(q >= robot.q_low) and np.all(q <= robot.q_high)
    T, _ = mujoco_tcp(robot, q)
    assert np.all(np.linalg.norm(T[:, :3, 3] - res.targets[res.ok][:, :3, 3], axis=1) <= POS_TOL_M + 1e-9)
    assert np.all(angle(T[:, :3, :3], res.targets[res.ok][:, :3, :3]) <= ROT_TOL_RAD + 1e-9)
    prev = np.concatenate([q0[:, None], res.q[:, :-1]], axis=1)[res.ok]
    assert np.all(np.abs(q - prev) <= MAX_JUMP + 1e-12)


# ---------------------------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("placement", [None, RobotPlacement((-0.5, 0.12, -0.45), 0.4)])
def test_chain_fk_matches_mujoco(paper, placement):
    robot = World(paper.instances[0], shelf=paper.shelf, camera=paper.camera, placement=placement).robot
    chain = read_chain(robot)
    np.testing.assert_allclose(chain.T_world_base, robot.T_world_base, atol=1e-9)
    q = np.random.default_rng(3).uniform(robot.q_low, robot.q_high, (64, 7))
    T_mj, J_mj = mujoco_tcp(robot, q)
    np.testing.assert_allclose(chain.fk(q), T_mj, atol=1e-9)  # float64 numpy: the acceptance's FK
    T_eager = np.asarray(chain_fk(chain.A, chain.axis, q))  # float32 JAX, not jitted
    T_jit = np.asarray(LineTracker(robot).fk(q))  # float32 JAX, jitted
    np.testing.assert_allclose(T_eager, T_mj, atol=1e-5)
    np.testing.assert_allclose(T_jit, T_mj, atol=1e-5)
    J = np.stack([np.asarray(chain_jacobian(chain.A, chain.axis, qi)) for qi in q[:8]])
    np.testing.assert_allclose(J, J_mj[:8], atol=1e-5)
    J_jit = np.asarray(jax.jit(chain_jacobian)(chain.A, chain.axis, q[8]))
    np.testing.assert_allclose(J_jit, J_mj[8], atol=1e-5)


def test_read_chain_rejects_a_mismatched_robot(robot):
    with pytest.raises(ValueError, match="joint_names"):
        read_chain(dataclasses.replace(robot, joint_names=robot.joint_names[::-1]))


# ---------------------------------------------------------------------------------------------- tracking


def test_tracked_lines_reach_their_targets(robot, kin, tracker, extraction):
    T0, T1, starts = extraction
    res = tracker.track(starts, T0, T1, 40, keep_orientation=True)
    assert res.ok.shape == (len(starts), 40)
    assert res.complete.sum() >= len(starts) // 2
    check_accepted(robot, starts, res)
    # Independently of the tracker's own FK: pytorch-kinematics float64 on the accepted lines.
    q = res.q[res.complete].reshape(-1, 7)
    T = kin.fk(q)
    tg = res.targets[res.complete].reshape(-1, 4, 4)
    assert np.all(np.linalg.norm(T[:, :3, 3] - tg[:, :3, 3], axis=1) <= POS_TOL_M)
    assert np.all(angle(T[:, :3, :3], tg[:, :3, :3]) <= ROT_TOL_RAD)
    # The waypoints are the line: equally spaced on T0 -> T1 at the fixed rotation.
    s = np.arange(1, 41) / 40
    np.testing.assert_allclose(res.targets[0, :, :3, 3], T0[:3, 3] + s[:, None] * (T1[:3, 3] - T0[:3, 3]))
    np.testing.assert_allclose(res.targets[0, :, :3, :3], np.broadcast_to(T0[:3, :3], (40, 3, 3)), atol=1e-12)


def test_rotation_is_interpolated_geodesically(robot, tracker, extraction):
    T0, _, starts = extraction
    q0 = starts[:4]
    Ts = tracker.chain.fk(q0)
    R_turn = np.array([[math.cos(0.3), -math.sin(0.3), 0.0], [math.sin(0.3), math.cos(0.3), 0.0], [0.0, 0.0, 1.0]])
    T1 = Ts.copy()
    T1[:, :3, :3] = R_turn @ Ts[:, :3, :3]  # yaw by 0.3 rad about world z, in place
    T1[:, 2, 3] += 0.03
    res = tracker.track(q0, None, T1, 12)
    check_accepted(robot, q0, res)
    assert res.complete.any()
    # Equal rotation steps about a fixed axis, ending at T1's rotation.
    steps = angle(res.targets[:, :-1, :3, :3], res.targets[:, 1:, :3, :3])
    np.testing.assert_allclose(steps, 0.3 / 12, atol=1e-9)
    np.testing.assert_allclose(res.targets[:, -1], T1, atol=1e-12)


def test_a_line_through_an_unreachable_target_fails_where_it_breaks(robot, kin, tracker, extraction):
    T0, _, starts = extraction
    q0 = starts[:1]
    far = pose([0.9, 0.0, 0.07])  # 1.6 m from the shoulder: beyond the arm's reach
    n = 170  # 5 mm waypoints
    res = tracker.track(q0, T0, far, n, keep_orientation=True)
    assert not res.complete[0]
    k = int(res.n_ok[0])
    check_accepted(robot, q0, res)
    # The start of the line is well inside the workspace and is tracked; nothing beyond the reach is accepted.
    # Joint origins (and the tcp) at q = 0; joint 2's origin is on joint 1's axis, fixed in the world. The tcp is
    # never farther from it than the sum of the segment lengths from there on.
    A = tracker.chain.A
    origins = np.array([np.linalg.multi_dot(list(A[: i + 1]) + [np.eye(4)])[:3, 3] for i in range(8)])
    reach = np.sum(np.linalg.norm(np.diff(origins[1:], axis=0), axis=1))
    beyond = np.linalg.norm(res.targets[0, :, :3, 3] - origins[1], axis=1) > reach
    assert beyond.any() and not res.ok[0, beyond].any()
    assert 10 <= k < int(np.argmax(beyond))
    # The first failed waypoint really breaks a rule (by float64 FK), so the line was cut where it breaks.
    broken = res.pos_err_m[0, k] > POS_TOL_M or res.rot_err_rad[0, k] > ROT_TOL_RAD or res.jump_rad[0, k] > MAX_JUMP
    assert broken
    # The old per-waypoint IK (pytorch-kinematics' solver, which cartesian lines used before this tracker), seeded by
    # the last accepted configuration, does not continue the line there either.
    old = RobotKinematics(robot, solver="torch").ik(res.targets[0, k][None], q_seed=res.q[0, k - 1], restarts=0)
    assert not (old.ok[0] and np.max(np.abs(old.q[0] - res.q[0, k - 1])) <= MAX_JUMP)
    # A batch: the unreachable line does not disturb the others, and padding does not change any line.
    both = tracker.track(np.concatenate([starts[:3], q0]), T0, np.stack([pose([-0.15, 0, 0.07])] * 3 + [far]), n)
    alone = tracker.track(starts[:3], T0, pose([-0.15, 0, 0.07]), n)
    np.testing.assert_array_equal(both.ok[:3], alone.ok)
    np.testing.assert_allclose(both.q[:3], alone.q, atol=1e-5)
    assert both.n_ok[3] == k


def test_jump_limit_and_tolerances_are_enforced(robot, tracker, extraction):
    T0, T1, starts = extraction
    ref = tracker.track(starts, T0, T1, 40, keep_orientation=True)
    q0 = starts[ref.complete][:2]
    assert len(q0) == 2
    tight = tracker.track(q0, T0, T1, 40, keep_orientation=True, max_jump_rad=1e-3)
    assert not tight.ok.any()  # each 5 mm step moves some joint by more than 1 mrad
    assert np.all(tight.jump_rad[:, 0] > 1e-3)
    # A start that is off the line's start by 2 mm: the first waypoint is still reached (the line starts at T0).
    res = tracker.track(q0, T0 @ pose([0.0, 0.0, 0.002], np.eye(3)), T1, 40, keep_orientation=True)
    check_accepted(robot, q0, res)


def test_bad_arguments_raise_typed_errors(tracker, extraction):
    T0, T1, starts = extraction
    with pytest.raises(ShapeError, match="q_start"):
        tracker.track(starts[0], T0, T1, 4)
    with pytest.raises(ShapeError, match="q_start"):
        tracker.track(starts[:, :6], T0, T1, 4)
    with pytest.raises(ShapeError, match="q_start"):
        tracker.track(np.full((2, 7), np.nan), T0, T1, 4)
    with pytest.raises(ShapeError, match="T0"):
        tracker.track(starts, T0[:3], T1, 4)
    with pytest.raises(ShapeError, match="T1"):
        tracker.track(starts, T0, np.stack([T1] * (len(starts) + 1)), 4)
    skewed = T1.copy()
    skewed[:3, :3] *= 2.0
    with pytest.raises(ShapeError, match="T1"):
        tracker.track(starts, T0, skewed, 4)
    tracker.track(starts[:1], T0, skewed, 4, keep_orientation=True)  # T1's rotation is not used then
    with pytest.raises(ShapeError, match="q"):
        tracker.fk(np.zeros(7))
    with pytest.raises(ValueError, match="n_waypoints"):
        tracker.track(starts, T0, T1, 0)
    with pytest.raises(ValueError, match="max_jump_rad"):
        tracker.track(starts, T0, T1, 4, max_jump_rad=0.0)


def test_batches_are_padded_to_powers_of_two(tracker, extraction):
    assert [lines._bucket(n) for n in (1, 2, 3, 5, 160, 256, 257)] == [1, 2, 4, 8, 256, 256, 512]
    # Line lengths that are not multiples of the chunk give the same waypoints as tracked in one piece.
    T0, T1, starts = extraction
    for K in (1, lines._CHUNK - 1, lines._CHUNK, lines._CHUNK + 1, 3 * lines._CHUNK):
        res = tracker.track(starts[:3], T0, T1, K, keep_orientation=True)
        assert res.q.shape == (3, K, 7) and res.ok.shape == (3, K)
        np.testing.assert_allclose(res.targets[:, -1], np.broadcast_to(T1, (3, 4, 4)), atol=1e-12)


# ---------------------------------------------------------------------------------------------- cartesian_path


def test_cartesian_path_uses_the_tracker(paper, robot, kin):
    world = World(paper.instances[0], shelf=paper.shelf, camera=paper.camera)
    checker = BeliefCollisionChecker(world.robot, world.shelf).update(
        init_belief(PerceptionConfig.for_shelf(world.shelf))
    )
    planner = MotionPlanner(robot, checker, kin)
    T0, T1 = pose([-0.05, 0.0, 0.07]), pose([-0.2, 0.0, 0.07])  # in front of the (unobserved) shelf
    seeds = np.random.default_rng(0).uniform(kin.q_low, kin.q_high, (48, 7))
    ik = kin.ik(np.repeat(T0[None], len(seeds), 0), q_seed=seeds, restarts=0, max_iterations=200)
    starts = ik.q[ik.ok][np.asarray(checker.check(ik.q[ik.ok]).free)]
    results = [planner.cartesian_path(q0, T1, step_m=0.005) for q0 in starts]
    assert all(r.status in ("ok", "ik_failed", "recheck_failed") for r in results)
    ok = [(q0, r) for q0, r in zip(starts, results) if r.ok]
    assert ok, [r.reason for r in results]
    q0, r = ok[0]
    assert set(r.timings_s) >= {"ik", "recheck", "total"}
    np.testing.assert_allclose(r.path[0], q0)
    assert checker.check(r.path).free.all()
    tcp = kin.fk(r.path)[:, :3, 3]
    p0 = kin.fk(q0[None])[0, :3, 3]
    np.testing.assert_allclose(tcp[-1], T1[:3, 3], atol=POS_TOL_M)
    u = (T1[:3, 3] - p0) / np.linalg.norm(T1[:3, 3] - p0)
    d = tcp - p0
    assert np.max(np.linalg.norm(d - (d @ u)[:, None] * u, axis=1)) < 2e-3  # a straight line
    assert np.max(np.abs(np.diff(r.path, axis=0))) <= planner.max_joint_step_rad + 1e-12
    # Into the shelf and beyond the arm's reach: IK fails at the tracker's first failed waypoint, before any check.
    far = pose([0.9, 0.0, 0.07])
    n = math.ceil(np.linalg.norm(far[:3, 3] - p0) / 0.005)
    line = kin.lines.track(q0[None], None, far, n, keep_orientation=True)
    bad = planner.cartesian_path(q0, far, step_m=0.005)
    assert bad.status == "ik_failed" and bad.path is None
    assert f"at waypoint {int(line.n_ok[0]) + 1} of {n}" in bad.reason
    world.close()
