"""``reconstruct(i)`` (grasp, lift, extract, sense at info-gain-chosen poses, put back). See
:mod:`jaxrecon.planning.primitives` for the safety rules and :mod:`jaxrecon.planning.grasping` for the pick and
the put-back."""

from __future__ import annotations

import dataclasses
import time

import jax.numpy as jnp
import numpy as np

from jaxrecon.camera import Camera
from jaxrecon.perception import order
from jaxrecon.planning.condition import condition_note
from jaxrecon.planning.grasping import GraspConfig, pick, put_back, recovery_note
from jaxrecon.planning.infogain import capacity_for, info_gain_batch, sample_sensing_poses
from jaxrecon.planning.primitives import (
    Planner,
    PrimitiveResult,
    extraction_problem,
    grasp_point,
    refusal,
    unseen_surface_count,
    with_grasp_cuts,
)

#: Where the held object's grid centre goes for sensing, metres (world): in front of the opening and to one side,
#: y mirrored to the side away from the object's place (:func:`sensing_centre`). In front of the paper's camera
#: (at y = 0, looking in along +x) a held object hides part of the shelf; at y = 0 that shadow covers the middle
#: of the shelf, so an object taken from there would hide its own former place (and what stands behind it)
#: from every view.
SENSING_CENTRE = (-0.25, 0.2, 0.16)
#: Where ``ReconstructConfig.fail_after`` may inject a failure (testing the recovery).
FAIL_POINTS = ("", "attach", "extraction", "sensing")


@dataclasses.dataclass(frozen=True)
class ReconstructConfig(GraspConfig):
    """The pick's distances (:class:`GraspConfig`) and the sensing phase's budget."""

    candidates: int = 256
    #: At most this many sensing poses. What stays unseen stays in the object's volume for good (its plausible
    #: volume, which every later placement and check uses): on a crowded shelf a few centimetres of unseen back
    #: can leave a large object no placement at all (ycb-8-3's cracker box, 4 cm deep behind its back face after
    #: 4 poses and a 25 % stop), so sensing goes on longer than the information gain alone would ask.
    max_waypoints: int = 8
    #: Sensing stops when the unseen surface (primitives.unseen_surface_count) is at most this fraction of
    #: what it was after the extraction, or at most ``unseen_voxels``. Not 0: the face under the cup and
    #: the tool's shadow stay unseen while the object is held.
    unseen_fraction: float = 0.05
    unseen_voxels: int = 40
    tries_per_waypoint: int = 3
    #: IK (and the collision check) runs on the candidates in batches of this many, best info gain first, until a
    #: batch holds a free solution (at most all ``candidates``): the same choice as solving all of them, the
    #: highest-gain candidate with a free IK solution, for a fraction of the IK.
    ik_candidates: int = 32
    sensing_centre: tuple = SENSING_CENTRE
    #: Testing only: fail on purpose right after this phase (one of ``FAIL_POINTS``; "" never), which exercises
    #: the recovery (the object is put back).
    fail_after: str = ""

    def __post_init__(self):
        if self.fail_after not in FAIL_POINTS:
            raise ValueError(f"fail_after: expected one of {FAIL_POINTS}, got {self.fail_after!r}")
        if self.ik_candidates < 1:
            raise ValueError(f"ik_candidates: must be >= 1, got {self.ik_candidates}")


def _done(ctx: Planner, status: str, reason: str, t0: float, **details) -> PrimitiveResult:
    timings = dict(ctx.timings_s)
    timings["total"] = time.perf_counter() - t0
    return PrimitiveResult(status, reason, ctx.belief, timings, ctx.motions, details, dict(ctx.calls))


def _reset(ctx: Planner) -> None:
    ctx.timings_s = {k: 0.0 for k in ctx.timings_s}
    ctx.calls = {k: 0 for k in ctx.calls}
    ctx.motions = 0


def holding(ctx: Planner) -> str:
    """Why no primitive may start now ("" if none): the robot holds an object (a recovery that failed). Every
    primitive plans with nothing held, so it refuses instead."""
    if ctx.held_slot is not None:
        return f"the robot holds object {ctx.held_slot}"
    return ""


def sensing_centre(cfg: ReconstructConfig, y_object_m: float) -> np.ndarray:
    """(3,) ``cfg.sensing_centre`` with its y on the side away from ``y_object_m`` (the object's place; y = 0
    counts as positive), metres, world frame."""
    c = np.asarray(cfg.sensing_centre, np.float64).copy()
    c[1] = -abs(c[1]) if y_object_m >= 0 else abs(c[1])
    return c


def _sensing_pose(ctx: Planner, i: int, cfg: ReconstructConfig, centre) -> tuple[np.ndarray | None, str, int]:
    """(path to the best reachable, collision-free candidate by info gain, why not, its gain).

    The info gain of every candidate comes first (one batched call); IK and the collision check then run on the
    candidates in order of decreasing gain (ties: sampling order), ``cfg.ik_candidates`` at a time, and the
    first ``cfg.tries_per_waypoint`` free ones in that order are planned to until a plan is found. The IK's
    random starts are drawn for all candidates from one seed (one draw from ``ctx.rng``), each batch taking its
    candidates' rows: a candidate starts where it would in one IK batch of all of them."""
    b, kin = ctx.belief, ctx.kin
    q = ctx.q()
    T_grid_now = kin.fk(q[None])[0] @ ctx.T_tcp_grid
    with ctx.timed("pose_generation"):
        cands = np.asarray(
            sample_sensing_poses(ctx.split_key(), cfg.candidates, T_grid_now, jnp.asarray(centre, jnp.float32)),
            np.float64,
        )
        for T in cands:  # re-orthonormalise the float32 rotations for IK
            u, _, vt = np.linalg.svd(T[:3, :3])
            T[:3, :3] = u @ vt
        T_tcp = cands @ np.linalg.inv(ctx.T_tcp_grid)
    m = b.models
    with ctx.timed("info_gain"):
        gains = np.asarray(
            info_gain_batch(
                m.tsdf[i], m.weight[i], m.grid, Camera.from_info(ctx.env.camera), jnp.asarray(cands, jnp.float32),
                capacity=capacity_for(m.tsdf[i], m.weight[i]),
            )
        )  # fmt: skip
    by_gain = np.argsort(-gains, kind="stable")
    restarts = 2
    starts = kin.random_starts(len(cands), restarts, int(ctx.rng.integers(1 << 30)))
    n_ik = n_free = tries = 0
    reason = ""
    for start in range(0, len(by_gain), cfg.ik_candidates):
        idx = by_gain[start : start + cfg.ik_candidates]
        with ctx.timed("ik"):
            ik = kin.ik(T_tcp[idx], q_seed=q, restarts=restarts, starts=starts[idx])
        ok = np.asarray(ik.ok)
        with ctx.timed("pose_generation"):
            free = np.zeros(len(idx), bool)
            if ok.any():
                free[ok] = ctx.checker.check(ik.q[ok]).free
        n_ik, n_free = n_ik + int(ok.sum()), n_free + int(free.sum())
        for k in np.flatnonzero(free)[: max(0, cfg.tries_per_waypoint - tries)]:  # by decreasing gain
            tries += 1
            path, reason = ctx.plan(ik.q[k], "to sensing pose")
            if path is not None:
                return path, "", int(gains[idx[k]])
        if n_free and tries >= cfg.tries_per_waypoint:
            break
    if n_free == 0:
        return None, f"none of {len(cands)} sensing candidates has a free IK solution ({n_ik} IK)", 0
    return None, reason, 0


def reconstruct(ctx: Planner, i: int, cfg: ReconstructConfig = ReconstructConfig()) -> PrimitiveResult:
    """Grasp object ``i``, extract it, sense it from info-gain-chosen poses, put it back exactly, retreat, home.

    Refused before anything moves when ``i`` may not be touched (:func:`primitives.refusal`) or when its extraction
    sweep meets something; for a general shape the sweep includes the space it may fill where the extraction
    condition is not shown (:func:`condition.possible_hidden`), and the reason then says so
    (:func:`condition.condition_note`).

    Any failure after the attach puts the object back first (:func:`grasping.put_back`); the result's reason
    says whether that worked and ``details["still_held"]`` whether the robot still holds it.
    """
    t0 = time.perf_counter()
    _reset(ctx)
    i = int(i)
    why = holding(ctx) or refusal(ctx.belief, i)
    if not why:
        if grasp_point(ctx.belief, i) is None:
            why = f"object {i} has no observed surface"
        else:  # the pull-out sweep of the volume it will carry (with the size prior)
            b_cut = with_grasp_cuts(ctx.belief, i, cfg.assumed_max_depth_m)
            why = extraction_problem(b_cut, i, cfg.lift_m, ctx.floor_band_m)
            note = condition_note(b_cut, i, ctx.floor_band_m) if why else ""
            why = f"{note}: {why}" if note else why
    if why:
        return _done(ctx, "refused", why, t0)
    centre = sensing_centre(cfg, float(grasp_point(ctx.belief, i)[1]))
    p, why = pick(ctx, i, cfg, fail_after_attach=cfg.fail_after == "attach", sweep_checked=True)
    if p is None:
        return _done(ctx, "failed", why + settle(ctx), t0, still_held=ctx.held_slot is not None)
    history: list[int] = []

    def fail(reason: str, **details) -> PrimitiveResult:
        """Put the object back if possible, then home; "failed" with the reason either way."""
        note = recovery_note(put_back(ctx, p, cfg)) + settle(ctx)
        return _done(
            ctx, "failed", f"{reason}; {note}", t0, still_held=ctx.held_slot is not None, unseen=history, **details
        )

    if cfg.fail_after == "extraction":
        return fail("injected failure after the extraction")
    ctx.sense()
    unseen0 = unseen_surface_count(ctx.belief, i)
    target = max(cfg.unseen_voxels, int(cfg.unseen_fraction * unseen0))
    history.append(unseen0)
    gains = []
    for _ in range(cfg.max_waypoints):
        if history[-1] <= target:
            break
        ctx.checker.update(ctx.belief, held_slot=i, T_tcp_grid=ctx.T_tcp_grid)
        path, why, gain = _sensing_pose(ctx, i, cfg, centre)
        if path is None:
            break
        why = ctx.execute(path, f"sense {i}")
        if why:
            return fail(why)
        ctx.sense()
        gains.append(gain)
        history.append(unseen_surface_count(ctx.belief, i))
        if cfg.fail_after == "sensing":
            return fail("injected failure after a sensing move")
    # Back to the post-extraction pose, then along the extraction and the lift reversed (re-checked), detach.
    why = put_back(ctx, p, cfg)
    if why:
        return _done(ctx, "failed", why, t0, unseen=history, still_held=ctx.held_slot is not None)
    why = go_home(ctx)
    if why:
        return _done(ctx, "failed", why, t0, unseen=history)
    ctx.belief = dataclasses.replace(ctx.belief, status=order.mark_reconstructed(ctx.belief.status, i))
    ctx.sense()
    return _done(ctx, "ok", "", t0, unseen=history, gains=gains, target=target)


def settle(ctx: Planner) -> str:
    """After a failure with nothing held: home (if not there) and sense, so that the robot does not stand in the
    camera's view of the next decision. "" or "; " and why not."""
    if ctx.held_slot is not None:
        return ""
    if np.max(np.abs(ctx.q() - ctx.env.robot.q_home)) > 1e-6:
        why = go_home(ctx)
        if why:
            return f"; not home: {why}"
    ctx.sense()
    return ""


def go_home(ctx: Planner) -> str:
    """Plan (checker on the current belief, nothing held) and execute a motion home; "" or why not."""
    ctx.checker.update(ctx.belief)
    path, why = ctx.plan(ctx.env.robot.q_home, "home")
    return why if path is None else ctx.execute(path, "home")
