"""Algorithms over the planning primitives: ours (Algorithm 2, monotone), and the random and greedy baselines.

Every algorithm is a function ``run(env, *, seed, n_objects=None, deadline_s=None, log=None) -> AlgorithmResult``
over an :class:`jaxrecon.env.Environment`. It stops by itself when it succeeds, fails, or reaches the
``deadline_s`` (seconds of ``time.perf_counter()``, absolute; None: no deadline) between actions; a hard timeout
is the caller's (the experiment runner's) job. ``n_objects`` is given to the baselines only (ours does not know
how many objects there are). ``log`` (a callable taking one string) receives one line per action.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable

#: The trial record's timing keys (DESIGN.md): wall seconds by component.
TIMING_KEYS = (
    "perception",
    "motion_planning",
    "ik",
    "pose_generation",
    "info_gain",
    "rearrangement",
    "execution",
)


@dataclasses.dataclass
class AlgorithmResult:
    """What an algorithm reports about one run (the world's audit is read by the caller).

    Attributes:
      success: every object it knows of reconstructed and no occluded volume left (its own belief).
      n_reconstructed: objects reconstructed.
      actions: primitive actions executed (reconstruct and rearrange calls that moved the robot).
      timings_s: wall seconds by component (``TIMING_KEYS``); calls: number of calls by component.
      remaining_occluded_m3: never-observed-free volume outside every object's volume at the end, m^3.
      failure_reason: "" on success, else why it stopped ("timeout" when the deadline was reached).
      belief: the final :class:`jaxrecon.perception.Belief` of the run (None: the algorithm keeps none), for the
        caller to read (the experiments measure its models against the ground truth); never serialised.
    """

    success: bool
    n_reconstructed: int
    actions: int
    timings_s: dict
    calls: dict
    remaining_occluded_m3: float
    failure_reason: str = ""
    belief: object = dataclasses.field(default=None, repr=False, compare=False)


#: Algorithm name -> "module:function" of its ``run``.
ALGORITHMS = {
    "ours": "jaxrecon.algorithms.monotone:run",
    "random": "jaxrecon.algorithms.baselines:run_random",
    "greedy": "jaxrecon.algorithms.baselines:run_greedy",
}


def get(name: str) -> Callable[..., AlgorithmResult]:
    """The ``run`` function of algorithm ``name`` (a key of ``ALGORITHMS`` or a "module:function" path).

    Raises:
      KeyError: an unknown name (the message lists the known ones).
    """
    spec = ALGORITHMS.get(name, name)
    if ":" not in spec:
        raise KeyError(f"algorithm {name!r}: expected one of {sorted(ALGORITHMS)} or 'module:function'")
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)
