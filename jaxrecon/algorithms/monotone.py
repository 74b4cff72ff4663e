"""Algorithm 2 of the paper (monotone): reconstruct the revealed objects one at a time, each after rearranging its
blockers, until nothing is left hidden.

The revealed queue holds the fully revealed, not yet reconstructed objects in the order they were revealed. The
head ``i`` is tried: ``rearrange(i)`` (move reconstructed blockers of its sweep volume and vision cone), then
``reconstruct(i)``. On failure ``i`` goes to the back of the queue and the failure count N_F grows; on success
N_F is reset. When N_F reaches :data:`ATTEMPTS` times the queue's length (every remaining candidate failed
since the last success, each given :data:`ATTEMPTS` tries: the primitives sample IK seeds, placements and
plans, so a second try can succeed where the first did not) the run fails, unless occluded space is left and a
reveal move (as below, at most :data:`STUCK_MOVES` of them) moves something: revealing the hidden objects shrinks
their volumes, which may open the floor a candidate's blockers need, so N_F is reset then. Perception runs after every
action (inside the primitives). When the queue is empty but occluded space is left (objects put back hide their
own former place from the views made while they were held, or objects jointly hide another), up to
:data:`VIS_MOVES` moves of reconstructed objects reveal it (the paper's vis_rearrange: the objects in front of a
partly revealed one, else the move that reveals the most, by the greedy baseline's estimate), and the queue is
refilled from what they reveal. The algorithm does not know how many objects there
are: it succeeds when no known object is unreconstructed and no occluded space that could hide an object is
left (no connected part of :func:`volumes.hideable_occluded` holds the interior of the smallest object,
:data:`HIDDEN_TOL_M3`). Every loop is bounded: each iteration either reconstructs an object or
counts a failure, and a failure streak ends the run (a reveal move resets it at most :data:`STUCK_MOVES` times).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from jaxrecon.algorithms import TIMING_KEYS, AlgorithmResult
from jaxrecon.env import Environment
from jaxrecon.perception import order, volumes
from jaxrecon.planning.primitives import Planner, PrimitiveResult, rearrange, reconstruct
from jaxrecon.planning.reveal import reveal

#: Connected part of the remaining occlusion (outside the wall shell, m^3; :func:`volumes.hideable_parts_m3`) at or
#: under which nothing can hide in it: less than the interior (2 x 2 x 7 voxels of 1 cm) of the smallest benchmark
#: object, 4 x 4 x 9 cm, which is connected and so lies in one part.
HIDDEN_TOL_M3 = 20e-6
#: Tries each remaining candidate gets since the last success before the run fails.
ATTEMPTS = 2
#: At most this many moves to reveal occlusion that is left when the queue is empty (the paper's vis_rearrange).
VIS_MOVES = 3
#: At most this many such moves when every queued candidate has failed its tries and occlusion is left (module docs).
STUCK_MOVES = 3


class Tally:
    """Timings (s) and calls by trial-record component, summed over primitive results."""

    def __init__(self):
        self.timings_s = {k: 0.0 for k in TIMING_KEYS}
        self.calls = {k: 0 for k in TIMING_KEYS}
        self.actions = 0

    def add(self, r: PrimitiveResult, rearrangement: bool = False) -> None:
        for k, v in r.timings_s.items():
            if k in self.timings_s:
                self.timings_s[k] += float(v)
                self.calls[k] += int(r.calls.get(k, 0))
        if rearrangement:
            self.timings_s["rearrangement"] += float(r.timings_s.get("total", 0.0))
            self.calls["rearrangement"] += 1
        self.actions += int(r.motions > 0)


def start(env: Environment, seed: int, ctx: Planner | None) -> tuple[Planner, Tally]:
    """The planning context of a run (``ctx``, or ``Planner.create(env, seed)``, which senses once) and a tally
    that counts the perception of that first sensing."""
    ctx = Planner.create(env, seed=seed) if ctx is None else ctx
    tally = Tally()
    tally.timings_s["perception"] += ctx.timings_s.get("perception", 0.0)
    return ctx, tally


def action_line(label: str, r: PrimitiveResult) -> str:
    """The log line of one primitive call: ``label: status[: reason] [seconds]``."""
    return f"{label}: {r.status}{': ' + r.reason if r.reason else ''} [{r.timings_s['total']:.2f} s]"


def finish(
    ctx: Planner,
    tally: Tally,
    reason: str,
    t0: float,
    say: Callable[[str], None],
    n_objects: int | None = None,
) -> AlgorithmResult:
    """The end of a run, the same success rule for every algorithm: no stop ``reason``, every known object
    reconstructed, at least ``n_objects`` reconstructed (when given: the baselines know n) and no hideable
    occlusion left (no connected part of it larger than ``HIDDEN_TOL_M3``, :func:`_nothing_hidden`). Logs the last line
    (``t0``: the run's start, ``time.perf_counter()`` seconds). The result carries the final belief."""
    b = ctx.belief
    codes = np.asarray(order.status_codes(b.status))
    known = np.asarray(b.models.label) >= 0
    n_rec = int(np.count_nonzero(known & (codes == order.RECONSTRUCTED)))
    parts = volumes.hideable_parts_m3(b, ctx.floor_band_m)
    hidden_m3 = float(parts.sum())  # volumes.hideable_occluded_m3
    left = [int(j) for j in np.flatnonzero(known & (codes != order.RECONSTRUCTED))]
    enough = n_objects is None or n_rec >= n_objects
    success = not reason and not left and enough and _fits_nothing(parts)
    if not reason and not success:
        if n_objects is None:
            reason = f"nothing left to try: objects {left} not reconstructed, {hidden_m3 * 1e6:.0f} cm^3 still hidden"
        else:
            reason = (
                f"{n_rec} of {n_objects} objects reconstructed (known, not reconstructed: {left}), "
                f"{hidden_m3 * 1e6:.0f} cm^3 still hidden"
            )
        if len(parts) > 1:
            reason += f" (largest part {parts[0] * 1e6:.0f} cm^3)"
    say(f"done in {time.perf_counter() - t0:.1f} s: {'success' if success else 'failure: ' + reason}")
    return AlgorithmResult(success, n_rec, tally.actions, tally.timings_s, tally.calls, hidden_m3, reason, belief=b)


def _nothing_hidden(ctx: Planner) -> bool:
    """Whether no occluded space that could hide an object is left: no connected part of
    :func:`volumes.hideable_occluded` larger than ``HIDDEN_TOL_M3``."""
    return _fits_nothing(volumes.hideable_parts_m3(ctx.belief, ctx.floor_band_m))


def _fits_nothing(parts: np.ndarray) -> bool:
    """Whether no part of the hideable occlusion ((K,) volumes, m^3, largest first) exceeds ``HIDDEN_TOL_M3``."""
    return len(parts) == 0 or parts[0] <= HIDDEN_TOL_M3


def _reveal(ctx: Planner, tally: Tally, say) -> bool:
    """With the queue empty and occlusion left (the paper's vis_rearrange): move the reconstructed objects in front
    of a partly revealed object out of its way (``reveal.reveal``, the first such object for which that
    works); else one move of a reconstructed object that reveals the most occluded volume (by the greedy
    baseline's estimate, at least ``HIDDEN_TOL_M3``). Whether anything moved."""
    from jaxrecon.algorithms.baselines import greedy_move  # the baselines build on this module

    codes = np.asarray(order.status_codes(ctx.belief.status))
    known = np.asarray(ctx.belief.models.label) >= 0
    for k in np.flatnonzero(known & (codes == order.PARTIAL)):
        r = reveal(ctx, int(k))
        if r.status == "refused":
            continue
        tally.add(r, rearrangement=True)
        say(action_line(f"reveal({int(k)})", r))
        if ctx.held_slot is not None:
            return False
        if r.ok or r.motions > 0:  # something moved: perceive and decide again
            return True
    r = greedy_move(ctx, min_gain_m3=HIDDEN_TOL_M3)
    tally.add(r, rearrangement=True)
    say(action_line("reveal", r))
    return r.ok


def run(
    env: Environment,
    *,
    seed: int = 0,
    n_objects: int | None = None,
    deadline_s: float | None = None,
    log: Callable[[str], None] | None = None,
    ctx: Planner | None = None,
) -> AlgorithmResult:
    """Run Algorithm 2 in ``env`` (see the module docs). ``n_objects`` is ignored (ours does not use it).

    Args:
      env: the world.
      seed: seeds the planner's randomness.
      deadline_s: absolute ``time.perf_counter()`` time after which no new action starts (None: none).
      log: receives one line per action.
      ctx: a planning context to use (default: ``Planner.create(env, seed)``, which senses once).
    """
    say = log or (lambda line: None)
    t0 = time.perf_counter()
    ctx, tally = start(env, seed, ctx)
    queue: list[int] = []
    failures = vis_moves = stuck_moves = 0
    reason = ""
    # Each pass reconstructs an object or counts a failure; a streak of ATTEMPTS * len(queue) failures ends the
    # run unless a reveal move (at most STUCK_MOVES in all) starts a new streak, and at most n_max objects are ever
    # reconstructed: the loop is bounded by (n_max + STUCK_MOVES) * (A * n_max + 1) + VIS_MOVES passes.
    n_max = ctx.belief.config.n_max
    for _ in range((n_max + STUCK_MOVES) * (ATTEMPTS * n_max + 1) + VIS_MOVES):
        codes = np.asarray(order.status_codes(ctx.belief.status))
        queue = [j for j in queue if codes[j] == order.REVEALED]
        queue += [int(j) for j in np.flatnonzero(codes == order.REVEALED) if int(j) not in queue]
        if deadline_s is not None and time.perf_counter() >= deadline_s:
            reason = "timeout" if queue or not _nothing_hidden(ctx) else ""
            break
        if not queue:
            if _nothing_hidden(ctx) or vis_moves >= VIS_MOVES:
                break
            moved = _reveal(ctx, tally, say)
            vis_moves += 1
            if ctx.held_slot is not None:
                reason = f"the robot still holds object {ctx.held_slot} after a failed recovery"
                break
            if not moved:
                break
            continue
        i = queue[0]
        r = rearrange(ctx, i)
        tally.add(r, rearrangement=True)
        say(action_line(f"rearrange({i})", r))
        if r.ok:
            r = reconstruct(ctx, i)
            tally.add(r)
            say(action_line(f"reconstruct({i})", r))
        if ctx.held_slot is not None:  # a failed recovery: no primitive may start while something is held
            reason = f"the robot still holds object {ctx.held_slot} after a failed recovery; last: {r.reason}"
            break
        if r.ok:
            failures = 0
            queue.remove(i)
        else:
            failures += 1
            queue = queue[1:] + [i]
            if failures >= ATTEMPTS * len(queue) and stuck_moves < STUCK_MOVES and not _nothing_hidden(ctx):
                # Every candidate failed, but occlusion is left: revealing it shrinks the hidden objects' volumes,
                # which may open the floor the candidates' blockers need (the vis_rearrange of an empty queue).
                stuck_moves += 1
                if _reveal(ctx, tally, say):
                    failures = 0
                    continue
                if ctx.held_slot is not None:
                    reason = f"the robot still holds object {ctx.held_slot} after a failed recovery"
                    break
            if failures >= ATTEMPTS * len(queue):
                reason = f"every remaining candidate failed since the last success: {queue}; last: {r.reason}"
                break
    else:
        reason = "pass bound reached"
    return finish(ctx, tally, reason, t0, say)
