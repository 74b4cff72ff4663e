"""``reveal(k)`` (the paper's vis_rearrange): move the reconstructed objects in front of the partly revealed object
``k`` out of its way, so that the camera sees more of it.

Each object in front (front-most first, a blocker's own blockers first, as in :func:`rearrange.rearrange`) goes to a
placement outside ``k``'s conservative volume and outside the lines of sight to it (its vision cone,
:func:`rearrange.vision_cone`), out of the sweeps of the objects in front still to move when it can be
(``RearrangeConfig.keep_out_of_lanes``). An object moved first because it stands in the way of one in front always
keeps out of the sweeps of the chain it was moved for (:func:`rearrange.chain_lanes`). A partly revealed object's
volume holds all the space it may fill, often a long shadow, and the lines of sight to all of it can cover much of
the floor in front. When an object has no such placement, it is placed out of the lines of sight to ``k``'s seen
part, grown by a voxel (``RearrangeConfig.reveal_seen_cone``): it then no longer stands where it hides what was seen
of ``k``, so moving it shows the camera the part of ``k`` it hid, and ``k``'s status is decided again from the new
frame. When that fails too, another reconstructed object may first be moved out of its way
(:func:`rearrange.make_room`, at most ``cfg.room_moves`` such moves). When no room can be made either, the object in
front is taken out, held aside and put back where it stood (:func:`peek`, ``RearrangeConfig.reveal_peek``): that
needs no floor, and the camera sees ``k`` and the space the object hid while it is out. All loops are bounded. Only
the placements' regions differ: every motion is planned and checked as in :func:`rearrange.rearrange`.
"""

from __future__ import annotations

import time

import numpy as np

from jaxrecon.perception import order, volumes
from jaxrecon.planning.grasping import pick, put_back, recovery_note
from jaxrecon.planning.primitives import Planner, PrimitiveResult, grasp_point, workspace_cons
from jaxrecon.planning.rearrange import (
    RearrangeConfig,
    _blocking_chain,
    _grow_yz,
    _out_of_lanes,
    _placement_or_room,
    _slot_in_workspace,
    _xy_yaw,
    chain_lanes,
    move_object,
    plan_placement,
    vision_cone,
)
from jaxrecon.planning.sensing import (
    ReconstructConfig,
    _done,
    _reset,
    _sensing_pose,
    go_home,
    holding,
    sensing_centre,
    settle,
)


def reveal_regions(ctx: Planner, k: int, cfg: RearrangeConfig) -> list[np.ndarray]:
    """The regions ((X, Y, Z) bool workspace masks) an object moved for ``k`` must keep out of, strictest first:
    ``k``'s volume (:func:`primitives.workspace_cons`) and the lines of sight to all of it; then (with
    ``cfg.reveal_seen_cone``) ``k``'s volume and the lines of sight to its seen part (its optimistic voxels,
    grown by one voxel along every axis)."""
    b = ctx.belief
    ws = b.config.workspace
    cons = workspace_cons(b)[k]
    regions = [vision_cone(ws.centres_np(), ws.voxel_m, cons, ctx.env.camera) | cons]
    if cfg.reveal_seen_cone:
        seen = _slot_in_workspace(b, volumes.optimistic(b.models), k)
        grown = _grow_yz(seen)
        grown[1:] |= grown[:-1].copy()
        grown[:-1] |= grown[1:].copy()
        regions.append(vision_cone(ws.centres_np(), ws.voxel_m, grown, ctx.env.camera) | cons)
    return regions


def _placement(ctx: Planner, j: int, regions: list, moved: dict, room: list, narrowed: list, cfg: RearrangeConfig):
    """(goal, "") a placement of ``j`` outside the first of ``regions`` that has one (``narrowed`` gets ``j`` when
    it is not the first); else, as :func:`rearrange._placement_or_room` on the last region: (None, "") after
    :func:`rearrange.make_room` moved another object out of ``j``'s way (plan ``j`` again on the new belief), or
    (None, why not)."""
    whys = []
    for region in regions[:-1]:
        goal, why = plan_placement(ctx, j, region, cfg)
        if goal is not None:
            return goal, ""
        whys.append(why)
    goal, why = _placement_or_room(ctx, j, regions[-1], moved, room, cfg)
    if goal is not None and len(regions) > 1:
        narrowed.append(j)
    if goal is not None or not why:
        return goal, ""
    return None, "; ".join(whys + [f"out of the view of the seen part only: {why}" if whys else why])


def reveal(ctx: Planner, k: int, cfg: RearrangeConfig = RearrangeConfig()) -> PrimitiveResult:
    """Move the reconstructed objects seen in front of the partly revealed object ``k`` (``belief.in_front``, the
    latest frame) out of its way (see the module docs). With ``k`` jointly hidden by several objects that were
    each put back where they stood, no ``reconstruct`` can reveal it; moving them can.

    "refused" when ``k`` is not a partly revealed known object or no reconstructed object is in front of it
    (nothing moved); "ok" when every such object was moved; "failed" with the reason otherwise. ``details``:
    ``fronts``, ``moved`` (slot -> (x, y, yaw), the room moves too), ``room`` (the objects moved to make room, in
    order), ``narrowed`` (the objects placed out of the view of ``k``'s seen part only) and, after a
    :func:`peek`, ``peeked`` (the objects held aside, each at most once, in order): "ok" as soon as ``k`` is revealed,
    else "failed" once every object in front was moved or peeked behind."""
    t0 = time.perf_counter()
    _reset(ctx)
    k = int(k)
    b = ctx.belief
    if holding(ctx):
        return _done(ctx, "refused", holding(ctx), t0)
    codes = np.asarray(order.status_codes(b.status))
    if not 0 <= k < b.config.n_max or int(np.asarray(b.models.label)[k]) < 0 or codes[k] != order.PARTIAL:
        return _done(ctx, "refused", f"object {k} is not a partly revealed known object", t0)
    in_front = np.asarray(b.in_front)[:, k]
    fronts = [int(j) for j in np.flatnonzero(in_front > 0) if codes[j] == order.RECONSTRUCTED]
    if not fronts:
        return _done(ctx, "refused", f"no reconstructed object is in front of object {k}", t0)
    moved: dict = {}
    room: list = []
    narrowed: list = []
    peeked: list = []
    info = dict(fronts=fronts, moved=moved, room=room, narrowed=narrowed, peeked=peeked)  # every outcome's details
    notes: list = []  # why the peeks did not reveal k
    # Each round moves an object (never one twice), makes room (at most cfg.room_moves) or peeks behind an object in
    # front (never one twice).
    for _ in range(3 * len(fronts) + 1 + cfg.room_moves):
        todo = [j for j in fronts if j not in moved and j not in peeked]
        if not todo:
            if peeked:
                return _done(ctx, "failed", f"object {k} still partly hidden after peeks behind objects {peeked}: "
                             + "; ".join(notes), t0, **info)  # fmt: skip
            return _done(ctx, "ok", "", t0, **info)
        with ctx.timed("pose_generation"):
            cons_ws = workspace_cons(ctx.belief)
            regions = reveal_regions(ctx, k, cfg)
        front = {j: float(np.argmax(cons_ws[j].any(axis=(1, 2)))) for j in todo}
        chain, why = _blocking_chain(ctx, min(todo, key=lambda s: front[s]), k, moved, cfg)
        if why:
            return _done(ctx, "failed", why, t0, **info)
        j = chain[-1]
        with ctx.timed("pose_generation"):
            lanes = chain_lanes(ctx.belief, chain, cfg)
        regions = [r | lanes for r in regions]
        goal = _out_of_lanes(ctx, j, [f for f in todo if f not in chain], regions[0], cfg)
        if goal is None:
            goal, why = _placement(ctx, j, regions, moved, room, narrowed, cfg)
        if goal is None and not why:  # another object moved out of j's way: plan j again on the next round
            continue
        if goal is None and cfg.reveal_peek and j in fronts:  # no floor for j: look behind it, put it back
            peeked.append(j)
            peek_why = _peek(ctx, j, cfg)
            if int(order.status_codes(ctx.belief.status)[k]) == order.REVEALED:
                return _done(ctx, "ok", f"object {k} was revealed while object {j} was held aside", t0, **info)
            if ctx.held_slot is not None:
                return _done(ctx, "failed", f"peeking behind object {j}: {peek_why}", t0, still_held=True, **info)
            notes.append(f"object {j}: {why}" + (f" ({peek_why})" if peek_why else ""))
            continue  # the other objects in front, on the belief the peek updated
        if goal is None:
            return _done(ctx, "failed", why, t0, **info)
        why = move_object(ctx, j, goal, cfg)
        if why:
            return _done(ctx, "failed", f"moving object {j}: {why}", t0, still_held=ctx.held_slot is not None, **info)
        moved[j] = _xy_yaw(goal.T_world_grid)
    return _done(ctx, "failed", f"objects in front of object {k} remain after the move bound", t0, **info)


def peek(ctx: Planner, j: int, cfg: RearrangeConfig = RearrangeConfig()) -> PrimitiveResult:
    """Take the reconstructed object ``j`` out of the shelf, hold it aside, look, and put it back where it stood
    (see :func:`_peek`). "refused" when ``j`` is not a reconstructed object (nothing moved); "ok" when it is back
    and the robot home; "failed" with the reason otherwise (``details["still_held"]``)."""
    t0 = time.perf_counter()
    _reset(ctx)
    j = int(j)
    b = ctx.belief
    if holding(ctx):
        return _done(ctx, "refused", holding(ctx), t0)
    if not 0 <= j < b.config.n_max or int(np.asarray(order.status_codes(b.status))[j]) != order.RECONSTRUCTED:
        return _done(ctx, "refused", f"object {j} is not a reconstructed object", t0)
    why = _peek(ctx, j, cfg)
    return _done(ctx, "failed" if why else "ok", why, t0, still_held=ctx.held_slot is not None)


def _peek(ctx: Planner, j: int, cfg: RearrangeConfig, sensing: ReconstructConfig = ReconstructConfig()) -> str:
    """Pick the reconstructed ``j`` (:func:`grasping.pick`, which checks its extraction), hold it at the best
    reachable sensing pose on the side away from its place (:func:`sensing.sensing_centre`; the shelf behind its
    place is then in view), observe, put it back exactly (:func:`grasping.put_back`), home, observe. The space
    ``j`` leaves is its own, so no placement is needed. "" or why not; a failure while holding puts ``j`` back."""
    face = grasp_point(ctx.belief, j)
    if face is None:
        return f"object {j} has no observed surface"
    centre = sensing_centre(sensing, float(face[1]))
    p, why = pick(ctx, j, cfg)
    if p is None:
        return why + settle(ctx)
    ctx.sense()
    ctx.checker.update(ctx.belief, held_slot=j, T_tcp_grid=ctx.T_tcp_grid)
    path, aside, _ = _sensing_pose(ctx, j, sensing, centre)
    if path is not None:
        aside = ctx.execute(path, f"hold {j} aside")
        if not aside:
            ctx.sense()
    why = put_back(ctx, p, cfg)
    if why:
        return f"{aside or 'held aside'}; {recovery_note(why)}" + settle(ctx)
    why = go_home(ctx)
    ctx.sense()
    return why or (f"not held aside: {aside}" if aside else "")
