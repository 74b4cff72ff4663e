"""Batched FK/IK of the tcp (jaxrecon.planning.kinematics), checked against MuJoCo on the robot's own MJCF."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from jaxrecon.env import RobotInfo
from jaxrecon.planning import kinematics
from jaxrecon.planning.kinematics import POS_TOL_M, ROT_TOL_RAD, IKResult, RobotKinematics
from sims.scene import RobotPlacement
from sims.world import World

INTO_SHELF = np.array([1.0, 0.0, 0.0])
# Tool horizontal, pointing into the shelf: tcp z = +x world, tcp y = +y world, tcp x = -z world.
R_INTO_SHELF = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


@pytest.fixture(scope="module")
def robot(paper) -> RobotInfo:
    return World(paper.instances[0], shelf=paper.shelf, camera=paper.camera).robot


@pytest.fixture(scope="module", params=kinematics.SOLVERS)
def kin(robot: RobotInfo, request) -> RobotKinematics:
    """Each IK solver in turn (the tests below hold for both)."""
    return RobotKinematics(robot, solver=request.param)


@pytest.fixture(scope="module")
def torch_kin(robot: RobotInfo) -> RobotKinematics:
    """The pytorch-kinematics solver (whose options the fallback tests change)."""
    return RobotKinematics(robot, solver="torch")


def mujoco_tcp(robot: RobotInfo, q: np.ndarray) -> np.ndarray:
    """(B, 4, 4) world poses of the tcp site by MuJoCo on ``robot.mjcf`` for configurations (B, 7)."""
    model = mujoco.MjModel.from_xml_string(robot.mjcf)
    data = mujoco.MjData(model)
    qadr = [model.joint(j).qposadr[0] for j in robot.joint_names]
    out = np.tile(np.eye(4), (len(q), 1, 1))
    for i, qi in enumerate(q):
        data.qpos[qadr] = qi
        mujoco.mj_kinematics(model, data)
        out[i, :3, :3] = data.site("tcp").xmat.reshape(3, 3)
        out[i, :3, 3] = data.site("tcp").xpos
    return out


def shelf_targets(n: int, seed: int) -> np.ndarray:
    """(n, 4, 4) tcp poses on the shelf's front-face region, tool horizontal into the shelf."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R_INTO_SHELF
    T[:, :3, 3] = np.stack([rng.uniform(0.0, 0.24, n), rng.uniform(-0.35, 0.35, n), rng.uniform(0.04, 0.13, n)], 1)
    return T


def angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    c = (np.trace(np.swapaxes(R_a, -1, -2) @ R_b, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def check_solutions(robot: RobotInfo, res: IKResult, T: np.ndarray) -> None:
    """Every ok row is within limits and reaches its target by MuJoCo FK; every other row is NaN."""
    assert res.q.shape == (len(T), 7) and res.ok.shape == res.pos_err_m.shape == res.rot_err_rad.shape == (len(T),)
    assert np.all(np.isnan(res.q[~res.ok]))
    q = res.q[res.ok]
    assert np.all(q >= robot.q_low) and np.all(q <= robot.q_high)
    Tm = mujoco_tcp(robot, q)
    assert np.all(np.linalg.norm(Tm[:, :3, 3] - T[res.ok, :3, 3], axis=1) <= POS_TOL_M + 1e-6)
    assert np.all(angle(Tm[:, :3, :3], T[res.ok, :3, :3]) <= ROT_TOL_RAD + 1e-6)


@pytest.mark.parametrize("placement", [None, RobotPlacement((-0.5, 0.12, -0.45), 0.4)])
def test_fk_matches_mujoco_in_the_world_frame(paper, placement):
    robot = World(paper.instances[0], shelf=paper.shelf, camera=paper.camera, placement=placement).robot
    kin = RobotKinematics(robot)
    q = np.random.default_rng(3).uniform(robot.q_low, robot.q_high, (64, 7))
    T = kin.fk(q)
    assert T.shape == (64, 4, 4)
    np.testing.assert_allclose(T, mujoco_tcp(robot, q), atol=1e-5)
    np.testing.assert_allclose(kin.T_world_base, robot.T_world_base, atol=1e-9)


def test_ik_round_trip_on_shelf_targets(robot, kin):
    T = shelf_targets(120, seed=0)
    res = kin.ik(T, restarts=10)
    assert res.ok.mean() >= 0.97, res.ok.mean()
    check_solutions(robot, res, T)


def test_ik_prefers_the_seed_and_takes_per_target_seeds(robot, kin):
    q0 = np.random.default_rng(5).uniform(robot.q_low + 0.3, robot.q_high - 0.3, (6, 7))
    T = kin.fk(q0)
    res = kin.ik(T, q0, restarts=4)
    assert res.ok.all()
    check_solutions(robot, res, T)
    assert np.all(np.linalg.norm(res.q - q0, axis=1) < 1e-3)


def test_unreachable_target_is_reported_not_raised(robot, kin):
    T = shelf_targets(2, seed=1)
    T[1, :3, 3] += [2.0, 0.0, 0.0]  # 2 m beyond the shelf front: far out of reach
    res = kin.ik(T, robot.q_home, restarts=4)
    assert res.ok.tolist() == [True, False]
    assert np.all(np.isnan(res.q[1])) and res.pos_err_m[1] > 0.5
    check_solutions(robot, res, T)


def test_ik_is_deterministic(kin):
    T = shelf_targets(20, seed=2)
    a, b = kin.ik(T, restarts=5, rng_seed=7), kin.ik(T, restarts=5, rng_seed=7)
    np.testing.assert_array_equal(a.ok, b.ok)
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.pos_err_m, b.pos_err_m)


def test_ik_takes_explicit_random_starts(robot, kin):
    """``starts`` replaces the draw from ``rng_seed`` (``random_starts`` is that draw), so a subset of targets can
    get the starts it has in a larger batch."""
    T = shelf_targets(12, seed=4)
    starts = kin.random_starts(12, 3, rng_seed=9)
    assert starts.shape == (12, 3, 7) and np.all((starts >= robot.q_low) & (starts <= robot.q_high))
    a, b = kin.ik(T, robot.q_home, restarts=3, rng_seed=9), kin.ik(T, robot.q_home, restarts=3, starts=starts)
    np.testing.assert_array_equal(a.ok, b.ok)
    np.testing.assert_array_equal(a.q, b.q)
    rows = np.array([7, 2, 11])
    sub = kin.ik(T[rows], robot.q_home, restarts=3, starts=starts[rows])
    check_solutions(robot, sub, T[rows])
    with pytest.raises(ValueError, match="starts"):
        kin.ik(T, robot.q_home, restarts=2, starts=starts)


def test_ik_axis_leaves_the_roll_free(robot, kin):
    p = shelf_targets(40, seed=3)[:, :3, 3]
    res = kin.ik_axis(p, INTO_SHELF, robot.q_home)
    assert res.ok.mean() >= 0.97, res.ok.mean()
    q = res.q[res.ok]
    assert np.all(q >= robot.q_low) and np.all(q <= robot.q_high)
    Tm = mujoco_tcp(robot, q)
    assert np.all(np.linalg.norm(Tm[:, :3, 3] - p[res.ok], axis=1) <= POS_TOL_M + 1e-6)
    assert np.all(np.arccos(np.clip(Tm[:, :3, 2] @ INTO_SHELF, -1, 1)) <= ROT_TOL_RAD + 1e-6)
    assert np.all(res.rot_err_rad[res.ok] <= ROT_TOL_RAD)
    far = kin.ik_axis(p[:1] + [2.0, 0.0, 0.0], np.tile(INTO_SHELF, (1, 1)))
    assert not far.ok[0] and np.all(np.isnan(far.q[0]))


def test_empty_batch(kin):
    res = kin.ik(np.zeros((0, 4, 4)))
    assert res.q.shape == (0, 7) and res.ok.shape == (0,)


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda k: k.fk(np.zeros(7)), "q"),
        (lambda k: k.fk(np.zeros((2, 6))), "q"),
        (lambda k: k.ik(np.eye(4)), "T_world_tcp_targets"),
        (lambda k: k.ik(np.full((1, 4, 4), np.nan)), "T_world_tcp_targets"),
        (lambda k: k.ik(2.0 * np.eye(4)[None]), "T_world_tcp_targets"),
        (lambda k: k.ik(np.eye(4)[None], np.zeros(6)), "q_seed"),
        (lambda k: k.ik(np.eye(4)[None], np.zeros((2, 7))), "q_seed"),
        (lambda k: k.ik(np.eye(4)[None], restarts=0), "restarts"),
        (lambda k: k.ik_axis(np.zeros((2, 2)), INTO_SHELF), "positions"),
        (lambda k: k.ik_axis(np.zeros((2, 3)), np.zeros((3, 3))), "axis"),
        (lambda k: k.ik_axis(np.zeros((2, 3)), np.zeros(3)), "axis"),
    ],
)
def test_bad_arguments_raise_value_errors_naming_them(kin, call, name):
    with pytest.raises(ValueError, match=name):
        call(kin)


@pytest.fixture
def crippled_first_pass(monkeypatch):
    """First-pass solver options that leave (almost) every target unsolved: all of them go to the fallback."""
    monkeypatch.setattr(kinematics, "SOLVER_OPTIONS", {**kinematics.SOLVER_OPTIONS, "lm_damping": 1e4})


def test_fallback_pass_solves_what_the_first_pass_leaves(robot, torch_kin, crippled_first_pass, monkeypatch):
    kin = torch_kin
    T = shelf_targets(30, seed=4)
    res = kin.ik(T, robot.q_home, restarts=10)
    assert res.ok.mean() >= 0.97, res.ok.mean()
    check_solutions(robot, res, T)
    p = T[:8, :3, 3]
    axis_res = kin.ik_axis(p, INTO_SHELF, robot.q_home)
    assert axis_res.ok.all()
    Tm = mujoco_tcp(robot, axis_res.q)
    assert np.all(np.linalg.norm(Tm[:, :3, 3] - p, axis=1) <= POS_TOL_M + 1e-6)
    monkeypatch.setattr(kinematics, "FALLBACK_OPTIONS", None)  # the first pass alone does fail
    assert kin.ik(T, robot.q_home, restarts=10).ok.mean() < 0.5
    assert kin.ik_axis(p, INTO_SHELF, robot.q_home).ok.mean() < 0.5


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_passes_solve_every_target_the_robust_options_alone_solve(robot, torch_kin, monkeypatch, seed):
    """The fast first pass plus the fallback solve at least the targets that pytorch-kinematics' robust
    options (the fallback's, run on every target) solve, on fixed target and restart sets."""
    kin = torch_kin
    T = shelf_targets(60, seed=seed)
    two = kin.ik(T, robot.q_home, restarts=3, rng_seed=seed)
    monkeypatch.setattr(kinematics, "SOLVER_OPTIONS", kinematics.FALLBACK_OPTIONS)
    monkeypatch.setattr(kinematics, "FALLBACK_OPTIONS", None)
    one = kin.ik(T, robot.q_home, restarts=3, rng_seed=seed)
    assert np.all(two.ok[one.ok]), np.flatnonzero(one.ok & ~two.ok)
    check_solutions(robot, two, T)


def test_float64_solver_agrees(robot):
    kin64 = RobotKinematics(robot, solver_dtype=torch.float64, solver="torch")
    assert kin64._solver_chain is kin64.chain
    T = shelf_targets(40, seed=5)
    res = kin64.ik(T, robot.q_home)
    assert res.ok.mean() >= 0.97, res.ok.mean()
    check_solutions(robot, res, T)


def test_jax_solver_solves_what_the_torch_solver_solves_nearly_as_often(robot):
    """On reachable poses (FK of random configurations) from the same random starts, the JAX solver's two passes
    solve at least 95 % of what pytorch-kinematics' two passes solve, and unknown solvers are refused."""
    rng = np.random.default_rng(7)
    by = {}
    T = mujoco_tcp(robot, rng.uniform(robot.q_low, robot.q_high, (48, 7)))
    for solver in kinematics.SOLVERS:
        kin = RobotKinematics(robot, solver=solver)
        res = kin.ik(T, robot.q_home, restarts=3, rng_seed=2)
        check_solutions(robot, res, T)
        by[solver] = res.ok
    assert by["torch"].mean() > 0.5
    assert by["jax"].mean() >= 0.95 * by["torch"].mean(), (by["jax"].mean(), by["torch"].mean())
    with pytest.raises(ValueError, match="solver"):
        RobotKinematics(robot, solver="scipy")
