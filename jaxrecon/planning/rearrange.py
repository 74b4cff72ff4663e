"""``rearrange(i)`` (paper section 5): clear object ``i``'s sweep volume and vision cone of other objects by moving
the reconstructed ones to sampled placements; refuse when a blocker is not reconstructed.

Per blocker (front-most first): the free placements come from one batched convolution of the blocker's
plausible footprint (``volumes.plausible_volumes``) at K yaws over a 2-D collision map of the floor
(:mod:`jaxrecon.planning.placement`) that also blocks ``i``'s sweep volume, vision cone and conservative
volume; a placement must be reachable by a straight push along +x from outside the shelf (every footprint along
the way free too); when none is, the object may be carried in higher (``RearrangeConfig.carry_m``), over
objects lower than its bottom there, and lowered straight down onto the placement, if it fits under the
ceiling. Sampled placements are validated by IK with the grasp the pick will use (a continuous family through
insertion, lowering and retreat) before anything moves; then the blocker is picked, carried and set down
(:mod:`jaxrecon.planning.grasping`), every motion planned and checked with the held object's plausible volume.
A reconstructed object that meets only the vision cone (not the sweep, not the tool corridor) and has no
placement, even after making room, is left where it is when ``RearrangeConfig.keep_cone_blockers`` is set
(``details["cone_kept"]``): the cone asks for visibility, not safety, so the extraction stays as safe, and the
occlusion the kept object leaves is revealed later by the algorithm's reveal moves (or the trial ends with it
reported). A placed object keeps out only of the part of that region it can meet where it stands
(:func:`reach.meetable`: the region's voxels wholly above the object's top do not block its placement). A blocker is
placed out of the sweeps of the blockers still to move after it when it can be (``RearrangeConfig.keep_out_of_lanes``),
and placements are drawn out of other objects' lanes first, then packed from the back
(:func:`reach.placement_priority`, ``RearrangeConfig.packing_cells``). All loops are bounded.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax.numpy as jnp
import numpy as np

from jaxrecon.env import CameraInfo
from jaxrecon.perception import order, volumes
from jaxrecon.perception.belief import Belief
from jaxrecon.planning import placement
from jaxrecon.planning.grasping import (
    GraspConfig,
    PlaceGoal,
    pick,
    place,
    place_poses,
    placement_end,
    put_back,
    recovery_note,
)
from jaxrecon.planning.primitives import (
    Planner,
    PrimitiveResult,
    extraction_hits,
    grasp_point,
    tcp_pose,
    with_grasp_cuts,
    workspace_cons,
)
from jaxrecon.planning.reach import carry_heights, first_reachable, placement_priority
from jaxrecon.planning.sensing import _done, _reset, go_home, holding, settle


@dataclasses.dataclass(frozen=True)
class RearrangeConfig(GraspConfig):
    """The pick's distances (:class:`GraspConfig`) and the placement search's bounds."""

    #: Yaw angles (radians, relative to the object's current orientation) of the footprint kernels.
    yaws: tuple = (0.0, math.pi / 12, -math.pi / 12, math.pi / 6, -math.pi / 6)
    samples: int = 32  # placements drawn per blocker from the free set
    #: Placements are drawn out of other objects' lanes first, then most enclosed first: by the number of non-free
    #: placements within this many cells (at the same yaw; :func:`reach.placement_priority`), at random among equal
    #: ones; this packs objects against walls and each other and keeps open floor whole for later moves, without
    #: standing in front of other objects. 0: uniformly from the free set.
    packing_cells: int = 2
    ik_tries: int = 8  # of those, at most this many validated by IK (in the order drawn)
    clearance_m: float = 0.01  # obstacles grown by this much in the collision map
    wall_margin_m: float = 0.01  # floor border kept clear at the back and side walls
    goal_seeds: int = 48  # random IK seeds of a placement's family
    #: Per ``rearrange`` call, at most this many moves of objects that are not blockers, to open floor for a
    #: blocker that has no placement (:func:`make_room`; the paper: "it may also move other reconstructed objects
    #: outside this region to open space for placements"); 0 never.
    room_moves: int = 2
    room_tries: int = 3  # per such move, at most this many objects tried (most room opened first)
    #: Heights (metres above the rest) at which an object is carried in over lower objects when no placement is
    #: reachable at its lift (:func:`carry_heights`, :attr:`grasping.PlaceGoal.T_carry`); () never.
    carry_m: tuple = (0.04, 0.06, 0.08, 0.10, 0.12, 0.14)
    #: Place a blocker out of the sweeps of the blockers still to move after it when it can be (else anywhere outside
    #: the target's region); False: anywhere outside the target's region.
    keep_out_of_lanes: bool = True
    #: Leave a reconstructed object that meets only the vision cone where it is when it has no placement (module
    #: docs); False: ``rearrange`` fails then.
    keep_cone_blockers: bool = True
    #: In ``reveal`` (:mod:`jaxrecon.planning.reveal`), when an object in front has no placement out of the lines
    #: of sight to the partly revealed object's whole volume, place it out of those to the object's seen part
    #: (grown by a voxel) instead; False: never.
    reveal_seen_cone: bool = True
    #: In ``reveal``, when an object in front has no placement at all (nor room made for one), take it out, hold it
    #: aside, look and put it back where it stood (``reveal.peek``); False: never.
    reveal_peek: bool = True


#: Radius (metres) of the tool's corridor kept clear for a pick: the suction cup's radius (12.5 mm) plus the
#: checker's margin (5 mm), half its sample spacing (2.5 mm) and 5 mm of the distance bound's slack.
TOOL_CORRIDOR_M = 0.025
#: How far behind the face point's plane (along +x) the corridor reaches, metres: the tool stops at the face and
#: never passes that plane; the checker's 5 mm margin plus 5 mm of the distance bound's slack.
TOOL_BEHIND_M = 0.01


def sweep_and_cone(belief: Belief, camera: CameraInfo, i: int, lift_m: float = 0.02,
                   corridor_m: float = TOOL_CORRIDOR_M):  # fmt: skip
    """(sweep, cone) (X, Y, Z) bool workspace masks of object ``i`` (which objects to move, not a safety check:
    the extraction is checked by ``primitives.extraction_problem`` and the held-object checker).

    sweep: the space in front of ``i`` along -x, at rest and lifted by ``lift_m`` (the union): per (y, z) row
      of ``i``'s plausible volume (:func:`volumes.plausible_volumes`, resampled to workspace voxels by their
      centres), the voxels in front of the row's observed front (:func:`_row_fronts`, from
      :func:`volumes.surface_evidence`). Behind it, the row is
      the object's own space when it is pulled out, as in ``primitives.extraction_problem``. With it, the
      tool's corridor (:func:`tool_corridor`): the tool enters along -x to the grasp point and leaves lifted,
      and the cup is wider than the narrowest objects' faces.
    cone: the vision cone, the workspace voxels that some line of sight from the camera to an observed
      (optimistic) voxel of ``i`` passes through in front of it (:func:`vision_cone`).
    """
    ws = belief.config.workspace
    vol = _centre_sampled(belief)[i]
    seen = _slot_in_workspace(belief, volumes.optimistic(belief.models), i)
    cone = vision_cone(ws.centres_np(), ws.voxel_m, seen, camera) & ~vol & ~seen
    return sweep_volume(belief, i, lift_m, corridor_m, vol), cone


def sweep_volume(belief: Belief, i: int, lift_m: float = 0.02, corridor_m: float = TOOL_CORRIDOR_M, vol=None):
    """(X, Y, Z) bool: the sweep of :func:`sweep_and_cone` alone (``vol``: ``i``'s centre-sampled plausible volume
    on the workspace, when the caller has it)."""
    ws = belief.config.workspace
    vol = _centre_sampled(belief)[i] if vol is None else vol
    k = math.ceil(lift_m / ws.voxel_m - 1e-9)
    front = _row_fronts(vol, _slot_in_workspace(belief, volumes.surface_evidence(belief.models), i))
    lifted = np.full_like(front, -1)
    lifted[:, k:] = front[:, :-k]
    x = np.arange(vol.shape[0])[:, None, None]
    sweep = (x <= front[None]) | (x <= lifted[None])
    face = grasp_point(belief, i)
    if face is not None and corridor_m > 0:
        sweep |= tool_corridor(ws.centres_np(), ws.voxel_m, face, lift_m, corridor_m)
    return sweep


def tool_corridor(
    centres_m: np.ndarray, voxel_m: float, face_m, lift_m: float, radius_m: float, behind_m: float = TOOL_BEHIND_M
) -> np.ndarray:
    """(X, Y, Z) bool: the voxels (centres ``centres_m`` (X, Y, Z, 3), world metres, cubes of side ``voxel_m``)
    whose cube comes within ``radius_m`` of the tool's axis on a pick of the face point ``face_m`` (3,): the
    tcp's straight lines along x from the opening side (any x in front of the face) to the face, at the face's
    height up to ``lift_m`` above it (the approach, the lift and the extraction), and reaches less than
    ``behind_m`` behind the face's plane (x = the face point's): the tool's cup stops at the face."""
    c = np.asarray(centres_m, np.float64)
    h = voxel_m / 2
    x0, y0, z0 = (float(v) for v in face_m)
    gx = np.maximum(c[..., 0] - h - x0, 0.0)  # in front of the face: no gap along x
    gy = np.maximum(np.abs(c[..., 1] - y0) - h, 0.0)
    gz = np.maximum(np.maximum(z0 - (c[..., 2] + h), (c[..., 2] - h) - (z0 + lift_m)), 0.0)
    return (gx**2 + gy**2 + gz**2 < radius_m**2) & (gx < behind_m)


def _slot_in_workspace(belief: Belief, masks, i: int) -> np.ndarray:
    """(X, Y, Z) slot ``i``'s grid mask (of ``masks`` (n_max, ...)) on the workspace, covering; only that slot
    is resampled (:func:`primitives.workspace_cons`)."""
    only = np.zeros(np.shape(masks), bool)
    only[i] = np.asarray(masks)[i]
    return workspace_cons(belief, only)[i]


def _row_fronts(vol: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """(Y, Z) int: per (y, z) row of ``vol`` (X, Y, Z bool), the last x index of the space in front of it: one
    voxel in front of the row's first ``seen`` voxel (surface evidence) (rows grown by one in y and z, as
    :func:`volumes.observed_front_index`), or of its first ``vol`` voxel if that is nearer; -1 for rows
    without volume."""
    grown = _grow_yz(seen)
    first_seen = np.where(grown.any(axis=0), np.argmax(grown, axis=0) - 1, vol.shape[0])
    first_vol = np.where(vol.any(axis=0), np.argmax(vol, axis=0), -1)
    return np.where(first_vol >= 0, np.minimum(first_vol, first_seen), -1)


def _grow_yz(mask: np.ndarray) -> np.ndarray:
    """``mask`` (X, Y, Z) grown by one voxel in y and z (no wrap-around)."""
    out = mask.copy()
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    cur = out.copy()
    cur[:, :, 1:] |= out[:, :, :-1]
    cur[:, :, :-1] |= out[:, :, 1:]
    return cur


def vision_cone(centres_m: np.ndarray, voxel_m: float, seen: np.ndarray, camera: CameraInfo) -> np.ndarray:
    """(X, Y, Z) bool: the voxels (centres ``centres_m`` (X, Y, Z, 3), world metres, side ``voxel_m``) that some
    line of sight from the camera to a ``seen`` voxel passes through, nearer to the camera than that voxel.

    By pixels: the seen voxels are splatted into a far-depth image (each as a square of its projected
    half-diagonal) and a voxel is in the cone when the pixel of its centre holds a farther seen voxel. Camera
    intrinsics and pose come from ``camera``.
    """
    K = np.asarray(camera.intrinsics.K, np.float64)
    W, H = int(camera.intrinsics.width), int(camera.intrinsics.height)
    T_cw = np.linalg.inv(np.asarray(camera.T_world_cam, np.float64))
    f = max(K[0, 0], K[1, 1])

    def proj(p):
        pc = p.reshape(-1, 3) @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = pc[:, 2]
        zs = np.maximum(z, 1e-6)
        return np.floor(K[0, 0] * pc[:, 0] / zs + K[0, 2] + 0.5), np.floor(K[1, 1] * pc[:, 1] / zs + K[1, 2] + 0.5), z

    far = np.full((H, W), -np.inf)
    u, v, z = proj(centres_m[seen])
    ok = z > 1e-3
    u, v, z = u[ok].astype(int), v[ok].astype(int), z[ok]
    r_seen = np.ceil(0.5 * math.sqrt(3) * voxel_m * f / z).astype(int)
    for du in range(-int(r_seen.max(initial=0)), int(r_seen.max(initial=0)) + 1):
        for dv in range(-int(r_seen.max(initial=0)), int(r_seen.max(initial=0)) + 1):
            m = (abs(du) <= r_seen) & (abs(dv) <= r_seen)
            uu, vv = u[m] + du, v[m] + dv
            inside = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H)
            np.maximum.at(far, (vv[inside], uu[inside]), z[m][inside])
    u, v, z = proj(centres_m)
    uu, vv = u.astype(int), v.astype(int)
    ok = (uu >= 0) & (uu < W) & (vv >= 0) & (vv < H) & (z > 1e-3)
    best = np.full(z.shape, -np.inf)
    best[ok] = far[vv[ok], uu[ok]]
    return (z < best).reshape(centres_m.shape[:-1])


def _centre_sampled(belief: Belief) -> np.ndarray:
    """(n_max, X, Y, Z) the plausible volumes on the workspace, by voxel centres (not covering)."""
    ws = belief.config.workspace
    return np.asarray(volumes.in_workspace(belief.models, volumes.plausible_volumes(belief), ws, cover=False))


def blockers(
    belief: Belief, camera: CameraInfo, i: int, lift_m: float = 0.02, floor_band_m: float = 0.0, max_depth_m=None,
    corridor_m: float = TOOL_CORRIDOR_M,
) -> tuple[list[int], dict]:  # fmt: skip
    """(slots to move for ``i``, details). Volumes: :func:`volumes.plausible_volumes` (revealed and reconstructed
    objects' conservative volumes cut to where the object can be), by voxel centres.

    To move: every object whose volume meets ``i``'s sweep, or that its extraction
    check meets (``primitives.extraction_hits`` on the belief as the pick will carry it,
    :func:`primitives.with_grasp_cuts` with ``max_depth_m``; None: no cut), and every reconstructed object whose
    volume meets its tool corridor (:func:`tool_corridor`, radius ``corridor_m``, outside ``i``'s own volume) or
    its vision cone (those meeting only the cone: ``details["cone_only"]``).
    An unreconstructed object that meets only the cone is left where it is (``details["cone_left"]``): ``i``
    is fully revealed, so no object truly stands between it and the camera, and an unreconstructed object's
    volume there is its unseen depth, which moving ``i`` out cannot hit. One that meets only the corridor (not the
    sweep) is left too (``details["corridor_left"]``): the corridor adds the tool's clearance with slack, and
    the pick checks the robot's own motions against every volume (the checker's margin), refusing the pick if
    the tool would come too near it.
    """
    sweep, cone = sweep_and_cone(belief, camera, i, lift_m, corridor_m=0.0)
    cons_ws = _centre_sampled(belief)
    codes = np.asarray(order.status_codes(belief.status))
    active = [int(j) for j in np.flatnonzero(np.asarray(belief.models.label) >= 0) if j != i]
    b_cut = belief if max_depth_m is None else with_grasp_cuts(belief, i, max_depth_m)
    met = set(extraction_hits(b_cut, i, lift_m, floor_band_m)[0])
    corridor = _corridor_obstacles(belief, i, cons_ws, lift_m, corridor_m)
    in_sweep = [j for j in active if np.any(cons_ws[j] & sweep) or j in met]
    in_corridor = [j for j in active if j not in in_sweep and np.any(corridor[j])]
    sweep = sweep | np.any(corridor, axis=0)
    in_cone = [j for j in active if j not in in_sweep and j not in in_corridor and np.any(cons_ws[j] & cone)]
    rec = [j for j in in_corridor + in_cone if codes[j] == order.RECONSTRUCTED]
    hit = in_sweep + rec
    hidden = np.asarray(belief.net_occluded) & sweep & ~cons_ws[i] & ~np.any(cons_ws, axis=0)
    return sorted(hit), {
        "sweep_voxels": int(sweep.sum()),
        "cone_voxels": int(cone.sum()),
        "hidden_in_sweep": int(hidden.sum()),
        "cone_left": [j for j in in_cone if j not in rec],
        "corridor_left": [j for j in in_corridor if j not in rec],
        "cone_only": [j for j in in_cone if j in rec],
    }


def _corridor_obstacles(belief: Belief, i: int, cons_ws, lift_m: float, corridor_m: float):
    """(n_max, X, Y, Z) bool: each object's volume voxels (``cons_ws``, by centres) in ``i``'s tool corridor and
    outside ``i``'s own volume (where the tool does not go)."""
    out = np.zeros_like(cons_ws)
    face = grasp_point(belief, i)
    if face is None or corridor_m <= 0:
        return out
    ws = belief.config.workspace
    corridor = tool_corridor(ws.centres_np(), ws.voxel_m, face, lift_m, corridor_m)
    out[:] = cons_ws & (corridor & ~cons_ws[i])[None]
    out[i] = False
    return out


def plan_placement(
    ctx: Planner, j: int, avoid: np.ndarray, cfg: RearrangeConfig, obstacles: np.ndarray | None = None
) -> tuple[PlaceGoal | None, str]:
    """A placement of ``j`` (not yet picked) validated by IK with the grasp its pick will use, or (None, why).
    ``avoid``, ``obstacles``: (X, Y, Z) workspace masks, as for :func:`reachable_placements`."""
    b = ctx.belief
    face = grasp_point(b, j)
    if face is None:
        return None, f"object {j} has no observed surface"
    T_grid = np.asarray(b.models.T_world_grid, np.float64)[j]
    T_tcp_grid = np.linalg.inv(tcp_pose(face - [cfg.standoff_m, 0, 0])) @ T_grid  # the grasp pick() will make
    with ctx.timed("pose_generation"):
        heights = carry_heights(b, j, cfg)  # tried in order when nothing is reachable at the lift
        free, carry = first_reachable(b, j, avoid, cfg, ctx.floor_band_m, [None, *heights], obstacles)
        priority = placement_priority(b, j, free, cfg) if cfg.packing_cells > 0 and free.any() else None
        drawn = placement.sample_placements(
            jnp.asarray(free), cfg.samples, ctx.split_key(), np.asarray(cfg.yaws), b.config.workspace, priority
        )
    if len(drawn) == 0:
        tried = f"; none carried {', '.join(f'{h:.2f}' for h in heights)} m high either" if heights else ""
        return None, f"no free placement of object {j} ({int(free.sum())} free cells{tried})"
    for x, y, yaw in drawn[: cfg.ik_tries]:
        goal = place_poses(ctx.belief, j, ctx.placed_pose(j, (x, y, yaw)), T_tcp_grid, cfg, carry)
        q_end = placement_end(ctx, j, goal, cfg.goal_seeds)
        if q_end is not None:
            return dataclasses.replace(goal, q_end=q_end), ""
    return None, f"none of {min(len(drawn), cfg.ik_tries)} placements of object {j} is reachable by IK"


def move_object(ctx: Planner, j: int, goal: PlaceGoal, cfg: RearrangeConfig) -> str:
    """Pick ``j``, carry it to ``goal`` (its poses re-derived for the grasp actually made) and set it down, then
    home. "" or why not; a failure while holding puts ``j`` back where it stood."""
    p, why = pick(ctx, j, cfg)
    if p is None:
        return why + settle(ctx)
    ctx.sense()  # j's old place is in view now
    goal = dataclasses.replace(
        place_poses(ctx.belief, j, goal.T_world_grid, ctx.T_tcp_grid, cfg, goal.carry_m), q_end=goal.q_end
    )
    why = place(ctx, goal, cfg)
    if why and ctx.held_slot is not None:
        why = f"{why}; {recovery_note(put_back(ctx, p, cfg))}"
    if why:
        return why + settle(ctx)
    why = go_home(ctx)
    ctx.sense()
    return why


def rearrange(ctx: Planner, i: int, cfg: RearrangeConfig = RearrangeConfig()) -> PrimitiveResult:
    """Clear object ``i``'s sweep volume and vision cone of other objects (see the module docs).

    "refused" when ``i`` is not a known object or a blocker is not reconstructed (nothing moved); "ok" when no
    blocker is left (or only cone blockers left with no placement, ``cfg.keep_cone_blockers``); "failed" with the
    reason otherwise. ``details``: ``blockers`` (at the start), ``moved`` (slot -> (x, y, yaw) placement), ``room``
    (the objects moved to make room, in order), ``cone_kept`` (cone blockers left in place) and the region's sizes.
    """
    t0 = time.perf_counter()
    _reset(ctx)
    i = int(i)
    n = ctx.belief.config.n_max
    if holding(ctx):
        return _done(ctx, "refused", holding(ctx), t0)
    if not 0 <= i < n or int(np.asarray(ctx.belief.models.label)[i]) < 0:
        return _done(ctx, "refused", f"object {i} is not a known object", t0)

    found: list = [None, None]  # (belief, result): the blockers of the belief they were found for

    def find() -> tuple[list[int], dict]:
        """:func:`blockers` of ``ctx.belief`` (once per belief: a belief is immutable, and only moves change it)."""
        if found[0] is not ctx.belief:
            found[:] = (
                ctx.belief,
                blockers(ctx.belief, ctx.env.camera, i, cfg.lift_m, ctx.floor_band_m, cfg.assumed_max_depth_m),
            )
        hit, details = found[1]
        return list(hit), dict(details)

    with ctx.timed("pose_generation"):
        hit, details = find()
    details["blockers"] = list(hit)
    codes = np.asarray(order.status_codes(ctx.belief.status))
    unrec = [j for j in hit if codes[j] != order.RECONSTRUCTED]
    if unrec:
        return _done(ctx, "refused", f"blockers {unrec} of object {i} are not reconstructed", t0, **details)
    moved: dict = {}
    room: list = []
    kept: list = []
    details["moved"], details["room"], details["cone_kept"] = moved, room, kept
    bound = 3 * len(hit) + 1 + cfg.room_moves
    for _ in range(bound):  # each round moves or keeps one object, never one twice: bounded by the objects
        with ctx.timed("pose_generation"):
            sweep, cone = sweep_and_cone(ctx.belief, ctx.env.camera, i)
            now, now_details = find()
        now = [j for j in now if j not in kept]
        if not now:
            if kept:
                return _done(ctx, "ok", f"the vision cone keeps objects {kept} (no placement)", t0, **details)
            return _done(ctx, "ok", "" if moved else f"object {i} has no blockers", t0, **details)
        if any(j in moved for j in now):
            return _done(ctx, "failed", f"moved blockers {sorted(moved)} still block object {i}", t0, **details)
        cons_ws = workspace_cons(ctx.belief)
        front = {j: float(np.argmax(cons_ws[j].any(axis=(1, 2)))) for j in now}
        first = min(now, key=lambda s: front[s])
        keepable = cfg.keep_cone_blockers and first in now_details["cone_only"]
        chain, why = _blocking_chain(ctx, first, i, moved, cfg)
        j = chain[-1] if chain else first
        goal = None
        region = sweep | cone | cons_ws[i]  # where a placed blocker must not stay
        if not why:
            with ctx.timed("pose_generation"):
                region = region | chain_lanes(ctx.belief, chain, cfg)
            goal = _out_of_lanes(ctx, j, [k for k in now if k not in chain], region, cfg)
        if not why and goal is None:
            goal, why = _placement_or_room(ctx, j, region, moved, room, cfg)
            if goal is None and not why:  # another object moved out of j's way: plan j again on the next round
                continue
        if goal is None and keepable:  # no way to move it: leave it in the cone
            kept.append(first)
            continue
        if goal is None:
            return _done(ctx, "failed", why, t0, **details)
        why = move_object(ctx, j, goal, cfg)
        if why:
            return _done(ctx, "failed", f"moving blocker {j}: {why}", t0, still_held=ctx.held_slot is not None,
                         **details)  # fmt: skip
        moved[j] = _xy_yaw(goal.T_world_grid)
    return _done(ctx, "failed", f"blockers of object {i} remain after {bound} moves", t0, **details)


def _out_of_lanes(ctx: Planner, j: int, others: list, avoid: np.ndarray, cfg: RearrangeConfig) -> PlaceGoal | None:
    """A placement of ``j`` (:func:`plan_placement`) outside ``avoid`` and out of the sweeps of ``others`` (the
    blockers still to move after it: set down there, ``j`` would be in their way), or None (none, or no others)."""
    if not others or not cfg.keep_out_of_lanes:
        return None
    with ctx.timed("pose_generation"):
        lanes = np.any([sweep_volume(ctx.belief, k, cfg.lift_m) for k in others], axis=0)
    return plan_placement(ctx, j, avoid | lanes, cfg)[0]


def _placement_or_room(ctx: Planner, j: int, avoid: np.ndarray, moved: dict, room: list, cfg: RearrangeConfig):
    """(goal, "") a placement of ``j`` outside ``avoid`` (:func:`plan_placement`); else, while ``room`` (the
    objects moved to make room so far, appended to) is shorter than ``cfg.room_moves``, (None, "") after
    :func:`make_room` moved another object out of ``j``'s way (plan ``j`` again on the new belief); else (None,
    why not)."""
    goal, why = plan_placement(ctx, j, avoid, cfg)
    if goal is None and len(room) < cfg.room_moves:
        k, room_why = make_room(ctx, j, avoid, moved, cfg)
        if k >= 0:
            room.append(k)
            return None, ""
        why = f"{why}; {room_why}"
    return goal, why


def _xy_yaw(T_world_grid) -> tuple[float, float, float]:
    """(x, y, yaw about z) of a placement's grid pose (4, 4), metres and radians: what ``details["moved"]`` keeps."""
    T = np.asarray(T_world_grid, np.float64)
    return float(T[0, 3]), float(T[1, 3]), float(math.atan2(T[1, 0], T[0, 0]))


def _without(belief: Belief, k: int) -> Belief:
    """``belief`` with slot ``k`` inactive: the floor as it would be with object ``k`` gone (a reconstructed
    object's own place was seen free while it was out for sensing)."""
    label = np.asarray(belief.models.label).copy()
    label[k] = -1
    return dataclasses.replace(belief, models=dataclasses.replace(belief.models, label=jnp.asarray(label)))


def _push_lane(belief: Belief, j: int, free: np.ndarray, cfg: RearrangeConfig) -> np.ndarray:
    """(X, Y, Z) bool: the workspace columns that ``j``'s footprint crosses when pushed in straight to the
    front-most of the ``free`` (K, X, Y) placements (the shortest lane; the first yaw and column of that row), from
    the opening to that placement, floor to top (a voxel of slack each side)."""
    ws = belief.config.workspace
    cells = np.argwhere(free)
    k, x, y = (int(v) for v in cells[np.lexsort((cells[:, 2], cells[:, 0], cells[:, 1]))[0]])
    kernel = np.asarray(placement.footprints(belief.models, j, jnp.asarray(cfg.yaws), cell_m=ws.voxel_m))[k]
    c = (kernel.shape[0] - 1) // 2
    rows, cols = np.nonzero(kernel)
    lane = np.zeros(ws.shape, bool)
    lane[: max(0, x + rows.max() - c + 2), max(0, y + cols.min() - c - 1) : max(0, y + cols.max() - c + 2)] = True
    return lane


def make_room(ctx: Planner, j: int, avoid: np.ndarray, moved: dict, cfg: RearrangeConfig) -> tuple[int, str]:
    """Move one reconstructed object out of the way of ``j``'s placement: (the object moved, "") or (-1, why not).

    Tried: reconstructed objects other than ``j`` whose volume is outside ``avoid`` ((X, Y, Z) workspace mask, the
    region the placement must keep out of), not moved yet (``moved``), whose own extraction is clear, and without
    which ``j`` would have reachable placements (:func:`reach.first_reachable` on the belief without them), most
    such placements first, at most ``cfg.room_tries``. Each is placed outside ``avoid`` and out of the lane of the
    front-most of ``j``'s placements that its going opens (:func:`_push_lane`), validated by IK, and moved like a
    blocker (:func:`move_object`). When another reconstructed object is in such an object's extraction sweep, the
    first of that chain (:func:`_blocking_chain`) is moved instead, out of the same region and of the chain's sweeps
    (:func:`chain_lanes`): the next call, if the caller's budget allows, moves the object itself. The caller plans
    ``j`` again on the new belief."""
    b = ctx.belief
    codes = np.asarray(order.status_codes(b.status))
    cons_ws = workspace_cons(b)
    labels = np.asarray(b.models.label)
    gains = []
    with ctx.timed("pose_generation"):
        heights = carry_heights(b, j, cfg)
        for k in np.flatnonzero((labels >= 0) & (codes == order.RECONSTRUCTED)):
            k = int(k)
            if k == j or k in moved or (cons_ws[k] & avoid).any():
                continue
            free, _ = first_reachable(_without(b, k), j, avoid, cfg, ctx.floor_band_m, [None, *heights])
            if free.any():
                gains.append((int(free.sum()), k, free))
    if not gains:
        return -1, f"no other object's move opens a placement of object {j}"
    whys = []
    for _, k, free in sorted(gains, key=lambda g: (-g[0], g[1]))[: cfg.room_tries]:
        chain, why = _blocking_chain(ctx, k, j, moved, cfg)
        if why:
            whys.append(f"object {k}: {why}")
            continue
        first = chain[-1]
        with ctx.timed("pose_generation"):
            lane = _push_lane(b, j, free, cfg) | chain_lanes(b, chain, cfg)
        goal, why = plan_placement(ctx, first, avoid | lane, cfg)
        if goal is None:
            whys.append(f"object {k}: {why}" if first == k else f"object {k}: object {first} in its way: {why}")
            continue
        why = move_object(ctx, first, goal, cfg)
        if why:
            return -1, f"moving object {first} to make room for object {j}: {why}"
        moved[first] = _xy_yaw(goal.T_world_grid)
        return first, ""
    return -1, f"no room made for object {j}: " + "; ".join(whys)


def _blocking_chain(ctx: Planner, j: int, i: int, moved: dict, cfg: RearrangeConfig) -> tuple[list, str]:
    """(the chain ``[j, ..., first]``, "") where each object's extraction sweep meets the next and the last's is
    clear: ``first`` is the object to move first so that blocker ``j`` can be moved (``[j]`` when ``j``'s own sweep
    is clear); or ([], why none can). Every object met must be reconstructed, not ``i``, not already moved."""
    codes = np.asarray(order.status_codes(ctx.belief.status))
    chain = [j]
    for _ in range(ctx.belief.config.n_max):
        k = chain[-1]
        met, hidden, why = extraction_hits(
            with_grasp_cuts(ctx.belief, k, cfg.assumed_max_depth_m), k, cfg.lift_m, ctx.floor_band_m
        )
        if why or hidden:
            return [], f"blocker {j} cannot be moved now: object {k}: {why or f'{hidden} never-observed-free cubes'}"
        if not met:
            return chain, ""
        bad = [m for m in met if m == i or m in chain or m in moved or codes[m] != order.RECONSTRUCTED]
        if bad:
            return [], f"blocker {j} cannot be moved now: the extraction sweep of object {k} meets objects {met}"
        chain.append(met[0])
    return [], f"blocker {j} cannot be moved now: a chain of {len(chain)} objects in each other's way"


def chain_lanes(belief: Belief, chain: list, cfg: RearrangeConfig) -> np.ndarray:
    """(X, Y, Z) bool: the sweep volumes (:func:`sweep_volume`) of every object of ``chain`` (:func:`_blocking_chain`)
    but its last, the one moved first. That object must be placed out of them, or it is still in the way of the
    objects it was moved for (and, moved once, cannot be moved again); all False for a chain of one."""
    lanes = np.zeros(belief.config.workspace.shape, bool)
    for k in chain[:-1]:
        lanes |= sweep_volume(belief, k, cfg.lift_m)
    return lanes
