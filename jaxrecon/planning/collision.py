"""Conservative collision checking of robot configurations against the belief (safety invariant 2).

A configuration is in collision if any of these holds (each part reported separately):

* ``shelf_or_self``: MuJoCo's own collision detection (C ``mj_collision``, on a model of the robot
  alone plus the shelf boxes) reports a robot-shelf or a robot-robot pair closer than ``margin_m``.
  The robot's ``<exclude>`` pairs and MuJoCo's parent-child filter are kept, exactly as in the world.
* ``belief``: a robot geom comes closer than ``margin_m`` to the belief's obstacles: every workspace
  voxel never observed free (``net_occluded``) and every object's conservative volume resampled onto
  the workspace so as to cover it (``volumes.in_workspace(cover=True)``). Voxels are cubes. Every
  capsule (cylinders as the capsule of equal radius and length, which encloses them) is sampled along
  its axis at spacing ``s <= SAMPLE_SPACING_M``; a sample is in collision if a lower bound of its
  distance to the obstacle cubes (:mod:`distance`) is below ``radius + margin_m + s / 2``, so the whole
  capsule, not only its samples, keeps the margin. Space outside the workspace grid (outside the shelf
  interior) holds no belief obstacle; the shelf itself is the first part.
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
  The rest of the robot (every other sample) is checked against everything, the target included.
  With ``held_slot`` set, the cup zone is exempt only from the held-object-vs-robot check. Without
  either slot nothing is exempt.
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
from jaxrecon.perception import volumes
from jaxrecon.perception.belief import Belief
from jaxrecon.planning import distance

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
        c, h = (lo + hi) / 2, (hi - lo) / 2
        ET.SubElement(
            world,
            "geom",
            name=SHELF_GEOM.format(k),
            type="box",
            pos=" ".join(f"{v:.9g}" for v in c),
            size=" ".join(f"{v:.9g}" for v in h),
            contype="1",
            conaffinity="1",
        )
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def _segment_distance(p, a, b):
    """Distance from points p to segments a-b, each a list of 3 broadcastable coordinate arrays."""
    ab = [bk - ak for ak, bk in zip(a, b)]
    t = sum((pk - ak) * dk for pk, ak, dk in zip(p, a, ab)) / jnp.maximum(sum(dk * dk for dk in ab), 1e-12)
    t = jnp.clip(t, 0.0, 1.0)
    return jnp.sqrt(sum((pk - ak - t * dk) ** 2 for pk, ak, dk in zip(p, a, ab)))


#: Per-kernel XLA options of the check kernels (never set globally); XLA's defaults measured fastest.
COMPILER_OPTIONS = None


def _belief_hits(full, zone, gpos, gaxis, samples):
    """(B,) any sample closer than its clearance. gpos, gaxis (B, G, 3); samples: (z, geom, clear) for the
    samples outside and inside the cup zone, each (S,)."""
    hit = jnp.zeros(gpos.shape[0], bool)
    for field, (z, geom, clear) in zip((full, zone), samples):
        pts = gpos[:, geom] + gaxis[:, geom] * z[None, :, None]
        hit = hit | jnp.any(distance.lower_bound(field, pts) < clear[None], axis=1)
    return hit


def _held_hits(full, boxes, pts_tcp, valid, T_tcp, seg_a, seg_b, seg_r, clear):
    """(B,) the held voxels (N, 3 in the tcp frame) meet a box, the obstacles or a robot segment.
    Per-coordinate arithmetic (XLA CPU is much slower on (..., 3) arrays)."""
    p = [
        T_tcp[:, k, 3][:, None] + sum(T_tcp[:, k, j][:, None] * pts_tcp[None, :, j] for j in range(3)) for k in range(3)
    ]
    hit = distance.lower_bound(full, jnp.stack(p, -1)) < clear
    for lo, hi in boxes:  # (K, 2, 3) static count
        gap2 = sum(jnp.maximum(jnp.maximum(lo[k] - p[k], p[k] - hi[k]), 0.0) ** 2 for k in range(3))
        hit = hit | (gap2 < clear**2)
    for g in range(seg_r.shape[0]):
        a = [seg_a[:, g, k][:, None] for k in range(3)]
        b = [seg_b[:, g, k][:, None] for k in range(3)]
        hit = hit | (_segment_distance(p, a, b) < seg_r[g] + clear)
    return jnp.any(valid[None] & hit, axis=1)


def _kernels(options: dict | None):
    return (jax.jit(_belief_hits, compiler_options=options), jax.jit(_held_hits, compiler_options=options))


def _bucket(n: int) -> int:
    return 1 << max(0, math.ceil(math.log2(max(n, 1))))


class BeliefCollisionChecker:
    """Conservative collision checks of (B, 7) configurations; see the module docs for what is checked.

    Args:
      robot, shelf: from the environment.
      margin_m: clearance every part must keep, metres (default 5 mm).
      cup_zone_m: length of the exempt cup zone back from the tcp along the tool, metres.
      touch_m: reach of the cup zone's exemption around the target slot's conservative volume, metres.
      compiler_options: XLA options of the check kernels (None: XLA's defaults).
    """

    def __init__(
        self,
        robot: RobotInfo,
        shelf: ShelfGeometry,
        margin_m: float = 0.005,
        cup_zone_m: float = 0.04,
        touch_m: float = 0.02,
        compiler_options: dict | None = COMPILER_OPTIONS,
    ):
        if not margin_m >= 0 or not cup_zone_m >= 0 or not touch_m >= 0:
            raise ValueError(f"margin_m, cup_zone_m, touch_m: must be >= 0, got {margin_m}, {cup_zone_m}, {touch_m}")
        self.robot, self.shelf = robot, shelf
        self.margin_m, self.cup_zone_m, self.touch_m = float(margin_m), float(cup_zone_m), float(touch_m)
        self.model = m = _robot_model(robot, shelf)
        m.geom_margin[:] = self.margin_m  # contacts are generated (and reported) up to margin_m apart
        self.data = mujoco.MjData(m)
        jid = [m.joint(j).id for j in robot.joint_names]
        self._qadr = m.jnt_qposadr[jid]
        self._tcp = m.site(TCP_SITE).id
        self._geoms = np.array([g for g in range(m.ngeom) if m.geom_bodyid[g] != 0])
        self._boxes = jnp.asarray(shelf.boxes, jnp.float32)
        # Samples along each robot geom's local z axis (capsules and cylinders alike).
        z, geom, clear, zone, self._seg_r, self._seg_h = [], [], [], [], [], []
        cup, shaft = m.geom(CUP_GEOM).id, m.geom(SHAFT_GEOM).id
        tcp_local = m.site_pos[self._tcp]  # the site and tool geoms share the tool body
        for k, g in enumerate(self._geoms):
            r, h = float(m.geom_size[g, 0]), float(m.geom_size[g, 1])
            n = max(2, math.ceil(2 * h / SAMPLE_SPACING_M) + 1)
            s = 2 * h / (n - 1)
            zs = np.linspace(-h, h, n)
            z += list(zs)
            geom += [k] * n
            clear += [r + self.margin_m + s / 2] * n
            axis_pos = m.geom_pos[g] + np.outer(zs, _quat_axis(m.geom_quat[g]))
            near = np.linalg.norm(axis_pos - tcp_local, axis=1) <= self.cup_zone_m
            zone += list((g == cup) | ((g == shaft) & near))
            self._seg_r.append(r if g != cup else -np.inf)  # the cup never meets the held object
            self._seg_h.append(h)
        zone = np.asarray(zone)
        self._samples = tuple(
            (
                jnp.asarray(np.asarray(z)[sel], jnp.float32),
                jnp.asarray(np.asarray(geom)[sel], jnp.int32),
                jnp.asarray(np.asarray(clear)[sel], jnp.float32),
            )
            for sel in (~zone, zone)
        )
        self._shaft_k = int(np.flatnonzero(self._geoms == shaft)[0])
        # The shaft's part outside the cup zone, [z0, z1] along its axis (for the held-object check).
        on_shaft = np.asarray(geom) == self._shaft_k
        zs, zin = np.asarray(z)[on_shaft], zone[on_shaft]
        self._shaft_span = (float(zs[~zin].min()), float(zs[~zin].max())) if (~zin).any() else (0.0, 0.0)
        self._max_clear = float(np.max(clear))
        self._full = self._zone_field = None
        self._belief_kernel, self._held_kernel = _kernels(compiler_options)
        self._held = None
        self._np_fields = None

    # ------------------------------------------------------------------ belief

    def update(self, belief: Belief, ignore_slot: int | None = None, held_slot: int | None = None, T_tcp_grid=None):
        """Rebuild the obstacle fields from a belief (once per belief). See the module docs."""
        n = belief.config.n_max
        for name, s in (("ignore_slot", ignore_slot), ("held_slot", held_slot)):
            if s is not None and not 0 <= int(s) < n:
                raise ShapeError(f"{name}: {s} is not a slot (n_max = {n})")
        if (held_slot is None) != (T_tcp_grid is None):
            raise ShapeError("T_tcp_grid: required with held_slot, and only then")
        ws = belief.config.workspace
        cons = volumes.conservative_in_shelf(belief)
        cons_ws = np.asarray(volumes.in_workspace(belief.models, cons, ws, cover=True))
        net = np.asarray(belief.net_occluded)
        keep = np.ones(n, bool)
        for s in (ignore_slot, held_slot):
            if s is not None:
                keep[int(s)] = False
        if held_slot is not None:
            net = net & ~cons_ws[int(held_slot)]
        others = np.any(cons_ws & keep[:, None, None, None], axis=0)
        pad = math.ceil(self._max_clear / ws.voxel_m) + 1
        cap = self._max_clear + 2 * math.sqrt(3) * ws.voxel_m
        target = cons_ws[int(ignore_slot)] if ignore_slot is not None else np.zeros_like(net)
        self._full = distance.build(net | others | target, ws, pad, cap)
        self._zone_field = self._full
        if ignore_slot is not None:
            near = np.asarray(distance.build(target, ws, 0, self.touch_m + ws.voxel_m).dist_m) <= self.touch_m
            self._zone_field = distance.build((net & ~near) | others, ws, pad, cap)
        self._held = None
        self._np_fields = None
        if held_slot is not None:
            T = np.asarray(T_tcp_grid, np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ShapeError(f"T_tcp_grid: expected a finite (4, 4) pose, got shape {np.shape(T_tcp_grid)}")
            g = belief.models.grid
            local = g.centres_np()[np.asarray(cons[int(held_slot)])]
            pts = local @ T[:3, :3].T + T[:3, 3]
            N = _bucket(len(pts))
            self._held = (
                self._full,
                jnp.asarray(np.pad(pts, [(0, N - len(pts)), (0, 0)]), jnp.float32),
                jnp.asarray(np.arange(N) < len(pts)),
                jnp.float32(0.5 * math.sqrt(3) * g.voxel_m + self.margin_m),
            )
        return self

    # ------------------------------------------------------------------ checks

    def _kinematics(self, qs: np.ndarray):
        m, d = self.model, self.data
        B = len(qs)
        gpos, gaxis = np.zeros((B, len(self._geoms), 3)), np.zeros((B, len(self._geoms), 3))
        T_tcp = np.tile(np.eye(4), (B, 1, 1))
        hit = np.zeros(B, bool)
        for i, q in enumerate(qs):
            d.qpos[self._qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            hit[i] = d.ncon > 0 and bool(np.any(d.contact.dist[: d.ncon] < self.margin_m))
            gpos[i] = d.geom_xpos[self._geoms]
            gaxis[i] = d.geom_xmat[self._geoms].reshape(-1, 3, 3)[:, :, 2]
            T_tcp[i, :3, :3] = d.site_xmat[self._tcp].reshape(3, 3)
            T_tcp[i, :3, 3] = d.site_xpos[self._tcp]
        return hit, gpos, gaxis, T_tcp

    def check(self, qs) -> CollisionReport:
        """Check (B, 7) configurations (radians) against the shelf, the robot itself and the belief."""
        if self._full is None:
            raise RuntimeError("BeliefCollisionChecker.check: call update(belief) first")
        qs = np.asarray(qs, np.float64)
        dof = self.robot.dof
        if qs.ndim != 2 or qs.shape[1] != dof or not np.all(np.isfinite(qs)):
            raise ShapeError(f"qs: expected a finite array of shape (B, {dof}), got shape {qs.shape}")
        B = len(qs)
        shelf_self, gpos, gaxis, T_tcp = self._kinematics(qs)
        P = _bucket(B)  # padded batch: few compilations
        pad = [(0, P - B)] + [(0, 0)] * 2
        gpos_j = jnp.asarray(np.pad(gpos, pad), jnp.float32)
        gaxis_j = jnp.asarray(np.pad(gaxis, pad), jnp.float32)
        belief_hit = np.asarray(self._belief_kernel(self._full, self._zone_field, gpos_j, gaxis_j, self._samples))[:B]
        held_hit = np.zeros(B, bool)
        if self._held is not None:
            field, pts, valid, clear = self._held
            h = jnp.asarray(self._seg_h, jnp.float32)[None, :, None]
            seg_a, seg_b = gpos_j - gaxis_j * h, gpos_j + gaxis_j * h
            k, (z0, z1) = self._shaft_k, self._shaft_span  # the shaft's part in the cup zone is exempt
            seg_a = seg_a.at[:, k].set(gpos_j[:, k] + gaxis_j[:, k] * z0)
            seg_b = seg_b.at[:, k].set(gpos_j[:, k] + gaxis_j[:, k] * z1)
            T = jnp.asarray(np.pad(T_tcp, [(0, P - B), (0, 0), (0, 0)]), jnp.float32)
            r = jnp.asarray(self._seg_r, jnp.float32)
            held_hit = np.asarray(self._held_kernel(field, self._boxes, pts, valid, T, seg_a, seg_b, r, clear))[:B]
        free = ~(shelf_self | belief_hit | held_hit)
        return CollisionReport(free=free, shelf_or_self=shelf_self, belief=belief_hit, held=held_hit)

    def is_free(self, q) -> bool:
        """Whether one (dof,) configuration is free."""
        q = np.asarray(q, np.float64)
        if q.shape != (self.robot.dof,):
            raise ShapeError(f"q: expected shape ({self.robot.dof},), got {q.shape}")
        return bool(self.check(q[None]).free[0])

    def is_free_fast(self, q) -> bool:
        """:meth:`is_free` for one (dof,) configuration (radians) without JAX dispatch (~80 us, not ~0.5 ms).

        The same test in float64 numpy, made more conservative by ``FAST_SLACK_M`` (10 um) so that it
        never calls free what :meth:`check` (float32) calls colliding. With ``held_slot`` set it is
        :meth:`is_free`.
        """
        q = np.asarray(q, np.float64)
        if q.shape != (self.robot.dof,) or not np.all(np.isfinite(q)):
            raise ShapeError(f"q: expected a finite array of shape ({self.robot.dof},), got {q.shape}")
        if self._full is None:
            raise RuntimeError("BeliefCollisionChecker.is_free_fast: call update(belief) first")
        if self._held is not None:
            return self.is_free(q)
        hit, gpos, gaxis, _ = self._kinematics(q[None])
        if hit[0]:
            return False
        if self._np_fields is None:
            self._np_fields = [_np_field(f) for f in (self._full, self._zone_field)]
            self._np_samples = [
                (np.asarray(z, np.float64), np.asarray(g), np.asarray(c, np.float64)) for z, g, c in self._samples
            ]
        for field, (z, geom, clear) in zip(self._np_fields, self._np_samples):
            pts = gpos[0, geom] + gaxis[0, geom] * z[:, None]
            near = _np_lower_bound(field, pts, nearest=True) - FAST_SLACK_M < clear  # <= the 8-centre bound
            if np.any(near) and np.any(_np_lower_bound(field, pts[near]) - FAST_SLACK_M < clear[near]):
                return False
        return True


#: Extra clearance of :meth:`BeliefCollisionChecker.is_free_fast` over :meth:`~BeliefCollisionChecker.check`, metres.
FAST_SLACK_M = 1e-5


def _np_field(field: distance.DistanceField) -> tuple:
    g = field.grid
    return (
        np.asarray(field.dist_m, np.float64).reshape(-1),
        np.asarray(g.origin_m, np.float64),
        float(g.voxel_m),
        np.asarray(g.shape),
    )


def _np_lower_bound(field: tuple, pts: np.ndarray, nearest: bool = False) -> np.ndarray:
    """(N,) :func:`distance.lower_bound` in numpy for points (N, 3); its 'inside' box grown by a hair, so
    that it never returns +inf where the JAX version is finite. ``nearest``: the bound from the nearest
    of the 8 centres only (cheaper, never larger)."""
    flat, origin, v, shape = field
    us = (pts - origin) / v - 0.5  # (N, 3) continuous centre indices
    inside = np.all((us >= -0.5 - 1e-4) & (us <= shape - 0.5 + 1e-4), axis=1)
    if nearest:
        c = np.clip(np.floor(us + 0.5), 0, shape - 1)
        lin = (c @ np.array([shape[1] * shape[2], shape[2], 1.0])).astype(np.int64)
        return np.where(inside, flat[lin] - v * np.sqrt(np.sum((us - c) ** 2, axis=1)), np.inf)
    ids = np.floor(us)[:, :, None] + (0.0, 1.0)  # (N, 3, 2) the two centres around each coordinate
    np.clip(ids, 0, (shape - 1)[:, None], out=ids)
    sq = (us[:, :, None] - ids) ** 2
    lin = ids * np.array([shape[1] * shape[2], shape[2], 1.0])[:, None]
    L = lin[:, 0, :, None, None] + lin[:, 1, None, :, None] + lin[:, 2, None, None, :]  # (N, 2, 2, 2)
    S = sq[:, 0, :, None, None] + sq[:, 1, None, :, None] + sq[:, 2, None, None, :]
    best = np.max((flat[L.astype(np.int64)] - v * np.sqrt(S)).reshape(len(pts), 8), axis=1)
    return np.where(inside, best, np.inf)


def _quat_axis(quat: np.ndarray) -> np.ndarray:
    """The local z axis of a geom with orientation ``quat`` in its body."""
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, np.float64))
    return R.reshape(3, 3)[:, 2]
