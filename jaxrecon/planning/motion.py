"""Joint-space motion planning (a straight line, one via point, else OMPL RRTConnect) and straight tcp lines,
all densely re-checked.

Every path this module returns is *dense*: consecutive waypoints differ by at most ``max_joint_step_rad``
(default just under 1 degree) per joint and their tcps (by forward kinematics, world frame) by at most
``max_tcp_step_m`` (default just under 1 cm), and every waypoint was checked free with
:meth:`BeliefCollisionChecker.check` in one batch. A world that steps at <= 1 degree / 1 cm (``sims``)
therefore executes exactly the configurations that were checked. OMPL's own edge validation (discrete,
at ``resolution`` of the space's extent) only guides the search; it is never trusted.

Configurations are (7,) or (T, 7) joint angles in radians in ``RobotInfo.joint_names`` order; poses are
(4, 4) ``T_world_tcp`` in the world (shelf) frame, metres. The checker is configured by the caller
(``update(belief, ignore_slot=..., held_slot=...)``) before planning.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from jaxrecon.env import Motion, RobotInfo, ShapeError, SuctionEvent
from jaxrecon.planning.collision import BeliefCollisionChecker
from jaxrecon.planning.kinematics import POS_TOL_M, ROT_TOL_RAD, RobotKinematics

ou.setLogLevel(ou.LogLevel.LOG_NONE)

#: Dense-path step bounds: a hair under the world's 1 degree per joint and 1 cm of tcp travel.
MAX_JOINT_STEP_RAD = math.radians(1.0) * 0.98
MAX_TCP_STEP_M = 0.01 * 0.98
#: Waypoints of a straight joint line probed by the fast checker (coarse to fine) before its batched check.
STRAIGHT_PROBES = 16
#: Random via points :meth:`MotionPlanner.via` tries (each two straight lines) before RRTConnect.
VIA_TRIES = 24
#: The via points' spread about the start-goal midpoint, radians per joint: from the first to the last try.
VIA_SIGMA_RAD = (0.3, 1.0)
#: Margin of :meth:`MotionPlanner.densify`'s tcp bound for the difference of two FK implementations, metres.
FK_HAIR_M = 1e-6


@dataclasses.dataclass(frozen=True)
class MotionResult:
    """Outcome of a planning call.

    Attributes:
      path: (T, 7) dense joint path in radians, first row the start, or None on failure.
      status: "ok", "start_invalid", "goal_invalid", "no_path", "recheck_failed" or (cartesian) "ik_failed".
      reason: a human-readable explanation ("" when ok).
      timings_s: wall seconds by phase: "straight", "via", "plan", "simplify", "recheck" (cartesian: "ik",
        "recheck"), "total".
      attempts: RRTConnect attempts used (seeds tried; 0 for a straight line or a via point).
    """

    path: np.ndarray | None
    status: str
    reason: str = ""
    timings_s: dict = dataclasses.field(default_factory=dict)
    attempts: int = 0

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def to_motion(path: np.ndarray, events: tuple[SuctionEvent, ...] = (), label: str = "") -> Motion:
    """A :class:`Motion` of the (T, 7) joint path (radians) with suction ``events``."""
    p = np.asarray(path, np.float64)
    if p.ndim != 2 or p.shape[0] < 1 or not np.all(np.isfinite(p)):
        raise ShapeError(f"path: expected a finite (T >= 1, dof) array, got shape {p.shape}")
    return Motion(path=p, events=tuple(events), label=label)


class MotionPlanner:
    """RRTConnect in the joint-limit box with the belief checker as validity, plus straight tcp lines.

    Args:
      robot: the robot (joint limits).
      checker: a belief collision checker, already ``update``-d by the caller.
      kinematics: FK/IK of the tcp.
      max_attempts: planner attempts (each a new seed and a finer OMPL resolution) when a dense
        re-check finds a collision.
      resolution: OMPL's state validity checking resolution, a fraction of the space's extent
        (extent about 13 rad here; 0.003 is about 2.2 degrees).
      simplify_steps: iterations of each of OMPL's vertex reduction and partial shortcutting (fixed
        counts, not time: reproducible).
      max_joint_step_rad, max_tcp_step_m: bounds of the dense path's steps.
      try_straight: first try the straight joint-space line from start to goal (densified and checked like any
        path; up to ``STRAIGHT_PROBES`` of its waypoints by the fast checker first, so that a blocked line costs
        little) and return it when free; RRTConnect only when it is not.
      via_tries: then up to this many random via points (:meth:`via`, two straight lines each, probed and
        checked the same way) before RRTConnect (0: none).
    """

    def __init__(
        self,
        robot: RobotInfo,
        checker: BeliefCollisionChecker,
        kinematics: RobotKinematics,
        *,
        max_attempts: int = 3,
        resolution: float = 0.003,
        simplify_steps: int = 40,
        max_joint_step_rad: float = MAX_JOINT_STEP_RAD,
        max_tcp_step_m: float = MAX_TCP_STEP_M,
        try_straight: bool = True,
        via_tries: int = VIA_TRIES,
    ):
        self.robot, self.checker, self.kin = robot, checker, kinematics
        self.max_attempts, self.resolution, self.simplify_steps = int(max_attempts), float(resolution), simplify_steps
        self.max_joint_step_rad, self.max_tcp_step_m = float(max_joint_step_rad), float(max_tcp_step_m)
        self.q_low, self.q_high = np.asarray(robot.q_low, np.float64), np.asarray(robot.q_high, np.float64)
        self.dof = robot.dof
        self.try_straight = bool(try_straight)
        if via_tries < 0:
            raise ValueError(f"via_tries: expected a count >= 0, got {via_tries}")
        self.via_tries = int(via_tries)

    # ------------------------------------------------------------------ helpers

    def _q(self, q, name: str) -> np.ndarray:
        a = np.asarray(q, np.float64)
        if a.shape != (self.dof,) or not np.all(np.isfinite(a)):
            raise ShapeError(f"{name}: expected a finite array of shape ({self.dof},), got {a.shape}")
        return a

    def _endpoint_problem(self, q: np.ndarray) -> str:
        """Why a start or goal configuration is unusable, or ""."""
        if np.any(q < self.q_low - 1e-9) or np.any(q > self.q_high + 1e-9):
            return "outside the joint limits"
        if self.checker.is_free_fast(q):  # never free where check collides: check only for the report
            return ""
        r = self.checker.check(q[None])
        if not r.free[0]:
            parts = [k for k in ("shelf_or_self", "belief", "held") if getattr(r, k)[0]]
            return "in collision (" + ", ".join(parts) + ")"
        return ""

    def densify(self, path: np.ndarray) -> np.ndarray:
        """(N, 7) the waypoints of ``path`` (T, 7), each exactly, with linear joint interpolation in between,
        every step within ``max_joint_step_rad`` per joint and ``max_tcp_step_m`` of tcp travel (MuJoCo's
        kinematics of the checker's model, ``FK_HAIR_M`` under the bound so that :meth:`RobotKinematics.fk`
        keeps it too; per refinement round only the segments that still step too far)."""
        path = np.asarray(path, np.float64)
        if path.ndim != 2 or path.shape[0] < 1 or path.shape[1] != self.dof or not np.all(np.isfinite(path)):
            raise ShapeError(f"path: expected a finite (T >= 1, {self.dof}) array, got shape {path.shape}")
        qa, dq = path[:-1], np.diff(path, axis=0)
        n = np.maximum(1, np.ceil(np.max(np.abs(dq), axis=1, initial=0.0) / self.max_joint_step_rad)).astype(int)
        pieces = [None] * len(dq)  # per segment: its waypoints (n + 1, 7), start and end included
        todo = np.arange(len(dq))
        for _ in range(30):
            if len(todo) == 0:
                break
            qs = [qa[k] + (np.arange(n[k] + 1)[:, None] / n[k]) * dq[k] for k in todo]
            for k, q in zip(todo, qs):
                q[-1] = path[k + 1]  # each waypoint exactly, not qa + 1 * (qb - qa)
            tcp = self.checker.tcp_positions(np.vstack(qs))
            ends = np.cumsum([len(q) for q in qs])
            step = np.linalg.norm(np.diff(tcp, axis=0), axis=1)
            bad = []
            for k, q, e in zip(todo, qs, ends):
                travel = float(np.max(step[e - len(q) : e - 1]))  # the steps within this segment
                pieces[k] = q
                if travel > self.max_tcp_step_m - FK_HAIR_M:
                    n[k] = math.ceil(n[k] * travel / self.max_tcp_step_m * 1.05) + 1
                    bad.append(k)
            todo = np.array(bad, int)
        if len(todo):
            raise RuntimeError(f"densify: segments {todo.tolist()} still step more than {self.max_tcp_step_m} m")
        return np.vstack([path[:1]] + [q[1:] for q in pieces])

    def recheck(self, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dense (N, 7), free (N,) bool): :meth:`densify` and one batched check of every waypoint."""
        dense = self.densify(path)
        return dense, np.asarray(self.checker.check(dense).free)

    # ------------------------------------------------------------------ joint space

    def straight(self, q_start: np.ndarray, q_goal: np.ndarray) -> np.ndarray | None:
        """The dense straight joint line from ``q_start`` to ``q_goal`` ((7,) each, radians) if every waypoint is
        free (:meth:`recheck`), else None. Up to ``STRAIGHT_PROBES`` waypoints spread along the line are tried
        with the fast checker first (never free where the batched check collides), so a blocked line is
        usually rejected after a few of them."""
        if not self._probe(q_start, q_goal):
            return None
        dense, free = self.recheck(np.vstack([q_start, q_goal]))
        return dense if free.all() else None

    def _probe(self, q_a: np.ndarray, q_b: np.ndarray) -> bool:
        """Whether up to ``STRAIGHT_PROBES`` points of the line ``q_a``-``q_b`` (spaced as :meth:`densify` would
        space them, coarse to fine) are free by the fast checker (which never calls free what ``check`` does not)."""
        dq = q_b - q_a
        n = max(1, math.ceil(float(np.max(np.abs(dq))) / self.max_joint_step_rad))
        return all(self.checker.is_free_fast(q_a + dq * (k / n)) for k in _coarse_to_fine(n + 1, STRAIGHT_PROBES))

    def via(self, q_start: np.ndarray, q_goal: np.ndarray, seed: int, deadline: float | None = None):
        """A dense path ``q_start`` -> via -> ``q_goal`` (two straight joint lines, (7,) each, radians), every
        waypoint free (one batched check), or None. Up to ``via_tries`` vias are drawn about the midpoint
        (normal, spread growing from ``VIA_SIGMA_RAD[0]`` to ``[1]`` per joint, clipped to the joint limits; from
        ``seed``, so reproducible), until ``deadline`` (``time.perf_counter()``). Each is probed like
        :meth:`straight` (the via itself, then both lines), so a blocked one costs a few fast checks."""
        rng = np.random.default_rng(seed)
        mid = 0.5 * (q_start + q_goal)
        for t in range(self.via_tries):
            if deadline is not None and time.perf_counter() >= deadline:
                return None
            sigma = VIA_SIGMA_RAD[0] + (VIA_SIGMA_RAD[1] - VIA_SIGMA_RAD[0]) * t / max(1, self.via_tries - 1)
            q_via = np.clip(mid + rng.normal(0.0, sigma, self.dof), self.q_low, self.q_high)
            if not self.checker.is_free_fast(q_via):
                continue
            if not (self._probe(q_start, q_via) and self._probe(q_via, q_goal)):
                continue
            dense, free = self.recheck(np.vstack([q_start, q_via, q_goal]))
            if free.all():
                return dense
        return None

    def _setup(self, seed: int, resolution: float) -> og.SimpleSetup:
        ou.RNG.setSeed(int(seed) % (2**31 - 2) + 1)  # before any OMPL object that samples
        space = ob.RealVectorStateSpace(self.dof)
        bounds = ob.RealVectorBounds(self.dof)
        for j in range(self.dof):
            bounds.setLow(j, float(self.q_low[j]))
            bounds.setHigh(j, float(self.q_high[j]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        fast, dof = self.checker.is_free_fast, self.dof
        ss.setStateValidityChecker(lambda s: fast(s[0:dof]))
        ss.getSpaceInformation().setStateValidityCheckingResolution(resolution)
        ss.setPlanner(og.RRTConnect(ss.getSpaceInformation()))
        space.setup()
        return ss

    def _state(self, ss: og.SimpleSetup, q: np.ndarray):
        space = ss.getStateSpace()
        s = space.allocState()
        space.copyFromReals(s, [float(v) for v in q])
        return s

    def plan(self, q_start, q_goal, *, time_limit_s: float = 1.0, seed: int = 0) -> MotionResult:
        """A dense, re-checked free joint path from ``q_start`` to ``q_goal`` (each (7,), radians).

        The straight joint line when it is free (``try_straight``; ``attempts`` 0, ``timings_s["straight"]``),
        else a free path through one random via point (:meth:`via`; ``attempts`` 0, ``timings_s["via"]``),
        else RRTConnect (planning time bounded by what is left of ``time_limit_s``), deterministic
        simplification, :meth:`densify` and a batched check; on a re-check collision, retry with the
        next seed and half the resolution, up to ``max_attempts``. The same seed gives the same path
        whenever the planner finishes within its time. Never raises for unreachable goals: see ``status``.
        """
        t0 = time.perf_counter()
        qs, qg = self._q(q_start, "q_start"), self._q(q_goal, "q_goal")
        timings = {"straight": 0.0, "via": 0.0, "plan": 0.0, "simplify": 0.0, "recheck": 0.0}

        def done(path, status, reason="", attempts=0) -> MotionResult:
            timings["total"] = time.perf_counter() - t0
            return MotionResult(path, status, reason, timings, attempts)

        for q, name, status in ((qs, "start", "start_invalid"), (qg, "goal", "goal_invalid")):
            problem = self._endpoint_problem(q)
            if problem:
                return done(None, status, f"{name} configuration {problem}")
        deadline = t0 + float(time_limit_s)
        if self.try_straight and time.perf_counter() < deadline:
            t = time.perf_counter()
            line = self.straight(qs, qg)
            timings["straight"] = time.perf_counter() - t
            if line is not None:
                return done(line, "ok", "", 0)
        if self.via_tries and time.perf_counter() < deadline:
            t = time.perf_counter()
            path = self.via(qs, qg, seed * 7919 + 104729, deadline)
            timings["via"] = time.perf_counter() - t
            if path is not None:
                return done(path, "ok", "", 0)
        reason = "no attempt within the time limit"
        status = "no_path"
        attempt = 0
        while attempt < self.max_attempts and time.perf_counter() < deadline:
            res = self.resolution / 2**attempt
            attempt += 1
            t = time.perf_counter()
            ss = self._setup(seed * 7919 + attempt - 1, res)
            ss.setStartAndGoalStates(self._state(ss, qs), self._state(ss, qg))
            solved = ss.solve(max(1e-3, deadline - time.perf_counter()))
            timings["plan"] += time.perf_counter() - t
            if not ss.haveExactSolutionPath():
                status, reason = "no_path", f"RRTConnect found no path ({solved}) within the time limit"
                break
            t = time.perf_counter()
            path = ss.getSolutionPath()
            simp = ss.getPathSimplifier()
            simp.reduceVertices(path, self.simplify_steps)
            simp.partialShortcutPath(path, self.simplify_steps)
            simp.reduceVertices(path, self.simplify_steps)
            wp = np.array([[path.getState(i)[j] for j in range(self.dof)] for i in range(path.getStateCount())])
            wp[0], wp[-1] = qs, qg
            timings["simplify"] += time.perf_counter() - t
            t = time.perf_counter()
            dense, free = self.recheck(wp)
            timings["recheck"] += time.perf_counter() - t
            if free.all():
                return done(dense, "ok", "", attempt)
            status = "recheck_failed"
            reason = f"dense re-check: {int((~free).sum())} of {len(dense)} waypoints collide (attempt {attempt})"
        return done(None, status, reason, attempt)

    # ------------------------------------------------------------------ cartesian

    def cartesian_path(
        self,
        q_start,
        T_goal,
        *,
        step_m: float = 0.005,
        keep_orientation: bool = True,
        max_jump_rad: float = math.radians(5.0),
    ) -> MotionResult:
        """A straight tcp line from FK(``q_start``) to ``T_goal`` (4, 4, world frame), by IK waypoints
        ``step_m`` apart (metres), each seeded by the previous one; then densified and re-checked.

        ``keep_orientation``: hold the start's tcp rotation (``T_goal``'s rotation is ignored);
        otherwise the rotation is interpolated (geodesic) to ``T_goal``'s. Fails ("ik_failed") if any
        waypoint's IK fails or moves a joint by more than ``max_jump_rad`` from the previous waypoint.
        The waypoints are tracked by :class:`jaxrecon.planning.lines.LineTracker` (``self.kin.lines``;
        accepted by float64 FK within the IK tolerances and the joint limits).
        """
        t0 = time.perf_counter()
        qs = self._q(q_start, "q_start")
        Tg = np.asarray(T_goal, np.float64)
        if Tg.shape != (4, 4) or not np.all(np.isfinite(Tg)):
            raise ShapeError(f"T_goal: expected a finite (4, 4) pose, got shape {Tg.shape}")
        if not step_m > 0:
            raise ValueError(f"step_m: must be > 0, got {step_m}")
        timings = {"ik": 0.0, "recheck": 0.0}

        def done(path, status, reason="") -> MotionResult:
            timings["total"] = time.perf_counter() - t0
            return MotionResult(path, status, reason, timings, 1)

        problem = self._endpoint_problem(qs)
        if problem:
            return done(None, "start_invalid", f"start configuration {problem}")
        T0 = self.kin.fk(qs[None])[0]
        p0, p1 = T0[:3, 3], Tg[:3, 3]
        n = max(1, math.ceil(np.linalg.norm(p1 - p0) / step_m))
        R_rel = T0[:3, :3].T @ (T0[:3, :3] if keep_orientation else Tg[:3, :3])
        _, angle = _log_rotation(R_rel)
        n = max(n, math.ceil(angle / math.radians(2.0)))
        t = time.perf_counter()
        line = self.kin.lines.track(qs[None], T0, Tg, n, keep_orientation=keep_orientation, max_jump_rad=max_jump_rad)
        timings["ik"] = time.perf_counter() - t
        if not line.ok[0].all():
            k = int(np.argmin(line.ok[0]))  # the first failed waypoint (0-based)
            jump = float(line.jump_rad[0, k])
            fits = line.pos_err_m[0, k] <= POS_TOL_M and line.rot_err_rad[0, k] <= ROT_TOL_RAD
            if fits and jump > max_jump_rad:
                return done(None, "ik_failed", f"IK jumped {math.degrees(jump):.1f} deg at waypoint {k + 1} of {n}")
            return done(None, "ik_failed", f"IK failed at waypoint {k + 1} of {n}")
        t = time.perf_counter()
        dense, free = self.recheck(np.vstack([qs[None], line.q[0]]))
        timings["recheck"] = time.perf_counter() - t
        if not free.all():
            first = int(np.flatnonzero(~free)[0])
            return done(
                None, "recheck_failed", f"{int((~free).sum())} of {len(dense)} waypoints collide, first {first}"
            )
        return done(dense, "ok")


def _coarse_to_fine(n: int, k: int) -> list[int]:
    """Up to ``k`` distinct indices of ``range(n)``: the middle first, then the quarter points, and so on."""
    out, seen, step = [], set(), 1 << max(0, (n - 1).bit_length())
    while step >= 1 and len(out) < k:
        for i in range(step // 2 if step > 1 else 0, n, step):
            if i not in seen and len(out) < k:
                seen.add(i)
                out.append(i)
        step //= 2
    return out


def _log_rotation(R: np.ndarray) -> tuple[np.ndarray, float]:
    """(unit axis (3,), angle in [0, pi]) of a rotation matrix (axis arbitrary for angle 0)."""
    angle = float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return np.array([0.0, 0.0, 1.0]), 0.0
    if np.linalg.norm(w) < 1e-9:  # angle near pi: the axis from the symmetric part
        M = (R + np.eye(3)) / 2.0
        a = M[:, int(np.argmax(np.diag(M)))]
        return a / np.linalg.norm(a), angle
    return w / np.linalg.norm(w), angle
