"""The ground-truth world: observe, execute kinematically, audit every step.

:class:`World` implements :class:`jaxrecon.env.Environment`. Motions are executed
kinematically (no dynamics): the path is interpolated in joint space in steps of at most
``MAX_TCP_STEP_M`` of tcp travel and ``MAX_JOINT_STEP_RAD`` per joint, a held object follows
the tcp rigidly, and at every step the audit records each contact of the robot or the held
object (penetration >= ``CONTACT_DEPTH_M``) with anything but the suction contact. On request
(:meth:`World.record_frames`, off by default) execution also renders the camera's colour image every
k steps, for videos.

Ground truth (object poses and shapes, visibility, the audit) is reached through
``World.truth`` and ``World.audit``: for experiments and tests, never for a planner.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import mujoco
import numpy as np

from jaxrecon.env import (
    CameraInfo,
    ExecutionResult,
    Motion,
    Observation,
    RobotInfo,
    ScenePriors,
    ShelfGeometry,
)
from sims.instances import CameraSpec, Instance, ShelfSpec
from sims.render import CameraRenderer, camera_info
from sims.scene import (
    ARM_JOINTS,
    CAMERA_NAME,
    Q_HOME,
    WALL_THICKNESS_M,
    RobotPlacement,
    build_mjcf,
    robot_mjcf,
    shelf_boxes,
)

MAX_TCP_STEP_M = 0.01
MAX_JOINT_STEP_RAD = math.radians(1.0)
#: Contacts at least this deep are collisions, metres.
CONTACT_DEPTH_M = 0.001
#: The cup must be within this distance of an object's surface to attach, metres.
ATTACH_DISTANCE_M = 0.005
#: A placed object's bottom may float at most this high above the floor, metres.
REST_HEIGHT_M = 0.003
#: A placed object may tilt at most this much from upright, radians.
REST_TILT_RAD = math.radians(2.0)
#: A path's first waypoint may differ from the current configuration by this much, radians.
START_TOLERANCE_RAD = 1e-4
#: Bound on interpolation steps for one path segment.
MAX_STEPS_PER_SEGMENT = 100_000


class ExecutionError(RuntimeError):
    """A motion the world refuses or cannot finish. The world stays where it stopped.

    Attributes:
      steps: interpolation steps executed before the error.
      waypoint: the path index at which it happened (or None).
    """

    def __init__(self, message: str, steps: int = 0, waypoint: int | None = None):
        super().__init__(message)
        self.steps = steps
        self.waypoint = waypoint


class MotionError(ExecutionError, ValueError):
    """A malformed motion: wrong shape, non-finite values, outside joint limits, bad events."""


class AttachError(ExecutionError):
    """Suction switched on with no object surface at the cup, or not the expected object."""


class DetachError(ExecutionError):
    """Suction switched off where the held object would not rest on the floor, free of contacts."""


@dataclasses.dataclass(frozen=True)
class ContactRecord:
    """One ground-truth collision found by the audit.

    Attributes:
      step: global interpolation step at which it happened.
      motion: index of the motion in the world's history (0-based).
      label: the motion's label.
      bodies: names of the two bodies (the robot's or held object's first).
      geoms: names of the two geoms.
      depth_m: penetration depth, metres (positive).
      kind: ``"robot"`` (robot with the world), ``"held"`` (held object with the world or robot)
        or ``"self"`` (robot with itself).
    """

    step: int
    motion: int
    label: str
    bodies: tuple[str, str]
    geoms: tuple[str, str]
    depth_m: float
    kind: str

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class Audit:
    """Everything the world saw go wrong, from ground truth."""

    collisions: list[ContactRecord] = dataclasses.field(default_factory=list)
    steps: int = 0
    motions: int = 0

    @property
    def ok(self) -> bool:
        return not self.collisions


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.empty(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
    return m.reshape(3, 3)


def _mat_to_quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    return q


class World:
    """A shelf scene in MuJoCo, seen by the paper's camera and worked in by the suction arm.

    Args:
      instance: the scene's objects.
      shelf, camera: from the instance file (defaults: the paper's).
      placement: the robot's base pose.
      q0: (7,) initial configuration in radians (default: home).
    """

    def __init__(
        self,
        instance: Instance,
        shelf: ShelfSpec | None = None,
        camera: CameraSpec | None = None,
        placement: RobotPlacement | None = None,
        q0: np.ndarray | None = None,
    ):
        self.instance = instance
        self.shelf_spec = shelf or ShelfSpec()
        self.camera_spec = camera or CameraSpec()
        self.placement = placement or RobotPlacement()
        self.mjcf = build_mjcf(instance, self.shelf_spec, self.camera_spec, self.placement)
        self.model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.q_low = m.jnt_range[[m.joint(j).id for j in ARM_JOINTS], 0].copy()
        self.q_high = m.jnt_range[[m.joint(j).id for j in ARM_JOINTS], 1].copy()
        n = len(instance.objects)
        self._obj_body = np.array([m.body(f"obj{i}").id for i in range(n)], dtype=int)
        self._obj_geom = np.array([m.geom(f"obj{i}").id for i in range(n)], dtype=int)
        self._obj_qadr = np.array([m.joint(f"obj{i}_free").qposadr[0] for i in range(n)], dtype=int)
        robot_bodies = {m.body(f"link{i}").id for i in range(8)} | {m.body("tool").id}
        self._is_robot_geom = np.array([m.geom_bodyid[g] in robot_bodies for g in range(m.ngeom)])
        self._geom_object = np.full(m.ngeom, -1, dtype=int)
        self._geom_object[self._obj_geom] = np.arange(n)
        self._cup_geom = m.geom("tool_cup").id
        self._tcp_site = m.site("tcp").id
        self._scratch = mujoco.MjData(m)
        self._renderer: CameraRenderer | None = None
        #: The last rendered frame, (scene key, depth, seg, rgb or None): :meth:`observe` reuses it while the scene
        #: is unchanged.
        self._frame: tuple[bytes, np.ndarray, np.ndarray, np.ndarray | None] | None = None
        self.held: int | None = None
        self._T_tcp_obj: np.ndarray | None = None
        self.audit = Audit()
        self.truth = GroundTruth(self)
        self._robot_info = None
        self._frame_hook: tuple[Callable[[np.ndarray, int], None], int, bool] | None = None
        self._set_q(Q_HOME if q0 is None else np.asarray(q0, float))
        mujoco.mj_camlight(m, self.data)

    # ------------------------------------------------------------------ Environment protocol

    @property
    def camera(self) -> CameraInfo:
        return camera_info(self.model, self.data, CAMERA_NAME, self.camera_spec.width, self.camera_spec.height)

    @property
    def shelf(self) -> ShelfGeometry:
        boxes = np.stack(list(shelf_boxes(self.shelf_spec).values()))
        return ShelfGeometry(
            inner_size_m=tuple(self.shelf_spec.inner_size), wall_thickness_m=WALL_THICKNESS_M, boxes=boxes
        )

    @property
    def priors(self) -> ScenePriors:
        """The scene's stated priors: ``prism_objects`` when every object is a box or a cylinder."""
        return ScenePriors(prism_objects=all(o.shape in ("box", "cylinder") for o in self.instance.objects))

    @property
    def robot(self) -> RobotInfo:
        if self._robot_info is None:
            self._robot_info = RobotInfo(
                mjcf=robot_mjcf(self.placement),
                joint_names=ARM_JOINTS,
                q_low=self.q_low.copy(),
                q_high=self.q_high.copy(),
                q_home=Q_HOME.copy(),
                T_world_base=self.placement.T_world_base(),
                tool_length_m=0.30,
            )
        return self._robot_info

    @property
    def q(self) -> np.ndarray:
        """(7,) current joint configuration, radians."""
        return self.data.qpos[self._qadr].copy()

    def observe(self, rgb: bool = False) -> Observation:
        """Render depth and segmentation (and RGB when asked) and read the joints.

        Rendering is deterministic, so a frame of an unchanged scene (:meth:`_scene_key`: every pose and model
        property the renderer reads, byte for byte) is the previous frame: it is returned again (fresh copies)
        instead of being rendered anew; the planner reads the joints through ``observe`` many times between
        motions."""
        if self._renderer is None:
            self._renderer = CameraRenderer(self.model, CAMERA_NAME, self.camera_spec.width, self.camera_spec.height)
            self._frame = None
        key = self._scene_key()
        f = self._frame
        if f is not None and f[0] == key and (f[3] is not None or not rgb):
            depth, seg, image = f[1].copy(), f[2].copy(), (f[3].copy() if rgb else None)
        else:
            depth, seg, image = self._renderer.render(self.data, rgb=rgb)
            self._frame = (key, depth.copy(), seg.copy(), None if image is None else image.copy())
        return Observation(depth_m=depth, seg=seg, q=self.q, held_object=self.held, camera=self.camera, rgb=image)

    def _scene_key(self) -> bytes:
        """The bytes of everything a frame depends on: the joints, the world poses of the bodies, geoms, sites,
        cameras and lights (kinematics as the renderer sees them), and the model's geometry, appearance and
        camera and light parameters."""
        d, m = self.data, self.model
        parts = (
            d.qpos, d.xpos, d.xmat, d.geom_xpos, d.geom_xmat, d.site_xpos, d.site_xmat, d.cam_xpos, d.cam_xmat,
            d.light_xpos, d.light_xdir, m.geom_type, m.geom_size, m.geom_rgba, m.geom_group, m.geom_matid,
            m.geom_dataid, m.site_size, m.site_rgba, m.site_group, m.cam_fovy, m.cam_intrinsic, m.cam_resolution,
            m.light_pos, m.light_dir, m.mat_rgba, m.vis.map.znear, m.vis.map.zfar, m.stat.extent,
        )  # fmt: skip
        return b"".join(np.ascontiguousarray(x).tobytes() for x in parts)

    def render_rgb(self, shadows: bool = False) -> np.ndarray:
        """(H, W, 3) uint8 colour image of the camera's view now (one lit pass, no depth or segmentation)."""
        if self._renderer is None:
            self._renderer = CameraRenderer(self.model, CAMERA_NAME, self.camera_spec.width, self.camera_spec.height)
        return self._renderer.render_rgb(self.data, shadows=shadows)

    def record_frames(
        self, callback: Callable[[np.ndarray, int], None] | None, every_n_steps: int = 1, shadows: bool = False
    ) -> None:
        """Call ``callback(rgb, step)`` with the camera's colour image (:meth:`render_rgb`) after every
        ``every_n_steps``-th execution step (``step``: the world's global step count, ``audit.steps``) during
        :meth:`execute`. ``None`` stops it; off by default, when execution renders nothing.

        Frames are rendered inside :meth:`execute`, so their cost (a few ms each) counts in execution time.
        """
        if callback is None:
            self._frame_hook = None
            return
        if int(every_n_steps) < 1:
            raise ValueError(f"every_n_steps: must be >= 1, got {every_n_steps}")
        self._frame_hook = (callback, int(every_n_steps), bool(shadows))

    def close(self) -> None:
        """Free the renderer's GL resources (the world stays usable; it renders anew on demand)."""
        self._frame = None
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def execute(self, motion: Motion) -> ExecutionResult:
        """Execute a motion step by step, auditing every step against ground truth.

        Raises:
          MotionError: the motion is malformed (nothing is executed).
          AttachError, DetachError: a suction event is impossible; the robot stays at that waypoint.
        """
        path = self._check_motion(motion)
        events: dict[int, list] = {}
        for ev in motion.events:
            events.setdefault(ev.index, []).append(ev)
        motion_index = self.audit.motions
        self.audit.motions += 1
        steps = 0
        for k in range(len(path)):
            if k > 0:
                for q in self.interpolate(path[k - 1], path[k]):
                    self._set_q(q)
                    steps += 1
                    self.audit.steps += 1
                    self._audit_step(motion_index, motion.label)
                    if self._frame_hook is not None and self.audit.steps % self._frame_hook[1] == 0:
                        callback, _, shadows = self._frame_hook
                        callback(self.render_rgb(shadows), self.audit.steps)
            for ev in events.get(k, ()):
                try:
                    if ev.kind == "attach":
                        self._attach(ev.object_id)
                    else:
                        self._detach()
                except ExecutionError as e:
                    e.steps, e.waypoint = steps, k
                    raise
        return ExecutionResult(completed=True, steps=steps, q=self.q, held_object=self.held)

    # ------------------------------------------------------------------ internals

    def _check_motion(self, motion: Motion) -> np.ndarray:
        path = np.asarray(motion.path, dtype=np.float64)
        if path.ndim != 2 or path.shape[1] != len(ARM_JOINTS) or path.shape[0] < 1:
            raise MotionError(f"motion.path: expected shape (T >= 1, {len(ARM_JOINTS)}), got {path.shape}")
        if not np.all(np.isfinite(path)):
            bad = np.argwhere(~np.isfinite(path))[0]
            raise MotionError(f"motion.path: non-finite value at waypoint {bad[0]}, joint {bad[1]}")
        out = (path < self.q_low - 1e-9) | (path > self.q_high + 1e-9)
        if out.any():
            w, j = np.argwhere(out)[0]
            raise MotionError(
                f"motion.path: waypoint {w} puts {ARM_JOINTS[j]} at {path[w, j]:.4f} rad, outside "
                f"[{self.q_low[j]:.4f}, {self.q_high[j]:.4f}]"
            )
        gap = np.max(np.abs(path[0] - self.q))
        if gap > START_TOLERANCE_RAD:
            raise MotionError(f"motion.path: starts {gap:.2e} rad away from the current configuration")
        last = -1
        for ev in motion.events:
            if ev.kind not in ("attach", "detach"):
                raise MotionError(f"motion.events: unknown kind {ev.kind!r}")
            if not 0 <= ev.index < len(path):
                raise MotionError(f"motion.events: index {ev.index} outside the path (0..{len(path) - 1})")
            if ev.index < last:
                raise MotionError("motion.events: not ordered by index")
            last = ev.index
        return path

    def _set_q(self, q: np.ndarray) -> None:
        d = self.data
        d.qpos[self._qadr] = q
        if self.held is not None:
            mujoco.mj_kinematics(self.model, d)
            T = self._tcp_pose(d) @ self._T_tcp_obj
            a = self._obj_qadr[self.held]
            d.qpos[a : a + 3] = T[:3, 3]
            d.qpos[a + 3 : a + 7] = _mat_to_quat(T[:3, :3])
        mujoco.mj_kinematics(self.model, d)

    def _tcp_pose(self, d: mujoco.MjData) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = d.site_xmat[self._tcp_site].reshape(3, 3)
        T[:3, 3] = d.site_xpos[self._tcp_site]
        return T

    def tcp_pose(self, q: np.ndarray | None = None) -> np.ndarray:
        """(4, 4) pose of the tcp in the world frame at ``q`` (default: now)."""
        if q is None:
            return self._tcp_pose(self.data)
        s = self._scratch
        s.qpos[:] = self.data.qpos
        s.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, s)
        return self._tcp_pose(s)

    def _tcp_positions(self, qs: np.ndarray) -> np.ndarray:
        s = self._scratch
        s.qpos[:] = self.data.qpos
        out = np.empty((len(qs), 3))
        for i, q in enumerate(qs):
            s.qpos[self._qadr] = q
            mujoco.mj_kinematics(self.model, s)
            out[i] = s.site_xpos[self._tcp_site]
        return out

    def interpolate(self, qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
        """(n, 7) configurations after qa up to qb, each step within the tcp and joint bounds."""
        n = max(1, math.ceil(np.max(np.abs(qb - qa)) / MAX_JOINT_STEP_RAD - 1e-9))
        for _ in range(20):
            t = np.arange(1, n + 1)[:, None] / n
            qs = qa + t * (qb - qa)
            tcp = self._tcp_positions(np.vstack([qa, qs]))
            travel = np.max(np.linalg.norm(np.diff(tcp, axis=0), axis=1))
            if travel <= MAX_TCP_STEP_M:
                return qs
            n = math.ceil(n * travel / MAX_TCP_STEP_M * 1.05) + 1
            if n > MAX_STEPS_PER_SEGMENT:
                break
        raise MotionError(f"segment needs more than {MAX_STEPS_PER_SEGMENT} steps to stay within the step bounds")

    def _audit_step(self, motion_index: int, label: str) -> None:
        m, d = self.model, self.data
        mujoco.mj_collision(m, d)
        worst: dict[tuple[int, int], float] = {}
        held_geom = self._obj_geom[self.held] if self.held is not None else -1
        for c in d.contact[: d.ncon]:
            if c.dist > -CONTACT_DEPTH_M:
                continue
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            r1, r2 = self._is_robot_geom[g1], self._is_robot_geom[g2]
            h1, h2 = g1 == held_geom, g2 == held_geom
            if not (r1 or r2 or h1 or h2):
                continue
            if {g1, g2} == {self._cup_geom, held_geom}:
                continue  # the suction contact
            key = (g1, g2) if (r1 or h1) else (g2, g1)
            worst[key] = max(worst.get(key, 0.0), -float(c.dist))
        for (g1, g2), depth in worst.items():
            r1, r2 = self._is_robot_geom[g1], self._is_robot_geom[g2]
            kind = "self" if (r1 and r2) else ("robot" if r1 and g2 != held_geom else "held")
            self.audit.collisions.append(
                ContactRecord(
                    step=self.audit.steps,
                    motion=motion_index,
                    label=label,
                    bodies=(m.body(m.geom_bodyid[g1]).name, m.body(m.geom_bodyid[g2]).name),
                    geoms=(m.geom(g1).name, m.geom(g2).name),
                    depth_m=depth,
                    kind=kind,
                )
            )

    def _geom_distance(self, g1: int, g2: int, distmax: float = 0.05) -> float:
        fromto = np.zeros(6)
        return float(mujoco.mj_geomDistance(self.model, self.data, g1, g2, distmax, fromto))

    def _attach(self, expected: int | None) -> None:
        if self.held is not None:
            raise AttachError(f"attach: already holding object {self.held}")
        dists = np.array([self._geom_distance(self._cup_geom, g) for g in self._obj_geom])
        best = int(np.argmin(dists))
        if dists[best] > ATTACH_DISTANCE_M:
            raise AttachError(
                f"attach: no object surface within {ATTACH_DISTANCE_M * 1000:.0f} mm of the cup "
                f"(nearest: object {best} at {dists[best] * 1000:.1f} mm)"
            )
        if expected is not None and expected != best:
            raise AttachError(f"attach: expected object {expected} at the cup, found object {best}")
        d = self.data
        T_obj = np.eye(4)
        T_obj[:3, :3] = d.xmat[self._obj_body[best]].reshape(3, 3)
        T_obj[:3, 3] = d.xpos[self._obj_body[best]]
        self._T_tcp_obj = np.linalg.inv(self._tcp_pose(d)) @ T_obj
        self.held = best

    def _detach(self) -> None:
        if self.held is None:
            raise DetachError("detach: not holding an object")
        i = self.held
        problem = self._resting_problem(i)
        if problem:
            raise DetachError(f"detach: object {i} {problem}")
        self.held = None
        self._T_tcp_obj = None

    def _resting_problem(self, i: int) -> str:
        """Why object i, where it is now, would not rest on the floor (or "" if it would)."""
        d = self.data
        R = d.xmat[self._obj_body[i]].reshape(3, 3)
        tilt = math.acos(np.clip(R[2, 2], -1.0, 1.0))
        if tilt > REST_TILT_RAD:
            return f"would be tilted {math.degrees(tilt):.1f} deg from upright"
        p = d.xpos[self._obj_body[i]]
        lo, hi = self.shelf_spec.low, self.shelf_spec.high
        if not (lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1]):
            return f"would not stand on the shelf floor (centre at x={p[0]:.3f}, y={p[1]:.3f} m)"
        bottom = p[2] - self.instance.objects[i].half_height
        if bottom > REST_HEIGHT_M:
            return f"would float {bottom * 1000:.1f} mm above the floor"
        mujoco.mj_collision(self.model, d)
        g = self._obj_geom[i]
        for c in d.contact[: d.ncon]:
            if g in (c.geom[0], c.geom[1]) and c.dist <= -CONTACT_DEPTH_M:
                if self._cup_geom in (c.geom[0], c.geom[1]):
                    continue
                other = c.geom[1] if c.geom[0] == g else c.geom[0]
                return f"would intersect {self.model.geom(int(other)).name} by {-c.dist * 1000:.1f} mm"
        return ""


class GroundTruth:
    """Ground-truth accessors of a world. For experiments and tests only, never for a planner."""

    def __init__(self, world: World):
        self._w = world

    def object_poses(self) -> np.ndarray:
        """(n, 4, 4) current poses of the objects' centres in the shelf frame."""
        w = self._w
        out = np.tile(np.eye(4), (len(w._obj_body), 1, 1))
        for i, b in enumerate(w._obj_body):
            out[i, :3, :3] = w.data.xmat[b].reshape(3, 3)
            out[i, :3, 3] = w.data.xpos[b]
        return out

    def objects(self):
        """The instance's object specs with their current positions and yaws."""
        w = self._w
        poses = self.object_poses()
        return tuple(
            dataclasses.replace(o, position=tuple(poses[i, :3, 3]), yaw=math.atan2(poses[i, 1, 0], poses[i, 0, 0]))
            for i, o in enumerate(w.instance.objects)
        )

    def interior_points(self, i: int, inset_m: float, step_m: float = 0.003) -> np.ndarray:
        """(N, 3) world points on a ``step_m`` lattice inside object ``i`` at its current pose (held or not), at
        least ``inset_m`` from its surface, metres. A mesh's points lie inside its collision hull and inside the model's
        own solid, which is what the camera sees (a mug's inside is not in it), to within 2 mm."""
        o = self._w.instance.objects[i]
        if o.shape == "box":
            h = np.asarray(o.size, np.float64) / 2 - inset_m
            axes = [np.arange(-a, a + 1e-9, step_m) for a in h]
            local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        elif o.shape == "cylinder":
            r, hz = o.radius - inset_m, o.height / 2 - inset_m
            xy = np.arange(-r, r + 1e-9, step_m)
            local = np.stack(np.meshgrid(xy, xy, np.arange(-hz, hz + 1e-9, step_m), indexing="ij"), -1).reshape(-1, 3)
            local = local[np.hypot(local[:, 0], local[:, 1]) <= r]
        else:
            shape = o.mesh_shape()
            h = shape.extents / 2
            axes = [np.arange(-a, a + 1e-9, step_m) for a in h]
            local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
            local = local[shape.contains(local, -inset_m) & shape.solid_contains(local, inset_m)]
        T = self.object_poses()[i]
        return local @ T[:3, :3].T + T[:3, 3]

    def visible_pixels(self) -> np.ndarray:
        """(n,) number of pixels of each object in the camera image now."""
        obs = self._w.observe()
        n = len(self._w.instance.objects)
        labels = obs.seg[obs.seg >= 0]
        return np.bincount(labels, minlength=n)[:n]

    def hidden_objects(self) -> list[int]:
        """Objects with zero visible pixels now."""
        return [int(i) for i in np.flatnonzero(self.visible_pixels() == 0)]

    def set_configuration(self, q: np.ndarray) -> None:
        """Teleport the robot (tests only): no interpolation, no audit."""
        self._w._set_q(np.asarray(q, float))

    def set_object_pose(self, i: int, T_world_obj: np.ndarray) -> None:
        """Teleport object i (tests only): (4, 4) pose of its centre in the shelf frame; no audit."""
        w = self._w
        T = np.asarray(T_world_obj, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_world_obj: expected shape (4, 4), got {T.shape}")
        if w.held == i:
            raise ValueError(f"object {i} is held; move the robot instead")
        a = w._obj_qadr[i]
        w.data.qpos[a : a + 3] = T[:3, 3]
        w.data.qpos[a + 3 : a + 7] = _mat_to_quat(T[:3, :3])
        mujoco.mj_kinematics(w.model, w.data)

    def contacts(self, min_depth_m: float = CONTACT_DEPTH_M) -> list[tuple[str, str, float]]:
        """All current contacts at least ``min_depth_m`` deep: (geom, geom, depth)."""
        m, d = self._w.model, self._w.data
        mujoco.mj_collision(m, d)
        return [
            (m.geom(int(c.geom[0])).name, m.geom(int(c.geom[1])).name, -float(c.dist))
            for c in d.contact[: d.ncon]
            if c.dist <= -min_depth_m
        ]
