"""Batched forward and inverse kinematics of the arm's ``tcp``: FK with pytorch-kinematics, IK in JAX or torch.

The chain is built from :attr:`RobotInfo.mjcf` (root body ``link0``, end frame the ``tcp`` site). A
pytorch-kinematics serial chain is expressed in its root's frame, so the base pose ``T_world_base``
(read from link0's placement in the MJCF) is applied here: every pose in this module's API is in the
WORLD (= shelf) frame. Metres and radians; configurations are (B, dof) in ``RobotInfo.joint_names`` order.

IK is damped least squares batched over targets and restarts: by default the Levenberg-Marquardt kernel of
:mod:`jaxrecon.planning.ik_jax` (JAX), or :class:`pytorch_kinematics.PseudoInverseIK` (``solver="torch"``).
Restarts are drawn from a local ``numpy`` generator, so results depend on ``rng_seed`` only. All attempts run
in one batch; the targets none of whose attempts is accepted are solved again from the same starts (JAX: with
twice the iterations; torch: with pytorch-kinematics' more robust defaults, :data:`FALLBACK_OPTIONS`, after the
fast :data:`SOLVER_OPTIONS`). The torch solver iterates in ``solver_dtype`` (float32 by default, ~10% cheaper
per iteration), the JAX one in float32; acceptance is always checked with FK in ``dtype`` (float64 by default).
Side by side on one core each (warm trials of 5-1-1, 5-2-1, 5-3-1): IK 1.4 s a trial with JAX, 3.3-7.0 s with
torch, for the same success.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from collections.abc import Callable, Iterator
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
#: Options of :class:`pytorch_kinematics.PseudoInverseIK`, tuned on the shelf targets of
#: ``experiments/bench_planning.py`` (100 targets, seed + 10 restarts): a lighter Levenberg-Marquardt damping
#: (0.03 instead of pytorch-kinematics' 0.1) converges more restarts in fewer iterations, so the batch stops
#: earlier and the nearest-to-seed choice has more accepted attempts to pick from, and no clamped refinement
#: iterations after the wrapping/clamping onto the limits (5 cost ~30% of the solve); without refinement that
#: wrapping/clamping is done here (:meth:`RobotKinematics._solve`), saving the solver's re-evaluation of the
#: clamped attempts, which our FK check repeats anyway. Both make a few more attempts end outside the limits or
#: tolerances: :data:`FALLBACK_OPTIONS` re-solves the targets left unsolved.
SOLVER_OPTIONS: dict = dict(
    early_stopping_any_converged=True,
    early_stopping_no_improvement=None,
    enforce_joint_limits=False,
    lm_damping=0.03,
)
#: Options of the second pass, run only on the targets none of whose first-pass attempts was accepted, from
#: the same starts: pytorch-kinematics' default damping and five refinement iterations, slower but more robust
#: where the light damping steps out of the joint limits (None: no second pass).
FALLBACK_OPTIONS: dict | None = dict(
    early_stopping_any_converged=True, early_stopping_no_improvement=None, num_limit_refinement_iterations=5
)
#: The solver's own convergence tolerances as a fraction of the acceptance tolerances.
SOLVER_TOL_FRACTION = 0.1
#: The IK solvers of :class:`RobotKinematics`.
SOLVERS = ("jax", "torch")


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
      dtype: torch dtype of FK and of the IK acceptance check (float64 recommended for 1e-5 agreement with
        MuJoCo).
      solver_dtype: torch dtype of the IK solver's iterations (its solutions are then verified by FK in
        ``dtype``); float32 is enough for the solver's 0.1 mm / 0.1 degree convergence and cheaper.
      num_threads: torch CPU threads during each call (torch's setting is process-wide: it is set on entry
        and restored on exit; None leaves it alone). One thread is fastest for these small batched kernels,
        and several threads slow down badly on a loaded machine.
      solver: the IK iterations: "jax" (:class:`ik_jax.PoseIK`, Levenberg-Marquardt; its second pass doubles
        the iterations) or "torch" (:class:`pytorch_kinematics.PseudoInverseIK` with :data:`SOLVER_OPTIONS`, then
        :data:`FALLBACK_OPTIONS`). Either way a solution is accepted only by FK in ``dtype``.

    Raises:
      ValueError: the MJCF's joints or base pose disagree with ``robot``.
    """

    def __init__(
        self,
        robot: RobotInfo,
        dtype: torch.dtype = torch.float64,
        num_threads: int | None = 1,
        solver_dtype: torch.dtype = torch.float32,
        solver: str = "jax",
    ):
        if solver not in SOLVERS:
            raise ValueError(f"solver: expected one of {SOLVERS}, got {solver!r}")
        self.solver = solver
        self.robot = robot
        self.dtype = dtype
        self.solver_dtype = solver_dtype
        self.num_threads = num_threads
        self.chain = pk.SerialChain(pk.build_chain_from_mjcf(robot.mjcf, body=BASE_BODY), TCP_SITE).to(dtype=dtype)
        # ``to`` converts in place: the solver gets its own chain unless the dtypes agree.
        self._solver_chain = (
            self.chain
            if solver_dtype == dtype
            else pk.SerialChain(pk.build_chain_from_mjcf(robot.mjcf, body=BASE_BODY), TCP_SITE).to(dtype=solver_dtype)
        )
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
        self._revolute = np.array([j.joint_type == "revolute" for j in self.chain.get_joints()])
        self._limits = torch.tensor(np.stack([self.q_low, self.q_high], 1), dtype=solver_dtype)

    @functools.cached_property
    def _pose_ik(self):
        from jaxrecon.planning.ik_jax import PoseIK  # ik_jax imports lines, which imports this module
        from jaxrecon.planning.lines import read_chain

        return PoseIK(read_chain(self.robot))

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
        starts: np.ndarray | None = None,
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
          starts: optional (B, restarts, dof) random starts to use instead of drawing them from ``rng_seed``
            (e.g. rows of :meth:`random_starts` for a larger batch: a subset of targets then gets the starts it
            would get in the whole batch).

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

        def errors(T_all: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            pos_err = np.linalg.norm(T_all[..., :3, 3] - T[rows, None, :3, 3], axis=-1)
            return pos_err, rotation_angle(T_all[..., :3, :3], T[rows, None, :3, :3])

        if starts is not None:
            starts = _array(starts, (n, restarts, self.dof), "starts")
        q, pos_err, rot_err = self._attempts(
            T, seeds, restarts, max_iterations, rng_seed, pos_tol_m, rot_tol_rad, errors, starts=starts
        )
        return self._choose(q, pos_err, rot_err, seeds, pos_tol_m, rot_tol_rad)

    def random_starts(self, n: int, restarts: int, rng_seed: int) -> np.ndarray:
        """(n, restarts, dof) random IK starts, uniform within the joint limits: those :meth:`ik` draws for ``n``
        targets from ``rng_seed``."""
        return np.random.default_rng(rng_seed).uniform(self.q_low, self.q_high, size=(n, restarts, self.dof))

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

        def errors(T_all: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            pos_err = np.linalg.norm(T_all[..., :3, 3] - p[rows, None], axis=-1)
            return pos_err, np.arccos(np.clip(np.einsum("nmi,ni->nm", T_all[..., :3, 2], a[rows]), -1.0, 1.0))

        q, pos_err, axis_err = self._attempts(  # the attempts of all rolls of a position together
            T.reshape(-1, 4, 4), seeds_r, restarts, max_iterations, rng_seed, pos_tol_m, rot_tol_rad, errors, rolls
        )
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
        errors: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
        group: int = 1,
        starts: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Attempts at targets ``T_world`` (G * group, 4, 4), in groups of ``group`` consecutive targets.

        Attempt 0 of each target starts at the seed (if any), the others uniformly within the joint limits
        (:meth:`random_starts`, or the given ``starts`` (G * group, restarts, dof)).
        ``errors(T_all, rows)`` gives the (position, rotation) errors (k, A) of the FK poses ``T_all``
        (k, A, 4, 4) of the attempts of groups ``rows`` (k,). Groups with no accepted attempt (within the
        tolerances and limits) are solved again from the same starts with :data:`FALLBACK_OPTIONS`, their
        attempts appended (the other groups' first-pass attempts are repeated in their place).

        Returns:
          Solver outputs (G, A, dof) within the limits and their errors (G, A), (G, A).
        """
        if restarts < 0 or iters < 1 or (restarts == 0 and seeds is None):
            raise ValueError(f"restarts, max_iterations: need >= 1 attempt and iteration, got {restarts}, {iters}")
        if not (pos_tol > 0 and rot_tol > 0):
            raise ValueError(f"pos_tol_m, rot_tol_rad: must be positive, got {pos_tol}, {rot_tol}")
        n = T_world.shape[0]
        if starts is None:
            starts = self.random_starts(n, restarts, rng_seed)
        if seeds is not None:
            starts = np.concatenate([seeds[:, None], starts], axis=1)
        g = n // group
        if n == 0:
            a = group * starts.shape[1]
            return np.zeros((0, a, self.dof)), np.zeros((0, a)), np.zeros((0, a))
        q, T_all = self._solve(T_world, starts, iters, pos_tol, rot_tol, SOLVER_OPTIONS)
        q, T_all = q.reshape(g, -1, self.dof), T_all.reshape(g, -1, 4, 4)
        pos_err, rot_err = errors(T_all, np.arange(g))
        failed = np.flatnonzero(~self._accepted(q, pos_err, rot_err, pos_tol, rot_tol).any(1))
        if FALLBACK_OPTIONS is None or len(failed) == 0:
            return q, pos_err, rot_err
        rows = (failed[:, None] * group + np.arange(group)).ravel()
        q2, T2 = self._solve(T_world[rows], starts[rows], iters, pos_tol, rot_tol, FALLBACK_OPTIONS)
        q2, T2 = q2.reshape(len(failed), -1, self.dof), T2.reshape(len(failed), -1, 4, 4)
        pos2, rot2 = errors(T2, failed)
        q, pos_err, rot_err = (np.concatenate([x, x], axis=1) for x in (q, pos_err, rot_err))
        a = q2.shape[1]
        q[failed, a:], pos_err[failed, a:], rot_err[failed, a:] = q2, pos2, rot2
        return q, pos_err, rot_err

    def _solve(
        self, T_world: np.ndarray, starts: np.ndarray, iters: int, pos_tol: float, rot_tol: float, options: dict
    ) -> tuple[np.ndarray, np.ndarray]:
        """Solver outputs (N, M, dof) within the limits and their FK poses (N, M, 4, 4) for targets (N, 4, 4)
        from starts (N, M, dof), with the :class:`pytorch_kinematics.PseudoInverseIK` ``options``."""
        n, m = starts.shape[:2]
        if self.solver == "jax":
            iterations = iters if options is SOLVER_OPTIONS else 2 * iters
            q = self._pose_ik.solve(T_world, starts, iterations, pos_tol, rot_tol)
            return q, self.fk(q.reshape(-1, self.dof)).reshape(n, m, 4, 4)
        dt = self.solver_dtype
        with self._threads():
            solver = pk.PseudoInverseIK(
                self._solver_chain,
                pos_tolerance=pos_tol * SOLVER_TOL_FRACTION,
                rot_tolerance=rot_tol * SOLVER_TOL_FRACTION,
                retry_configs=torch.as_tensor(starts[0], dtype=dt),
                joint_limits=self._limits,
                max_iterations=iters,
                **options,
            )
            solver.initial_config = torch.as_tensor(starts, dtype=dt)  # per-target starts (N, M, dof)
            T_base = torch.as_tensor(self.T_base_world @ T_world, dtype=dt)
            sol = solver.solve(pk.Transform3d(matrix=T_base, dtype=dt))
        q = sol.solutions.detach().numpy().astype(np.float64).reshape(n, m, self.dof)
        # As the solver's limit enforcement (if on, this is a no-op after it): shift revolute joints by 2 pi
        # multiples nearest the middle of their limits (FK unchanged; never moves a joint out of its limits), then
        # clip onto the limits (the chain's are float32-rounded, ~1e-7 rad off ours), and verify with FK in dtype.
        mid = (self.q_low + self.q_high) / 2.0
        q = np.where(self._revolute, q + 2.0 * np.pi * np.round((mid - q) / (2.0 * np.pi)), q)
        q = np.clip(q, self.q_low, self.q_high)
        return q, self.fk(q.reshape(-1, self.dof)).reshape(n, m, 4, 4)

    def _accepted(
        self, q: np.ndarray, pos_err: np.ndarray, rot_err: np.ndarray, pos_tol: float, rot_tol: float
    ) -> np.ndarray:
        """(N, M) attempts within the tolerances and the joint limits."""
        in_limits = np.all((q >= self.q_low) & (q <= self.q_high), axis=-1)
        return (pos_err <= pos_tol) & (rot_err <= rot_tol) & in_limits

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
        good = self._accepted(q, pos_err, rot_err, pos_tol, rot_tol)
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
