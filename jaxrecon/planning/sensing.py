"""``reconstruct(i)`` (grasp, lift, extract, sense at info-gain-chosen poses, put back) and ``rearrange(i)``
(blockers of i's sweep volume and vision cone). See :mod:`jaxrecon.planning.primitives` for the safety rules."""

from __future__ import annotations

import dataclasses
import time

import jax.numpy as jnp
import numpy as np

from jaxrecon.camera import Camera
from jaxrecon.perception import order
from jaxrecon.perception.belief import Belief
from jaxrecon.perception.update import grasp_offset
from jaxrecon.planning.infogain import capacity_for, info_gain_batch, sample_sensing_poses
from jaxrecon.planning.primitives import (
    Planner,
    PrimitiveResult,
    grasp_point,
    lift_sweep_problem,
    mark_outside_empty,
    refusal,
    set_grid_pose,
    slot_points,
    tcp_pose,
    unseen_surface_count,
    workspace_cons,
)

SENSING_CENTRE = (-0.25, 0.0, 0.16)


@dataclasses.dataclass(frozen=True)
class ReconstructConfig:
    pregrasp_m: float = 0.05  # tcp this far in front of the face before the straight approach
    standoff_m: float = 0.0015  # tcp this far in front of the observed face at the attach
    lift_m: float = 0.02
    out_margin_m: float = (
        0.015  # the held volume's voxel faces end this far in front of the shelf (x = 0) after extraction
    )
    candidates: int = 256
    max_waypoints: int = 4
    #: Sensing stops when the unseen surface (primitives.unseen_surface_count) is at most this fraction of
    #: what it was after the extraction, or at most ``unseen_voxels``. Not 0: the face under the cup and
    #: the tool's shadow stay unseen while the object is held.
    unseen_fraction: float = 0.25
    unseen_voxels: int = 40
    tries_per_waypoint: int = 3
    sensing_centre: tuple = SENSING_CENTRE
    #: PRIOR on object size (see primitives' module docs); None disables it.
    assumed_max_depth_m: float | None = 0.16
    #: Testing only: fail right after the attach (exercises the recovery); "" never.
    fail_after_attach: str = ""


def _done(ctx: Planner, status: str, reason: str, t0: float, **details) -> PrimitiveResult:
    timings = dict(ctx.timings_s)
    timings["total"] = time.perf_counter() - t0
    return PrimitiveResult(status, reason, ctx.belief, timings, ctx.motions, details)


def _reset(ctx: Planner) -> None:
    ctx.timings_s = {k: 0.0 for k in ctx.timings_s}
    ctx.motions = 0


def _sensing_pose(ctx: Planner, i: int, cfg: ReconstructConfig) -> tuple[np.ndarray | None, str, int]:
    """(path to the best reachable, collision-free candidate by info gain, why not, its gain)."""
    b, kin = ctx.belief, ctx.kin
    q = ctx.q()
    T_grid_now = kin.fk(q[None])[0] @ ctx.T_tcp_grid
    with ctx.timed("pose_generation"):
        cands = np.asarray(
            sample_sensing_poses(ctx.split_key(), cfg.candidates, T_grid_now, jnp.asarray(cfg.sensing_centre)),
            np.float64,
        )
        for T in cands:  # re-orthonormalise the float32 rotations for IK
            u, _, vt = np.linalg.svd(T[:3, :3])
            T[:3, :3] = u @ vt
        T_tcp = cands @ np.linalg.inv(ctx.T_tcp_grid)
    with ctx.timed("ik"):
        ik = kin.ik(T_tcp, q_seed=q, restarts=2, rng_seed=int(ctx.rng.integers(1 << 30)))
    ok = np.asarray(ik.ok)
    with ctx.timed("pose_generation"):
        free = np.zeros(len(cands), bool)
        if ok.any():
            free[ok] = ctx.checker.check(ik.q[ok]).free
    if not free.any():
        return None, f"none of {len(cands)} sensing candidates has a free IK solution ({int(ok.sum())} IK)", 0
    m = b.models
    with ctx.timed("info_gain"):
        gains = np.asarray(
            info_gain_batch(
                m.tsdf[i], m.weight[i], m.grid, Camera.from_info(ctx.env.camera), jnp.asarray(cands, jnp.float32),
                capacity=capacity_for(m.tsdf[i], m.weight[i]),
            )
        )  # fmt: skip
    score = np.where(free, gains, -1)
    reason = ""
    for k in np.argsort(-score, kind="stable")[: cfg.tries_per_waypoint]:
        if score[k] < 0:
            break
        path, reason = ctx.plan(ik.q[k], "to sensing pose")
        if path is not None:
            return path, "", int(gains[k])
    return None, reason, 0


def _walk(
    ctx: Planner, q: np.ndarray, T0: np.ndarray, T1: np.ndarray, step_m: float = 0.005, path: list | None = None
) -> np.ndarray | None:
    """Kinematics only (no collision check): the end configuration of a straight tcp line T0 -> T1 (fixed
    rotation) walked by seeded IK as ``cartesian_path`` does (5 degree jump limit), or None where it breaks;
    the walked configurations are appended to ``path`` if given.
    Used only to choose the IK family; every executed line is planned and checked by ``cartesian_path``."""
    n = max(1, int(np.ceil(np.linalg.norm(T1[:3, 3] - T0[:3, 3]) / step_m)))
    for k in range(1, n + 1):
        T = T0.copy()
        T[:3, 3] = T0[:3, 3] + k / n * (T1[:3, 3] - T0[:3, 3])
        r = ctx.kin.ik(T[None], q_seed=q, restarts=0)
        if not r.ok[0] or np.max(np.abs(r.q[0] - q)) > np.radians(5.0):
            return None
        q = r.q[0]
        if path is not None:
            path.append(q)
    return q


def _pregrasp_family(ctx: Planner, T_pre, T_touch, T_lift, T_out, n_seeds: int = 160) -> np.ndarray | None:
    """A pre-grasp configuration, free under the checker as configured, from which the straight chain
    pre -> touch -> lift -> out is kinematically continuous and whose extraction walk keeps the robot clear of
    the shelf and itself (``shelf_or_self``; a filter only, the executed line is checked in full): solve the
    lifted pose from random seeds, keep the solutions whose extraction walk reaches ``T_out``, walk them back
    to the pre-grasp; nearest to home wins."""
    kin = ctx.kin
    seeds = ctx.rng.uniform(kin.q_low, kin.q_high, (n_seeds, kin.dof))
    with ctx.timed("ik"):
        ik = kin.ik(np.repeat(T_lift[None], n_seeds, 0), q_seed=seeds, restarts=0, max_iterations=200)
        cands, outs = [], []
        for q in ik.q[ik.ok]:
            out = [q]
            if _walk(ctx, q, T_lift, T_out, path=out) is None:
                continue
            qt = _walk(ctx, q, T_lift, T_touch)
            qp = None if qt is None else _walk(ctx, qt, T_touch, T_pre)
            if qp is not None:
                cands.append(qp)
                outs.append(np.array(out))
    if not cands:
        return None
    cands = np.array(cands)
    with ctx.timed("motion_planning"):
        free = np.asarray(ctx.checker.check(cands).free)
        for k in np.flatnonzero(free):
            free[k] = not np.any(ctx.checker.check(outs[k]).shelf_or_self)
    if not free.any():
        return None
    cands = cands[free]
    return cands[np.argmin(np.linalg.norm(cands - ctx.env.robot.q_home, axis=1))]


def _put_back(ctx: Planner, i: int, cfg: ReconstructConfig, segs: list, approach: np.ndarray, q_touch) -> str:
    """Holding ``i``: reverse the executed straight segments ``segs`` (lift first; each re-checked with the
    held checker; from the configuration nearest to where the robot is), lower with the lift reversed and
    detach, retreat along the approach reversed. "" or why not (the message says whether it is still held)."""
    lift = segs[0]
    ctx.checker.update(ctx.belief, held_slot=i, T_tcp_grid=ctx.T_tcp_grid)
    for seg in segs[:0:-1]:
        back = seg[::-1]
        back = back[int(np.argmin(np.max(np.abs(back - ctx.q()), axis=1))) :]
        if np.max(np.abs(back[0] - ctx.q())) > 1e-6 or not ctx.recheck(back):
            return "the way back into the shelf is not free (object still held)"
        why = ctx.execute(back, f"insert {i}")
        if why:
            return why + " (object still held)"
    down = lift[::-1]
    down = down[int(np.argmin(np.max(np.abs(down - ctx.q()), axis=1))) :]
    if np.max(np.abs(down[0] - ctx.q())) > 1e-6:
        return "not on the lift line (object still held)"
    T_rest = ctx.kin.fk(q_touch[None])[0] @ ctx.T_tcp_grid
    b = ctx.belief = set_grid_pose(ctx.belief, i, T_rest)  # where the lowering puts it (same tcp as the grasp)
    ctx.checker.update(b, ignore_slot=i)
    with ctx.timed("motion_planning"):
        why = lift_sweep_problem(b, i, cfg.lift_m) if len(down) > 1 else ""
    if why or not ctx.recheck(down):
        return f"lowering is not safe: {why or 'robot collides'} (object still held)"
    why = ctx.execute(down, f"place back {i}", events=[_event(len(down) - 1, "detach", None)])
    if why:
        return why + " (object may still be held)"
    ctx.held_slot, ctx.T_tcp_grid = None, None
    retreat = approach[::-1]
    if not ctx.recheck(retreat):
        return "the retreat is not free (object placed back)"
    return ctx.execute(retreat, f"retreat {i}")


def reconstruct(ctx: Planner, i: int, cfg: ReconstructConfig = ReconstructConfig()) -> PrimitiveResult:
    """Grasp object ``i``, extract it, sense it from info-gain-chosen poses, put it back exactly, retreat."""
    t0 = time.perf_counter()
    _reset(ctx)
    i = int(i)
    why = refusal(ctx.belief, i)
    if why:
        return _done(ctx, "refused", why, t0)
    b, kin = ctx.belief, ctx.kin
    face = grasp_point(b, i)
    if face is None:
        return _done(ctx, "refused", f"object {i} has no observed surface", t0)
    T_touch = tcp_pose(face - [cfg.standoff_m, 0, 0])
    T_pre = tcp_pose(face - [cfg.pregrasp_m, 0, 0])
    T_lift = T_touch.copy()
    T_lift[2, 3] += cfg.lift_m
    # The held volume as it will be after the attach (with the prior), lifted: how far the extraction goes.
    b_held = mark_outside_empty(b, i, face[0], cfg.assumed_max_depth_m)
    pts = slot_points(b_held, i, _cons(b_held, i))
    T_out = T_lift.copy()
    T_out[0, 3] -= pts[:, 0].max() + b.models.grid.voxel_m / 2 + cfg.out_margin_m
    ctx.checker.update(b)
    q_pre = _pregrasp_family(ctx, T_pre, T_touch, T_lift, T_out)
    if q_pre is None:
        return _done(ctx, "failed", f"no free pre-grasp of object {i} from which the extraction is reachable", t0)
    path, why = ctx.plan(q_pre, "to pre-grasp")
    if path is None:
        return _done(ctx, "failed", why, t0)
    why = ctx.execute(path, f"to pre-grasp {i}")
    if why:
        return _done(ctx, "failed", why, t0)
    # Straight approach, the target exempt for the cup zone only.
    ctx.checker.update(b, ignore_slot=i)
    approach, why = ctx.line(T_touch, "approach")
    if approach is None:
        return _done(ctx, "failed", why, t0)
    lift, why = ctx.line(T_lift, "lift", q_start=approach[-1])
    if lift is None:
        return _done(ctx, "failed", why, t0)
    why = lift_sweep_problem(b, i, cfg.lift_m)
    if why:
        return _done(ctx, "failed", f"lift: {why}", t0)
    q_touch = approach[-1]
    why = ctx.execute(approach, f"approach {i}", events=[_event(len(approach) - 1, "attach", i)])
    if why:
        back = approach[::-1][np.argmin(np.max(np.abs(approach[::-1] - ctx.q()), axis=1)) :]
        ctx.execute(back, "retreat after failed attach")
        return _done(ctx, "failed", why, t0)
    # Holding i: the held volume rides the tcp. Its outside-the-shelf voxels (and, by the prior, those deeper
    # than assumed_max_depth_m behind its front) are known empty.
    b = ctx.belief = b_held
    ctx.held_slot, ctx.T_tcp_grid = i, grasp_offset(b, i, kin.fk(q_touch[None])[0])
    segs = [approach[-1:]]

    def fail(reason: str, **details) -> PrimitiveResult:
        """Put the object back if possible; "failed" with the reason either way."""
        problem = _put_back(ctx, i, cfg, segs, approach, q_touch)
        state = "object put back" if not problem else f"recovery failed: {problem}"
        return _done(ctx, "failed", f"{reason}; {state}", t0, still_held=ctx.held_slot is not None, **details)

    ctx.checker.update(b, held_slot=i, T_tcp_grid=ctx.T_tcp_grid)
    if cfg.fail_after_attach:
        return fail(cfg.fail_after_attach)
    if not ctx.checker.check(lift[-1:]).free[0]:
        return fail("the held object is not free at the lifted pose")
    segs = [lift]
    why = ctx.execute(lift, f"lift {i}")
    if why:
        return fail(why)
    extract, why = ctx.line(T_out, "extract")
    if extract is None:
        return fail(why)
    segs.append(extract)
    why = ctx.execute(extract, f"extract {i}")
    if why:
        return fail(why)
    q_out = extract[-1]
    ctx.sense()
    unseen0 = unseen_surface_count(ctx.belief, i)
    target = max(cfg.unseen_voxels, int(cfg.unseen_fraction * unseen0))
    history, gains = [unseen0], []
    for _ in range(cfg.max_waypoints):
        if history[-1] <= target:
            break
        ctx.checker.update(ctx.belief, held_slot=i, T_tcp_grid=ctx.T_tcp_grid)
        path, why, gain = _sensing_pose(ctx, i, cfg)
        if path is None:
            break
        why = ctx.execute(path, f"sense {i}")
        if why:
            return _done(ctx, "failed", why + " (object still held)", t0, unseen=history, still_held=True)
        ctx.sense()
        gains.append(gain)
        history.append(unseen_surface_count(ctx.belief, i))
    # Back to the post-extraction pose, then along the extraction and the lift reversed (re-checked), detach.
    ctx.checker.update(ctx.belief, held_slot=i, T_tcp_grid=ctx.T_tcp_grid)
    if np.max(np.abs(ctx.q() - q_out)) > 1e-9:
        path, why = ctx.plan(q_out, "back to the post-extraction pose")
        if path is None:
            return _done(ctx, "failed", why + " (object still held)", t0, unseen=history, still_held=True)
        why = ctx.execute(path, f"return {i}")
        if why:
            return _done(ctx, "failed", why + " (object still held)", t0, unseen=history, still_held=True)
    why = _put_back(ctx, i, cfg, segs, approach, q_touch)
    if why:
        return _done(ctx, "failed", why, t0, unseen=history, still_held=ctx.held_slot is not None)
    ctx.checker.update(ctx.belief)
    path, why = ctx.plan(ctx.env.robot.q_home, "home")
    if path is None:
        return _done(ctx, "failed", why, t0, unseen=history)
    why = ctx.execute(path, "home")
    if why:
        return _done(ctx, "failed", why, t0, unseen=history)
    ctx.belief = dataclasses.replace(ctx.belief, status=order.mark_reconstructed(ctx.belief.status, i))
    ctx.sense()
    return _done(ctx, "ok", "", t0, unseen=history, gains=gains, target=target)


def _event(index: int, kind: str, obj):
    from jaxrecon.env import SuctionEvent

    return SuctionEvent(int(index), kind, obj)


def _cons(b: Belief, i: int) -> np.ndarray:
    from jaxrecon.perception import volumes

    return np.asarray(volumes.conservative_in_shelf(b))[i]


# ---------------------------------------------------------------------------------------------- rearrange


def sweep_and_cone(belief: Belief, camera_T_world_cam: np.ndarray, i: int, block_px: int = 4):
    """(sweep, cone) (X, Y, Z) bool workspace masks of object ``i``.

    sweep: ``i``'s conservative volume (workspace, covering) swept along -x to the opening: every voxel of a
      (y, z) row at or in front of the row's back-most voxel of the volume.
    cone: the workspace voxels between the camera and ``i``'s volume: projected into ``block_px``-pixel blocks,
      a voxel counts if its block holds one of ``i``'s voxels and it is nearer than that block's farthest one.
    """
    ws = belief.config.workspace
    vol = workspace_cons(belief)[i]
    X = vol.shape[0]
    back = np.where(vol.any(axis=0), X - 1 - np.argmax(vol[::-1], axis=0), -1)  # (Y, Z)
    sweep = np.arange(X)[:, None, None] <= back[None]
    c = ws.centres_np().reshape(-1, 3)
    T_cw = np.linalg.inv(np.asarray(camera_T_world_cam, np.float64))
    pc = c @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    ok = z > 1e-3
    f = 1.0 / np.maximum(z, 1e-3)
    key = np.floor(pc[:, 0] * f * 160.0 / block_px).astype(np.int64) * 100003 + np.floor(
        pc[:, 1] * f * 160.0 / block_px
    ).astype(np.int64)
    # Neighbouring blocks too: a voxel's projection spans a few pixels.
    mine = vol.reshape(-1) & ok
    far: dict = {}
    for dk in (-100003, 0, 100003):
        for dj in (-1, 0, 1):
            for k, d in zip(key[mine] + dk + dj, z[mine]):
                if d > far.get(k, -1.0):
                    far[k] = d
    lim = np.array([far.get(k, -1.0) for k in key])
    cone = (ok & (z < lim)).reshape(vol.shape) & ~vol
    return sweep, cone


def blockers(belief: Belief, camera_T_world_cam: np.ndarray, i: int) -> tuple[list[int], dict]:
    """(slots whose conservative volumes meet ``i``'s sweep or vision cone, details)."""
    sweep, cone = sweep_and_cone(belief, camera_T_world_cam, i)
    cons_ws = workspace_cons(belief)
    active = np.asarray(belief.models.label) >= 0
    hit = [int(j) for j in np.flatnonzero(active) if j != i and np.any(cons_ws[j] & (sweep | cone))]
    hidden = np.asarray(belief.net_occluded) & sweep & ~cons_ws[i] & ~np.any(cons_ws, axis=0)
    return hit, {"sweep_voxels": int(sweep.sum()), "cone_voxels": int(cone.sum()), "hidden_in_sweep": int(hidden.sum())}


def rearrange(ctx: Planner, i: int) -> PrimitiveResult:
    """Clear object ``i``'s sweep volume and vision cone of other objects. Refuses when a blocker is not
    reconstructed; moving reconstructed blockers is not implemented (a failure status, nothing moved)."""
    t0 = time.perf_counter()
    _reset(ctx)
    i = int(i)
    n = ctx.belief.config.n_max
    if not 0 <= i < n or int(np.asarray(ctx.belief.models.label)[i]) < 0:
        return _done(ctx, "refused", f"object {i} is not a known object", t0)
    with ctx.timed("pose_generation"):
        hit, details = blockers(ctx.belief, ctx.env.camera.T_world_cam, i)
    details["blockers"] = hit
    codes = np.asarray(order.status_codes(ctx.belief.status))
    unrec = [j for j in hit if codes[j] != order.RECONSTRUCTED]
    if unrec:
        return _done(ctx, "refused", f"blockers {unrec} of object {i} are not reconstructed", t0, **details)
    if not hit:
        return _done(ctx, "ok", f"object {i} has no blockers", t0, **details)
    return _done(ctx, "failed", f"not implemented: moving blockers {hit}", t0, **details)
