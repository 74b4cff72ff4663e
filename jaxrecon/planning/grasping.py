"""Pick and place with the suction tool: grasp an object's observed front face, lift it, pull it straight out of
the shelf (:func:`pick`); put it back where it stood (:func:`put_back`) or set it down at a new placement
(:func:`place`). Used by ``reconstruct`` and ``rearrange`` (see :mod:`jaxrecon.planning.primitives` for the
safety rules these follow).

Every executed motion is planned by ``MotionPlanner.plan`` or ``MotionPlanner.cartesian_path`` (dense, re-checked),
or is a line of the pick's IK family (:func:`jaxrecon.planning.families.family_chain`: kinematic walks, the same
tracking as ``cartesian_path``) densified and re-checked (``Planner.checked``), always with the checker configured
for what is held. Executing the family's own lines keeps the approach, the lift and the pull on the configurations the
family was chosen for (re-tracking them from the pre-grasp could end in another posture at the touch).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from jaxrecon.env import SuctionEvent
from jaxrecon.perception import volumes
from jaxrecon.perception.belief import Belief
from jaxrecon.perception.update import grasp_offset
from jaxrecon.planning.families import family, family_chain, walk
from jaxrecon.planning.primitives import (
    Planner,
    extraction_problem,
    grasp_point,
    mark_outside_empty,
    rest_problem,
    set_grid_pose,
    slot_points,
    tcp_pose,
)
from jaxrecon.planning.stacking import lift_sweep_problem


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Distances of the pick-and-place lines, metres."""

    pregrasp_m: float = 0.05  # tcp this far in front of the face before the straight approach
    standoff_m: float = 0.0015  # tcp this far in front of the observed face at the attach
    lift_m: float = 0.02
    #: When the lift at rest is refused (:func:`stacking.lift_sweep_problem`), the pick tries these slides along
    #: -x at rest height before the lift, in order (the slide is the extraction's start at no lift); () disables.
    slides_m: tuple[float, ...] = (0.012, 0.024)
    #: The held volume's voxel faces end this far in front of the shelf (x = 0) after extraction.
    out_margin_m: float = 0.015
    #: PRIOR on object size (see primitives' module docs); None disables it.
    assumed_max_depth_m: float | None = 0.16
    #: Random IK seeds tried for the family of a pick or a placement.
    family_seeds: int = 160
    #: A set-down is refused when the executed rest (IK within 1 mm, 1 degree) would put the object's volume
    #: lower than planned by more than this anywhere (:func:`set_down_drop`); the world counts 1 mm as contact.
    max_drop_m: float = 5e-4


@dataclasses.dataclass
class Pick:
    """A held object and the executed straight segments that got it out (each a dense (T, 7) path).

    Attributes:
      slot: the held slot.
      approach: pre-grasp -> touch; lift: touch -> lifted (touch -> slid -> lifted when ``slide_m`` > 0);
        extract: lifted -> out of the shelf.
      executed: the segments executed so far after the attach, in order (``[touch]``, then lift, extract).
      q_out: the configuration after the extraction (None until it is executed).
      ignore_boxes: shelf boxes the lift and the pull cannot approach (:func:`receding_boxes`), not checked against
        the held object on those lines.
      slide_m: how far the object slid along -x at rest height before its lift, metres (0: lifted where it stood).
      lift_belief: the belief the pick's lift check passed on (the held volume at rest, before the attach). The
        put-back's lowering is that lift reversed on the same joint path, in a world where nothing but the held
        object has moved since, so it is checked on this belief (:func:`put_back`), not on a later one whose held
        volume has shrunk and no longer covers the object's own former space.
    """

    slot: int
    approach: np.ndarray
    lift: np.ndarray
    extract: np.ndarray | None = None
    executed: list = dataclasses.field(default_factory=list)
    q_out: np.ndarray | None = None
    ignore_boxes: tuple = ()
    slide_m: float = 0.0
    lift_belief: Belief | None = None

    @property
    def q_touch(self) -> np.ndarray:
        return self.approach[-1]


def event(index: int, kind: str, obj) -> SuctionEvent:
    return SuctionEvent(int(index), kind, obj)


def cons_in_shelf(b: Belief, i: int) -> np.ndarray:
    return np.asarray(volumes.conservative_in_shelf(b))[i]


def out_distance(b: Belief, i: int, out_margin_m: float, T_world_grid=None) -> float:
    """How far (metres, along -x) the held volume of ``i`` (at ``T_world_grid``, default its belief pose) must
    travel for its voxel faces to end ``out_margin_m`` in front of the shelf (x = 0)."""
    pts = slot_points(b, i, cons_in_shelf(b, i), T_world_grid)
    return float(pts[:, 0].max() + b.models.grid.voxel_m / 2 + out_margin_m)


def pick(
    ctx: Planner, i: int, cfg: GraspConfig, fail_after_attach: bool = False, sweep_checked: bool = False
) -> tuple[Pick | None, str]:
    """Grasp ``i`` on its observed front face, lift it by ``lift_m`` and pull it straight out along -x.

    When the lift where ``i`` stands is refused (:func:`stacking.lift_sweep_problem`), the first of
    ``cfg.slides_m`` whose slide passes the extraction check at no lift and whose lift after that slide passes
    the lift check is used: ``i`` is slid straight along -x at rest height, then lifted and pulled. (The lift
    then sweeps the space over the object's own front part instead of the unseen strip over its back edge.)

    The caller has checked that ``i`` may be touched. On success the robot holds ``i`` out of the shelf
    (``ctx.held_slot``, ``ctx.T_tcp_grid`` set; the belief carries the known-empty cuts of the held volume)
    and the :class:`Pick` says how to put it back. On failure: (None, why); if it failed after the attach,
    the object was put back first (:func:`put_back`), and the reason says whether that worked.
    ``fail_after_attach`` (testing only) fails on purpose right after the attach. ``sweep_checked``: the caller
    already found ``primitives.extraction_problem`` empty for this belief and configuration (not repeated).
    """
    if ctx.held_slot is not None:  # planning below assumes an empty cup
        return None, f"the robot holds object {ctx.held_slot}"
    b = ctx.belief
    face = grasp_point(b, i)
    if face is None:
        return None, f"object {i} has no observed surface"
    T_touch = tcp_pose(face - [cfg.standoff_m, 0, 0])
    T_pre = tcp_pose(face - [cfg.pregrasp_m, 0, 0])
    # The held volume as it will be after the attach (with the prior), lifted: how far the extraction goes.
    b_held = mark_outside_empty(b, i, face[0], cfg.assumed_max_depth_m)
    why = "" if sweep_checked else extraction_problem(b_held, i, cfg.lift_m, ctx.floor_band_m)
    if why:
        return None, why
    slide_m, why = lift_slide(ctx, b_held, i, cfg)
    if why:
        return None, f"lift: {why}"
    T_slid = T_touch.copy()
    T_slid[0, 3] -= slide_m
    T_lift = T_slid.copy()
    T_lift[2, 3] += cfg.lift_m
    T_out = T_touch.copy()
    T_out[2, 3] += cfg.lift_m
    T_out[0, 3] -= out_distance(b_held, i, cfg.out_margin_m)

    approach_free = touch_filter(ctx, b, i, b)  # the approach's checker: the target exempt for the cup zone only
    ctx.checker.update(b)
    chain = family_chain(
        ctx, T_lift, T_out, T_touch, T_pre, cfg.family_seeds, end_walk_free=approach_free, lift_too=True,
        T_touch_via=T_slid if slide_m > 0 else None,
    )  # fmt: skip
    if chain is None:
        return None, f"no free pre-grasp of object {i} from which the extraction is reachable"
    path, why = ctx.plan(chain.q_end, "to pre-grasp")
    if path is None:
        return None, why
    why = ctx.execute(path, f"to pre-grasp {i}")
    if why:
        return None, why
    # The chain's straight lines (the family's own configurations, re-checked densely): the approach and the lift
    # with the target exempt for the cup zone only.
    ctx.checker.update(b, ignore_slot=i)
    approach, why = ctx.checked(chain.approach, "approach")
    if approach is None:
        return None, why
    lift, why = ctx.checked(chain.lift, "lift")
    if lift is None:
        return None, why
    why = ctx.execute(approach, f"approach {i}", events=[event(len(approach) - 1, "attach", i)])
    if why:
        back = approach[::-1][np.argmin(np.max(np.abs(approach[::-1] - ctx.q()), axis=1)) :]
        ctx.execute(back, "retreat after failed attach")
        return None, why
    # Holding i: the held volume rides the tcp. Its outside-the-shelf voxels (and, by the prior, those deeper
    # than assumed_max_depth_m behind its front) are known empty.
    ctx.belief = b_held
    T_stood = np.asarray(b.models.T_world_grid, np.float64)[i]  # at its first pick: upright on the floor
    ctx.rest_z_m.setdefault(i, float(T_stood[2, 3]))
    ctx.held_slot, ctx.T_tcp_grid = i, grasp_offset(b_held, i, ctx.kin.fk(approach[-1:])[0])
    held_pts = slot_points(b_held, i, volumes.plausible_volumes(b_held)[i])
    ignore = receding_boxes(np.asarray(ctx.env.shelf.boxes), held_pts.min(0), held_pts.max(0), cfg.lift_m)
    p = Pick(i, approach, lift, executed=[approach[-1:]], ignore_boxes=ignore, slide_m=slide_m, lift_belief=b_held)

    def fail(reason: str) -> tuple[None, str]:
        return None, f"{reason}; {recovery_note(put_back(ctx, p, cfg))}"

    if fail_after_attach:
        return fail("injected failure after the attach")
    _check_for_extraction(ctx, p)
    # A vertical lift only nears the shelf boxes it does not ignore, so its end bounds it; a slide is checked whole.
    if not ctx.recheck(lift if slide_m > 0 else lift[-1:]):
        return fail("the held object is not free at the lifted pose" + (" or on the slide" if slide_m > 0 else ""))
    p.executed = [lift]
    why = ctx.execute(lift, f"lift {i}")
    if why:
        return fail(why)
    extract, why = ctx.checked(chain.extract, "extract")
    if extract is None:
        return fail(why)
    p.extract = extract
    p.executed.append(extract)
    why = ctx.execute(extract, f"extract {i}")
    if why:
        return fail(why)
    p.q_out = extract[-1]
    return p, ""


def lift_slide(ctx: Planner, b_held: Belief, i: int, cfg: GraspConfig) -> tuple[float, str]:
    """(slide, "") with the slide along -x before the lift of ``i`` (metres; 0 when the lift where it stands is
    safe), or (0, why not) naming the lift's problem where it stands. ``b_held``: the belief as the attach will
    carry it. A slide must pass ``primitives.extraction_problem`` at no lift (its sweep, and on to the opening) and
    the lift after it :func:`stacking.lift_sweep_problem` with ``slide_m``; ``cfg.slides_m`` are tried in order."""
    with ctx.timed("motion_planning"):
        why = lift_sweep_problem(b_held, i, cfg.lift_m)
        if not why or not cfg.slides_m:
            return 0.0, why
        if extraction_problem(b_held, i, 0.0, ctx.floor_band_m):
            return 0.0, why
        for s in cfg.slides_m:
            if not lift_sweep_problem(b_held, i, cfg.lift_m, slide_m=s):
                return float(s), ""
    return 0.0, why


def receding_boxes(boxes: np.ndarray, lo: np.ndarray, hi: np.ndarray, lift_m: float) -> tuple[int, ...]:
    """Indices of the axis-aligned shelf boxes (K, 2, 3) that lifting a volume with bounding box ``lo``-``hi``
    (world, metres) and pulling it along -x (in either order or in parts: a pick's slide, lift and pull) cannot
    bring closer to any of its points.

    The distance from a point to a box is the norm of the per-axis gaps. Lifting changes only the z gap, which
    cannot shrink if the box does not start above the point (box ``lo_z <= lo[2]``); pulling along -x changes
    only the x gap, which cannot shrink if the box reaches at least as far back as the point (box
    ``hi_x >= hi[0]``). ``lift_m`` does not enter: the conditions hold throughout both motions."""
    del lift_m
    out = []
    for k, (blo, bhi) in enumerate(np.asarray(boxes, np.float64).reshape(-1, 2, 3)):
        if blo[2] <= lo[2] and bhi[0] >= hi[0]:
            out.append(k)
    return tuple(out)


def _check_for_extraction(ctx: Planner, p: Pick) -> None:
    """Configure the checker for the lift and the extraction (and their reverses) of the held ``p.slot``: the held
    volume against the shelf boxes it may approach and the robot only; its sweep against belief obstacles was
    checked by ``primitives.extraction_problem`` before the pick (see :mod:`jaxrecon.planning.primitives`).

    The belief obstacles leave out the held object's volume at its rest pose (where the pick found it and the
    put-back returns it), as they did when the pull started: the object itself stands there at the ends of
    these lines, and while it is out in front of the camera it hides its own former place from view. The cup zone
    is exempt from other objects' voxels behind the held object's front at rest (``cup_behind_held``): on these
    lines the object stays between them and the cup."""
    everything = np.ones(ctx.belief.config.workspace.shape, bool)
    T_rest = ctx.kin.fk(p.q_touch[None])[0] @ ctx.T_tcp_grid
    ctx.checker.update(
        set_grid_pose(ctx.belief, p.slot, T_rest), held_slot=p.slot, T_tcp_grid=ctx.T_tcp_grid,
        held_exempt=everything, held_ignore_boxes=p.ignore_boxes, cup_behind_held=True,
    )  # fmt: skip


def recovery_note(problem: str) -> str:
    return "object put back" if not problem else f"recovery failed: {problem}"


def put_back(ctx: Planner, p: Pick, cfg: GraspConfig) -> str:
    """Holding ``p.slot``: back to the post-extraction pose if the robot left it (planned, held checker), then
    the executed straight segments reversed (each re-checked with the held checker, from the configuration
    nearest to where the robot is), lower with the lift reversed (its sweep checked on :attr:`Pick.lift_belief`)
    and detach, retreat along the approach reversed.
    "" or why not (the message says whether the object is still held)."""
    i = p.slot
    ctx.checker.update(ctx.belief, held_slot=i, T_tcp_grid=ctx.T_tcp_grid)
    if p.q_out is not None and np.max(np.abs(ctx.q() - p.q_out)) > 1e-9:
        on_line = np.min(np.max(np.abs(p.executed[-1] - ctx.q()), axis=1)) <= 1e-6
        if not on_line:
            why = _plan_and_go(ctx, p.q_out, "back to the post-extraction pose", f"return {i}")
            if why:
                return why + " (object still held)"
    _check_for_extraction(ctx, p)
    for seg in p.executed[:0:-1]:
        back = seg[::-1]
        back = back[int(np.argmin(np.max(np.abs(back - ctx.q()), axis=1))) :]
        if np.max(np.abs(back[0] - ctx.q())) > 1e-6 or not ctx.recheck(back):
            return "the way back into the shelf is not free (object still held)"
        why = ctx.execute(back, f"insert {i}")
        if why:
            return why + " (object still held)"
    down = p.executed[0][::-1]
    down = down[int(np.argmin(np.max(np.abs(down - ctx.q()), axis=1))) :]
    if np.max(np.abs(down[0] - ctx.q())) > 1e-6:
        return "not on the lift line (object still held)"
    T_rest = ctx.kin.fk(p.q_touch[None])[0] @ ctx.T_tcp_grid
    why = _lower_and_release(ctx, i, cfg, down, T_rest, f"place back {i}", slide_m=p.slide_m, lift_belief=p.lift_belief)
    if why:
        return why
    retreat = p.approach[::-1]
    if not ctx.recheck(retreat):
        return "the retreat is not free (object placed back)"
    return ctx.execute(retreat, f"retreat {i}")


def _retract(ctx: Planner, i: int, insert: np.ndarray) -> str:
    """Holding ``i`` at the end of the executed straight ``insert`` (dense): back out along it, re-checked with the
    held checker, so that a recovery plans from outside the shelf. The note to append to the failure."""
    ctx.checker.update(ctx.belief, held_slot=i, T_tcp_grid=ctx.T_tcp_grid)
    back, why = ctx.checked(insert[::-1], "retract")
    if back is None:
        return f"; not retracted: {why} (object still held)"
    why = ctx.execute(back, f"retract {i}")
    return f"; retract: {why} (object still held)" if why else "; retracted out of the shelf (object still held)"


def _plan_and_go(ctx: Planner, q_goal: np.ndarray, plan_label: str, label: str) -> str:
    """Plan a motion to ``q_goal`` with the checker as configured and execute it; "" or why not."""
    path, why = ctx.plan(q_goal, plan_label)
    return why if path is None else ctx.execute(path, label)


def _lower_and_release(
    ctx: Planner,
    i: int,
    cfg: GraspConfig,
    down: np.ndarray,
    T_rest,
    label: str,
    slide_m: float = 0.0,
    lift_belief: Belief | None = None,
) -> str:
    """Lower the held ``i`` along the dense path ``down`` (ending at rest pose ``T_rest`` of its grid) and detach.
    ``slide_m``: ``down`` lowers the object that far along -x from its rest and then slides it back (a pick's
    lift reversed, :func:`pick`). The lowering's sweep is checked on ``lift_belief`` when given (a put-back:
    :attr:`Pick.lift_belief`), else on the current belief; the robot along ``down`` on the current belief. The
    checker is left configured with ``ignore_slot=i`` (the cup touches ``i``)."""
    b = ctx.belief = set_grid_pose(ctx.belief, i, T_rest)  # where the lowering puts it (same tcp as the grasp)
    ctx.checker.update(b, ignore_slot=i)
    with ctx.timed("motion_planning"):
        swept = b if lift_belief is None else lift_belief
        why = lift_sweep_problem(swept, i, cfg.lift_m, slide_m=slide_m) if len(down) > 1 else ""
    if why or not ctx.recheck(down):
        return f"lowering is not safe: {why or 'robot collides'} (object still held)"
    why = ctx.execute(down, label, events=[event(len(down) - 1, "detach", None)])
    if why:
        return why + " (object may still be held)"
    ctx.held_slot, ctx.T_tcp_grid = None, None
    return ""


def set_down_drop(b: Belief, slot: int, T_planned, T_executed) -> float:
    """How far below its planned pose ``T_planned`` (4, 4) the executed pose ``T_executed`` puts ``slot``'s object,
    metres: the largest drop over the corners of the box around its plausible volume's voxels (grid frame), which
    bounds the drop of every point of the object (the drop is affine in the point). 0 or less: nowhere lower."""
    grid = b.models.grid
    idx = np.argwhere(np.asarray(volumes.plausible_volumes(b)[slot]))
    if len(idx) == 0:
        return 0.0
    lo = np.asarray(grid.origin_m) + idx.min(0) * grid.voxel_m
    hi = np.asarray(grid.origin_m) + (idx.max(0) + 1) * grid.voxel_m
    corners = np.array(list(itertools.product(*zip(lo, hi))))  # (8, 3)
    dz = np.asarray(T_planned, np.float64)[2] - np.asarray(T_executed, np.float64)[2]  # (4,): z row difference
    return float(np.max(corners @ dz[:3] + dz[3]))


@dataclasses.dataclass(frozen=True)
class PlaceGoal:
    """A placement's tcp poses (world frame) with the grasp of the pick, and the chosen end configuration.

    Attributes:
      T_world_grid: the held grid's pose at rest at the placement; T_rest: the tcp there; T_lift: lifted by
        ``lift_m``; T_out: pulled out of the shelf along -x (from ``T_carry`` if there is one); T_retreat: the
        tcp backed off along its axis.
      q_end: a configuration at ``T_retreat`` from which retreat, lowering and insertion are continuous.
      T_carry: None (the object is carried in at its lift), or the tcp lifted by ``carry_m`` (more than
        ``lift_m``) above the rest: the object is carried in at that height, over lower objects, and lowered
        onto its lift straight down.
      carry_m: the carry's lift above the rest, metres (None: ``lift_m``).
    """

    T_world_grid: np.ndarray
    T_rest: np.ndarray
    T_lift: np.ndarray
    T_out: np.ndarray
    T_retreat: np.ndarray
    q_end: np.ndarray
    T_carry: np.ndarray | None = None
    carry_m: float | None = None

    def lines(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The straight tcp lines from the lift out of the shelf, in walking order: lift -> out, or lift ->
        carry -> out."""
        if self.T_carry is None:
            return [(self.T_lift, self.T_out)]
        return [(self.T_lift, self.T_carry), (self.T_carry, self.T_out)]


def place_poses(
    b: Belief, slot: int, T_world_grid, T_tcp_grid, cfg: GraspConfig, carry_m: float | None = None
) -> PlaceGoal:
    """The tcp poses of setting ``slot`` down with its grid at ``T_world_grid`` and the grasp ``T_tcp_grid``
    (``q_end`` None: the caller finds the IK family, :func:`family`). ``carry_m`` (metres, more than ``lift_m``):
    carried in that high above the rest (``PlaceGoal.T_carry``); None: at the lift."""
    T_rest = np.asarray(T_world_grid, np.float64) @ np.linalg.inv(T_tcp_grid)
    T_lift = T_rest.copy()
    T_lift[2, 3] += cfg.lift_m
    T_carry = None
    if carry_m is not None:
        if not carry_m > cfg.lift_m:
            raise ValueError(f"carry_m: must exceed lift_m = {cfg.lift_m} m, got {carry_m}")
        T_carry = T_rest.copy()
        T_carry[2, 3] += carry_m
    T_in = T_lift if T_carry is None else T_carry
    T_out = T_in.copy()
    T_out[0, 3] -= out_distance(b, slot, cfg.out_margin_m, T_in @ T_tcp_grid)
    T_retreat = T_rest.copy()
    T_retreat[:3, 3] -= cfg.pregrasp_m * T_rest[:3, 2]
    return PlaceGoal(
        np.asarray(T_world_grid, np.float64), T_rest, T_lift, T_out, T_retreat, None, T_carry, carry_m
    )  # fmt: skip


def placement_end(ctx: Planner, j: int, goal: PlaceGoal, n_seeds: int) -> np.ndarray | None:
    """``goal.q_end`` for setting ``j`` (not yet picked) down at ``goal``: the end configuration of a
    :func:`family` of the placement whose retreat (rest -> retreat, the rest included) is free with ``j`` at the
    goal and the cup zone exempt for it, and whose end is free with ``j`` at the goal (filters: :func:`place`
    checks the executed lines again), or None. Both are checked on the shelf as it is after the placement, where
    ``j``'s old place is empty: a placement deeper in ``j``'s own lane has its retreat end where ``j`` stands now.
    The checker is left configured for the belief."""
    b = ctx.belief
    after = set_grid_pose(b, j, goal.T_world_grid)
    retreat_free = touch_filter(ctx, after, j, after)
    ctx.checker.update(after)
    try:
        return family(
            ctx, goal.T_lift, goal.T_out, goal.T_rest, goal.T_retreat, n_seeds, end_walk_free=retreat_free,
            T_via=goal.T_carry,
        )  # fmt: skip
    finally:
        ctx.checker.update(b)


def touch_filter(ctx: Planner, b_touch: Belief, slot: int, b_after: Belief):
    """A filter ((M, 7) configurations -> (M,) bool) for :func:`family`'s ``end_walk_free``: free under the checker
    on ``b_touch`` with the cup zone exempt for ``slot`` (touching it); the checker is configured for ``b_after``
    again after each call."""

    def free(qs: np.ndarray) -> np.ndarray:
        ctx.checker.update(b_touch, ignore_slot=slot)
        try:
            return np.asarray(ctx.checker.check(qs).free)
        finally:
            ctx.checker.update(b_after)

    return free


def place(ctx: Planner, goal: PlaceGoal, cfg: GraspConfig) -> str:
    """Holding an object out of the shelf: carry it to ``goal.T_out`` (planned with the held checker), insert it
    straight along +x (at its carry height, then straight down to its lift, when ``goal.T_carry`` is set; the
    whole insertion is checked with the held checker), lower and detach it, retreat along the tool axis. "" or
    why not (the message says whether the object is still held). The belief's grid pose of the object is its
    placed pose. :func:`primitives.rest_problem` must hold at the placement (with ``ctx.floor_band_m``)."""
    i = ctx.held_slot
    kin = ctx.kin
    why = rest_problem(ctx.belief, i, goal.T_world_grid, ctx.floor_band_m)
    if why:
        return f"placement: {why} (object still held)"
    # The goal family's lines, walked from its configuration at the retreat pose: retreat -> rest -> lift -> out.
    # Executed reversed (out -> lift -> rest -> retreat), each densified and re-checked, so that the insertion,
    # the lowering and the retreat stay on the configurations the family was chosen for.
    q = goal.q_end[None]
    lines = []
    for T0, T1 in [(goal.T_retreat, goal.T_rest), (goal.T_rest, goal.T_lift)] + goal.lines():
        path, ok = walk(ctx, q, T0, T1)
        if not ok[0]:
            return "the placement's IK family broke (object still held)"
        lines.append(np.vstack([q, path[0]]))
        q = path[:, -1]
    back_up, up, out = lines[0], lines[1], np.vstack([lines[2]] + [x[1:] for x in lines[3:]])
    ctx.checker.update(ctx.belief, held_slot=i, T_tcp_grid=ctx.T_tcp_grid)
    why = _plan_and_go(ctx, out[-1], "to the placement", f"carry {i}")
    if why:
        return why + " (object still held)"
    insert, why = ctx.checked(out[::-1], "insert")
    if insert is None:
        return why + " (object still held)"
    why = ctx.execute(insert, f"insert {i}")
    if why:
        return why + " (object still held)"
    # The lowering, checked for the robot with the target exempt (the object where it is set down).
    saved = ctx.belief
    ctx.belief = set_grid_pose(ctx.belief, i, goal.T_world_grid)
    ctx.checker.update(ctx.belief, ignore_slot=i)
    down, why = ctx.checked(up[::-1], "lower")
    ctx.belief = saved
    if down is None:
        return why + _retract(ctx, i, insert)
    T_rest_grid = kin.fk(down[-1:])[0] @ ctx.T_tcp_grid
    drop = set_down_drop(saved, i, goal.T_world_grid, T_rest_grid)
    if drop > cfg.max_drop_m:
        ctx.belief = saved
        return f"the lowering would end {drop * 1000:.1f} mm below the planned rest" + _retract(ctx, i, insert)
    why = _lower_and_release(ctx, i, cfg, down, T_rest_grid, f"place {i}")
    if why:
        if why.endswith("(object still held)"):  # refused before anything moved: the object is still lifted
            ctx.belief = saved
            return why.removesuffix(" (object still held)") + _retract(ctx, i, insert)
        return why
    retreat, why = ctx.checked(back_up[::-1], "retreat")
    if retreat is None:
        return why + " (object placed)"
    return ctx.execute(retreat, f"retreat {i}")
