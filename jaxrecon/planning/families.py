"""IK families for the straight lines of a pick or a placement: the chain end -> touch -> lift -> out as one
kinematically continuous set of joint paths (:func:`family_chain`), found from random IK seeds at the lifted pose
and kinematic walks (:func:`walk`, the same tracking as ``MotionPlanner.cartesian_path``). Kinematics and filters
only: :mod:`jaxrecon.planning.grasping` executes a family's lines after a dense re-check with the checker
configured for what is held.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxrecon.planning.primitives import Planner


def walk(ctx: Planner, qs: np.ndarray, T0: np.ndarray, T1: np.ndarray, step_m: float = 0.005):
    """Kinematics only (no collision check): straight tcp lines T0 -> T1 (fixed rotation, waypoints at most
    ``step_m`` apart) tracked from each of the (B, 7) start configurations ``qs`` in one batch, as
    ``cartesian_path`` does (5 degree jump limit). Returns (B, K, 7) waypoints (NaN after a break) and (B,)
    whether each line is complete. Used only to choose IK families; every executed line is planned and checked
    by ``cartesian_path``."""
    qs = np.asarray(qs, np.float64).reshape(-1, ctx.kin.dof)
    n = max(1, int(np.ceil(np.linalg.norm(np.asarray(T1)[:3, 3] - np.asarray(T0)[:3, 3]) / step_m)))
    if len(qs) == 0:
        return np.zeros((0, n, ctx.kin.dof)), np.zeros(0, bool)
    with ctx.timed("ik"):
        r = ctx.kin.lines.track(qs, T0, T1, n, keep_orientation=True)
    return r.q, np.asarray(r.complete)


#: :func:`family` tries this fraction of its seeds first and the rest only if none of those gives a family.
FIRST_SEEDS_FRACTION = 0.25


@dataclasses.dataclass(frozen=True)
class Chain:
    """A :func:`family`'s straight chain end -> touch -> lift -> out as joint paths (each (K, 7), tcp steps of at
    most 5 mm, first to last configuration included): ``approach`` end -> touch, ``lift`` touch -> lift (through
    :func:`family_chain`'s ``T_touch_via`` when given), ``extract`` lift -> out. Kinematics only: a caller
    executes them after a dense re-check (:meth:`Planner.checked`) with the checker configured for the line."""

    approach: np.ndarray
    lift: np.ndarray
    extract: np.ndarray

    @property
    def q_end(self) -> np.ndarray:
        return self.approach[0]


def family(
    ctx: Planner, T_lift, T_out, T_touch, T_end, n_seeds: int = 160, end_walk_free=None, T_via=None
) -> np.ndarray | None:
    """The end configuration of :func:`family_chain` (None if there is none)."""
    chain = family_chain(ctx, T_lift, T_out, T_touch, T_end, n_seeds, end_walk_free, T_via=T_via)
    return None if chain is None else chain.q_end


def family_chain(
    ctx: Planner,
    T_lift,
    T_out,
    T_touch,
    T_end,
    n_seeds: int = 160,
    end_walk_free=None,
    lift_too: bool = False,
    T_via=None,
    T_touch_via=None,
) -> Chain | None:
    """A chain end -> touch -> lift -> out whose end configuration at ``T_end`` is free under the checker as
    configured, which is kinematically continuous and whose lift -> out walk keeps the robot clear of the shelf
    and itself (``shelf_or_self``; a filter only, the executed line is checked in full): solve the lifted pose
    from random seeds, keep the solutions whose walk reaches ``T_out``, walk them to ``T_touch`` and on to
    ``T_end`` (all walks batched); the end nearest to home wins. For a pick ``T_end`` is the pre-grasp; for a
    placement, the retreat's end. ``end_walk_free`` ((M, 7) configurations -> (M,) bool), when given, must
    also accept every configuration of the touch -> end walk, the touch included (a filter: the executed line
    is checked again); with ``lift_too`` also every configuration of the touch -> lift walk (a pick: the lift
    is checked under the approach's checker).

    ``n_seeds`` random IK seeds in all, in two batches: :data:`FIRST_SEEDS_FRACTION` of them, then (only if
    that batch gave no family) the rest. ``T_via``: the lift -> out line goes through this pose (two straight
    lines, lift -> via -> out: a placement carried higher than its lift, :func:`place_poses`). ``T_touch_via``: the
    touch -> lift line goes through this pose (touch -> via -> lift: a pick that slides the object before its
    lift)."""
    first = max(1, int(round(FIRST_SEEDS_FRACTION * n_seeds)))
    for n in (first, n_seeds - first):
        if n > 0:
            chain = _family_batch(ctx, T_lift, T_out, T_touch, T_end, n, end_walk_free, lift_too, T_via, T_touch_via)
            if chain is not None:
                return chain
    return None


def _family_batch(
    ctx: Planner,
    T_lift,
    T_out,
    T_touch,
    T_end,
    n_seeds: int,
    end_walk_free,
    lift_too: bool = False,
    T_via=None,
    T_touch_via=None,
) -> Chain | None:
    """:func:`family_chain` from one batch of ``n_seeds`` random seeds."""
    kin = ctx.kin
    seeds = ctx.rng.uniform(kin.q_low, kin.q_high, (n_seeds, kin.dof))
    with ctx.timed("ik"):
        ik = kin.ik(np.repeat(T_lift[None], n_seeds, 0), q_seed=seeds, restarts=0, max_iterations=200)
    q_lift = ik.q[ik.ok]
    out, ok = walk(ctx, q_lift, T_lift, T_out if T_via is None else T_via)
    q_lift, out = q_lift[ok], out[ok]
    if T_via is not None:  # on from the via pose to the out pose
        rest, ok = walk(ctx, out[:, -1], T_via, T_out)
        q_lift, out = q_lift[ok], np.concatenate([out, rest], axis=1)[ok]
    if T_touch_via is None:
        touch, ok = walk(ctx, q_lift, T_lift, T_touch)
    else:  # lift -> via, then on to the touch
        touch, ok = walk(ctx, q_lift, T_lift, T_touch_via)
        q_lift, out, touch = q_lift[ok], out[ok], touch[ok]
        rest, ok = walk(ctx, touch[:, -1], T_touch_via, T_touch)
        touch = np.concatenate([touch, rest], axis=1)
    q_lift, out, touch = q_lift[ok], out[ok], touch[ok]
    end, ok = walk(ctx, touch[:, -1], T_touch, T_end)
    q_lift, out, touch, walks = q_lift[ok], out[ok], touch[ok], end[ok]
    cands = walks[:, -1]
    if len(cands) == 0:
        return None
    with ctx.timed("motion_planning"):
        free = np.asarray(ctx.checker.check(cands).free)
        if free.any():
            walked = ctx.checker.check(out[free].reshape(-1, kin.dof)).shelf_or_self.reshape(int(free.sum()), -1)
            free[np.flatnonzero(free)[walked.any(axis=1)]] = False
        if end_walk_free is not None and free.any():
            idx = np.flatnonzero(free)
            with_touch = np.concatenate([touch[idx, -1:], walks[idx]], axis=1)
            if lift_too:  # the lift's walk (lift -> touch) and the lifted configuration
                with_touch = np.concatenate([with_touch, touch[idx], q_lift[idx, None]], axis=1)
            good = np.asarray(end_walk_free(with_touch.reshape(-1, kin.dof))).reshape(len(idx), -1).all(axis=1)
            free[idx[~good]] = False
    if not free.any():
        return None
    idx = np.flatnonzero(free)
    k = idx[np.argmin(np.linalg.norm(cands[idx] - ctx.env.robot.q_home, axis=1))]
    approach = np.vstack([walks[k][::-1], touch[k, -1:]])  # end -> touch
    lift = np.vstack([touch[k][::-1], q_lift[k : k + 1]])  # touch -> lift (the walk ran lift -> touch)
    return Chain(approach=approach, lift=lift, extract=np.vstack([q_lift[k : k + 1], out[k]]))
