"""Numerical inverse kinematics and collision queries for the suction arm, on the MuJoCo model.

Targets are 5-D: the ``tcp`` site's position (metres, world = shelf frame) and its approach
axis (the site's local +z, a unit vector in the world frame); the roll about that axis is free.
The solver is damped least squares on ``mj_jacSite`` with the joint limits enforced by
clamping, a bounded number of iterations per attempt and a bounded number of attempts
(the given seeds first, then uniformly random configurations from a seeded generator).

Everything works on a private ``MjData``: the caller's data is never modified.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable

import mujoco
import numpy as np

from sims.scene import ARM_JOINTS

TCP_SITE = "tcp"
ROBOT_BODY = re.compile(r"^(link\d+|tool)$")
SHELF_GEOM_PREFIX = "shelf_"


@dataclasses.dataclass(frozen=True)
class RobotContact:
    """One penetrating contact of a robot geom.

    Attributes:
      geom1, geom2: geom names (the robot's first; for self-contacts both are the robot's).
      dist_m: signed distance in metres (negative: penetration).
      kind: ``"shelf"`` (robot with a ``shelf_*`` geom) or ``"self"`` (robot with itself).
    """

    geom1: str
    geom2: str
    dist_m: float
    kind: str


def _vec(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected a finite array of shape ({n},), got shape {a.shape}")
    return a


class _Arm:
    """Index bookkeeping of the arm in a compiled model."""

    def __init__(self, model: mujoco.MjModel):
        jid = np.array([model.joint(j).id for j in ARM_JOINTS])
        self.qadr = model.jnt_qposadr[jid]
        self.dadr = model.jnt_dofadr[jid]
        self.low = model.jnt_range[jid, 0].copy()
        self.high = model.jnt_range[jid, 1].copy()
        self.site = model.site(TCP_SITE).id
        bodies = [model.body(b).name for b in range(model.nbody)]
        self.is_robot = np.array([bool(ROBOT_BODY.match(bodies[b])) for b in model.geom_bodyid])
        self.is_shelf = np.array([model.geom(g).name.startswith(SHELF_GEOM_PREFIX) for g in range(model.ngeom)])


def joint_limits(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(7,) lower and (7,) upper limits of joint1..joint7, radians."""
    arm = _Arm(model)
    return arm.low, arm.high


def tcp_pose(model: mujoco.MjModel, q: np.ndarray) -> np.ndarray:
    """(4, 4) pose of the ``tcp`` site in the world frame at the arm configuration ``q`` (7,), radians."""
    arm = _Arm(model)
    q = _vec(q, len(ARM_JOINTS), "q")
    data = mujoco.MjData(model)
    data.qpos[arm.qadr] = q
    mujoco.mj_kinematics(model, data)
    T = np.eye(4)
    T[:3, :3] = data.site_xmat[arm.site].reshape(3, 3)
    T[:3, 3] = data.site_xpos[arm.site]
    return T


def robot_collisions(model: mujoco.MjModel, data: mujoco.MjData, q: np.ndarray) -> list[RobotContact]:
    """Penetrating contacts (``dist < 0``) of the robot with the shelf and with itself at ``q``.

    Runs ``mj_kinematics`` and ``mj_collision`` on ``data`` with the arm set to ``q`` (7,),
    radians; everything else in ``data.qpos`` (e.g. objects) is left as it is. Only what
    ``mj_collision`` reports counts, so the MJCF's ``<exclude>`` pairs and MuJoCo's
    parent-child filter are honoured. Contacts with other geoms (objects) are ignored.
    """
    arm = _Arm(model)
    data.qpos[arm.qadr] = _vec(q, len(arm.qadr), "q")
    return _collisions(model, data, arm)


def _collisions(model: mujoco.MjModel, data: mujoco.MjData, arm: _Arm) -> list[RobotContact]:
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)
    out = []
    for c in data.contact[: data.ncon]:
        if c.dist >= 0.0:
            continue
        g1, g2 = int(c.geom[0]), int(c.geom[1])
        if arm.is_robot[g2] and not arm.is_robot[g1]:
            g1, g2 = g2, g1
        if not arm.is_robot[g1] or not (arm.is_robot[g2] or arm.is_shelf[g2]):
            continue
        kind = "self" if arm.is_robot[g2] else "shelf"
        out.append(RobotContact(model.geom(g1).name, model.geom(g2).name, float(c.dist), kind))
    return out


def _axis_error(z: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, float]:
    """Rotation vector (3,) that turns unit vector ``z`` onto ``axis``, and its angle in radians."""
    s = np.cross(z, axis)
    sn = float(np.linalg.norm(s))
    angle = float(np.arctan2(sn, float(z @ axis)))
    if sn < 1e-12:
        if angle < 1.0:
            return np.zeros(3), angle
        s = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])  # antiparallel: any normal
        sn = float(np.linalg.norm(s))
    return s / sn * angle, angle


def _rotation_error(R: np.ndarray, R_t: np.ndarray) -> tuple[np.ndarray, float]:
    """World-frame rotation vector (3,) that turns ``R`` onto ``R_t``, and its angle in radians."""
    quat, vel = np.empty(4), np.empty(3)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R_t @ R.T).reshape(9))
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel, float(np.linalg.norm(vel))


def solve_tool_ik(
    model: mujoco.MjModel,
    target_pos: np.ndarray,
    target_axis: np.ndarray,
    q0: np.ndarray | None = None,
    *,
    tol_pos_m: float = 1e-4,
    tol_angle_rad: float = 1e-3,
    max_iters: int = 100,
    restarts: int = 20,
    rng: np.random.Generator | None = None,
    damping: float = 1e-2,
    max_step_rad: float = 0.3,
    collision_free: bool = False,
    accept: Callable[[np.ndarray], bool] | None = None,
    target_rot: np.ndarray | None = None,
) -> np.ndarray | None:
    """A joint configuration that puts the tcp at ``target_pos`` with its +z along ``target_axis``.

    Args:
      model: a compiled model containing the arm (joints ``joint1..joint7``, site ``tcp``).
      target_pos: (3,) tcp position in the world (shelf) frame, metres.
      target_axis: (3,) approach direction in the world frame (normalised here; must be nonzero).
      q0: seeds, radians: (7,) or (k, 7), tried in order before random ones (default: none).
      tol_pos_m: position tolerance, metres.
      tol_angle_rad: tolerance on the angle between the tcp's +z and ``target_axis``, radians.
      max_iters: iterations per attempt (each evaluates the error and, unless converged, takes one step).
      restarts: random attempts after the seeds (uniform within the joint limits).
      rng: generator for the random seeds (default: ``np.random.default_rng(0)``: deterministic).
      damping: damping factor lambda of the least-squares step (metres / radians).
      max_step_rad: largest change of any joint in one iteration, radians.
      collision_free: reject solutions with a penetrating shelf or self contact
        (see :func:`robot_collisions`; the model's other bodies stay at their default pose).
      accept: further predicate on a converged (7,) solution; rejected solutions count as failed attempts.
      target_rot: (3, 3) full tcp orientation in the world frame (a 6-D target: the roll is fixed
        too, e.g. to carry a held object without turning it); its third column must be
        ``target_axis``. ``tol_angle_rad`` then bounds the whole rotation error.

    Returns:
      (7,) joint angles in radians (joint1..joint7) within the joint limits, or None if no
      attempt converged (at most ``(k + restarts) * max_iters`` iterations).

    Raises:
      ValueError: an argument has the wrong shape or value (the message names it).
    """
    arm = _Arm(model)
    n = len(arm.qadr)
    p_t = _vec(target_pos, 3, "target_pos")
    a_t = _vec(target_axis, 3, "target_axis")
    if np.linalg.norm(a_t) < 1e-9:
        raise ValueError("target_axis: must be a nonzero vector")
    a_t = a_t / np.linalg.norm(a_t)
    R_t = None
    if target_rot is not None:
        R_t = np.asarray(target_rot, dtype=np.float64)
        if R_t.shape != (3, 3) or not np.allclose(R_t @ R_t.T, np.eye(3), atol=1e-6) or np.linalg.det(R_t) < 0:
            raise ValueError(f"target_rot: expected a (3, 3) rotation matrix, got {R_t.tolist()}")
        if not np.allclose(R_t[:, 2], a_t, atol=1e-6):
            raise ValueError("target_rot: its third column must equal target_axis")
    seeds = np.empty((0, n)) if q0 is None else np.asarray(q0, dtype=np.float64)
    if seeds.ndim == 1:
        seeds = seeds[None]
    if seeds.ndim != 2 or seeds.shape[1] != n or not np.all(np.isfinite(seeds)):
        raise ValueError(f"q0: expected a finite array of shape ({n},) or (k, {n}), got shape {seeds.shape}")
    for name, v in (
        ("tol_pos_m", tol_pos_m),
        ("tol_angle_rad", tol_angle_rad),
        ("damping", damping),
        ("max_step_rad", max_step_rad),
    ):
        if not v > 0:
            raise ValueError(f"{name}: must be positive, got {v}")
    if max_iters < 1 or restarts < 0:
        raise ValueError(f"max_iters, restarts: need max_iters >= 1 and restarts >= 0, got {max_iters}, {restarts}")
    rng = np.random.default_rng(0) if rng is None else rng

    data = mujoco.MjData(model)
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    lam2 = damping**2
    for attempt in range(len(seeds) + restarts):
        q = seeds[attempt] if attempt < len(seeds) else rng.uniform(arm.low, arm.high)
        q = np.clip(q, arm.low, arm.high)
        for _ in range(max_iters):
            data.qpos[arm.qadr] = q
            mujoco.mj_kinematics(model, data)
            p = data.site_xpos[arm.site]
            R = data.site_xmat[arm.site].reshape(3, 3)
            e_pos = p_t - p
            w, angle = _axis_error(R[:, 2], a_t) if R_t is None else _rotation_error(R, R_t)
            if np.linalg.norm(e_pos) <= tol_pos_m and angle <= tol_angle_rad:
                if (not collision_free or not _collisions(model, data, arm)) and (accept is None or accept(q.copy())):
                    return q.copy()
                break
            mujoco.mj_comPos(model, data)
            mujoco.mj_jacSite(model, data, jacp, jacr, arm.site)
            if R_t is None:
                # Angular rows only across the tcp axis (R[:, 0], R[:, 1]): roll about it is free.
                J = np.vstack([jacp[:, arm.dadr], R[:, :2].T @ jacr[:, arm.dadr]])
                e = np.concatenate([e_pos, R[:, :2].T @ w])
            else:
                J = np.vstack([jacp[:, arm.dadr], jacr[:, arm.dadr]])
                e = np.concatenate([e_pos, w])
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(len(e)), e)
            big = np.max(np.abs(dq))
            if big > max_step_rad:
                dq *= max_step_rad / big
            q = np.clip(q + dq, arm.low, arm.high)
    return None
