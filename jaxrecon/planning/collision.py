"""Conservative collision checking of robot configurations against the belief (safety invariant 2).

A configuration is in collision if any of these holds (each part reported separately):

* ``shelf_or_self``: MuJoCo's own collision detection (C ``mj_collision``, on a model of the robot
  alone plus the shelf boxes) reports a robot-shelf or a robot-robot pair closer than ``margin_m``.
  The robot's ``<exclude>`` pairs and MuJoCo's parent-child filter are kept, exactly as in the world.
* ``belief``: a robot geom comes closer than ``margin_m`` to the belief's obstacles: every workspace
  voxel never observed free (``net_occluded``) and every object's conservative volume (revealed and
  reconstructed objects' cut to where they can be: ``volumes.plausible_volumes``, the paper's extraction
  condition) resampled onto the workspace so as to cover it (``volumes.in_workspace(cover=True)``). Voxels
  are cubes. Every
  capsule (cylinders as the capsule of equal radius and length, which encloses them) is sampled along
  its axis at spacing ``s <= SAMPLE_SPACING_M``; a sample is in collision if its distance to the obstacle
  cubes is below ``radius + margin_m + s / 2``, so the whole capsule, not only its samples, keeps the margin.
  The kernel bounds that distance from below (:mod:`distance`); the configurations it finds colliding are
  decided again by the exact distance of the samples it flags (float64, :class:`collision_np.ExactCubes`), an
  object's cube by the box of its object voxels' part in it, a never-observed-free cube by the box of its fine
  voxels never observed free (``Belief.net_occluded_fine``; :mod:`obstacle_boxes`).
  Space outside the workspace grid (outside the shelf interior) holds no belief obstacle; the shelf itself is
  the first part.
* ``held``: with ``held_slot`` set, that object's conservative voxels (``volumes.conservative_in_shelf``,
  carried rigidly by the tcp: ``T_world_tcp(q) @ T_tcp_grid``) as cubes come closer than ``margin_m`` to a shelf box,
  to the belief's obstacles, or to a robot capsule other than the exempt cup zone.

Exemptions (all that is exempted, nothing else):

* The held slot (``held_slot``) is removed from the obstacles (it moves with the tcp: the held part
  checks it), and so are the never-observed-free voxels inside its conservative volume at its belief
  pose (it filled them, as for reconstructed objects in ``volumes.remaining_occluded``). The target
  slot (``ignore_slot``) stays an obstacle for everything but the cup zone.
* The cup zone: the ``tool_cup`` geom and the samples of ``tool_shaft`` within ``cup_zone_m`` (default
  4 cm) of the tcp. With ``ignore_slot`` set (the target of an approach), the cup zone is checked
  against the other objects' conservative volumes and against never-observed-free voxels farther than
  ``touch_m`` (default 2 cm) from the target's conservative volume, but not against the target itself
  nor the unobserved voxels within ``touch_m`` of it (its surface voxels, which the cup must touch).
  Nor is it checked against the other objects' voxels wholly behind the target's observed front above
  ``behind_above_m`` (:func:`footprint.behind_front`, the paper's upright prisms: the target lies between).
  The rest of the robot (every other sample) is checked against everything, the target included.
  With ``held_slot`` set, the cup zone is exempt only from the held-object-vs-robot check, and with
  ``cup_behind_held`` (a lift or pull along -x from the held object's belief pose) from the other objects' voxels
  behind that pose's observed front. Without either slot nothing is exempt.
* ``held_exempt`` (a workspace mask, only with ``held_slot``): belief obstacles inside it are not obstacles
  for the held object's voxels (the robot's capsules still meet them). The planner passes the held object's
  conservative volume at rest while lifting and extracting it (see :mod:`jaxrecon.planning.primitives`).
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxrecon.env import RobotInfo, ShapeError, ShelfGeometry
from jaxrecon.perception import footprint, volumes
from jaxrecon.perception.belief import Belief
from jaxrecon.perception.grid import VoxelGrid
from jaxrecon.planning import collision_np, distance, obstacle_boxes, sweep
from jaxrecon.planning.collision_np import FAST_SLACK_M  # noqa: F401 (re-exported)
from jaxrecon.planning.cover import cylinder_cover

#: The held object's obstacle field is built on workspace voxels split this many times per axis (same cubes).
HELD_FIELD_REFINE = 2
#: Largest spacing of the samples along a robot capsule's axis, metres (half a 1 cm voxel).
SAMPLE_SPACING_M = 0.005
CUP_GEOM, SHAFT_GEOM, TCP_SITE = "tool_cup", "tool_shaft", "tcp"
SHELF_GEOM = "shelf_box{}"


@dataclasses.dataclass(frozen=True)
class CollisionReport:
    """Per configuration (B,) bools: ``free`` and the parts that failed (see the module docs)."""

    free: np.ndarray
    shelf_or_self: np.ndarray
    belief: np.ndarray
    held: np.ndarray


def _robot_model(robot: RobotInfo, shelf: ShelfGeometry) -> mujoco.MjModel:
    root = ET.fromstring(robot.mjcf)
    world = root.find("worldbody")
    for k, (lo, hi) in enumerate(np.asarray(shelf.boxes, np.float64)):
        pos, size = (" ".join(f"{v:.9g}" for v in a) for a in ((lo + hi) / 2, (hi - lo) / 2))
        attrs = dict(name=SHELF_GEOM.format(k), type="box", pos=pos, size=size, contype="1", conaffinity="1")
        ET.SubElement(world, "geom", attrs)
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


#: Per-kernel XLA options of the check kernels (never set globally); XLA's defaults measured fastest.
COMPILER_OPTIONS = None


def _belief_hits(full, zone, gpos, gaxis, samples, T_tcp, cup):
    """(B,) any sample closer than its clearance. gpos, gaxis (B, G, 3); samples: (z, geom, clear) for the
    samples outside and inside the cup zone, each (S,); T_tcp (B, 4, 4); cup: (points (C, 3) in the tcp frame,
    clear (C,)), checked with the zone."""
    hit = jnp.zeros(gpos.shape[0], bool)
    for field, (z, geom, clear) in zip((full, zone), samples):
        pts = gpos[:, geom] + gaxis[:, geom] * z[None, :, None]
        hit = hit | jnp.any(distance.lower_bound(field, pts) < clear[None], axis=1)
    cup_tcp, cup_clear = cup
    p = [
        T_tcp[:, k, 3][:, None] + sum(T_tcp[:, k, j][:, None] * cup_tcp[None, :, j] for j in range(3)) for k in range(3)
    ]
    return hit | jnp.any(distance.lower_bound(zone, jnp.stack(p, -1)) < cup_clear[None], axis=1)


def _held_hits(full, boxes, pts_tcp, valid, T_tcp, gpos, gaxis, seg_z, seg_r, clear):
    """(B,) the held voxels (N, 3 in the tcp frame) meet a box, the obstacles or a robot segment. gpos, gaxis
    (B, G, 3): the geoms' centres and axes; seg_z (2, G): each segment's ends along its axis, metres.
    Per-coordinate arithmetic (XLA CPU is much slower on (..., 3) arrays)."""
    p = [
        T_tcp[:, k, 3][:, None] + sum(T_tcp[:, k, j][:, None] * pts_tcp[None, :, j] for j in range(3)) for k in range(3)
    ]
    hit = distance.lower_bound(full, jnp.stack(p, -1)) < clear
    for lo, hi in boxes:  # (K, 2, 3) static count
        gap2 = sum(jnp.maximum(jnp.maximum(lo[k] - p[k], p[k] - hi[k]), 0.0) ** 2 for k in range(3))
        hit = hit | (gap2 < clear**2)
    for g in range(seg_r.shape[0]):
        a = [(gpos[:, g, k] + gaxis[:, g, k] * seg_z[0, g])[:, None] for k in range(3)]
        b = [(gpos[:, g, k] + gaxis[:, g, k] * seg_z[1, g])[:, None] for k in range(3)]
        hit = hit | (distance.segment_distance(p, a, b) < seg_r[g] + clear)
    return jnp.any(valid[None] & hit, axis=1)


def _kernels(options: dict | None):
    return (jax.jit(_belief_hits, compiler_options=options), jax.jit(_held_hits, compiler_options=options))


#: Batch sizes of the check kernels: powers of four from MIN_BATCH to MAX_BATCH (larger batches run in chunks
#: of MAX_BATCH), so that each kernel compiles at most once per size (4 sizes).
MIN_BATCH, MAX_BATCH = 4, 256
#: The held object's voxels enter the held kernel in chunks of this many (one compilation per batch size).
HELD_CHUNK = 256


def _bucket(n: int) -> int:
    """The padded batch size of ``n`` (>= 1) configurations, at most MAX_BATCH."""
    P = MIN_BATCH
    while P < min(n, MAX_BATCH):
        P *= 4
    return P


def _f32(x: np.ndarray, rows: int) -> jax.Array:
    """``x`` padded with zero rows to ``rows`` rows, as a float32 device array. (The checker moves numpy arrays
    with ``jax.device_put``: ``jnp.asarray`` compiles a staging computation per new shape.)"""
    x = np.asarray(x, np.float32)
    return jax.device_put(np.pad(x, [(0, rows - len(x))] + [(0, 0)] * (x.ndim - 1)))


class BeliefCollisionChecker:
    """Conservative collision checks of (B, 7) configurations; see the module docs for what is checked.

    Args:
      robot, shelf: from the environment.
      margin_m: clearance every part must keep, metres (default 5 mm).
      cup_zone_m: length of the exempt cup zone back from the tcp along the tool, metres.
      touch_m: reach of the cup zone's exemption around the target slot's conservative volume, metres.
      behind_above_m: the cup zone's exemption behind the target's front starts this high over the floor, metres
        (at least the lift of a pick or a placement's lowering, during which the target may be that much higher).
      compiler_options: XLA options of the check kernels (None: XLA's defaults).
      floor_band_m: ASSUMPTION of :func:`volumes.floor_cleared` (0: none): never-observed-free voxels of the
        floor band under space seen free are not obstacles.
      field_cache: how many obstacle fields :meth:`update` keeps, found again by their masks' content
        (:class:`distance.FieldCache`; 0: every update builds its fields afresh).
    """

    def __init__(
        self,
        robot: RobotInfo,
        shelf: ShelfGeometry,
        margin_m: float = 0.005,
        cup_zone_m: float = 0.04,
        touch_m: float = 0.02,
        behind_above_m: float = 0.03,
        compiler_options: dict | None = COMPILER_OPTIONS,
        floor_band_m: float = 0.0,
        field_cache: int = 8,
    ):
        if not floor_band_m >= 0:
            raise ValueError(f"floor_band_m: must be >= 0, got {floor_band_m}")
        if not all(v >= 0 for v in (margin_m, cup_zone_m, touch_m, behind_above_m)):  # NaN fails too
            raise ValueError(
                f"margin_m, cup_zone_m, touch_m, behind_above_m: must be >= 0, got {margin_m}, {cup_zone_m}, "
                f"{touch_m}, {behind_above_m}"
            )
        self.robot, self.shelf = robot, shelf
        self.floor_band_m = float(floor_band_m)
        self.margin_m, self.cup_zone_m, self.touch_m = float(margin_m), float(cup_zone_m), float(touch_m)
        self.behind_above_m = float(behind_above_m)
        self.model = m = _robot_model(robot, shelf)
        m.geom_margin[:] = self.margin_m  # contacts are generated (and reported) up to margin_m apart
        self.data = mujoco.MjData(m)
        jid = [m.joint(j).id for j in robot.joint_names]
        self._qadr = m.jnt_qposadr[jid]
        contiguous = np.array_equal(self._qadr, np.arange(self._qadr[0], self._qadr[0] + len(jid)))
        self._qpos = slice(int(self._qadr[0]), int(self._qadr[0]) + len(jid)) if contiguous else self._qadr
        self._tcp = m.site(TCP_SITE).id
        self._geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] != 0])
        self._boxes = jax.device_put(np.asarray(shelf.boxes, np.float32))
        # Samples along each robot geom's local z axis (capsules and cylinders alike).
        z, geom, clear, zone, self._seg_r, self._seg_h = [], [], [], [], [], []
        cup, shaft = m.geom(CUP_GEOM).id, m.geom(SHAFT_GEOM).id
        tcp_local = m.site_pos[self._tcp]  # the site and tool geoms share the tool body
        for k, g in enumerate(self._geoms):
            r, h = float(m.geom_size[g, 0]), float(m.geom_size[g, 1])
            self._seg_r.append(r if g != cup else -np.inf)  # the cup never meets the held object
            self._seg_h.append(h)
            if g == cup:  # sampled as a cylinder in the tcp frame below, not as a capsule
                continue
            n = max(2, math.ceil(2 * h / SAMPLE_SPACING_M) + 1)
            s = 2 * h / (n - 1)
            zs = np.linspace(-h, h, n)
            z += list(zs)
            geom += [k] * n
            clear += [r + self.margin_m + s / 2] * n
            axis_pos = m.geom_pos[g] + np.outer(zs, _quat_axis(m.geom_quat[g]))
            near = np.linalg.norm(axis_pos - tcp_local, axis=1) <= self.cup_zone_m
            zone += list((g == shaft) & near)
        zone = np.asarray(zone)
        # The cup, a cylinder whose end face is the tcp: balls covering it (not its capsule, whose end cap would
        # reach its radius beyond the face), in the tcp frame, checked with the cup zone.
        R_tcp = np.empty(9)
        mujoco.mju_quat2Mat(R_tcp, m.site_quat[self._tcp])
        R_tcp = R_tcp.reshape(3, 3)
        R_cup = np.empty(9)
        mujoco.mju_quat2Mat(R_cup, m.geom_quat[cup])
        local, ball_r = cylinder_cover(float(m.geom_size[cup, 0]), float(m.geom_size[cup, 1]))
        in_body = local @ R_cup.reshape(3, 3).T + m.geom_pos[cup]
        if m.geom_bodyid[cup] != m.site_bodyid[self._tcp]:
            raise ValueError(f"{CUP_GEOM} and {TCP_SITE} must be in one body")
        cup_pts = (in_body - tcp_local) @ R_tcp
        cup_clear = np.full(len(cup_pts), ball_r + self.margin_m)
        self._cup = (jax.device_put(cup_pts.astype(np.float32)), jax.device_put(cup_clear.astype(np.float32)))
        self._np_cup = (cup_pts, cup_clear)
        self._samples = tuple(
            (
                jax.device_put(np.asarray(z, np.float32)[sel]),
                jax.device_put(np.asarray(geom, np.int32)[sel]),
                jax.device_put(np.asarray(clear, np.float32)[sel]),
            )
            for sel in (~zone, zone)
        )
        self._shaft_k = int(np.flatnonzero(self._geoms == shaft)[0])
        # The shaft's part outside the cup zone, [z0, z1] along its axis (for the held-object check).
        on_shaft = np.asarray(geom) == self._shaft_k
        zs, zin = np.asarray(z)[on_shaft], zone[on_shaft]
        self._shaft_span = (float(zs[~zin].min()), float(zs[~zin].max())) if (~zin).any() else (0.0, 0.0)
        self._max_clear = float(np.max(clear))
        # Each segment's ends along its axis (2, G), the shaft's cup-zone part cut off (the held-object check).
        seg_z = np.stack([-np.asarray(self._seg_h), np.asarray(self._seg_h)])
        seg_z[:, self._shaft_k] = self._shaft_span
        self._seg_z_np = seg_z
        self._seg_z = jax.device_put(seg_z.astype(np.float32))
        self._seg_r_j = jax.device_put(np.asarray(self._seg_r, np.float32))
        self._boxes_np = np.asarray(shelf.boxes, np.float64).reshape(-1, 2, 3)
        self._np_samples = tuple(tuple(np.asarray(a) for a in s) for s in self._samples)
        # The segments rigid with the tcp (welded to its body) and their ends in the tcp frame (2, G, 3).
        self._rigid = m.body_weldid[m.geom_bodyid[self._geoms]] == m.body_weldid[m.site_bodyid[self._tcp]]
        mujoco.mj_kinematics(m, self.data)
        R, t = self.data.site_xmat[self._tcp].reshape(3, 3), self.data.site_xpos[self._tcp]
        ends = self.data.geom_xpos[self._geoms] + self.data.geom_xmat[self._geoms, 2::3] * seg_z[:, :, None]
        self._seg_tcp = (ends - t) @ R
        self._full = self._zone_field = None
        self._np_fields_cache = None
        self.fields = distance.FieldCache(field_cache)
        self._boxes = None  # obstacle_boxes.ObjectBoxes for the exact stage (made at the first update)
        self._belief_kernel, self._held_kernel = _kernels(compiler_options)
        self._held = None
        self._fast = None  # the numpy fast path (built on first use after each update)

    # ------------------------------------------------------------------ belief

    def update(
        self,
        belief: Belief,
        ignore_slot: int | None = None,
        held_slot: int | None = None,
        T_tcp_grid=None,
        held_exempt=None,
        held_ignore_boxes=(),
        cup_behind_held: bool = False,
    ):
        """Rebuild the obstacle fields from a belief (once per belief). See the module docs.

        Args:
          belief: the belief.
          ignore_slot: the target of an approach (cup-zone exemption).
          held_slot, T_tcp_grid: the held slot and its grid pose in the tcp frame (4, 4), together or neither.
          held_exempt: optional (X, Y, Z) bool workspace mask (only with ``held_slot``): belief obstacles inside
            it are not obstacles for the held object (the robot is still checked against them). The planner
            passes the held object's conservative volume at rest, for the lift and the extraction only.
          held_ignore_boxes: indices of shelf boxes (``ShelfGeometry.boxes``) not checked against the held object
            (only with ``held_slot``): the planner passes the boxes a lift or a pull along -x cannot approach.
          cup_behind_held: the cup zone's exemption behind the held object's front (only with ``held_slot``; only
            for configurations that lift it by at most ``behind_above_m`` or pull it along -x from its belief pose).
        """
        n = belief.config.n_max
        for name, s in (("ignore_slot", ignore_slot), ("held_slot", held_slot)):
            if s is not None and not 0 <= int(s) < n:
                raise ShapeError(f"{name}: {s} is not a slot (n_max = {n})")
        if (held_slot is None) != (T_tcp_grid is None):
            raise ShapeError("T_tcp_grid: required with held_slot, and only then")
        if cup_behind_held and held_slot is None:
            raise ShapeError("cup_behind_held: only with held_slot")
        ws = belief.config.workspace
        if held_exempt is not None:
            held_exempt = np.asarray(held_exempt)
            if held_slot is None:
                raise ShapeError("held_exempt: only with held_slot")
            if held_exempt.shape != ws.shape or held_exempt.dtype != bool:
                raise ShapeError(
                    f"held_exempt: expected a bool {ws.shape} mask, got {held_exempt.dtype} {held_exempt.shape}"
                )
        # Revealed and reconstructed objects: cut to where they can be (volumes.plausible_volumes, the paper's
        # extraction condition); unseen space stays an obstacle as never-observed-free space.
        cons = volumes.plausible_volumes(belief)
        cons_ws = volumes.plausible_in_workspace(belief)
        net = np.asarray(volumes.floor_cleared(belief.net_occluded, self.floor_band_m, ws.voxel_m))
        keep = np.ones(n, bool)
        for s in (ignore_slot, held_slot):
            if s is not None:
                keep[int(s)] = False
        own_ws = volumes.plausible_in_workspace(belief, exact=False)  # exempted own space: the wide cover
        if held_slot is not None:
            net = net & ~own_ws[int(held_slot)]
        net_fine = sweep.fine_hidden(belief, net, self.floor_band_m)  # the exact stage's boxes of hidden cubes
        others = np.any(cons_ws & keep[:, None, None, None], axis=0)
        if self._boxes is None or self._boxes.workspace != ws:
            self._boxes = obstacle_boxes.ObjectBoxes(ws)
        active = np.flatnonzero(np.asarray(belief.models.label) >= 0)
        kept = [int(s) for s in active if keep[s]]  # the exact stage's objects: kept, and the target where it counts
        with_target = kept + ([int(ignore_slot)] if ignore_slot is not None else [])
        pad = math.ceil(self._max_clear / ws.voxel_m) + 1
        cap = self._max_clear + 2 * math.sqrt(3) * ws.voxel_m
        target = cons_ws[int(ignore_slot)] if ignore_slot is not None else np.zeros_like(net)
        self._full_mask = net | others | target
        self._full = self.fields.build(self._full_mask, ws, pad, cap)
        self._held_field = None
        ignore = sorted({int(k) for k in held_ignore_boxes})
        if ignore and held_slot is None:
            raise ShapeError("held_ignore_boxes: only with held_slot")
        if any(not 0 <= k < len(self._boxes_np) for k in ignore):
            raise ShapeError(f"held_ignore_boxes: {ignore} are not all shelf box indices (< {len(self._boxes_np)})")
        keep_boxes = [k for k in range(len(self._boxes_np)) if k not in ignore]
        self._held_boxes_np = self._boxes_np[keep_boxes]
        # The kernel gets every box (a static count: one compilation), the ignored ones emptied (lo +inf, hi -inf).
        boxes = self._boxes_np.copy()
        boxes[ignore] = [np.full(3, np.inf), np.full(3, -np.inf)]
        self._held_boxes = jax.device_put(boxes.astype(np.float32))
        self._held_cap_m = None
        if held_slot is not None:  # at half the workspace voxel: the held check's distance bound is twice as tight
            held_obstacles = (net | others | target) & (True if held_exempt is None else ~held_exempt)
            self._held_exact = self._boxes.exact(held_obstacles, net, net_fine, belief.models, cons, with_target)
            fine = VoxelGrid(
                ws.origin_m, ws.voxel_m / HELD_FIELD_REFINE, tuple(n * HELD_FIELD_REFINE for n in ws.shape)
            )
            up = held_obstacles
            for axis in range(3):
                up = np.repeat(up, HELD_FIELD_REFINE, axis=axis)
            # Capped and padded for the held voxels' clearance only (not the robot's): the smallest field with
            # which neither held test loses a bound (collision_np.held_field_cap_m).
            held_clear = 0.5 * math.sqrt(3) * belief.models.grid.voxel_m + self.margin_m
            self._held_cap_m = collision_np.held_field_cap_m(held_clear, fine.voxel_m)
            held_pad = math.ceil(self._held_cap_m / fine.voxel_m) + 1
            self._held_field = self.fields.build(up, fine, held_pad, self._held_cap_m)
        self._cap_m = cap
        self._zone_field, self._zone_mask = self._full, self._full_mask
        shield = ignore_slot if ignore_slot is not None else (held_slot if cup_behind_held else None)
        if shield is not None:
            behind = footprint.behind_front(belief.models, int(shield), ws, self.behind_above_m)
            near = np.zeros_like(net)
            if ignore_slot is not None:
                near = np.asarray(self.fields.build(own_ws[int(shield)], ws, 0, self.touch_m + ws.voxel_m).dist_m)
                near = near <= self.touch_m
            self._zone_mask = (net & ~near) | (others & ~behind)
            self._zone_field = self.fields.build(self._zone_mask, ws, pad, cap)
        full_exact = self._boxes.exact(self._full_mask, net, net_fine, belief.models, cons, with_target)
        if self._zone_mask is self._full_mask:  # no shield: the cup zone's obstacles are the full ones
            self._exact = (full_exact, full_exact)
        else:
            self._exact = (
                full_exact,
                self._boxes.exact(self._zone_mask, net & ~near, net_fine, belief.models, cons, kept),
            )
        self._held = None
        self._fast = None
        self._np_fields_cache = None
        if held_slot is not None:
            T = np.asarray(T_tcp_grid, np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ShapeError(f"T_tcp_grid: expected a finite (4, 4) pose, got shape {np.shape(T_tcp_grid)}")
            g = belief.models.grid
            local = g.centres_np()[np.asarray(cons)[int(held_slot)]]  # numpy indexing: no per-shape compilation
            pts = local @ T[:3, :3].T + T[:3, 3]
            N = max(1, math.ceil(len(pts) / HELD_CHUNK)) * HELD_CHUNK
            pts_j, valid = np.pad(pts, [(0, N - len(pts)), (0, 0)]).astype(np.float32), np.arange(N) < len(pts)
            chunks = [
                (jax.device_put(pts_j[c : c + HELD_CHUNK]), jax.device_put(valid[c : c + HELD_CHUNK]))
                for c in range(0, N, HELD_CHUNK)
            ]  # (HELD_CHUNK, 3) float32 and (HELD_CHUNK,) bool each
            clear = 0.5 * math.sqrt(3) * g.voxel_m + self.margin_m
            self._held = (pts, chunks, clear, jax.device_put(np.float32(clear)))
        return self

    # ------------------------------------------------------------------ checks

    def _pose(self, q: np.ndarray) -> bool:
        """Set the model to configuration ``q`` (dof,); whether MuJoCo finds a robot-shelf or robot-robot pair
        closer than ``margin_m``."""
        m, d = self.model, self.data
        d.qpos[self._qpos] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        return d.ncon > 0 and bool(np.any(d.contact.dist[: d.ncon] < self.margin_m))

    def _kinematics(self, qs: np.ndarray):
        """For configurations (B, dof): (hit (B,), geom centres (B, G, 3), geom axes (B, G, 3), T_tcp (B, 4, 4))."""
        m, d, tcp = self.model, self.data, self._tcp
        B = len(qs)
        xpos, xmat = np.empty((B, m.ngeom, 3)), np.empty((B, m.ngeom, 9))
        T_tcp = np.tile(np.eye(4), (B, 1, 1))
        hit = np.zeros(B, bool)
        for i in range(B):  # whole-array copies in the loop, the robot geoms' rows picked after it
            hit[i] = self._pose(qs[i])
            xpos[i], xmat[i] = d.geom_xpos, d.geom_xmat
            T_tcp[i, :3, :3] = d.site_xmat[tcp].reshape(3, 3)
            T_tcp[i, :3, 3] = d.site_xpos[tcp]
        return hit, xpos[:, self._geoms], xmat[:, self._geoms, 2::3], T_tcp

    def tcp_positions(self, qs) -> np.ndarray:
        """(B, 3) world tcp positions (metres) of configurations (B, dof) by MuJoCo's kinematics (float64; within
        ~1e-7 m of :meth:`RobotKinematics.fk`)."""
        qs = np.asarray(qs, np.float64)
        if qs.ndim != 2 or qs.shape[1] != self.robot.dof or not np.all(np.isfinite(qs)):
            raise ShapeError(f"qs: expected a finite array of shape (B, {self.robot.dof}), got shape {qs.shape}")
        m, d, tcp = self.model, self.data, self._tcp
        out = np.empty((len(qs), 3))
        for i in range(len(qs)):
            d.qpos[self._qpos] = qs[i]
            mujoco.mj_kinematics(m, d)
            out[i] = d.site_xpos[tcp]
        return out

    def check(self, qs) -> CollisionReport:
        """Check (B, 7) configurations (radians) against the shelf, the robot itself and the belief.

        The kernels run on batches padded to a power of four between MIN_BATCH and MAX_BATCH (chunks of
        MAX_BATCH beyond), so each compiles at most once per size."""
        if self._full is None:
            raise RuntimeError("BeliefCollisionChecker.check: call update(belief) first")
        qs = np.asarray(qs, np.float64)
        dof = self.robot.dof
        if qs.ndim != 2 or qs.shape[1] != dof or not np.all(np.isfinite(qs)):
            raise ShapeError(f"qs: expected a finite array of shape (B, {dof}), got shape {qs.shape}")
        B = len(qs)
        shelf_self, gpos, gaxis, T_tcp = self._kinematics(qs)
        belief_hit, held_hit = np.zeros(B, bool), np.zeros(B, bool)
        for i in range(0, B, MAX_BATCH):
            n = min(MAX_BATCH, B - i)
            P = _bucket(n)
            gpos_j, gaxis_j = _f32(gpos[i : i + n], P), _f32(gaxis[i : i + n], P)
            T = _f32(T_tcp[i : i + n], P)
            hits = self._belief_kernel(self._full, self._zone_field, gpos_j, gaxis_j, self._samples, T, self._cup)
            belief_hit[i : i + n] = np.asarray(hits)[:n]
            if self._held is not None:
                _, chunks, _, clear = self._held
                for pts, valid in chunks:
                    args = (pts, valid, T, gpos_j, gaxis_j, self._seg_z, self._seg_r_j, clear)
                    held_hit[i : i + n] |= np.asarray(self._held_kernel(self._held_field, self._held_boxes, *args))[:n]
        for i in np.flatnonzero(belief_hit & ~shelf_self):  # the kernel's bound is below: decide exactly
            belief_hit[i] = self._exact_belief_hit(gpos[i], gaxis[i], T_tcp[i])
        for i in np.flatnonzero(held_hit & ~shelf_self & ~belief_hit):  # the held part, decided exactly
            held_hit[i] = self._exact_held_hit(gpos[i], gaxis[i], T_tcp[i])
        free = ~(shelf_self | belief_hit | held_hit)
        return CollisionReport(free=free, shelf_or_self=shelf_self, belief=belief_hit, held=held_hit)

    def sample_points(self, gpos: np.ndarray, gaxis: np.ndarray, T_tcp: np.ndarray):
        """The robot's samples of one configuration: for the samples outside and inside the cup zone, (points
        (S, 3) world metres, clearances (S,) metres), from its robot geoms' centres and axes ((G, 3) each) and
        its tcp pose (4, 4)."""
        out = []
        for k, (z, geom, clear) in enumerate(self._np_samples):
            pts = gpos[geom] + gaxis[geom] * np.asarray(z, np.float64)[:, None]
            clear = np.asarray(clear, np.float64)
            if k == 1:  # the cup's balls are in the zone
                cup_pts, cup_clear = self._np_cup
                pts = np.vstack([pts, cup_pts @ T_tcp[:3, :3].T + T_tcp[:3, 3]])
                clear = np.concatenate([clear, cup_clear])
            out.append((pts, clear))
        return out

    def _exact_belief_hit(self, gpos: np.ndarray, gaxis: np.ndarray, T_tcp: np.ndarray) -> bool:
        """Whether a sample of one configuration (its robot geoms' centres and axes, (G, 3) each, and tcp pose) is
        closer than its clearance to the obstacle cubes: the samples whose float64 field bound is below the
        clearance, decided by their exact distance (most violating first)."""
        for k, (pts, clear) in enumerate(self.sample_points(gpos, gaxis, T_tcp)):
            field = self._np_fields()[k]
            bound = field.lower_bound(pts)
            low = bound < clear
            if low.any() and self._exact[k].any_closer(pts[low], clear[low], np.argsort(bound[low] - clear[low])):
                return True
        return False

    def _exact_held_hit(self, gpos: np.ndarray, gaxis: np.ndarray, T_tcp: np.ndarray) -> bool:
        """The held part of one configuration (robot geoms' centres and axes (G, 3), tcp pose (4, 4)) decided by the
        numpy path of :meth:`is_free_fast`: the shelf boxes and robot segments exactly, the obstacle cubes by their
        exact distance (:class:`collision_np.ExactCubes`), each with its 10 um slack."""
        if self._fast is None:
            self._fast = self._build_fast()
        held = self._fast[1]
        seg_a, seg_b = gpos + gaxis * self._seg_z_np[0, :, None], gpos + gaxis * self._seg_z_np[1, :, None]
        return bool(held.hits(T_tcp, seg_a, seg_b))

    def _np_fields(self) -> tuple[collision_np.NpField, collision_np.NpField]:
        """The two robot fields in float64 numpy (built once per update)."""
        if self._np_fields_cache is None:
            full = self._np_field(self._full)
            zone = full if self._zone_field is self._full else self._np_field(self._zone_field)
            self._np_fields_cache = (full, zone)
        return self._np_fields_cache

    def _np_field(self, field: distance.DistanceField) -> collision_np.NpField:
        """``field`` in float64 numpy, kept with it in the field cache."""
        return self.fields.derived(field, "numpy", collision_np.NpField.of)

    def is_free(self, q) -> bool:
        """Whether one (dof,) configuration is free."""
        q = np.asarray(q, np.float64)
        if q.shape != (self.robot.dof,):
            raise ShapeError(f"q: expected shape ({self.robot.dof},), got {q.shape}")
        return bool(self.check(q[None]).free[0])

    def is_free_fast(self, q) -> bool:
        """:meth:`is_free` for one (dof,) configuration (radians) without JAX dispatch (tens of us, not ~0.5 ms).

        The same tests in float64 numpy (:mod:`collision_np`), held object included, made more conservative
        by ``FAST_SLACK_M`` (10 um) so that it never calls free what :meth:`check` (float32) calls colliding.
        """
        q = np.asarray(q, np.float64)
        if q.shape != (self.robot.dof,) or not np.all(np.isfinite(q)):
            raise ShapeError(f"q: expected a finite array of shape ({self.robot.dof},), got {q.shape}")
        if self._full is None:
            raise RuntimeError("BeliefCollisionChecker.is_free_fast: call update(belief) first")
        if self._pose(q):
            return False
        if self._fast is None:
            self._fast = self._build_fast()
        samples, held = self._fast
        d = self.data
        T = np.eye(4)
        T[:3, :3] = d.site_xmat[self._tcp].reshape(3, 3)
        T[:3, 3] = d.site_xpos[self._tcp]
        if samples.hits(d.geom_xpos, d.geom_xmat, T):
            return False
        if held is None:
            return True
        gpos, gaxis = d.geom_xpos[self._geoms], d.geom_xmat[self._geoms, 2::3]
        seg_a, seg_b = gpos + gaxis * self._seg_z_np[0, :, None], gpos + gaxis * self._seg_z_np[1, :, None]
        return not held.hits(T, seg_a, seg_b)

    def _build_fast(self) -> tuple[collision_np.RobotSamples, collision_np.HeldObject | None]:
        samples = collision_np.RobotSamples(
            self._np_fields(),
            self._geoms,
            self.model.ngeom,
            self._np_samples,
            exact=self._exact,
            tcp_points=self._np_cup,
        )
        held = None
        if self._held is not None:
            pts, _, clear, _ = self._held
            held_field = self._np_field(self._held_field)
            held = collision_np.HeldObject(
                pts,
                clear,
                held_field,
                self._held_boxes_np,
                np.asarray(self._seg_r),
                self._rigid,
                self._seg_tcp,
                self._held_cap_m,
                exact=self._held_exact,
            )
        return samples, held


def _quat_axis(quat: np.ndarray) -> np.ndarray:
    """The local z axis of a geom with orientation ``quat`` in its body."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, np.float64))
    return R.reshape(3, 3)[:, 2]
