"""Motion planning (jaxrecon.planning.motion): an OMPL path home -> pre-grasp and a straight approach,
both densely re-checked free and executed with zero ground-truth collisions; determinism; failures."""

from __future__ import annotations

import numpy as np
import pytest

from jaxrecon.env import Motion
from jaxrecon.perception import volumes
from jaxrecon.perception.belief import PerceptionConfig, init_belief
from jaxrecon.perception.update import perceive
from jaxrecon.planning.collision import BeliefCollisionChecker
from jaxrecon.planning.kinematics import RobotKinematics
from jaxrecon.planning.motion import MAX_JOINT_STEP_RAD, MAX_TCP_STEP_M, MotionPlanner, MotionResult, to_motion
from sims.world import World

# Tool horizontal, pointing into the shelf (+x world): tcp z = +x, tcp y = +y, tcp x = -z.
R_INTO_SHELF = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def front_target(belief, slot: int) -> tuple[float, np.ndarray]:
    """(x of the slot's conservative front face, (3,) the face's centre), world frame."""
    cons = np.asarray(volumes.conservative_in_shelf(belief))[slot]
    opt = np.asarray(volumes.optimistic(belief.models))[slot]
    T = np.asarray(belief.models.T_world_grid[slot], np.float64)
    g = belief.models.grid
    world = g.centres_np() @ T[:3, :3].T + T[:3, 3]
    front = world[cons][:, 0].min() - g.voxel_m / 2
    face = world[opt & (world[..., 0] < front + 0.02)]
    return float(front), np.array([front, face[:, 1].mean(), face[:, 2].mean()])


def pose(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_INTO_SHELF, p
    return T


@pytest.fixture(scope="module")
def scene(paper):
    world = World(paper.get("5-1-1"), paper.shelf, paper.camera)
    belief = perceive(init_belief(PerceptionConfig.for_shelf(world.shelf)), world.observe())
    checker = BeliefCollisionChecker(world.robot, world.shelf).update(belief)
    kin = RobotKinematics(world.robot)
    planner = MotionPlanner(world.robot, checker, kin)
    # A revealed object whose pre-grasp (tcp 5 cm in front of its face) has a free IK solution. The
    # solver returns one solution per call (the nearest to the seed); several random restart sets give
    # several solutions, of which the checker-free one nearest to q_home is taken.
    q_home = world.robot.q_home
    for slot in np.flatnonzero(np.asarray(belief.status.revealed)):
        front, face = front_target(belief, int(slot))
        if not np.all(np.isfinite(face)):  # no optimistic voxels near the conservative front
            continue
        free = []
        for rng_seed in range(8):
            ik = kin.ik(pose(face - [0.05, 0, 0])[None], q_seed=q_home, restarts=20, rng_seed=rng_seed)
            if ik.ok[0] and checker.check(ik.q).free[0]:
                free.append(ik.q[0])
        if free:
            q_pre = min(free, key=lambda q: float(np.linalg.norm(q - q_home)))
            break
    else:
        pytest.fail("no revealed object with a free pre-grasp configuration")
    yield world, belief, checker, kin, planner, int(slot), face, q_pre
    world.close()


def assert_dense(kin, path):
    assert np.max(np.abs(np.diff(path, axis=0))) <= MAX_JOINT_STEP_RAD + 1e-12
    assert np.max(np.linalg.norm(np.diff(kin.fk(path)[:, :3, 3], axis=0), axis=1)) <= MAX_TCP_STEP_M + 1e-9


def test_plan_pregrasp_and_approach_execute_without_collisions(scene):
    world, belief, checker, kin, planner, slot, face, q_pre = scene
    q_home = world.robot.q_home
    res = planner.plan(q_home, q_pre, time_limit_s=2.0, seed=0)
    assert isinstance(res, MotionResult) and res.status == "ok", res.reason
    assert set(res.timings_s) >= {"plan", "simplify", "recheck"}
    np.testing.assert_allclose(res.path[0], q_home)
    np.testing.assert_allclose(res.path[-1], q_pre)
    assert_dense(kin, res.path)
    assert checker.check(res.path).free.all()
    world.execute(to_motion(res.path, label="to pre-grasp"))
    assert world.audit.collisions == []
    # Straight approach to 1 cm from the face, the target exempt for the cup zone.
    checker.update(belief, ignore_slot=slot)
    try:
        T_goal = pose(face - [0.01, 0, 0])
        app = planner.cartesian_path(world.q, T_goal, step_m=0.005)
        assert app.status == "ok", app.reason
        assert_dense(kin, app.path)
        tcp = kin.fk(app.path)[:, :3, 3]
        np.testing.assert_allclose(tcp[-1], T_goal[:3, 3], atol=2e-3)
        d = tcp - tcp[0]
        u = (T_goal[:3, 3] - tcp[0]) / np.linalg.norm(T_goal[:3, 3] - tcp[0])
        assert np.max(np.linalg.norm(d - (d @ u)[:, None] * u, axis=1)) < 2e-3  # a straight line
        motion = to_motion(app.path, label="approach")
        assert isinstance(motion, Motion) and motion.label == "approach"
        world.execute(motion)
        assert world.audit.collisions == []
        # Without the exemption the last waypoints touch the target's clearance: refused.
        checker.update(belief)
        back = planner.cartesian_path(world.q, pose(face - [0.05, 0, 0]))
        assert back.status == "start_invalid"
    finally:
        checker.update(belief)


def test_same_seed_same_path(scene):
    world, _, _, _, planner, _, _, q_pre = scene
    a = planner.plan(world.robot.q_home, q_pre, seed=3)
    b = planner.plan(world.robot.q_home, q_pre, seed=3)
    assert a.ok and b.ok
    np.testing.assert_array_equal(a.path, b.path)


def test_impossible_queries_fail_with_a_status(scene):
    world, belief, checker, kin, planner, slot, face, q_pre = scene
    q_home = world.robot.q_home
    # A goal with the tcp inside the object: the checker reports it colliding.
    ik = kin.ik(pose(face + [0.02, 0, 0])[None], q_seed=q_pre)
    assert ik.ok[0] and not checker.check(ik.q).free[0]
    r = planner.plan(q_home, ik.q[0], seed=0)
    assert r.status == "goal_invalid" and r.path is None and "collision" in r.reason
    r = planner.plan(ik.q[0], q_home, seed=0)
    assert r.status == "start_invalid"
    r = planner.plan(q_home, world.robot.q_high + 0.1)
    assert r.status == "goal_invalid" and "limits" in r.reason
    # A valid goal with no time: a failure status, no attempt. With a tiny limit (RRTConnect gets at least 1 ms),
    # either a checked path or a failure status, never a hang.
    r = planner.plan(q_home, q_pre, time_limit_s=0.0, seed=0)
    assert r.status == "no_path" and r.path is None and r.attempts == 0
    r = planner.plan(q_home, q_pre, time_limit_s=1e-4, seed=0)
    assert (r.status == "ok" and r.path is not None) or (r.status == "no_path" and r.path is None), r.status
    # A cartesian line through the object stops at the re-check.
    checker.update(belief, ignore_slot=slot)
    try:
        start = kin.ik(pose(face - [0.05, 0, 0])[None], q_seed=q_pre).q[0]
        r = planner.cartesian_path(start, pose(face + [0.06, 0, 0]))
        assert r.status in ("recheck_failed", "ik_failed") and r.path is None
    finally:
        checker.update(belief)
    with pytest.raises(ValueError, match="q_start"):
        planner.plan(np.zeros(6), q_home)


def test_densify_keeps_the_waypoints_and_the_step_bounds(scene):
    world, _, checker, kin, planner, _, _, q_pre = scene
    q_home = world.robot.q_home
    swing = q_pre + np.array([1.0, 0, 0, 0, 0, 0, 0])  # the base yaw with the arm reaching out: the tcp moves fast
    path = np.array([q_home, q_pre, swing, swing, q_home])  # a repeated waypoint: a zero-length segment
    dense = planner.densify(path)
    assert_dense(kin, dense)  # by the planner's FK; densify steps by MuJoCo's (the checker's model):
    np.testing.assert_allclose(checker.tcp_positions(dense), kin.fk(dense)[:, :3, 3], rtol=0, atol=1e-6)
    rows = [np.flatnonzero(np.all(dense == q, axis=1)).tolist() for q in path]  # every waypoint, exactly
    assert rows[0] == rows[4] == [0, len(dense) - 1] and 0 < rows[1][0] < rows[2][0]
    assert rows[2] == rows[3] == [rows[2][0], rows[2][0] + 1]  # the zero-length segment: one repeated row
    # The tcp bound, not only the joint bound, sets the count on some segment (FK refined it).
    joint_only = sum(max(1, int(np.ceil(np.max(np.abs(b - a)) / MAX_JOINT_STEP_RAD))) for a, b in zip(path, path[1:]))
    assert len(dense) - 1 > joint_only
    np.testing.assert_array_equal(planner.densify(path[:1]), path[:1])
    with pytest.raises(ValueError, match="path"):
        planner.densify(np.zeros((3, 6)))


class TwoIslands:
    """A checker whose free space is two small joint-space boxes around ``a`` and ``b`` (half width ``r`` rad):
    every path between them leaves free space, so a query between them is impossible."""

    def __init__(self, a, b, r: float = 0.05):
        self.a, self.b, self.r = np.asarray(a), np.asarray(b), r
        self.calls = 0

    def _free(self, qs):
        qs = np.atleast_2d(qs)
        return np.array([np.max(np.abs(q - self.a)) < self.r or np.max(np.abs(q - self.b)) < self.r for q in qs])

    def is_free_fast(self, q) -> bool:
        self.calls += 1
        return bool(self._free(q)[0])

    def check(self, qs):
        from jaxrecon.planning.collision import CollisionReport

        free = self._free(qs)
        return CollisionReport(free=free, shelf_or_self=~free, belief=np.zeros_like(free), held=np.zeros_like(free))


@pytest.mark.parametrize("limit_s", [0.3, 1.0])
def test_an_impossible_goal_fails_within_the_time_limit(scene, limit_s):
    """Start and goal are free but lie in disconnected free components: the planner searches until its time
    limit, then returns "no_path" (it never hangs and never returns a path through blocked space)."""
    import time

    world, _, _, kin, _, _, _, q_pre = scene
    islands = TwoIslands(world.robot.q_home, q_pre)
    planner = MotionPlanner(world.robot, islands, kin)
    t0 = time.perf_counter()
    r = planner.plan(world.robot.q_home, q_pre, time_limit_s=limit_s, seed=3)
    elapsed = time.perf_counter() - t0
    assert r.status == "no_path" and r.path is None, (r.status, r.reason)
    assert islands.calls > 100  # it did search
    assert elapsed < limit_s + 0.5, elapsed  # the limit bounds the whole call, simplification included
    assert r.timings_s["total"] <= elapsed


def test_straight_line_is_taken_only_when_every_waypoint_is_free(scene):
    world, _, checker, kin, planner, _, _, q_pre = scene
    rng = np.random.default_rng(0)
    lo, hi = world.robot.q_low, world.robot.q_high
    free_qs = [q for q in rng.uniform(lo, hi, size=(400, 7)) if checker.is_free(q)][:24]
    assert len(free_qs) >= 12
    outcomes = set()
    for a, b in zip(free_qs[::2], free_qs[1::2]):
        line = planner.straight(a, b)
        oracle = planner.densify(np.vstack([a, b]))
        all_free = bool(np.asarray(checker.check(oracle).free).all())
        assert (line is not None) == all_free
        if line is not None:
            np.testing.assert_array_equal(line, oracle)
            assert_dense(kin, line)
        outcomes.add(line is not None)
    assert outcomes == {True, False}  # both kinds of line among the pairs
    # plan() returns the free straight line without RRTConnect; with try_straight off it plans.
    q_home = world.robot.q_home
    if planner.straight(q_home, q_pre) is not None:
        r = planner.plan(q_home, q_pre, seed=0)
        assert r.ok and r.attempts == 0 and r.timings_s["plan"] == 0.0
        np.testing.assert_array_equal(r.path, planner.densify(np.vstack([q_home, q_pre])))
    rrt = MotionPlanner(world.robot, checker, kin, try_straight=False, via_tries=0).plan(q_home, q_pre, seed=0)
    assert rrt.ok and rrt.attempts >= 1 and rrt.timings_s["straight"] == 0.0 and rrt.timings_s["via"] == 0.0


def test_a_via_path_is_two_lines_every_waypoint_free(scene):
    """Among random free pairs whose straight line is blocked, :meth:`MotionPlanner.via` returns None or the
    densified polyline start -> via -> goal, each waypoint free by the batched check (the oracle), and the same
    path for the same seed; plan() takes it (no RRTConnect) where it exists."""
    world, _, checker, kin, planner, _, _, _ = scene
    rng = np.random.default_rng(1)
    lo, hi = world.robot.q_low, world.robot.q_high
    free_qs = [q for q in rng.uniform(lo, hi, size=(600, 7)) if checker.is_free(q)]
    pairs = [(a, b) for a, b in zip(free_qs[::2], free_qs[1::2]) if planner.straight(a, b) is None][:8]
    assert len(pairs) >= 4
    found = 0
    for k, (a, b) in enumerate(pairs):
        path = planner.via(a, b, seed=k)
        if path is None:
            continue
        found += 1
        assert checker.check(path).free.all()
        assert_dense(kin, path)
        # One corner: the path is densify([a, via, b]) for one of its own waypoints.
        corners = [q for q in path[1:-1] if np.array_equal(planner.densify(np.vstack([a, q, b])), path)]
        assert len(corners) == 1
        np.testing.assert_array_equal(planner.via(a, b, seed=k), path)  # reproducible
        r = planner.plan(a, b, seed=k)
        assert r.ok and r.attempts == 0 and r.timings_s["via"] > 0 and r.timings_s["plan"] == 0.0
        assert checker.check(r.path).free.all()
    assert found >= 2  # vias exist for most blocked pairs
    with pytest.raises(ValueError, match="via_tries"):
        MotionPlanner(world.robot, checker, kin, via_tries=-1)
