"""Batched pose IK of the ``tcp`` by Levenberg-Marquardt in JAX: one kernel for all targets and restarts.

For each problem (a target pose and a start configuration) the solver iterates damped least-squares steps
``dq = J^T (J J^T + lambda^2 I)^-1 e`` on the 6-D error ``e`` (position, metres; rotation vector of
``R_target R^T``, radians; world frame) with the geometric Jacobian of :func:`lines.chain_jacobian`. A step is
kept only if it lowers the error (measured in units of the tolerances, the larger of the two); then lambda
shrinks, else it grows and the step is retried from the same configuration. Iterates are clipped onto the joint
limits. Every problem runs until it converged (errors below ``CONVERGED_FRACTION`` of the tolerances), its
lambda exceeds ``LAMBDA_MAX`` (a limit or a singularity: no step helps) or ``max_iterations`` passed; the batch
runs until all have (a ``lax.while_loop``, ``vmap`` over problems). float32 (JAX's default); a caller accepts a
solution only by its own float64 check (:class:`kinematics.RobotKinematics` does).

Problems run in batches of two fixed sizes (two compilations per process, about 1-2 s each on this CPU).
Units: metres and radians; configurations (N, dof) in ``RobotInfo.joint_names`` order.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxrecon.env import ShapeError
from jaxrecon.planning.lines import Chain, _fk_frames, _jacobian, _rot_log, _spd_solve

#: A problem stops once both errors are below this fraction of their tolerances.
CONVERGED_FRACTION = 0.1
#: The initial damping lambda, and its bounds: past LAMBDA_MAX a problem stops (no step lowers its error).
LAMBDA_0 = 0.3
LAMBDA_MIN = 1e-4
LAMBDA_MAX = 1e3
#: Metres per radian of rotation error in the least squares (1: a radian weighs like a metre).
ROT_WEIGHT_M = 0.3
#: Factors of lambda after a kept step and after a refused one.
SHRINK, GROW = 0.5, 4.0


def _solve_one(params: dict, T_target: jax.Array, q0: jax.Array, max_iterations: int) -> tuple[jax.Array, jax.Array]:
    """(q (dof,), iterations ()) for one target (4, 4) from one start (dof,)."""
    A, axis, lo, hi = params["A"], params["axis"], params["q_low"], params["q_high"]
    pos_tol, rot_tol = params["pos_tol"], params["rot_tol"]
    pt, Rt = T_target[:3, 3], T_target[:3, :3]
    eye6 = jnp.eye(6, dtype=q0.dtype)

    w = jnp.concatenate([jnp.ones(3, q0.dtype), jnp.full(3, params["rot_weight"], q0.dtype)])

    def error(q):
        p, R, origins, axes = _fk_frames(A, axis, q)
        e = jnp.concatenate([pt - p, _rot_log(Rt @ R.T)])
        done = jnp.maximum(jnp.linalg.norm(e[:3]) / pos_tol, jnp.linalg.norm(e[3:]) / rot_tol)
        ew = e * w
        return ew, jnp.sum(ew * ew), w[:, None] * _jacobian(p, origins, axes), done

    def cond(c):
        _, _, _, _, lam, it, done = c
        return (done > CONVERGED_FRACTION) & (lam < LAMBDA_MAX) & (it < max_iterations)

    def body(c):
        q, e, m, J, lam, it, done = c
        dq = J.T @ _spd_solve(J @ J.T + (lam * lam) * eye6, e)
        q_new = jnp.clip(q + dq, lo, hi)
        e_new, m_new, J_new, done_new = error(q_new)
        better = m_new < m
        pick = lambda a, b: jnp.where(better, a, b)  # noqa: E731
        lam = jnp.where(better, jnp.maximum(lam * SHRINK, LAMBDA_MIN), lam * GROW)
        return pick(q_new, q), pick(e_new, e), pick(m_new, m), pick(J_new, J), lam, it + 1, pick(done_new, done)

    q0 = jnp.clip(q0, lo, hi)
    e0, m0, J0, d0 = error(q0)
    init = (q0, e0, m0, J0, jnp.asarray(params["lambda0"], q0.dtype), 0, d0)
    q, _, _, _, _, it, _ = jax.lax.while_loop(cond, body, init)
    return q, it


@jax.jit
def _solve_batch(params: dict, T_target: jax.Array, q0: jax.Array, max_iterations: jax.Array):
    """(N, dof) solutions and (N,) iteration counts for targets (N, 4, 4) and starts (N, dof); float32. The
    iteration bound is traced: one compilation per batch size."""
    return jax.vmap(lambda T, q: _solve_one(params, T, q, max_iterations))(T_target, q0)


#: Batch sizes of the kernel: a small batch is padded to SMALL, a larger one runs in chunks of CHUNK (two
#: compilations in all).
SMALL, CHUNK = 16, 64


class PoseIK:
    """The batched LM solver for a :class:`lines.Chain` (module docs).

    Args:
      chain: the tcp chain (world frame).
    """

    def __init__(self, chain: Chain):
        self.chain = chain
        f32 = np.float32
        self._params = dict(
            A=jnp.asarray(chain.A, f32),
            axis=jnp.asarray(chain.axis, f32),
            q_low=jnp.asarray(chain.q_low, f32),
            q_high=jnp.asarray(chain.q_high, f32),
        )

    def solve(
        self, T_world: np.ndarray, starts: np.ndarray, max_iterations: int, pos_tol_m: float, rot_tol_rad: float
    ) -> np.ndarray:
        """(N, M, dof) float64 solver outputs, clipped onto the (float64) joint limits, for targets ``T_world``
        (N, 4, 4, world frame) from starts (N, M, dof): problem (n, m) solves target n from start (n, m). Not
        verified here: check them with float64 forward kinematics.

        Raises:
          ShapeError: wrong shapes; ValueError: non-positive iterations or tolerances.
        """
        T = np.asarray(T_world, np.float64)
        q0 = np.asarray(starts, np.float64)
        dof = self.chain.dof
        if T.ndim != 3 or T.shape[1:] != (4, 4):
            raise ShapeError(f"T_world: expected shape (N, 4, 4), got {T.shape}")
        if q0.ndim != 3 or q0.shape[0] != T.shape[0] or q0.shape[2] != dof:
            raise ShapeError(f"starts: expected shape ({T.shape[0]}, M, {dof}), got {q0.shape}")
        if int(max_iterations) < 1 or not (pos_tol_m > 0 and rot_tol_rad > 0):
            raise ValueError(f"max_iterations, tolerances: need >= 1 and > 0, got {max_iterations}, {pos_tol_m}")
        n, m = q0.shape[:2]
        if n * m == 0:
            return np.zeros((n, m, dof))
        flat_T = np.repeat(T, m, axis=0).astype(np.float32)
        flat_q = q0.reshape(-1, dof).astype(np.float32)
        total = len(flat_q)
        size = SMALL if total <= SMALL else CHUNK
        params = dict(
            self._params,
            pos_tol=np.float32(pos_tol_m),
            rot_tol=np.float32(rot_tol_rad),
            rot_weight=np.float32(ROT_WEIGHT_M),
            lambda0=np.float32(LAMBDA_0),
        )
        iters = jnp.asarray(int(max_iterations), jnp.int32)
        out = []
        for start in range(0, total, size):
            rows = np.minimum(np.arange(start, start + size), total - 1)  # padding repeats the last problem
            q, _ = _solve_batch(params, jnp.asarray(flat_T[rows]), jnp.asarray(flat_q[rows]), iters)
            out.append(np.asarray(q, np.float64)[: min(size, total - start)])
        q = np.concatenate(out).reshape(n, m, dof)
        return np.clip(q, self.chain.q_low, self.chain.q_high)
