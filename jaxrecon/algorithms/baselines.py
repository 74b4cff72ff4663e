"""The random and greedy baselines of the paper's section 7.1.

Both know the number of objects ``n`` (``n_objects``, required) and stop when ``n`` objects are reconstructed,
at the deadline ("timeout"), or at an explicit bound on attempts. They follow the safety rules of ours: they
touch only objects that are fully revealed (to reconstruct them, with ``reconstruct``) or reconstructed (to move
them, after ``primitives.extraction_problem`` found their extraction safe, with ``rearrange.plan_placement`` and
``rearrange.move_object``), and an object is reconstructed before any other action on it. Success is the rule of
every algorithm (:func:`monotone.finish`): ``n`` objects reconstructed and no hideable occlusion left.

* Random (:func:`run_random`): each attempt picks an object uniformly among the revealed or reconstructed ones; a
  revealed one is reconstructed, a reconstructed one is moved to a uniformly drawn reachable placement.
* Greedy (:func:`run_greedy`): reconstruct a revealed object whenever ``reconstruct`` accepts one (its refusal
  means it is not safe); otherwise draw ``GREEDY_SAMPLES`` (object, placement) choices among the reconstructed
  objects that can be extracted safely and move the one whose move reveals the most occluded volume
  (:func:`revealed_counts`), trying at most ``GREEDY_IK_TRIES`` of them, best first, for an IK-feasible goal.

A refusal on an unchanged belief is deterministic, so refused objects are not tried again until something moved;
when every candidate is refused the run stops ("nothing left to try"). Every loop is bounded.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence

import numpy as np

from jaxrecon.algorithms import AlgorithmResult
from jaxrecon.algorithms.monotone import action_line, finish, start
from jaxrecon.env import CameraInfo, Environment
from jaxrecon.perception import order, volumes
from jaxrecon.planning import placement
from jaxrecon.planning.grasping import PlaceGoal, place_poses, placement_end
from jaxrecon.planning.primitives import (
    Planner,
    PrimitiveResult,
    extraction_problem,
    grasp_point,
    reconstruct,
    slot_points,
    tcp_pose,
)
from jaxrecon.planning.reach import reachable_placements
from jaxrecon.planning.rearrange import RearrangeConfig, move_object, plan_placement
from jaxrecon.planning.sensing import _done, _reset

#: Random: at most this many attempts (primitive calls, refused or not) per object, ``RANDOM_ATTEMPTS * n``.
RANDOM_ATTEMPTS = 40
#: Greedy: at most this many steps per object, ``GREEDY_STEPS * n``. A step: ``reconstruct`` tried on the revealed
#: objects until one does not refuse (at most ``n_max`` calls; refusals move nothing), else one move attempt.
GREEDY_STEPS = 20
#: Greedy: (object, placement) choices drawn per move step, spread over the movable objects.
GREEDY_SAMPLES = 24
#: Greedy: of those, at most this many (best gain first) checked for an IK-feasible placement.
GREEDY_IK_TRIES = 4
#: The placement search of both baselines: fewer samples and IK tries than rearrange's defaults (speed).
BASELINE_PLACEMENT = RearrangeConfig(samples=16, ik_tries=4)


# ------------------------------------------------------------------------------------------------ info gain


def _project_blocks(points: np.ndarray, camera: CameraInfo, block_px: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Project (N, 3) world points (metres) into blocks of ``block_px`` x ``block_px`` pixels of the camera.

    Returns (flat (N,) int block index row * Wb + col, -1 outside the image or behind the near plane;
    z (N,) camera depth in metres; number of blocks Hb * Wb).
    """
    intr = camera.intrinsics
    T = np.linalg.inv(np.asarray(camera.T_world_cam, np.float64))
    p = np.asarray(points, np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    safe = np.where(z > 1e-9, z, 1e-9)
    u = intr.fx * p[:, 0] / safe + intr.cx  # integer values at pixel centres
    v = intr.fy * p[:, 1] / safe + intr.cy
    wb, hb = math.ceil(intr.width / block_px), math.ceil(intr.height / block_px)
    col = np.floor((u + 0.5) / block_px).astype(np.int64)
    row = np.floor((v + 0.5) / block_px).astype(np.int64)
    ok = (z >= intr.near_m) & (u > -0.5) & (u < intr.width - 0.5) & (v > -0.5) & (v < intr.height - 0.5)
    return np.where(ok, row * wb + col, -1), z, hb * wb


def _zbuffer(flat: np.ndarray, z: np.ndarray, n_blocks: int, batch: np.ndarray | None = None, n_batch: int = 1):
    """(n_batch, n_blocks) nearest depth (m) of the projected points per block (inf where none); ``batch`` (N,)
    assigns each point to a row (default: all to row 0)."""
    zb = np.full(n_batch * n_blocks, np.inf)
    ok = flat >= 0
    idx = flat[ok] if batch is None else flat[ok] + np.asarray(batch)[ok] * n_blocks
    np.minimum.at(zb, idx, z[ok])
    return zb.reshape(n_batch, n_blocks)


def revealed_counts(
    target: np.ndarray,
    others: np.ndarray,
    old: np.ndarray,
    new: Sequence[np.ndarray],
    camera: CameraInfo,
    block_px: int = 2,
    eps_m: float = 0.005,
) -> np.ndarray:
    """How many occluded target voxels each candidate move of one object would bring into the static camera's view.

    A target point is hidden by a set of occluder points when one of them projects into its pixel block nearer to
    the camera (by more than ``eps_m``). A candidate moves the object from its ``old`` points to its ``new[c]``
    points; it reveals the target points that the occluders (``others`` and ``old``) hide now and that ``others``
    and ``new[c]`` do not hide. Target points no known occluder hides now (outside the image, or unseen for
    another reason) are revealed by no move. Space observed free stays so (net occlusion only shrinks), so what a
    new place hides costs only what the move would otherwise reveal. Occluders are sampled points (object-grid
    voxel centres, 6 mm): blocks must be coarse enough that their projections leave no holes (``block_px`` 2
    for 6 mm voxels at about a metre with the paper's camera, 1 px per voxel).

    Args:
      target: (N, 3) world centres of the occluded voxels to reveal (e.g. ``volumes.hideable_occluded``), metres.
      others: (M, 3) world points of the other objects' volumes (occluders that stay put).
      old: (P, 3) world points of the moved object's volume where it stands.
      new: C arrays (Q_c, 3) of world points of the moved object's volume at each candidate placement.
      camera: the static camera (intrinsics, ``T_world_cam``).
      block_px: pixel block edge of the depth buffers.
      eps_m: depth margin, metres (a target point this close behind an occluder point is not hidden by it).

    Returns:
      (C,) int number of target points each candidate reveals (times the voxel volume: m^3).
    """
    ft, zt, nb = _project_blocks(target, camera, block_px)
    fo, zo, _ = _project_blocks(others, camera, block_px)
    fp, zp, _ = _project_blocks(old, camera, block_px)
    static = _zbuffer(fo, zo, nb)[0]
    now = np.minimum(static, _zbuffer(fp, zp, nb)[0])
    hidden_now = (ft >= 0) & (now[np.maximum(ft, 0)] < zt - eps_m)
    ft, zt = ft[hidden_now], zt[hidden_now]
    if len(new) == 0:
        return np.zeros(0, np.int64)
    pts = np.concatenate([np.asarray(q, np.float64).reshape(-1, 3) for q in new])
    batch = np.repeat(np.arange(len(new)), [len(np.asarray(q).reshape(-1, 3)) for q in new])
    fn, zn, _ = _project_blocks(pts, camera, block_px)
    after = np.minimum(static[None], _zbuffer(fn, zn, nb, batch, len(new)))  # (C, nb)
    return np.count_nonzero(~(after[:, ft] < zt[None] - eps_m), axis=1)


# ------------------------------------------------------------------------------------------------ moves


def _codes(ctx: Planner) -> np.ndarray:
    """(n_max,) int status codes of the known objects (-1 for slots without an object)."""
    codes = np.asarray(order.status_codes(ctx.belief.status))
    return np.where(np.asarray(ctx.belief.models.label) >= 0, codes, -1)


def _goal_at(ctx: Planner, j: int, xy_yaw, cfg: RearrangeConfig) -> PlaceGoal | None:
    """The goal of setting ``j`` (not yet picked) down at placement (x, y, yaw), validated by IK with the grasp its
    pick will use (as ``rearrange.plan_placement`` validates each placement it draws), or None."""
    b = ctx.belief
    face = grasp_point(b, j)
    if face is None:
        return None
    T_grid = np.asarray(b.models.T_world_grid, np.float64)[j]
    T_tcp_grid = np.linalg.inv(tcp_pose(face - [cfg.standoff_m, 0, 0])) @ T_grid
    goal = place_poses(b, j, ctx.placed_pose(j, xy_yaw), T_tcp_grid, cfg)
    q_end = placement_end(ctx, j, goal, cfg.goal_seeds)
    return None if q_end is None else dataclasses.replace(goal, q_end=q_end)


def _move(ctx: Planner, j: int, goal: PlaceGoal, cfg: RearrangeConfig, t0: float, **details) -> PrimitiveResult:
    """Move reconstructed ``j`` (its extraction found safe) to ``goal``: the primitive result of the move, "ok" or
    "failed" with why (timings since the caller's ``_reset``; ``t0`` its start)."""
    why = move_object(ctx, j, goal, cfg)
    x, y = goal.T_world_grid[:2, 3]
    yaw = math.atan2(goal.T_world_grid[1, 0], goal.T_world_grid[0, 0])
    details.update(placement=(float(x), float(y), float(yaw)), still_held=ctx.held_slot is not None)
    return _done(ctx, "failed" if why else "ok", why, t0, **details)


def _move_line(r: PrimitiveResult) -> str:
    """The log line of a move: ``move(slot) to (x, y, yaw)``, the estimated gain if any, then as ``action_line``."""
    d = r.details
    label = f"move({d['slot']})" if "slot" in d else "move"
    if "placement" in d:
        x, y, yaw = d["placement"]
        label += f" to ({x:.3f}, {y:.3f}, {math.degrees(yaw):.0f} deg)"
    if "gain_m3" in d:
        label += f" gain~{d['gain_m3'] * 1e6:.0f} cm^3"
    return action_line(label, r)


def _check_n(n_objects: int | None) -> int:
    if n_objects is None:
        raise ValueError("n_objects: the baselines need the number of objects (paper section 7.1), got None")
    if int(n_objects) < 1:
        raise ValueError(f"n_objects: expected a positive int, got {n_objects!r}")
    return int(n_objects)


def _stop_reason(ctx: Planner, deadline_s: float | None) -> str:
    if ctx.held_slot is not None:
        return f"the robot still holds object {ctx.held_slot} after a failed recovery"
    if deadline_s is not None and time.perf_counter() >= deadline_s:
        return "timeout"
    return ""


# ------------------------------------------------------------------------------------------------ random


def run_random(
    env: Environment,
    *,
    seed: int = 0,
    n_objects: int | None = None,
    deadline_s: float | None = None,
    log: Callable[[str], None] | None = None,
    ctx: Planner | None = None,
    cfg: RearrangeConfig = BASELINE_PLACEMENT,
) -> AlgorithmResult:
    """The random baseline in ``env`` (see the module docs).

    Each attempt draws an object uniformly among the revealed or reconstructed ones not refused since the last
    motion: a revealed one is reconstructed; a reconstructed one is moved, when its extraction is safe, to the
    first IK-feasible placement of ``cfg.samples`` drawn uniformly from its reachable free placements
    (``plan_placement`` with nothing extra to avoid). At most ``RANDOM_ATTEMPTS * n_objects`` attempts.

    Args:
      env: the world.
      seed: seeds the planner's randomness (and the draws).
      n_objects: the number of objects (required).
      deadline_s: absolute ``time.perf_counter()`` time after which no new attempt starts (None: none).
      log: receives one line per attempt.
      ctx: a planning context to use (default: ``Planner.create(env, seed)``, which senses once).
      cfg: the placement search and the pick's distances.

    Raises:
      ValueError: ``n_objects`` is None or not positive.
    """
    n = _check_n(n_objects)
    say = log or (lambda line: None)
    t0 = time.perf_counter()
    ctx, tally = start(env, seed, ctx)
    refused: set[int] = set()
    reason = ""
    for _ in range(RANDOM_ATTEMPTS * n):
        codes = _codes(ctx)
        if np.count_nonzero(codes == order.RECONSTRUCTED) >= n:
            break
        reason = _stop_reason(ctx, deadline_s)
        if reason:
            break
        cands = [int(j) for j in np.flatnonzero(codes >= order.REVEALED) if int(j) not in refused]
        if not cands:
            reason = f"nothing left to try: every revealed or reconstructed object is refused ({sorted(refused)})"
            break
        j = cands[int(ctx.rng.integers(len(cands)))]
        if codes[j] == order.REVEALED:
            r = reconstruct(ctx, j)
            tally.add(r)
            say(action_line(f"reconstruct({j})", r))
            deterministic = True  # refusal() and extraction_problem() on an unchanged belief
        else:
            r = _random_move(ctx, j, cfg)
            tally.add(r, rearrangement=True)
            say(_move_line(r))
            deterministic = r.details.get("stage") == "extraction"  # not a missed random draw
        if r.motions > 0:
            refused.clear()  # the belief changed: refusals may no longer hold
        elif r.status == "refused" and deterministic:
            refused.add(j)
    else:
        reason = f"attempt bound reached ({RANDOM_ATTEMPTS * n} attempts)"
    return finish(ctx, tally, reason or _stop_reason(ctx, None), t0, say, n_objects=n)


def _random_move(ctx: Planner, j: int, cfg: RearrangeConfig) -> PrimitiveResult:
    """Move reconstructed ``j`` to a uniformly drawn reachable placement: "refused" (nothing moved, ``details``
    stage "extraction" or "placement") when its extraction is unsafe or no drawn placement is IK-feasible."""
    t0 = time.perf_counter()
    _reset(ctx)
    why = extraction_problem(ctx.belief, j, cfg.lift_m, ctx.floor_band_m)
    if why:
        return _done(ctx, "refused", why, t0, stage="extraction", slot=j)
    goal, why = plan_placement(ctx, j, np.zeros(ctx.belief.config.workspace.shape, bool), cfg)
    if goal is None:
        return _done(ctx, "refused", why, t0, stage="placement", slot=j)
    return _move(ctx, j, goal, cfg, t0, slot=j)


# ------------------------------------------------------------------------------------------------ greedy


def move_choices(
    ctx: Planner, movable: Sequence[int], n_samples: int, cfg: RearrangeConfig
) -> tuple[list[tuple[int, np.ndarray]], np.ndarray]:
    """Draw about ``n_samples`` (object, placement) choices over the ``movable`` objects (as evenly as their free
    sets allow) and estimate what each move reveals (:func:`revealed_counts`).

    Placements: uniform draws (``placement.sample_placements``) from each object's reachable free placements
    (``reach.reachable_placements``, nothing extra avoided). Target: the hideable occlusion
    (``volumes.hideable_occluded``, workspace voxel centres); occluders: every known object's plausible volume
    (``volumes.plausible_volumes``, object-grid voxel centres) at its belief pose, the moved one's at the placement.

    Returns:
      choices: [(slot, (3,) placement x, y (m), yaw (rad))]; gains: (len(choices),) revealed volume, m^3.
    """
    b = ctx.belief
    ws = b.config.workspace
    avoid = np.zeros(ws.shape, bool)
    choices: list[tuple[int, np.ndarray]] = []
    per = max(1, math.ceil(n_samples / max(1, len(movable))))
    with ctx.timed("pose_generation"):
        for j in movable:
            free = reachable_placements(b, j, avoid, cfg, ctx.floor_band_m)
            drawn = placement.sample_placements(free, per, ctx.split_key(), np.asarray(cfg.yaws), ws)
            choices += [(int(j), p) for p in drawn]
    if not choices:
        return [], np.zeros(0)
    with ctx.timed("info_gain"):
        vols = volumes.plausible_volumes(b)
        active = [int(s) for s in np.flatnonzero(np.asarray(b.models.label) >= 0)]
        pts = {s: slot_points(b, s, vols[s]) for s in active}
        target = ws.centres_np()[np.asarray(volumes.hideable_occluded(b, ctx.floor_band_m))]
        gains = np.zeros(len(choices))
        for j in sorted({c[0] for c in choices}):
            idx = [k for k, c in enumerate(choices) if c[0] == j]
            others = np.concatenate([pts[s] for s in active if s != j] or [np.zeros((0, 3))])
            new = [slot_points(b, j, vols[j], ctx.placed_pose(j, choices[k][1])) for k in idx]
            gains[idx] = revealed_counts(target, others, pts[j], new, ctx.env.camera) * ws.voxel_volume_m3
    return choices, gains


def run_greedy(
    env: Environment,
    *,
    seed: int = 0,
    n_objects: int | None = None,
    deadline_s: float | None = None,
    log: Callable[[str], None] | None = None,
    ctx: Planner | None = None,
    cfg: RearrangeConfig = BASELINE_PLACEMENT,
) -> AlgorithmResult:
    """The greedy baseline in ``env`` (see the module docs).

    Each step first tries ``reconstruct`` on the revealed objects in slot order, skipping those refused since the
    last motion and those that failed since the last success, and ends at the first that does not refuse. If
    all refuse, it makes one greedy move (:func:`greedy_move`). At most ``GREEDY_STEPS * n_objects`` steps.

    Args and raises: as :func:`run_random`.
    """
    n = _check_n(n_objects)
    say = log or (lambda line: None)
    t0 = time.perf_counter()
    ctx, tally = start(env, seed, ctx)
    refused: set[int] = set()  # reconstructions refused since the last motion (deterministic)
    failed: set[int] = set()  # reconstructions that failed since the last successful action
    reason = ""
    for _ in range(GREEDY_STEPS * n):
        codes = _codes(ctx)
        if np.count_nonzero(codes == order.RECONSTRUCTED) >= n:
            break
        r = None
        for i in [int(i) for i in np.flatnonzero(codes == order.REVEALED) if int(i) not in refused | failed]:
            reason = _stop_reason(ctx, deadline_s)
            if reason:
                break
            r = reconstruct(ctx, i)
            tally.add(r)
            say(action_line(f"reconstruct({i})", r))
            if r.status != "refused":
                break
            refused.add(i)
        reason = reason or _stop_reason(ctx, deadline_s)
        if reason:
            break
        if r is None or r.status == "refused":
            r = greedy_move(ctx, cfg)
            tally.add(r, rearrangement=True)
            say(_move_line(r))
            if r.details.get("stage") == "none":
                reason = f"nothing left to try: no revealed object can be reconstructed, none moved: {r.reason}"
                break
        elif not r.ok:
            failed.add(i)
        if r.ok:
            failed.clear()
        if r.motions > 0:
            refused.clear()
    else:
        reason = f"step bound reached ({GREEDY_STEPS * n} steps)"
    return finish(ctx, tally, reason or _stop_reason(ctx, None), t0, say, n_objects=n)


def greedy_move(ctx: Planner, cfg: RearrangeConfig = BASELINE_PLACEMENT, min_gain_m3: float = 0.0) -> PrimitiveResult:
    """One greedy move, as one primitive result: draw ``GREEDY_SAMPLES`` moves of the reconstructed objects whose
    extraction is safe (:func:`move_choices`), try the ``GREEDY_IK_TRIES`` with the largest estimated revealed
    volume, best first (ties: in the order drawn), for an IK-feasible goal (:func:`_goal_at`), and execute the
    first found (:func:`rearrange.move_object`).

    "refused" (nothing moved) with ``details["stage"]`` "none" when no reconstructed object can be extracted
    safely or none has a free placement (a state only a motion changes), "placement" when no tried goal is
    IK-feasible (another draw may find one); else "ok" or "failed". ``details``: ``slot``, ``gain_m3``
    (estimated) and ``placement`` (x, y, yaw) of the move tried. Moves estimated to reveal less than
    ``min_gain_m3`` are not tried ("refused", stage "gain", when none is left).
    """
    t0 = time.perf_counter()
    _reset(ctx)
    with ctx.timed("pose_generation"):
        movable = [
            int(j)
            for j in np.flatnonzero(_codes(ctx) == order.RECONSTRUCTED)
            if not extraction_problem(ctx.belief, int(j), cfg.lift_m, ctx.floor_band_m)
        ]
    if not movable:
        return _done(ctx, "refused", "no reconstructed object can be extracted safely", t0, stage="none")
    choices, gains = move_choices(ctx, movable, GREEDY_SAMPLES, cfg)
    if not choices:
        return _done(ctx, "refused", f"no free placement for objects {movable}", t0, stage="none")
    if not np.any(gains >= min_gain_m3):
        return _done(ctx, "refused", f"no move reveals {min_gain_m3 * 1e6:.0f} cm^3", t0, stage="gain",
                     gain_m3=float(gains.max()))  # fmt: skip
    ctx.checker.update(ctx.belief)
    for k in [k for k in np.argsort(-gains, kind="stable") if gains[k] >= min_gain_m3][:GREEDY_IK_TRIES]:
        j, p = choices[k]
        goal = _goal_at(ctx, j, p, cfg)
        if goal is not None:
            return _move(ctx, j, goal, cfg, t0, slot=j, gain_m3=float(gains[k]))
    tried = min(GREEDY_IK_TRIES, len(choices))
    return _done(ctx, "refused", f"none of the {tried} best moves is reachable by IK", t0, stage="placement",
                 gain_m3=float(gains.max()))  # fmt: skip
