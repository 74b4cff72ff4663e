"""The random and greedy baselines (jaxrecon.algorithms.baselines): the greedy's info-gain estimate against hand-made
and brute-force cases, their argument checks and deadline, and short runs in the sims World on a two-object scene
(a box in front of a taller, partly hidden box) with zero ground-truth collisions, only revealed or reconstructed
objects ever moved, and a well-formed result."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

from jaxrecon.algorithms import TIMING_KEYS, AlgorithmResult, baselines, get
from jaxrecon.algorithms.monotone import HIDDEN_TOL_M3
from jaxrecon.env import CameraInfo, CameraIntrinsics
from jaxrecon.perception import order
from jaxrecon.planning.primitives import Planner
from sims.instances import Instance, ObjectSpec
from sims.world import World

FRONT = ObjectSpec("box", (0.06, 0.0, 0.046), 0.0, size=(0.05, 0.05, 0.09))  # slot 0: revealed, in front
BEHIND = ObjectSpec("box", (0.20, 0.03, 0.061), 0.0, size=(0.06, 0.06, 0.12))  # slot 1: partly hidden by it
SCENE = Instance(name="front-behind", n_objects=2, level=1, objects=(FRONT, BEHIND))


# ---------------------------------------------------------------------------------------------- info gain


def pinhole(width: int, height: int) -> CameraInfo:
    """A camera at the world origin looking along +z (OpenCV frame = world frame), f = 4 px."""
    intr = CameraIntrinsics(width, height, 4.0, 4.0, (width - 1) / 2, (height - 1) / 2, 0.01, 10.0)
    return CameraInfo(intr, np.eye(4))


def at(cam: CameraInfo, u: float, v: float, z: float) -> np.ndarray:
    """(1, 3) the world point at depth z seen at pixel (u, v)."""
    i = cam.intrinsics
    return np.array([[(u - i.cx) * z / i.fx, (v - i.cy) * z / i.fy, z]])


def test_revealed_counts_hand_case():
    cam = pinhole(8, 8)
    # Targets at depth 2 on pixels (0,0), (2,0), (4,0), (6,0) of row 0, and one outside the image.
    target = np.vstack([at(cam, u, 0, 2.0) for u in (0, 2, 4, 6)] + [at(cam, 12, 0, 2.0)])
    others = at(cam, 2, 0, 1.0)  # keeps hiding target 1
    # The object hides targets 0 and 1 now; its point at (6, 0) lies behind target 3 (hides nothing); its point
    # in front of the outside target is outside the image too.
    old = np.vstack([at(cam, 0, 0, 1.0), at(cam, 2, 0, 1.0), at(cam, 6, 0, 3.0), at(cam, 12, 0, 1.0)])
    new = [
        at(cam, 0, 0, 1.0),  # back in front of target 0: reveals nothing
        at(cam, 4, 0, 1.0),  # hides target 2, which was visible (costs nothing): reveals target 0
        at(cam, 0, 0, 3.0),  # behind target 0: reveals it
        np.zeros((0, 3)),  # nowhere in view: reveals target 0
        np.vstack([at(cam, 0, 0, 1.0), at(cam, 2, 0, 1.0)]),  # where it was: nothing
        at(cam, 0, 0, 1.998),  # 2 mm in front of target 0, within eps_m: does not hide it
    ]
    got = baselines.revealed_counts(target, others, old, new, cam, block_px=1, eps_m=0.005)
    np.testing.assert_array_equal(got, [0, 1, 1, 1, 0, 1])
    # Blocks of 2 x 2 pixels: a point on pixel (1, 1) shares target 0's block and hides it again.
    got2 = baselines.revealed_counts(target, others, old, [at(cam, 1, 1, 1.0), at(cam, 2, 1, 1.0)], cam, block_px=2)
    np.testing.assert_array_equal(got2, [0, 1])
    assert baselines.revealed_counts(target, others, old, [], cam).shape == (0,)


def test_revealed_counts_matches_a_brute_force_reference():
    cam = pinhole(6, 4)  # not square: rows and columns must not be swapped
    rng = np.random.default_rng(3)

    def cloud(n, z_lo, z_hi):
        pts = [at(cam, rng.integers(-1, 7), rng.integers(-1, 5), rng.uniform(z_lo, z_hi)) for _ in range(n)]
        return np.vstack(pts) if pts else np.zeros((0, 3))

    target, others, old = cloud(60, 1.5, 3.0), cloud(4, 1.0, 2.0), cloud(12, 1.0, 2.0)
    new = [cloud(k, 1.0, 2.5) for k in (0, 3, 8, 15)]
    K = cam.intrinsics.K

    def pixel(p):
        u, v = K[0, 0] * p[0] / p[2] + K[0, 2], K[1, 1] * p[1] / p[2] + K[1, 2]
        c, r = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        return (r, c) if 0 <= c < 6 and 0 <= r < 4 else None

    def hidden(t, occluders):
        pt = pixel(t)
        return pt is not None and any(pixel(o) == pt and o[2] < t[2] - 0.005 for o in occluders)

    want = [
        sum(hidden(t, np.vstack([others, old])) and not hidden(t, np.vstack([others, q])) for t in target) for q in new
    ]
    got = baselines.revealed_counts(target, others, old, new, cam, block_px=1, eps_m=0.005)
    np.testing.assert_array_equal(got, want)
    assert max(want) > 0  # the case is not vacuous


# ---------------------------------------------------------------------------------------------- arguments


@pytest.mark.parametrize("name", ["random", "greedy"])
def test_the_baselines_need_the_number_of_objects(name):
    with pytest.raises(ValueError, match="n_objects"):
        get(name)(None, seed=0, n_objects=None)  # raised before the environment is touched
    with pytest.raises(ValueError, match="n_objects"):
        get(name)(None, seed=0, n_objects=0)


def test_a_past_deadline_stops_before_any_action(paper):
    with World(SCENE, paper.shelf, paper.camera) as world:
        ctx = Planner.create(world, seed=0)
        for name in ("random", "greedy"):
            r = get(name)(world, seed=0, n_objects=2, deadline_s=time.perf_counter() - 1.0, ctx=ctx)
            assert (r.success, r.failure_reason, r.actions, r.n_reconstructed) == (False, "timeout", 0, 0)
        assert world.audit.motions == 0


# ---------------------------------------------------------------------------------------------- runs


def record_moves(world: World, ctx: Planner) -> list:
    """Wrap ``world.execute``: per executed motion, (objects whose true pose changed, the planner's status codes
    when it started)."""
    events = []
    inner = world.execute

    def execute(motion):
        before = world.truth.object_poses()
        codes = np.asarray(order.status_codes(ctx.belief.status)).copy()
        try:
            return inner(motion)
        finally:
            moved = np.flatnonzero(np.abs(world.truth.object_poses() - before).max(axis=(1, 2)) > 1e-9)
            events.append(([int(m) for m in moved], codes))

    world.execute = execute
    return events


def run_in_scene(paper, name: str, budget_s: float, seed: int = 0):
    lines: list[tuple[float, str]] = []
    with World(SCENE, paper.shelf, paper.camera) as world:
        start_poses = world.truth.object_poses()
        ctx = Planner.create(world, seed=seed)
        events = record_moves(world, ctx)
        t0 = time.perf_counter()
        deadline = t0 + budget_s
        r = get(name)(
            world, seed=seed, n_objects=2, deadline_s=deadline, ctx=ctx,
            log=lambda line: lines.append((time.perf_counter(), line)),
        )  # fmt: skip
        t1 = time.perf_counter()
        collisions = list(world.audit.collisions)
        held = world.held
        end_poses = world.truth.object_poses()
        codes = np.asarray(order.status_codes(ctx.belief.status))
    return r, lines, events, collisions, held, (start_poses, end_poses), codes, (deadline, t1)


def check_run(r, lines, events, collisions, held, poses, codes, times):
    """What every baseline run must satisfy, whatever its outcome."""
    assert collisions == [], collisions
    assert held is None
    # Safety: only fully revealed (being reconstructed) or reconstructed objects ever moved.
    for moved, c in events:
        for m in moved:
            assert c[m] in (order.REVEALED, order.RECONSTRUCTED), (m, c[m], [s for _, s in lines])
    # An object that ends away from where it stood was moved, hence reconstructed first.
    start, end = poses
    for m in np.flatnonzero(np.linalg.norm(end[:, :3, 3] - start[:, :3, 3], axis=1) > 0.01):
        assert codes[m] == order.RECONSTRUCTED, m
    # The result is well formed.
    assert isinstance(r, AlgorithmResult)
    assert set(r.timings_s) == set(TIMING_KEYS) and set(r.calls) == set(TIMING_KEYS)
    assert all(v >= 0 for v in r.timings_s.values()) and all(v >= 0 for v in r.calls.values())
    assert 0 <= r.n_reconstructed <= 2 and r.remaining_occluded_m3 >= 0.0
    assert r.success == (r.failure_reason == "")
    actions = [s for _, s in lines[:-1]]
    assert lines[-1][1].startswith("done in")
    ok = [s for s in actions if ": ok" in s]
    assert len(ok) <= r.actions <= len(actions)
    assert r.calls["rearrangement"] == sum(s.startswith("move") for s in actions)
    assert sum(s.startswith("reconstruct(") and ": ok" in s for s in actions) == r.n_reconstructed
    # The deadline: no action started after it (an action's start = its log time minus its duration).
    deadline, t_end = times
    for t, s in lines[:-1]:
        m = re.search(r"\[(\d+\.\d+) s\]$", s)
        assert m, s
        assert t - float(m.group(1)) <= deadline + 0.5, (s, t - deadline)
    if t_end > deadline and not r.success:
        assert r.failure_reason == "timeout", r.failure_reason


def test_greedy_reconstructs_both_objects_by_moving_the_front_one(paper):
    out = run_in_scene(paper, "greedy", budget_s=150.0)
    r, lines, events = out[:3]
    check_run(*out)
    assert r.success, (r.failure_reason, [s for _, s in lines])
    assert r.n_reconstructed == 2 and r.remaining_occluded_m3 <= HIDDEN_TOL_M3
    # It had to move the front box (reconstructed) to reveal the one behind, with a positive estimated gain.
    assert any(0 in moved and c[0] == order.RECONSTRUCTED for moved, c in events)
    moves = [s for _, s in lines if s.startswith("move(0)") and ": ok" in s]
    assert moves and int(re.search(r"gain~(\d+) cm", moves[0]).group(1)) > 0


def test_random_moves_only_what_it_may_and_stops_at_its_deadline(paper):
    out = run_in_scene(paper, "random", budget_s=20.0, seed=1)
    r, lines, events = out[:3]
    check_run(*out)
    assert any(moved for moved, _ in events)  # it acted: the safety checks above were not vacuous
    assert r.success or r.failure_reason == "timeout", r.failure_reason
    # It stopped within one action of the deadline.
    deadline, t_end = out[-1]
    longest = max(float(re.search(r"\[(\d+\.\d+) s\]$", s).group(1)) for _, s in lines[:-1])
    assert t_end <= deadline + longest + 5.0
