"""The planner's primitives (paper section 5): ``reconstruct(i)`` and ``rearrange(i)``, a thin imperative layer
over the perception, collision, motion, placement and info-gain kernels.

Every primitive returns a :class:`PrimitiveResult`; ordinary failure (no IK, no path, a refused suction event)
never raises. Every loop is bounded. Safety (DESIGN.md, "Safety invariants") is decided here:

* Only a fully revealed object that is extractable now (an ODG sink) is touched (invariant 1).
* Every free-space motion comes from :class:`MotionPlanner` (dense, re-checked); every straight line from
  ``cartesian_path`` (dense, re-checked) with the checker configured for what is held (invariant 2).
* The extraction is a straight tcp line along -x (the shelf's outward normal) checked with the held object's
  conservative volume against unrevealed space and the other objects (invariant 3); before anything moves, the
  sweep of that volume (lifted) must meet no other object and no never-observed-free space
  (:func:`extraction_problem`), else the target is refused.
* The 2 cm vertical lift after attaching (and the matching lowering before detaching) cannot be checked with
  the held-object checker: at rest the held volume's bottom voxels straddle the floor. It is checked instead
  by (a) the robot along the whole lift (target exempt only for the cup zone), (b) the held volume at the lifted
  pose by the held check (the shelf), and (c) :func:`stacking.lift_sweep_problem`: observed footprints must not
  overlap (objects do not stack), and the space over the observed top must be known free of other objects'
  volumes and of unseen space (:mod:`jaxrecon.planning.stacking`). When (c) refuses the lift where the object
  stands, the pick may slide it along -x at rest height first (checked as an extraction at no lift, and the
  held volume along the slide by the held checker) and lift it there (c, at the slid pose).
* Held-volume exemption along the lift and the extraction (and their reverses when putting back): the space the
  held volume sweeps on these two lines is checked before anything moves, cube by cube, against every other
  object's volume and never-observed-free space outside the held object's own rest volume
  (:func:`extraction_problem`, a 6 mm margin); the checker then
  checks the held volume on these lines against the shelf and the robot only (``held_exempt``), not again
  against belief obstacles, with its clearance made for arbitrary motions (up to 2-3 cm with the distance
  bound's slack). The robot itself is checked against everything. This rests on the paper's extraction
  condition (objects are convex and lie in the sweep of their visible surface along -x), which also cuts
  revealed objects' volumes to where they can be (``volumes.plausible_volumes``).

Known-empty prior: an object standing where it was first seen lies inside the shelf
(``volumes.conservative_in_shelf`` cuts its conservative volume to the workspace). When it is grasped, the grid
voxels outside the workspace at that pose are marked observed-empty in its model, so the cut survives once the
object moves (they cannot hold it: it stood in the shelf).

Object-size PRIOR (an assumption): at grasp time, the held slot's grid voxels more than
``ReconstructConfig.assumed_max_depth_m`` (default 0.16 m, above the footprint diagonal of every benchmark
object, at most 11 x 11 cm) behind its observed front surface along +x are marked observed-empty as well
(``mark_outside_empty(front_x=, max_depth_m=)``); without it the camera shadow makes the held volume so deep
that no straight extraction of the arm can get it out of the shelf. Set it to None to disable the prior.

Recovery: when a phase after the attach fails, the executed straight segments are reversed (each re-checked)
down to the grasp pose, the object is detached and the tool retreats; if even that cannot be planned the
result says the object is still held.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.env import Environment, ScenePriors
from jaxrecon.perception import footprint, order, volumes
from jaxrecon.perception.belief import Belief, PerceptionConfig, init_belief
from jaxrecon.perception.update import perceive
from jaxrecon.planning import condition, sweep
from jaxrecon.planning import placement as placements
from jaxrecon.planning.collision import BeliefCollisionChecker
from jaxrecon.planning.kinematics import RobotKinematics
from jaxrecon.planning.motion import MotionPlanner, to_motion
from jaxrecon.planning.sweep import slot_points
from jaxrecon.planning.sweep import ws_lookup as _ws_lookup

#: Tool horizontal, pointing into the shelf (+x world): tcp z = +x, tcp y = +y, tcp x = -z.
R_INTO_SHELF = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
PHASES = ("perception", "motion_planning", "ik", "pose_generation", "info_gain", "execution")


@dataclasses.dataclass
class PrimitiveResult:
    """Outcome of a primitive: ``status`` "ok", "refused" (preconditions unmet, nothing moved) or "failed"."""

    status: str
    reason: str
    belief: Belief
    timings_s: dict
    motions: int = 0
    details: dict = dataclasses.field(default_factory=dict)
    calls: dict = dataclasses.field(default_factory=dict)  # calls by phase (the keys of timings_s)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclasses.dataclass
class Planner:
    """The planning context: the world interface, kinematics, checker, motion planner, belief and randomness.

    Attributes:
      held_slot, T_tcp_grid: the held object's slot and its grid pose in the tcp frame (None when not holding).
      rest_z_m: {slot: the height of its grid origin, metres, when it was first picked}: where it stood upright
        on the floor (its grid starts upright), the height every placement of it sets it down at
        (:meth:`placed_pose`).
      time_limit_s: planning time limit per motion-planning call.
      floor_band_m: ASSUMPTION (objects stand upright on the floor and are taller than this plus a voxel; the
        benchmark's are at least 9 cm): never-observed-free voxels of the floor band under space seen free
        hold no object (:func:`volumes.floor_cleared`), for the checker, placements and set-downs. One view at a
        grazing angle never observes a thin layer of floor-level voxels free, which would otherwise block the
        lowest 2 cm above the floor everywhere behind the first objects. 0 disables it.
    """

    env: Environment
    kin: RobotKinematics
    checker: BeliefCollisionChecker
    motion: MotionPlanner
    belief: Belief
    rng: np.random.Generator
    key: jax.Array
    held_slot: int | None = None
    T_tcp_grid: np.ndarray | None = None
    rest_z_m: dict = dataclasses.field(default_factory=dict)
    time_limit_s: float = 3.0
    floor_band_m: float = 0.01
    timings_s: dict = dataclasses.field(default_factory=lambda: {k: 0.0 for k in PHASES})
    calls: dict = dataclasses.field(default_factory=lambda: {k: 0 for k in PHASES})
    motions: int = 0

    @staticmethod
    def create(env: Environment, seed: int = 0, belief: Belief | None = None, **config) -> "Planner":
        """A context for ``env``; senses once when no belief is given (a new belief takes the scene's priors,
        ``env.priors``)."""
        robot = env.robot
        kin = RobotKinematics(robot)
        checker = BeliefCollisionChecker(robot, env.shelf, floor_band_m=config.get("floor_band_m", 0.01))
        if belief is None:
            priors = getattr(env, "priors", None) or ScenePriors()
            b = init_belief(
                PerceptionConfig.for_shelf(env.shelf, camera=env.camera, prism_objects=priors.prism_objects)
            )
        else:
            b = belief
        ctx = Planner(env, kin, checker, MotionPlanner(robot, checker, kin), b, np.random.default_rng(seed),
                      jax.random.key(seed), **config)  # fmt: skip
        if belief is None:
            ctx.sense()
        return ctx

    @contextlib.contextmanager
    def timed(self, phase: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.timings_s[phase] = self.timings_s.get(phase, 0.0) + time.perf_counter() - t
            self.calls[phase] = self.calls.get(phase, 0) + 1

    def q(self) -> np.ndarray:
        return np.asarray(self.env.observe().q, np.float64)

    def placed_pose(self, slot: int, placement) -> np.ndarray:
        """(4, 4) ``slot``'s grid pose after the placement (x, y, yaw) (:func:`placement.placed_pose`): upright at
        the height it first stood at, once it has been picked; turned about the vertical before (its grid is
        still upright where it stands)."""
        T = np.asarray(self.belief.models.T_world_grid, np.float64)[slot]
        return placements.placed_pose(T, placement, self.rest_z_m.get(int(slot)))

    def sense(self) -> Belief:
        """Observe and fuse; while holding, the held grid's pose is ``T_world_tcp(q) @ T_tcp_grid``."""
        with self.timed("perception"):
            obs = self.env.observe()
            T = None
            if obs.held_object is not None:
                if self.T_tcp_grid is None or obs.held_object != self.held_slot:
                    raise RuntimeError(f"sense: holding object {obs.held_object} without a known grasp")
                T = self.kin.fk(np.asarray(obs.q)[None])[0] @ self.T_tcp_grid
            self.belief = perceive(self.belief, obs, T_world_grid_held=T)
            jax.block_until_ready(self.belief.net_occluded)
        return self.belief

    def split_key(self) -> jax.Array:
        self.key, k = jax.random.split(self.key)
        return k

    def execute(self, path: np.ndarray, label: str, events=()) -> str:
        """Execute a dense checked path; "" or why it failed (the world's refusal is reported, not raised)."""
        with self.timed("execution"):
            try:
                r = self.env.execute(to_motion(path, tuple(events), label))
            except Exception as e:  # the world's refusals (suction, malformed): a failure status, not a crash
                return f"{label}: {type(e).__name__}: {e}"
            finally:
                self.motions += 1
        return "" if r.completed else f"{label}: stopped early: {r.message}"

    def plan(self, q_goal: np.ndarray, label: str) -> tuple[np.ndarray | None, str]:
        with self.timed("motion_planning"):
            r = self.motion.plan(self.q(), q_goal, time_limit_s=self.time_limit_s, seed=int(self.rng.integers(1 << 30)))
        return (r.path, "") if r.ok else (None, f"{label}: {r.status}: {r.reason}")

    def line(
        self, T_goal: np.ndarray, label: str, q_start=None, keep_orientation: bool = True
    ) -> tuple[np.ndarray | None, str]:
        """A dense checked straight tcp line to ``T_goal`` (rotation held, or interpolated to ``T_goal``'s)."""
        with self.timed("motion_planning"):
            q0 = self.q() if q_start is None else q_start
            r = self.motion.cartesian_path(q0, T_goal, step_m=0.005, keep_orientation=keep_orientation)
        return (r.path, "") if r.ok else (None, f"{label}: {r.status}: {r.reason}")

    def free_ik(self, T_world_tcp: np.ndarray, q_seed: np.ndarray, n_seeds: int = 32) -> np.ndarray | None:
        """A configuration reaching ``T_world_tcp`` that the checker (as configured) finds free, nearest to
        ``q_seed`` among solutions from the seed and ``n_seeds - 1`` random seeds; None if there is none."""
        lo, hi = self.kin.q_low, self.kin.q_high
        seeds = np.vstack([q_seed, self.rng.uniform(lo, hi, (n_seeds - 1, len(lo)))])
        with self.timed("ik"):
            ik = self.kin.ik(np.repeat(T_world_tcp[None], n_seeds, 0), q_seed=seeds, restarts=1)
        if not ik.ok.any():
            return None
        qs = ik.q[ik.ok]
        with self.timed("motion_planning"):
            free = np.asarray(self.checker.check(qs).free)
        if not free.any():
            return None
        qs = qs[free]
        return qs[np.argmin(np.linalg.norm(qs - q_seed, axis=1))]

    def checked(self, path: np.ndarray, label: str) -> tuple[np.ndarray | None, str]:
        """``path`` (K, 7) densified and checked with the checker as configured (``MotionPlanner.recheck``): the
        dense path, or None and why (as :meth:`line` says it)."""
        with self.timed("motion_planning"):
            dense, free = self.motion.recheck(np.asarray(path, np.float64))
        if free.all():
            return dense, ""
        first = int(np.flatnonzero(~free)[0])
        return None, f"{label}: recheck_failed: {int((~free).sum())} of {len(dense)} waypoints collide, first {first}"

    def recheck(self, path: np.ndarray) -> bool:
        with self.timed("motion_planning"):
            return bool(np.all(self.checker.check(path).free))


# ---------------------------------------------------------------------------------------------- geometry


#: The grasp point stands this far in front of the observed footprint's front-most point, metres: the true front
#: may lie ahead of it by the pixel sampling of a curved face (a 1.5 cm cylinder seen at 7 mm pixels: 0.4 mm)
#: and the footprint's direction sampling (0.26 mm for an 11 cm object, :mod:`jaxrecon.perception.footprint`).
FOOTPRINT_FACE_MARGIN_M = 5e-4
#: Radius of the suction cup (the tool's ``tool_cup`` cylinder), metres.
CUP_RADIUS_M = 0.0125


def grasp_point(belief: Belief, slot: int) -> np.ndarray | None:
    """(3,) the centre of the observed front face, world metres; None if nothing was observed.

    y and z: the mean of the front layer of the optimistic volume (voxel centres within 1.5 voxels of its
    front-most one). x, for an upright grid with an observed footprint (:mod:`jaxrecon.perception.footprint`):
    the footprint's front over the cup's span ``y +- CUP_RADIUS_M`` (:func:`footprint.span_front_x`; an exact
    surface point where the span holds the footprint's front-most point) less ``FOOTPRINT_FACE_MARGIN_M``: the cup
    first meets the object there, so a box turned a few degrees, whose front layer reaches far along its long face
    from the front corner, is touched on that face and not 5 mm short of it. This rests on
    the footprint holding the object's true front: the front-most point of an unoccluded convex object faces
    the camera, and the planner senses after every placement (a grid turned in the belief with no frame since
    can bring an unseen back to the front). After several views the optimistic voxels can reach a voxel past
    the true face (the negative band behind silhouettes): taking x from them left the cup 8.5 mm short of a
    reconstructed object, past the attach's 5 mm.

    Without a footprint, or for a tilted grid, x is the farther out of two points. One is the optimistic
    volume's front voxel face: for a grid turned about z, its turned cubes' most forward corners (``v / 2``
    times the sum of ``|R[0, :]|`` in front of the centres) and another half voxel further out. The other is
    half a voxel in front of the plausible volume's cubes. So the cup stops short of the true face rather than
    inside it (the approach's cup zone does not check the target)."""
    opt = np.asarray(volumes.optimistic(belief.models))[slot]
    p = slot_points(belief, slot, opt)
    if len(p) == 0:
        return None
    v = belief.models.grid.voxel_m
    front = p[:, 0].min()
    face = p[p[:, 0] < front + 1.5 * v]
    T = np.asarray(belief.models.T_world_grid, np.float64)[slot]
    seen = footprint.points_world(belief.models, slot)
    if len(seen) >= 3 and np.allclose(T[:3, 2], [0, 0, 1], atol=1e-3):
        y = face[:, 1].mean()
        x = footprint.span_front_x(seen, y - CUP_RADIUS_M, y + CUP_RADIUS_M)  # where the cup first meets it
        return np.array([x - FOOTPRINT_FACE_MARGIN_M, y, face[:, 2].mean()])
    spread = float(np.abs(T[0, :3]).sum())  # 1 for a world-aligned grid: cube corners this many v / 2 ahead
    reach = v / 2 if spread < 1 + 1e-3 else v / 2 * spread + v / 2
    plausible = slot_points(belief, slot, volumes.plausible_volumes(belief)[slot])
    cons_front = plausible[:, 0].min() - v / 2 * spread if len(plausible) else np.inf
    return np.array([min(front - reach, cons_front - v / 2), face[:, 1].mean(), face[:, 2].mean()])


def tcp_pose(p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R_INTO_SHELF, p
    return T


def workspace_cons(belief: Belief, masks=None, exact: bool = True) -> np.ndarray:
    """(n_max, X, Y, Z) the objects' volumes on the workspace (covering): by default
    :func:`volumes.plausible_in_workspace` (conservative volumes, those of revealed and reconstructed objects cut to
    where the object can be under the paper's extraction condition; cached per belief), or the given
    (n_max, ...) grid ``masks``. ``exact``: as in :func:`volumes.in_workspace` (obstacles exact; an object's own
    space exempted from a check wide, ``exact=False``)."""
    if masks is None:
        return volumes.plausible_in_workspace(belief, exact)
    return volumes.cover_slots(belief, masks, exact)


def dilate_mask(mask: np.ndarray, r: int) -> np.ndarray:
    """``mask`` (any shape, bool) grown by ``r`` voxels along each axis in turn (a cube of side 2r + 1), without
    wrapping around the array's edges (a wrap would carry the back wall's unseen shell to the opening)."""
    out = np.asarray(mask, bool).copy()
    for axis in range(out.ndim):
        cur = out.copy()
        n = out.shape[axis]
        for s in range(1, min(r, n - 1) + 1):
            lo = [slice(None)] * out.ndim
            hi = [slice(None)] * out.ndim
            lo[axis], hi[axis] = slice(0, n - s), slice(s, n)
            cur[tuple(hi)] |= out[tuple(lo)]  # shifted up by s
            cur[tuple(lo)] |= out[tuple(hi)]  # shifted down by s
        out = cur
    return out


def extraction_problem(belief: Belief, slot: int, lift_m: float, floor_band_m: float = 0.0) -> str:
    """Why lifting ``slot`` by ``lift_m`` and pulling it straight out along -x would sweep unsafe space, or ""
    (the message of :func:`extraction_hits`)."""
    hit, hidden, why = extraction_hits(belief, slot, lift_m, floor_band_m)
    if why:
        return why
    if hit:
        return f"the extraction sweep of object {slot} meets objects {hit}"
    if hidden:
        return f"the extraction sweep of object {slot} meets never-observed-free space ({hidden} voxels)"
    return ""


def extraction_hits(belief: Belief, slot: int, lift_m: float, floor_band_m: float = 0.0) -> tuple[list, int, str]:
    """(objects met, never-observed-free cubes met, "" or why the sweep cannot be formed) by lifting ``slot``
    by ``lift_m`` and pulling it straight out along -x.

    The object's plausible volume (:func:`volumes.plausible_volumes`; pass the belief with the grasp-time cuts of
    :func:`mark_outside_empty`) is lifted by ``lift_m`` (each point up its own column: objects do not stack) and
    swept as grid-voxel cubes in steps of half a voxel along -x until it has left the shelf (x < 0). Under the
    paper's extraction condition a point of the object and its row's observed front bound a segment of object, so a
    cube still wholly behind its row's front (:func:`volumes.observed_front_index`: the first surface evidence in
    the row's column, the paper's objects being upright prisms) is the lifted object's own space. Every other swept
    cube (in front of the lifted object) must not meet another object's plausible volume (looked up at the cube's 8
    corners, a hair inside: two axis-aligned cubes of one size overlap iff a corner of one lies in the other; other
    grids are the same size) nor a never-observed-free workspace voxel outside the object's own rest volume (looked
    up at the cube's 8 corners; the floor band cleared as in :func:`volumes.floor_cleared` with ``floor_band_m``, an
    assumption) where it also meets one of the voxel's fine voxels never observed free (:mod:`sweep`: the fine
    record sees the thin space in front of a curved face free). Along these two lines the held checker relies on
    this check for the held volume against belief obstacles (module docs).
    """
    vols = volumes.plausible_volumes(belief)
    vols[slot] |= condition.possible_hidden(belief, slot)  # a general shape's unverified rows are swept too
    if not vols[slot].any():
        return [], 0, f"object {slot} has no volume"
    rest_ws = workspace_cons(belief, exact=False)[slot]
    ws = belief.config.workspace
    net = np.asarray(volumes.floor_cleared(belief.net_occluded, floor_band_m, ws.voxel_m)) & ~rest_ws
    front = volumes.observed_front_index(belief, slot)
    if front is None:  # a turned grid: its rows are not along the pull; sweep cube by cube
        return sweep.hits_by_cubes(belief, slot, lift_m, vols, net, floor_band_m)
    return sweep.hits_by_rows(belief, slot, lift_m, vols, net, front, floor_band_m)


def with_grasp_cuts(belief: Belief, slot: int, max_depth_m: float) -> Belief:
    """The belief as a pick of ``slot`` will carry it: :func:`mark_outside_empty` from its observed front face,
    with the object-depth prior ``max_depth_m`` (unchanged when it has no observed surface)."""
    face = grasp_point(belief, slot)
    return belief if face is None else mark_outside_empty(belief, slot, face[0], max_depth_m)


def rest_problem(belief: Belief, slot: int, T_world_grid: np.ndarray, floor_band_m: float = 0.0) -> str:
    """Why setting ``slot`` down with its grid at ``T_world_grid`` would put it into unsafe space, or "": its
    plausible voxels there (:func:`volumes.plausible_volumes`: the conservative volume cut to where the object can
    be) must lie at least one voxel away from every other object's volume and from never-observed-free space
    (other than its own current volume; the floor band cleared as in :func:`volumes.floor_cleared` with
    ``floor_band_m``, an assumption)."""
    cons = volumes.plausible_volumes(belief)[slot]
    pts = slot_points(belief, slot, cons, T_world_grid)
    if len(pts) == 0:
        return "no conservative volume"
    net = volumes.floor_cleared(belief.net_occluded, floor_band_m, belief.config.workspace.voxel_m)
    bad = _near_others_or_hidden(belief, slot, pts, net)
    if bad:
        return f"{bad} of {len(pts)} voxels at the placement meet hidden space or another object"
    return ""


def _near_others_or_hidden(belief: Belief, slot: int, pts: np.ndarray, net_occluded) -> int:
    """How many world points (N, 3) lie within one workspace voxel of another object's volume or of
    never-observed-free space (``net_occluded``) outside ``slot``'s own volume."""
    cons_ws = workspace_cons(belief)
    others = np.delete(cons_ws, slot, axis=0).any(axis=0)
    hidden = np.asarray(net_occluded) & ~workspace_cons(belief, exact=False)[slot]
    return int(np.count_nonzero(_ws_lookup(belief, dilate_mask(others | hidden, 1), pts)))


def mark_outside_empty(
    belief: Belief, slot: int, front_x: float | None = None, max_depth_m: float | None = None
) -> Belief:
    """The belief with ``slot``'s grid voxels outside the workspace (at its current, unmoved pose) observed
    empty: the object stood inside the shelf (see the module docs); and those outside :func:`behind_observed`
    (:func:`volumes.behind_observed`, the paper's extraction condition) but for the space a general shape may fill
    where the condition is not shown (:func:`condition.possible_hidden`). Only for an unmoved slot.

    PRIOR (an assumption, not an observation): with ``front_x`` (world x of the observed front surface) and
    ``max_depth_m`` given, the grid voxels whose centres lie farther than ``max_depth_m`` behind ``front_x``
    along +x are marked observed-empty too: no object is deeper than that (the benchmark's boxes and cylinders
    are at most 11 x 11 cm, footprint diagonal under 16 cm). Used only for the held slot at grasp time."""
    if bool(belief.moved[slot]):
        return belief
    m, ws = belief.models, belief.config.workspace
    T = np.asarray(m.T_world_grid, np.float64)[slot]
    c = m.grid.centres_np() @ T[:3, :3].T + T[:3, 3]
    lo = np.asarray(ws.origin_m) - 0.5 * m.grid.voxel_m
    hi = np.asarray(ws.high_m) + 0.5 * m.grid.voxel_m
    outside = ~np.all((c >= lo) & (c <= hi), axis=-1)
    # The extraction condition's cut, less the space a general shape may fill where the condition is not shown.
    outside |= ~volumes.behind_observed(belief, slot) & ~condition.possible_hidden(belief, slot)
    if front_x is not None and max_depth_m is not None:
        outside |= c[..., 0] > float(front_x) + float(max_depth_m)
    outside = jnp.asarray(outside)
    tsdf = m.tsdf.at[slot].set(jnp.where(outside, 1.0, m.tsdf[slot]))
    weight = m.weight.at[slot].set(jnp.where(outside, jnp.maximum(m.weight[slot], 1.0), m.weight[slot]))
    return dataclasses.replace(belief, models=dataclasses.replace(m, tsdf=tsdf, weight=weight))


def unseen_surface_count(belief: Belief, slot: int) -> int:
    """Never-observed voxels of the slot's conservative volume that a camera could still reveal: those
    6-adjacent to a voxel observed empty (``weight > 0``, ``tsdf > 0``) or to the grid's border. Unseen
    voxels enclosed by observed surface are the solid's inside, which no view can observe (the TSDF is
    truncated at one voxel behind the surface); they stay in the conservative volume."""
    cons = np.asarray(volumes.conservative_in_shelf(belief))[slot]
    weight = np.asarray(belief.models.weight)[slot]
    unseen = cons & (weight == 0)
    empty = np.pad((weight > 0) & (np.asarray(belief.models.tsdf)[slot] > 0), 1, constant_values=True)
    n = unseen.shape
    touches = np.zeros(n, bool)
    for axis in range(3):
        for step in (0, 2):
            touches |= np.take(empty, np.arange(step, step + n[axis]), axis=axis)[
                tuple(slice(1, 1 + n[a]) if a != axis else slice(None) for a in range(3))
            ]
    return int(np.count_nonzero(unseen & touches))


def set_grid_pose(belief: Belief, slot: int, T_world_grid: np.ndarray) -> Belief:
    m = belief.models
    T = m.T_world_grid.at[slot].set(jnp.asarray(T_world_grid, jnp.float32))
    return dataclasses.replace(belief, models=dataclasses.replace(m, T_world_grid=T))


def refusal(belief: Belief, slot: int) -> str:
    """Why ``slot`` may not be touched now (invariant 1), or ""."""
    n = belief.config.n_max
    if not 0 <= slot < n:
        return f"object {slot} is not a slot (n_max = {n})"
    code = int(np.asarray(order.status_codes(belief.status))[slot])
    names = {order.HIDDEN: "hidden", order.PARTIAL: "partially revealed", order.RECONSTRUCTED: "reconstructed"}
    if code != order.REVEALED:
        return f"object {slot} is {names.get(code, code)}, not fully revealed"
    if not bool(np.asarray(order.extractable_past_known(belief.status, belief.in_front, belief.flags))[slot]):
        return f"object {slot} is not extractable now (an unreconstructed object or an uncertainty is in front of it)"
    return ""


_EXPORTS = {
    "ReconstructConfig": "jaxrecon.planning.sensing",
    "reconstruct": "jaxrecon.planning.sensing",
    "RearrangeConfig": "jaxrecon.planning.rearrange",
    "rearrange": "jaxrecon.planning.rearrange",
    "sweep_and_cone": "jaxrecon.planning.rearrange",
    "blockers": "jaxrecon.planning.rearrange",
}


def __getattr__(name: str):
    """The primitives themselves live in :mod:`sensing` and :mod:`rearrange` (which import this module); they are
    re-exported here lazily, so that importing any of the three first works."""
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["Planner", "PrimitiveResult", *_EXPORTS]  # noqa: F822 (lazy, see __getattr__)
