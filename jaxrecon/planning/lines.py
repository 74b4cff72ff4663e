"""Straight tcp lines tracked by differential IK, for a batch of start configurations at once, in JAX.

The tcp chain is read from :attr:`RobotInfo.mjcf` with MuJoCo (body offsets from ``link0`` to the ``tcp``
site's body, hinge axes and anchors, the site's offset; base pose = link0's placement in the world), and its
forward kinematics and geometric Jacobian are written in JAX (:func:`chain_fk`, :func:`chain_jacobian`).

A line from ``T0`` to ``T1`` (world-frame (4, 4) tcp poses) is sampled at ``K`` waypoints ``s = k / K``,
``k = 1..K`` (the start ``s = 0`` is the given start configuration itself): positions linear, rotations
geodesic from ``T0``'s to ``T1``'s, or ``T0``'s held. Each waypoint is solved by damped-least-squares
Newton iterations seeded by the previous waypoint's solution (``lax.scan`` over waypoints, ``vmap`` over
lines; a joint that a step would push past its limit is set to the limit and the others re-solve the rest,
and every iterate is clipped to the limits). The iterations run in float32 (JAX's default: its rounding,
about 1e-7 m, is far below the tolerances, and float64 is no faster here); every waypoint is then ACCEPTED
only by a float64 check with :meth:`Chain.fk` (numpy, equal to MuJoCo's kinematics to 1e-9): tcp within
``pos_tol_m`` / ``rot_tol_rad`` of its target (defaults 1 mm, 1 degree, as :mod:`kinematics`), inside the
joint limits, and no joint moved more than ``max_jump_rad`` (default 5 degrees) from the previous waypoint
(or the start). After a line's first failure every later waypoint is failed too.

Batch sizes are padded to powers of two, and the waypoints run through the kernel in chunks of a fixed
length (the last chunk padded with the last waypoint), so a run compiles the kernel once per batch bucket,
whatever the lines' lengths (the compiled kernels are shared by all :class:`LineTracker` instances whose
chains have the same number of joints). One compilation takes about 2 s on this CPU.

Units: metres and radians; configurations (B, dof) in ``RobotInfo.joint_names`` order.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxrecon.env import RobotInfo, ShapeError
from jaxrecon.planning.kinematics import BASE_BODY, POS_TOL_M, ROT_TOL_RAD, TCP_SITE, rotation_angle

#: Default jump limit between consecutive waypoints, radians per joint.
MAX_JUMP_RAD = math.radians(5.0)
#: Waypoints per kernel call (the scan's length; longer lines take several calls).
_CHUNK = 16
#: Newton iterations stop once the float32 error is below these fractions of the acceptance tolerances.
_CONVERGED_FRACTION = 0.1


@dataclasses.dataclass(frozen=True)
class Chain:
    """The serial tcp chain in the world frame, read from an MJCF (float64 numpy).

    ``T_world_tcp(q) = A[0] @ H(0, q0) @ A[1] @ H(1, q1) @ ... @ H(n-1, q_{n-1}) @ A[n]`` where
    ``H(i, qi)`` rotates by ``qi`` about the unit ``axis[i]`` through the origin (hinge anchors are
    folded into the ``A``). ``A[0]`` includes the base pose ``T_world_base``.

    Attributes:
      A: (dof + 1, 4, 4) fixed transforms.
      axis: (dof, 3) unit hinge axes, each in its joint's frame.
      q_low, q_high: (dof,) joint limits, radians.
      T_world_base: (4, 4) link0's pose in the world frame.
    """

    A: np.ndarray
    axis: np.ndarray
    q_low: np.ndarray
    q_high: np.ndarray
    T_world_base: np.ndarray

    @property
    def dof(self) -> int:
        return self.axis.shape[0]

    def fk(self, q: np.ndarray) -> np.ndarray:
        """(N, 4, 4) float64 world tcp poses for configurations ``q`` (N, dof), radians (numpy)."""
        q = np.asarray(q, np.float64)
        T = np.broadcast_to(self.A[0], (q.shape[0], 4, 4))
        H = np.zeros((q.shape[0], 4, 4))
        H[:, 3, 3] = 1.0
        for i in range(self.dof):
            K = _skew(self.axis[i])
            s, c = np.sin(q[:, i])[:, None, None], np.cos(q[:, i])[:, None, None]
            H[:, :3, :3] = np.eye(3) + s * K + (1.0 - c) * (K @ K)
            T = T @ H @ self.A[i + 1]
        return T


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _pose(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(4, 4) transform of a position and a MuJoCo (w, x, y, z) quaternion."""
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(quat, np.float64) / np.linalg.norm(quat))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = m.reshape(3, 3), pos
    return T


def _translation(p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = p
    return T


def read_chain(robot: RobotInfo) -> Chain:
    """The :class:`Chain` from ``link0`` to the ``tcp`` site of ``robot.mjcf``.

    Raises:
      ValueError: the MJCF lacks link0 or the tcp site, the site is not below link0, a body between them
        has a joint that is not a single hinge, or the hinges differ from ``robot.joint_names``.
    """
    model = mujoco.MjModel.from_xml_string(robot.mjcf)
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, BASE_BODY)
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, TCP_SITE)
    if base < 0 or site < 0:
        raise ValueError(f"robot: the MJCF needs body {BASE_BODY!r} and site {TCP_SITE!r}")
    bodies = []  # from the site's body up to (excluding) link0
    b = int(model.site_bodyid[site])
    while b != base:
        if b == 0:
            raise ValueError(f"robot: site {TCP_SITE!r} is not below body {BASE_BODY!r}")
        bodies.append(b)
        b = int(model.body_parentid[b])
    T_world_base = np.eye(4)
    T_world_base[:3, :3] = data.xmat[base].reshape(3, 3)
    T_world_base[:3, 3] = data.xpos[base]
    A, axes, names, pending = [], [], [], T_world_base
    for b in reversed(bodies):
        pending = pending @ _pose(model.body_pos[b], model.body_quat[b])
        nj = int(model.body_jntnum[b])
        if nj == 0:
            continue
        j = int(model.body_jntadr[b])
        if nj != 1 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            raise ValueError(f"robot: body {model.body(b).name!r} must have a single hinge joint")
        anchor = np.asarray(model.jnt_pos[j], np.float64)
        A.append(pending @ _translation(anchor))
        axes.append(np.asarray(model.jnt_axis[j], np.float64) / np.linalg.norm(model.jnt_axis[j]))
        names.append(model.joint(j).name)
        pending = _translation(-anchor)
    A.append(pending @ _pose(model.site_pos[site], model.site_quat[site]))
    if tuple(names) != tuple(robot.joint_names):
        raise ValueError(f"robot: MJCF chain joints {tuple(names)} differ from joint_names {robot.joint_names}")
    return Chain(
        A=np.stack(A),
        axis=np.stack(axes),
        q_low=np.asarray(robot.q_low, np.float64),
        q_high=np.asarray(robot.q_high, np.float64),
        T_world_base=T_world_base,
    )


# ---------------------------------------------------------------------------------------------- JAX kernels


def _hinge(axis: jax.Array, q: jax.Array) -> jax.Array:
    """(3, 3) rotation by ``q`` about the unit ``axis`` (Rodrigues)."""
    x, y, z = axis[0], axis[1], axis[2]
    K = jnp.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]], dtype=q.dtype)
    return jnp.eye(3, dtype=q.dtype) + jnp.sin(q) * K + (1.0 - jnp.cos(q)) * (K @ K)


def _fk_frames(A: jax.Array, axis: jax.Array, q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Unbatched FK of (dof,) ``q``: tcp position (3,) and rotation (3, 3), joint origins (dof, 3) and
    world joint axes (dof, 3)."""
    R, p = A[0, :3, :3], A[0, :3, 3]
    origins, axes = [], []
    for i in range(axis.shape[0]):
        origins.append(p)
        axes.append(R @ axis[i])
        R = R @ _hinge(axis[i], q[i])
        Ai = A[i + 1]
        p = p + R @ Ai[:3, 3]
        R = R @ Ai[:3, :3]
    return p, R, jnp.stack(origins), jnp.stack(axes)


def chain_fk(A: jax.Array, axis: jax.Array, q: jax.Array) -> jax.Array:
    """(..., 4, 4) world tcp poses for configurations ``q`` (..., dof) of a chain (``A``, ``axis``) as
    in :class:`Chain`; dtype of ``q``. Traceable (jit, vmap, grad)."""
    q = jnp.asarray(q)
    A, axis = jnp.asarray(A, q.dtype), jnp.asarray(axis, q.dtype)
    flat = q.reshape(-1, q.shape[-1])
    p, R, _, _ = jax.vmap(lambda qi: _fk_frames(A, axis, qi))(flat)
    top = jnp.concatenate([R, p[:, :, None]], axis=2)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], q.dtype), (flat.shape[0], 1, 4))
    return jnp.concatenate([top, bottom], axis=1).reshape(q.shape[:-1] + (4, 4))


def _jacobian(p: jax.Array, origins: jax.Array, axes: jax.Array) -> jax.Array:
    """(6, dof) geometric Jacobian, rows (linear velocity of the tcp; angular velocity), world frame."""
    return jnp.concatenate([jnp.cross(axes, p - origins).T, axes.T], axis=0)


def chain_jacobian(A: jax.Array, axis: jax.Array, q: jax.Array) -> jax.Array:
    """(6, dof) world-frame geometric Jacobian of the tcp (linear; angular) at (dof,) ``q``."""
    q = jnp.asarray(q)
    p, _, origins, axes = _fk_frames(jnp.asarray(A, q.dtype), jnp.asarray(axis, q.dtype), q)
    return _jacobian(p, origins, axes)


def _spd_solve(M: jax.Array, b: jax.Array) -> jax.Array:
    """x with ``M x = b`` for a small symmetric positive definite (n, n) ``M``: Cholesky unrolled into scalar
    ops (several times faster than batched LAPACK calls for 6 x 6 under vmap on CPU, and as accurate)."""
    n = M.shape[0]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        L[j][j] = jnp.sqrt(M[j, j] - sum((L[j][k] * L[j][k] for k in range(j)), 0.0))
        for i in range(j + 1, n):
            L[i][j] = (M[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), 0.0)) / L[j][j]
    y = []
    for i in range(n):
        y.append((b[i] - sum((L[i][k] * y[k] for k in range(i)), 0.0)) / L[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((L[k][i] * x[k] for k in range(i + 1, n)), 0.0)) / L[i][i]
    return jnp.stack(x)


def _rot_log(R: jax.Array) -> jax.Array:
    """(3,) rotation vector of (3, 3) ``R`` (accurate for angles away from pi)."""
    w = 0.5 * jnp.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = jnp.linalg.norm(w)
    theta = jnp.arctan2(s, 0.5 * (jnp.trace(R) - 1.0))
    scale = jnp.where(s > 1e-6, theta / jnp.maximum(s, 1e-12), 1.0 + s * s / 6.0)
    return scale * w


def _track_one(
    params: dict, q0: jax.Array, alive0: jax.Array, p_t: jax.Array, R_t: jax.Array, max_iterations: int
) -> tuple[jax.Array, jax.Array]:
    """DLS tracking of one line's waypoints: start (dof,) and whether the line is still alive (), targets
    (C, 3) and (C, 3, 3); returns the configurations (C, dof) and whether the line is alive after them.

    A line whose waypoint ends clearly outside the tolerances (twice) or jumps clearly above the limit is
    dead: its later waypoints are not iterated (they repeat its last configuration, and the float64
    acceptance fails them), so failed lines cost nothing in the batch's shared iteration count."""
    A, axis, lo, hi = params["A"], params["axis"], params["q_low"], params["q_high"]
    lam2, pos_conv, rot_conv = params["damping2"], params["pos_conv"], params["rot_conv"]
    pos_dead, rot_dead, jump_dead = 2.0 * params["pos_tol"], 2.0 * params["rot_tol"], 1.5 * params["max_jump"]
    eye6 = jnp.eye(6, dtype=q0.dtype)

    def metric(e):  # error in units of the convergence thresholds
        return jnp.maximum(jnp.linalg.norm(e[:3]) / pos_conv, jnp.linalg.norm(e[3:]) / rot_conv)

    def dls(J, e):
        return J.T @ _spd_solve(J @ J.T + lam2 * eye6, e)

    def newton(q, e, J):
        """The next candidate from ``q`` with error ``e`` and Jacobian ``J``."""
        dq = dls(J, e)
        # Joints the step would push past a limit go to the limit; the others re-solve what is left.
        blocked = (q + dq < lo) | (q + dq > hi)
        d_blocked = jnp.where(blocked, jnp.clip(q + dq, lo, hi) - q, 0.0)
        dq = d_blocked + dls(jnp.where(blocked[None], 0.0, J), e - J @ d_blocked)
        return jnp.clip(q + dq, lo, hi)

    def waypoint(carry, target):
        q_prev, alive = carry
        pt, Rt = target

        # Each pass evaluates one candidate (the first is the previous waypoint's configuration), keeps the
        # best so far and proposes a Newton step from it. Newton's steps shrink the error quadratically; a
        # candidate that does not cut the best error by ``stall`` means a limit or a singularity: stop there,
        # the acceptance decides.
        def cond(c):
            _, _, m_best, _, it, stuck = c
            return alive & (it <= max_iterations) & (m_best > 1.0) & ~stuck

        def body(c):
            q_best, e_best, m_best, q, it, _ = c
            p, R, origins, axes = _fk_frames(A, axis, q)
            e = jnp.concatenate([pt - p, _rot_log(Rt @ R.T)])
            J = _jacobian(p, origins, axes)
            m = metric(e)
            better = m < m_best
            q_best, e_best, m_new = jnp.where(better, q, q_best), jnp.where(better, e, e_best), jnp.minimum(m, m_best)
            stuck = m > params["stall"] * m_best
            q_next = newton(q, e, J)  # from the candidate; only used if it was the better one
            q_next = jnp.where(better, q_next, q_best)
            return q_best, e_best, m_new, q_next, it + 1, stuck

        inf = jnp.array(jnp.inf, q_prev.dtype)
        init = (q_prev, jnp.full(6, inf), inf, q_prev, 0, jnp.array(False))
        q, e, _, _, _, _ = jax.lax.while_loop(cond, body, init)
        alive = (
            alive
            & (jnp.linalg.norm(e[:3]) <= pos_dead)
            & (jnp.linalg.norm(e[3:]) <= rot_dead)
            & (jnp.max(jnp.abs(q - q_prev)) <= jump_dead)
        )
        return (q, alive), q

    (_, alive), qs = jax.lax.scan(waypoint, (q0, alive0), (p_t, R_t))
    return qs, alive


@functools.partial(jax.jit, static_argnames=("max_iterations",))
def _track_batch(
    params: dict, q0: jax.Array, alive: jax.Array, p_t: jax.Array, R_t: jax.Array, max_iterations: int
) -> tuple[jax.Array, jax.Array]:
    """(B, C, dof) configurations and (B,) alive flags for starts (B, dof), alive flags (B,), targets (B, C, 3)
    and (B, C, 3, 3); float32."""
    return jax.vmap(lambda q, a, p, R: _track_one(params, q, a, p, R, max_iterations))(q0, alive, p_t, R_t)


# ---------------------------------------------------------------------------------------------- API


@dataclasses.dataclass(frozen=True)
class LineResult:
    """Tracked straight tcp lines.

    Attributes:
      q: (B, K, dof) configurations of waypoints 1..K in radians (float64, within the joint limits);
        NaN from each line's first failed waypoint on.
      ok: (B, K) True where the waypoint and all before it are accepted (float64 FK within the tolerances,
        inside the limits, no joint jump above the limit); once False, False to the end of the line.
      pos_err_m: (B, K) tcp position error of the tracked configuration (also where not ok).
      rot_err_rad: (B, K) tcp rotation error, radians (also where not ok).
      jump_rad: (B, K) largest joint change from the previous waypoint (the start for waypoint 1).
      targets: (B, K, 4, 4) the waypoints' target tcp poses, world frame.
    """

    q: np.ndarray
    ok: np.ndarray
    pos_err_m: np.ndarray
    rot_err_rad: np.ndarray
    jump_rad: np.ndarray
    targets: np.ndarray

    @property
    def n_ok(self) -> np.ndarray:
        """(B,) number of leading accepted waypoints (K where the whole line is accepted)."""
        return self.ok.sum(axis=1)

    @property
    def complete(self) -> np.ndarray:
        """(B,) True where every waypoint of the line is accepted."""
        return self.ok.all(axis=1) if self.ok.shape[1] else np.ones(self.ok.shape[0], bool)


def _bucket(n: int, minimum: int = 1) -> int:
    """Smallest size >= n among powers of two."""
    return max(minimum, 1 << max(0, n - 1).bit_length())


def _poses(x: object, n: int, name: str, rotations: bool = True) -> np.ndarray:
    """``x`` as (n, 4, 4) finite poses (a (4, 4) is broadcast) with proper rotation blocks (if ``rotations``),
    else ShapeError."""
    a = np.asarray(x, dtype=np.float64)
    if a.shape == (4, 4):
        a = np.broadcast_to(a, (n, 4, 4))
    if a.shape != (n, 4, 4):
        raise ShapeError(f"{name}: expected shape (4, 4) or ({n}, 4, 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ShapeError(f"{name}: contains non-finite values")
    R = a[:, :3, :3]
    if rotations and not np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-6) or np.any(np.linalg.det(R) < 0):
        raise ShapeError(f"{name}: rotation blocks must be proper rotation matrices")
    return a


def _rotvec(R: np.ndarray) -> np.ndarray:
    """(B, 3) rotation vectors of (B, 3, 3) rotations (angle in [0, pi])."""
    angle = rotation_angle(np.broadcast_to(np.eye(3), R.shape), R)
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)
    n = np.linalg.norm(w, axis=1)
    axis = np.where(n[:, None] > 1e-9, w / np.maximum(n, 1e-300)[:, None], [[0.0, 0.0, 1.0]])
    near_pi = (n <= 1e-9) & (angle > 1.0)  # the axis from the symmetric part
    for i in np.flatnonzero(near_pi):
        M = (R[i] + np.eye(3)) / 2.0
        a = M[:, int(np.argmax(np.diag(M)))]
        axis[i] = a / np.linalg.norm(a)
    return axis * angle[:, None]


def _rotmat(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations of (..., 3) rotation vectors (Rodrigues)."""
    th = np.linalg.norm(v, axis=-1)
    k = v / np.maximum(th, 1e-300)[..., None]
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    s, c = np.sin(th)[..., None, None], np.cos(th)[..., None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def line_targets(T0: np.ndarray, T1: np.ndarray, n_waypoints: int, keep_orientation: bool = False) -> np.ndarray:
    """(B, K, 4, 4) waypoint poses ``s = k / K``, k = 1..K, of lines ``T0`` -> ``T1`` (B, 4, 4 each):
    positions linear; rotations geodesic from T0's to T1's, or T0's if ``keep_orientation``."""
    s = np.arange(1, n_waypoints + 1) / n_waypoints
    out = np.tile(np.eye(4), (T0.shape[0], n_waypoints, 1, 1))
    out[..., :3, 3] = T0[:, None, :3, 3] + s[None, :, None] * (T1[:, None, :3, 3] - T0[:, None, :3, 3])
    R0 = T0[:, :3, :3]
    if keep_orientation:
        out[..., :3, :3] = R0[:, None]
    else:
        v = _rotvec(np.swapaxes(R0, 1, 2) @ T1[:, :3, :3])
        out[..., :3, :3] = R0[:, None] @ _rotmat(s[None, :, None] * v[:, None])
    return out


class LineTracker:
    """Batched straight-line tracking of the ``tcp`` of a robot (see the module docstring).

    Args:
      robot: the robot; its ``mjcf`` chain must match ``robot.joint_names`` (see :func:`read_chain`).
      max_iterations: damped-least-squares iterations per waypoint at most (fewer once converged to a tenth
        of the tolerances).
      damping: the DLS damping lambda (metres / radians); lambda^2 is added to J J^T.
      stall: a waypoint's iterations stop when one does not shrink the error by this factor (a joint limit, a
        singularity; Newton's steps shrink it much faster): the acceptance then decides.

    Raises:
      ValueError: the MJCF's chain or base pose disagrees with ``robot``.
    """

    def __init__(
        self,
        robot: RobotInfo,
        *,
        max_iterations: int = 8,
        damping: float = 1e-2,
        stall: float = 0.5,
    ):
        self.robot = robot
        self.chain = read_chain(robot)
        if not np.allclose(self.chain.T_world_base, robot.T_world_base, atol=1e-6):
            raise ValueError("robot: link0's pose in the MJCF differs from T_world_base")
        if int(max_iterations) < 1 or not damping >= 0 or not 0 < stall <= 1:
            raise ValueError(
                f"max_iterations, damping, stall: need >= 1, >= 0, in (0, 1], got {max_iterations}, {damping}, {stall}"
            )
        self.dof = self.chain.dof
        self.max_iterations = int(max_iterations)
        self.damping = float(damping)
        self.stall = float(stall)
        f32 = np.float32
        self._params = dict(
            A=jnp.asarray(self.chain.A, f32),
            axis=jnp.asarray(self.chain.axis, f32),
            q_low=jnp.asarray(self.chain.q_low, f32),
            q_high=jnp.asarray(self.chain.q_high, f32),
            damping2=jnp.asarray(self.damping**2, f32),
            stall=jnp.asarray(self.stall, f32),
        )

    def fk(self, q: np.ndarray) -> jax.Array:
        """(B, 4, 4) float32 world tcp poses of the JAX chain for configurations ``q`` (B, dof), radians."""
        q = np.asarray(q, np.float32)
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise ShapeError(f"q: expected shape (B, {self.dof}), got {q.shape}")
        return _fk_jit(self._params["A"], self._params["axis"], jnp.asarray(q))

    def track(
        self,
        q_start: np.ndarray,
        T0: np.ndarray | None,
        T1: np.ndarray,
        n_waypoints: int,
        *,
        keep_orientation: bool = False,
        max_jump_rad: float = MAX_JUMP_RAD,
        pos_tol_m: float = POS_TOL_M,
        rot_tol_rad: float = ROT_TOL_RAD,
    ) -> LineResult:
        """Track B straight tcp lines, one per start configuration.

        Args:
          q_start: (B, dof) start configurations, radians (line ``b`` starts from ``q_start[b]``).
          T0: (4, 4) or (B, 4, 4) line starts, world frame; None: the FK of ``q_start``.
          T1: (4, 4) or (B, 4, 4) line ends, world frame.
          n_waypoints: K >= 1, waypoints at ``s = k / K``, k = 1..K.
          keep_orientation: hold ``T0``'s rotation (``T1``'s is ignored, not validated); else interpolate
            geodesically.
          max_jump_rad: largest accepted joint change between consecutive waypoints, radians.
          pos_tol_m, rot_tol_rad: acceptance tolerances (defaults 1 mm, 1 degree), float64 FK.

        Returns:
          A :class:`LineResult`; failures are reported per waypoint, never raised.

        Raises:
          ShapeError: an argument has the wrong shape or values; the message names it.
          ValueError: a non-positive count, jump limit or tolerance.
        """
        q0 = np.asarray(q_start, np.float64)
        if q0.ndim != 2 or q0.shape[1] != self.dof:
            raise ShapeError(f"q_start: expected shape (B, {self.dof}), got {q0.shape}")
        if not np.all(np.isfinite(q0)):
            raise ShapeError("q_start: contains non-finite values")
        if int(n_waypoints) != n_waypoints or n_waypoints < 1:
            raise ValueError(f"n_waypoints: need an integer >= 1, got {n_waypoints}")
        if not (max_jump_rad > 0 and pos_tol_m > 0 and rot_tol_rad > 0):
            raise ValueError(
                f"max_jump_rad, pos_tol_m, rot_tol_rad: must be positive, got {max_jump_rad}, {pos_tol_m}, "
                f"{rot_tol_rad}"
            )
        B, K = q0.shape[0], int(n_waypoints)
        T0 = self.chain.fk(q0) if T0 is None else _poses(T0, B, "T0")
        T1 = _poses(T1, B, "T1", rotations=not keep_orientation)
        targets = line_targets(T0, T1, K, keep_orientation)
        if B == 0:
            z = np.zeros((0, K))
            return LineResult(np.zeros((0, K, self.dof)), z.astype(bool), z, z, z, targets)
        q = self._solve(q0, targets, max_jump_rad, pos_tol_m, rot_tol_rad)
        return self._accept(q0, q, targets, max_jump_rad, pos_tol_m, rot_tol_rad)

    def _solve(
        self, q0: np.ndarray, targets: np.ndarray, max_jump: float, pos_tol: float, rot_tol: float
    ) -> np.ndarray:
        """(B, K, dof) float64 kernel output (clipped onto the float64 limits) for (B, K, 4, 4) targets."""
        B, K = targets.shape[:2]
        Bp, C = _bucket(B), _CHUNK
        rows = np.minimum(np.arange(Bp), B - 1)  # padding repeats real rows / the last waypoint
        cols = np.minimum(np.arange(-(-K // C) * C), K - 1)
        T = targets[rows][:, cols].astype(np.float32)
        f32 = np.float32
        params = dict(
            self._params,
            max_jump=f32(max_jump),
            pos_tol=f32(pos_tol),
            rot_tol=f32(rot_tol),
            pos_conv=f32(pos_tol * _CONVERGED_FRACTION),
            rot_conv=f32(rot_tol * _CONVERGED_FRACTION),
        )
        q_last, alive, out = jnp.asarray(q0[rows], f32), jnp.ones(Bp, bool), []
        for c in range(0, len(cols), C):  # fixed-length chunks: the waypoint count never recompiles
            qs, alive = _track_batch(
                params, q_last, alive, T[:, c : c + C, :3, 3], T[:, c : c + C, :3, :3], self.max_iterations
            )
            q_last = qs[:, -1]
            out.append(qs)
        # Joined on the host: a jnp.concatenate would compile once per (bucket, chunk count).
        q = np.concatenate([np.asarray(x) for x in out], axis=1).astype(np.float64)[:B, :K]
        # float32-rounded limits can be ~1e-7 rad outside ours: clip onto ours, then verify in float64.
        return np.clip(q, self.chain.q_low, self.chain.q_high)

    def _accept(
        self, q0: np.ndarray, q: np.ndarray, targets: np.ndarray, max_jump: float, pos_tol: float, rot_tol: float
    ) -> LineResult:
        B, K = q.shape[:2]
        T = self.chain.fk(q.reshape(-1, self.dof)).reshape(B, K, 4, 4)
        pos_err = np.linalg.norm(T[..., :3, 3] - targets[..., :3, 3], axis=-1)
        rot_err = rotation_angle(T[..., :3, :3], targets[..., :3, :3])
        prev = np.concatenate([q0[:, None], q[:, :-1]], axis=1)
        jump = np.max(np.abs(q - prev), axis=-1)
        in_limits = np.all((q >= self.chain.q_low) & (q <= self.chain.q_high), axis=-1)
        good = (pos_err <= pos_tol) & (rot_err <= rot_tol) & in_limits & (jump <= max_jump)
        ok = np.cumprod(good, axis=1).astype(bool)
        return LineResult(
            q=np.where(ok[..., None], q, np.nan),
            ok=ok,
            pos_err_m=pos_err,
            rot_err_rad=rot_err,
            jump_rad=jump,
            targets=targets,
        )


_fk_jit = jax.jit(chain_fk)
