"""Batched forward and inverse kinematics of the arm's ``tcp``, with pytorch-kinematics.

The chain is built from :attr:`RobotInfo.mjcf` (root body ``link0``, end frame the ``tcp`` site). A
pytorch-kinematics serial chain is expressed in its root's frame, so the base pose ``T_world_base``
(read from link0's placement in the MJCF) is applied here: every pose in this module's API is in the
WORLD (= shelf) frame. Metres and radians; configurations are (B, dof) in ``RobotInfo.joint_names`` order.

IK is damped least squares (:class:`pytorch_kinematics.PseudoInverseIK`) batched over targets and
restarts; restarts are drawn from a local ``numpy`` generator, so results depend on ``rng_seed`` only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from collections.abc import Iterator
from typing import TYPE_CHECKING

import mujoco
import numpy as np
import pytorch_kinematics as pk
import pytorch_kinematics.mjcf as pk_mjcf
import torch

from jaxrecon.env import RobotInfo, ShapeError

if TYPE_CHECKING:
    from jaxrecon.planning.lines import LineTracker

# pytorch-kinematics keys its MJCF joint-type map by mujoco.mjtJoint enums, which recent MuJoCo (here 4.x) no longer
# hashes like the numpy ints that ``model.joint(i).type[0]`` returns (KeyError: np.int32(3)). Rekey it by int.
pk_mjcf.JOINT_TYPE_MAP = {int(k): v for k, v in pk_mjcf.JOINT_TYPE_MAP.items()}

TCP_SITE = "tcp"
BASE_BODY = "link0"
#: Acceptance tolerances of an IK solution: position (metres) and rotation (radians).
POS_TOL_M = 1e-3
ROT_TOL_RAD = float(np.deg2rad(1.0))
#: Options of :class:`pytorch_kinematics.PseudoInverseIK` (tuned for speed on the shelf targets).
SOLVER_OPTIONS: dict = dict(
    early_stopping_any_converged=True, early_stopping_no_improvement=None, num_limit_refinement_iterations=5
)


@dataclasses.dataclass(frozen=True)
class IKResult:
    """Per-target IK outcome.

    Attributes:
      q: (B, dof) joint angles in radians within the limits; NaN rows where ``ok`` is False.
      ok: (B,) True where a solution within the tolerances and joint limits was found.
      pos_err_m: (B,) tcp position error (metres) of the returned solution, or of the best attempt if not ok.
      rot_err_rad: (B,) rotation error (radians; for :meth:`RobotKinematics.ik_axis` the angle between the
        tcp's approach axis and the target axis), same convention as ``pos_err_m``.
    """

    q: np.ndarray
    ok: np.ndarray
    pos_err_m: np.ndarray
    rot_err_rad: np.ndarray


def _array(x: object, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    """``x`` as a finite float64 array of ``shape`` (None: any size), else ShapeError naming ``name``."""
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = "(" + ", ".join("B" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ShapeError(f"{name}: contains non-finite values")
    return a


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """(...) angle in radians of the rotation between (..., 3, 3) rotation matrices ``R_a`` and ``R_b``."""
    R = np.swapaxes(R_a, -1, -2) @ R_b
    cos = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.arctan2(np.linalg.norm(w, axis=-1) / 2.0, cos)


def axis_frames(axis: np.ndarray, rolls: int) -> np.ndarray:
    """(B, rolls, 3, 3) rotations whose third column is the unit ``axis`` (B, 3), rolled by 2 pi k / rolls."""
    z = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    ref = np.where(np.abs(z[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    x0 = np.cross(ref, z)
    x0 /= np.linalg.norm(x0, axis=-1, keepdims=True)
    y0 = np.cross(z, x0)
    th = 2.0 * np.pi * np.arange(rolls) / rolls
    x = np.cos(th)[None, :, None] * x0[:, None] + np.sin(th)[None, :, None] * y0[:, None]
    y = np.cross(z[:, None], x)
    return np.stack([x, y, np.broadcast_to(z[:, None], x.shape)], axis=-1)


class RobotKinematics:
    """FK and IK of the ``tcp`` site of a :class:`RobotInfo` robot, in the world frame.

    Args:
      robot: the robot; its ``mjcf`` must contain body ``link0`` and site ``tcp``, and link0's placement
        must equal ``robot.T_world_base``.
      dtype: torch dtype of the computations (float64 recommended for 1e-5 agreement with MuJoCo).
      num_threads: torch CPU threads during each call (torch's setting is process-wide: it is set on entry
        and restored on exit; None leaves it alone). One thread is fastest for these small batched kernels,
        and several threads slow down badly on a loaded machine.

    Raises:
      ValueError: the MJCF's joints or base pose disagree with ``robot``.
    """

    def __init__(self, robot: RobotInfo, dtype: torch.dtype = torch.float64, num_threads: int | None = 1):
        self.robot = robot
        self.dtype = dtype
        self.num_threads = num_threads
        chain = pk.build_chain_from_mjcf(robot.mjcf, body=BASE_BODY)
        self.chain = pk.SerialChain(chain, TCP_SITE).to(dtype=dtype)
        names = tuple(self.chain.get_joint_parameter_names())
        if names != tuple(robot.joint_names):
            raise ValueError(f"robot: MJCF chain joints {names} differ from joint_names {robot.joint_names}")
        model = mujoco.MjModel.from_xml_string(robot.mjcf)
        data = mujoco.MjData(model)
        mujoco.mj_kinematics(model, data)
        T = np.eye(4)
        T[:3, :3] = data.body(BASE_BODY).xmat.reshape(3, 3)
        T[:3, 3] = data.body(BASE_BODY).xpos
        if not np.allclose(T, robot.T_world_base, atol=1e-6):
            raise ValueError(f"robot: link0's pose in the MJCF {T.tolist()} differs from T_world_base")
        self.T_world_base = T
        self.T_base_world = np.linalg.inv(T)
        self.q_low = np.asarray(robot.q_low, dtype=np.float64)
        self.q_high = np.asarray(robot.q_high, dtype=np.float64)
        self.dof = len(names)
        self._limits = torch.tensor(np.stack([self.q_low, self.q_high], 1), dtype=dtype)

    @functools.cached_property
    def lines(self) -> LineTracker:
        """The batched straight-line tracker (:class:`jaxrecon.planning.lines.LineTracker`) of this robot,
        built on first use and shared by everything holding this object (its compiled kernels are shared
        by all trackers anyway)."""
        from jaxrecon.planning.lines import LineTracker  # lines imports this module's constants

        return LineTracker(self.robot)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """(B, 4, 4) poses ``T_world_tcp`` for joint configurations ``q`` (B, dof), radians."""
        q = _array(q, (None, self.dof), "q")
        with self._threads():
            T_base_tcp = self.chain.forward_kinematics(torch.as_tensor(q, dtype=self.dtype)).get_matrix()
        return self.T_world_base @ T_base_tcp.detach().numpy().astype(np.float64)

    def _seeds(self, q_seed: np.ndarray | None, n: int) -> np.ndarray | None:
        if q_seed is None:
            return None
        s = np.asarray(q_seed, dtype=np.float64)
        s = _array(np.broadcast_to(s, (n, self.dof)) if s.shape == (self.dof,) else s, (n, self.dof), "q_seed")
        return np.clip(s, self.q_low, self.q_high)

    def ik(
        self,
        T_world_tcp_targets: np.ndarray,
        q_seed: np.ndarray | None = None,
        *,
        restarts: int = 10,
        max_iterations: int = 50,
        rng_seed: int = 0,
        pos_tol_m: float = POS_TOL_M,
        rot_tol_rad: float = ROT_TOL_RAD,
    ) -> IKResult:
        """Joint configurations reaching full 6-D tcp poses.

        Args:
          T_world_tcp_targets: (B, 4, 4) target tcp poses in the world frame (rotation blocks orthonormal).
          q_seed: (dof,) or (B, dof) seed configurations in radians (clipped to the limits), tried first and
            preferred: among the accepted attempts the one nearest to the seed (default: ``q_home``) wins.
          restarts: random attempts per target, uniform within the joint limits (besides the seed).
          max_iterations: solver iterations per attempt.
          rng_seed: seed of the local generator of the random attempts.
          pos_tol_m, rot_tol_rad: acceptance tolerances (defaults 1 mm, 1 degree), checked with our FK.

        Returns:
          An :class:`IKResult`; unreachable targets are reported (``ok`` False, NaN row), never raised.

        Raises:
          ShapeError (a ValueError): an argument has the wrong shape or values; the message names it.
        """
        T = _array(T_world_tcp_targets, (None, 4, 4), "T_world_tcp_targets")
        R = T[:, :3, :3]
        if not np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-6) or np.any(np.linalg.det(R) < 0):
            raise ShapeError("T_world_tcp_targets: rotation blocks must be proper rotation matrices")
        n = T.shape[0]
        seeds = self._seeds(q_seed, n)
        q, T_all = self._attempts(T, seeds, restarts, max_iterations, rng_seed, pos_tol_m, rot_tol_rad)
        pos_err = np.linalg.norm(T_all[..., :3, 3] - T[:, None, :3, 3], axis=-1)
        rot_err = rotation_angle(T_all[..., :3, :3], T[:, None, :3, :3])
        return self._choose(q, pos_err, rot_err, seeds, pos_tol_m, rot_tol_rad)

    def ik_axis(
        self,
        positions: np.ndarray,
        axis: np.ndarray,
        q_seed: np.ndarray | None = None,
        *,
        rolls: int = 8,
        restarts: int = 2,
        max_iterations: int = 50,
        rng_seed: int = 0,
        pos_tol_m: float = POS_TOL_M,
        rot_tol_rad: float = ROT_TOL_RAD,
    ) -> IKResult:
        """Joint configurations putting the tcp at ``positions`` with its approach axis along ``axis``; roll free.

        Solves ``rolls`` 6-D targets per position (rolls 2 pi k / rolls about the axis), each with the seed
        and ``restarts`` random attempts: ``B * rolls * (restarts + [seed given])`` attempts in one batch.
        Among the accepted attempts of all rolls the one nearest to the seed (default ``q_home``) wins.

        Args:
          positions: (B, 3) tcp positions in the world frame, metres.
          axis: (3,) or (B, 3) nonzero approach directions in the world frame (normalised here).
          q_seed, restarts, max_iterations, rng_seed, pos_tol_m: as in :meth:`ik`.
          rolls: number of rolls tried about the axis.
          rot_tol_rad: tolerance on the angle between the tcp's +z and ``axis``, radians.

        Returns:
          An :class:`IKResult` whose ``rot_err_rad`` is the angle between the tcp's +z and ``axis``.
        """
        p = _array(positions, (None, 3), "positions")
        n = p.shape[0]
        a = np.asarray(axis, dtype=np.float64)
        a = _array(np.broadcast_to(a, (n, 3)) if a.shape == (3,) else a, (n, 3), "axis")
        if np.any(np.linalg.norm(a, axis=1) < 1e-9):
            raise ShapeError("axis: must be nonzero")
        if rolls < 1:
            raise ValueError(f"rolls: need >= 1, got {rolls}")
        a = a / np.linalg.norm(a, axis=1, keepdims=True)
        seeds = self._seeds(q_seed, n)
        T = np.tile(np.eye(4), (n, rolls, 1, 1))
        T[..., :3, :3] = axis_frames(a, rolls)
        T[..., :3, 3] = p[:, None]
        seeds_r = None if seeds is None else np.repeat(seeds, rolls, axis=0)
        q, T_all = self._attempts(
            T.reshape(-1, 4, 4), seeds_r, restarts, max_iterations, rng_seed, pos_tol_m, rot_tol_rad
        )
        q, T_all = q.reshape(n, -1, self.dof), T_all.reshape(n, -1, 4, 4)  # attempts of all rolls together
        pos_err = np.linalg.norm(T_all[..., :3, 3] - p[:, None], axis=-1)
        axis_err = np.arccos(np.clip(np.einsum("nmi,ni->nm", T_all[..., :3, 2], a), -1.0, 1.0))
        return self._choose(q, pos_err, axis_err, seeds, pos_tol_m, rot_tol_rad)

    def _attempts(
        self,
        T_world: np.ndarray,
        seeds: np.ndarray | None,
        restarts: int,
        iters: int,
        rng_seed: int,
        pos_tol: float,
        rot_tol: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Solver outputs (N, M, dof) within the limits and their FK poses (N, M, 4, 4) for targets (N, 4, 4).

        Attempt 0 starts at the seed (if any), the others uniformly within the joint limits.
        """
        if restarts < 0 or iters < 1 or (restarts == 0 and seeds is None):
            raise ValueError(f"restarts, max_iterations: need >= 1 attempt and iteration, got {restarts}, {iters}")
        if not (pos_tol > 0 and rot_tol > 0):
            raise ValueError(f"pos_tol_m, rot_tol_rad: must be positive, got {pos_tol}, {rot_tol}")
        n = T_world.shape[0]
        rng = np.random.default_rng(rng_seed)
        starts = rng.uniform(self.q_low, self.q_high, size=(n, restarts, self.dof))
        if seeds is not None:
            starts = np.concatenate([seeds[:, None], starts], axis=1)
        m = starts.shape[1]
        if n == 0:
            return starts, np.zeros((0, m, 4, 4))
        with self._threads():
            solver = pk.PseudoInverseIK(
                self.chain,
                pos_tolerance=pos_tol / 10.0,
                rot_tolerance=rot_tol / 10.0,
                retry_configs=torch.as_tensor(starts[0], dtype=self.dtype),
                joint_limits=self._limits,
                max_iterations=iters,
                **SOLVER_OPTIONS,
            )
            solver.initial_config = torch.as_tensor(starts, dtype=self.dtype)  # per-target starts (N, M, dof)
            T_base = torch.as_tensor(self.T_base_world @ T_world, dtype=self.dtype)
            sol = solver.solve(pk.Transform3d(matrix=T_base, dtype=self.dtype))
        q = sol.solutions.detach().numpy().astype(np.float64).reshape(n, m, self.dof)
        # The chain's limits are float32-rounded (~1e-7 rad off): clip onto ours, then verify with FK.
        q = np.clip(q, self.q_low, self.q_high)
        return q, self.fk(q.reshape(-1, self.dof)).reshape(n, m, 4, 4)

    @contextlib.contextmanager
    def _threads(self) -> Iterator[None]:
        """Run torch on ``num_threads`` threads for the duration of a call, then restore the setting."""
        before = torch.get_num_threads()
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        try:
            yield
        finally:
            torch.set_num_threads(before)

    def _choose(
        self,
        q: np.ndarray,
        pos_err: np.ndarray,
        rot_err: np.ndarray,
        seeds: np.ndarray | None,
        pos_tol: float,
        rot_tol: float,
    ) -> IKResult:
        """Per target (axis 0) the accepted attempt (axis 1) nearest to the seed or home, else the best one."""
        ref = np.broadcast_to(self.robot.q_home, (q.shape[0], self.dof)) if seeds is None else seeds
        in_limits = np.all((q >= self.q_low) & (q <= self.q_high), axis=-1)
        good = (pos_err <= pos_tol) & (rot_err <= rot_tol) & in_limits
        if q.shape[0] == 0:
            return IKResult(np.zeros((0, self.dof)), np.zeros(0, bool), np.zeros(0), np.zeros(0))
        dist = np.linalg.norm(q - ref[:, None], axis=-1)
        score = np.where(good, dist, np.inf)
        best = np.where(good.any(1), np.argmin(score, 1), np.argmin(pos_err / pos_tol + rot_err / rot_tol, 1))
        rows = np.arange(q.shape[0])
        found = good[rows, best]
        return IKResult(
            q=np.where(found[:, None], q[rows, best], np.nan),
            ok=found,
            pos_err_m=pos_err[rows, best],
            rot_err_rad=rot_err[rows, best],
        )
