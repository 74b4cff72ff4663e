"""Random benchmark instances following the paper's distribution (arXiv 2205.11719, section 7.1).

Objects are upright boxes and cylinders (50/50). Their footprint widths come from size classes,
small {4, 5} cm, medium {7, 8} cm and large {10, 11} cm (a box draws its x and its y width
independently from its class, a cylinder its diameter), and their heights from {9, 12, 15} cm.
A difficulty level fixes the class mix: level 1 (easy) all small, level 2 60/30/10 %
small/medium/large, level 3 (hard) 25/50/25 %. The mix is applied as exact per-instance quotas
(largest remainder, ties to the smaller class), which is how the paper's own files are built
(an 11-2 instance holds 7 small, 3 medium and 1 large object).

Every object stands 1 mm above the floor (``position z = height / 2 + 0.001``, as in the paper's
file), its footprint inside the placement region (x in [0, 0.26] m, |y| <= 0.37 m for the paper's
shelf), at least 1.5 cm from every other object. Object 0 is placed in the shadow of object 1 as
seen from the camera, so that it starts fully hidden; this is first checked analytically (its image
outline lies inside object 1's) and then verified by rendering the scene with
:class:`sims.world.World`. Generation is deterministic given a seed and bounded: every sampling loop
has a maximum number of attempts, and :class:`GenerationError` is raised when they run out.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from sims.instances import (
    DEFAULT_TIMEOUTS_S,
    CameraSpec,
    Instance,
    InstanceSet,
    ObjectSpec,
    ShelfSpec,
    check_scene,
    object_bounds,
    object_distance,
)
from sims.occluders import extent_along, occludes

#: Size classes: name -> the footprint widths (box x and y, cylinder diameter) it draws from, metres.
SIZE_CLASSES: dict[str, tuple[float, ...]] = {
    "small": (0.04, 0.05),
    "medium": (0.07, 0.08),
    "large": (0.10, 0.11),
}
CLASS_NAMES: tuple[str, ...] = tuple(SIZE_CLASSES)
#: Object heights, metres.
HEIGHTS_M: tuple[float, ...] = (0.09, 0.12, 0.15)
#: Difficulty level -> fractions of small, medium and large objects.
LEVEL_FRACTIONS: dict[int, tuple[float, float, float]] = {
    1: (1.0, 0.0, 0.0),
    2: (0.6, 0.3, 0.1),
    3: (0.25, 0.5, 0.25),
}
SHAPES: tuple[str, ...] = ("box", "cylinder")
#: The paper's nine scenarios ``"n-k"``: n objects at level k.
SCENARIOS: tuple[str, ...] = ("5-1", "5-2", "5-3", "8-1", "8-2", "8-3", "11-1", "11-2", "11-3")
#: Minimum clearance between two objects, metres.
MIN_GAP_M = 0.015
#: Height of every object's bottom above the floor, metres.
FLOOR_CLEARANCE_M = 0.001
#: Positions are rounded to this many decimals (10 micrometres), like the paper's file.
POSITION_DECIMALS = 5
#: Placement region margins for a shelf other than the paper's: back wall and side walls, metres.
REGION_BACK_MARGIN_M = 0.04
REGION_SIDE_MARGIN_M = 0.03
#: Occluder-hidden object pairs tried per instance attempt.
_PAIRS_PER_ATTEMPT = 4
#: The hidden object's centre lies at most this far beyond the occluder's (along the viewing
#: direction) and at most this far to the side, metres.
_SHADOW_DEPTH_M = 0.20
_SHADOW_SIDE_M = 0.03


class GenerationError(RuntimeError):
    """No instance satisfying the constraints was found within the attempt bounds.

    Attributes:
      scenario: ``"n-k"`` of the instance being generated.
      name: the instance's name.
      reason: what failed (on the last attempt, or the infeasibility found up front).
    """

    def __init__(self, message: str, *, scenario: str, name: str, reason: str):
        super().__init__(f"scenario {scenario}, instance {name!r}: {message}")
        self.scenario = scenario
        self.name = name
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class PlacementRegion:
    """The axis-aligned floor rectangle that must hold every object's footprint, metres.

    Attributes:
      low: (x, y) lower corner.
      high: (x, y) upper corner.
    """

    low: tuple[float, float] = (0.0, -0.37)
    high: tuple[float, float] = (0.26, 0.37)

    @classmethod
    def for_shelf(cls, shelf: ShelfSpec) -> PlacementRegion:
        """The paper's region for its shelf; otherwise the interior less 4 cm at the back and
        3 cm at each side."""
        if tuple(shelf.inner_size) == tuple(ShelfSpec().inner_size):
            return cls()
        depth, width, _ = shelf.inner_size
        x_hi = max(depth - REGION_BACK_MARGIN_M, 0.0)
        y_hi = max(width / 2 - REGION_SIDE_MARGIN_M, 0.0)
        return cls(low=(0.0, -y_hi), high=(x_hi, y_hi))

    @property
    def area_m2(self) -> float:
        return (self.high[0] - self.low[0]) * (self.high[1] - self.low[1])

    def contains(self, obj: ObjectSpec) -> bool:
        """Whether the object's footprint lies inside the region (within 1 micrometre)."""
        lo, hi = object_bounds(obj)
        tol = 1e-6
        return bool(
            lo[0] >= self.low[0] - tol
            and lo[1] >= self.low[1] - tol
            and hi[0] <= self.high[0] + tol
            and hi[1] <= self.high[1] + tol
        )


# ----------------------------------------------------------------------------- drawing objects


def class_counts(n_objects: int, fractions: Sequence[float]) -> tuple[int, ...]:
    """Per-class object counts for ``n_objects`` by the largest-remainder rule.

    Ties in the remainders go to the smaller class, so 5 objects at 60/30/10 % give (3, 2, 0)
    and 11 objects at 25/50/25 % give (3, 5, 3), as in the paper's file.
    """
    f = np.asarray(fractions, dtype=float)
    if f.ndim != 1 or len(f) != len(CLASS_NAMES) or np.any(~np.isfinite(f)) or np.any(f < 0) or f.sum() <= 0:
        raise ValueError(f"class fractions must be {len(CLASS_NAMES)} non-negative numbers, got {fractions!r}")
    quota = n_objects * f / f.sum()
    counts = np.floor(quota + 1e-9).astype(int)
    remainder = quota - counts
    # Stable sort: equal remainders keep class order (smaller class first).
    for k in np.argsort(-np.round(remainder, 9), kind="stable")[: n_objects - counts.sum()]:
        counts[k] += 1
    return tuple(int(c) for c in counts)


def size_class(obj: ObjectSpec) -> str | None:
    """The size class whose widths an object's footprint is drawn from, or None if none fits."""
    widths = obj.size[:2] if obj.shape == "box" else (2 * obj.radius, 2 * obj.radius)
    for name, allowed in SIZE_CLASSES.items():
        if all(any(abs(w - a) < 1e-9 for a in allowed) for w in widths):
            return name
    return None


def sample_objects(
    rng: np.random.Generator,
    n_objects: int,
    level: int,
    *,
    class_fractions: Sequence[float] | None = None,
    yaw_range_rad: float = 0.0,
) -> list[ObjectSpec]:
    """Draw the shapes and sizes of one instance's objects (all at the origin of the floor).

    Args:
      rng: the random source.
      n_objects: how many objects.
      level: difficulty 1, 2 or 3 (selects the class mix).
      class_fractions: (small, medium, large) fractions overriding the level's mix.
      yaw_range_rad: boxes get a yaw drawn uniformly from [-yaw_range_rad, yaw_range_rad]
        (0: axis-aligned, like the paper's file); cylinders keep yaw 0.

    Returns:
      ``n_objects`` objects ordered small, then medium, then large, each at
      ``(0, 0, height / 2 + FLOOR_CLEARANCE_M)``.
    """
    fractions = LEVEL_FRACTIONS[level] if class_fractions is None else class_fractions
    objects = []
    for name, count in zip(CLASS_NAMES, class_counts(n_objects, fractions)):
        widths = SIZE_CLASSES[name]
        for _ in range(count):
            shape = SHAPES[int(rng.integers(len(SHAPES)))]
            height = float(HEIGHTS_M[int(rng.integers(len(HEIGHTS_M)))])
            position = (0.0, 0.0, round(height / 2 + FLOOR_CLEARANCE_M, 9))
            if shape == "box":
                x, y = (float(widths[int(i)]) for i in rng.integers(len(widths), size=2))
                yaw = float(rng.uniform(-yaw_range_rad, yaw_range_rad)) if yaw_range_rad > 0 else 0.0
                objects.append(ObjectSpec("box", position, yaw, size=(x, y, height)))
            else:
                diameter = float(widths[int(rng.integers(len(widths)))])
                objects.append(ObjectSpec("cylinder", position, 0.0, radius=diameter / 2, height=height))
    return objects


def _dilated_area_m2(obj: ObjectSpec, pad_m: float) -> float:
    """Area of the footprint grown by ``pad_m`` in every direction, m^2."""
    if obj.shape == "box":
        x, y = obj.size[0], obj.size[1]
        return x * y + 2 * pad_m * (x + y) + math.pi * pad_m**2
    return math.pi * (obj.radius + pad_m) ** 2


def area_shortfall_m2(objects: Sequence[ObjectSpec], region: PlacementRegion, min_gap_m: float) -> float:
    """How much the objects' footprints, grown by half the gap, exceed the grown region, m^2.

    Objects at least ``min_gap_m`` apart have disjoint footprints once each is grown by
    ``min_gap_m / 2``, and those lie in the region grown by the same amount; a positive result
    therefore proves the objects cannot all be placed.
    """
    pad = min_gap_m / 2
    dx, dy = region.high[0] - region.low[0], region.high[1] - region.low[1]
    available = dx * dy + 2 * pad * (dx + dy) + math.pi * pad**2
    return sum(_dilated_area_m2(o, pad) for o in objects) - available


# ----------------------------------------------------------------------------- placement


def _at(obj: ObjectSpec, xy: Sequence[float]) -> ObjectSpec:
    """The object moved to floor position ``xy`` (rounded to POSITION_DECIMALS), keeping its z."""
    x, y = (round(float(v), POSITION_DECIMALS) + 0.0 for v in xy)
    return dataclasses.replace(obj, position=(x, y, obj.position[2]))


def _half_extents(obj: ObjectSpec) -> np.ndarray:
    """(2,) half widths of the footprint's axis-aligned bounds, metres."""
    lo, hi = object_bounds(_at(obj, (0.0, 0.0)))
    return (hi[:2] - lo[:2]) / 2


def _sample_xy(rng: np.random.Generator, obj: ObjectSpec, region: PlacementRegion) -> np.ndarray | None:
    """A uniform floor position keeping the footprint inside the region, or None if it cannot fit."""
    half = _half_extents(obj)
    lo = np.asarray(region.low) + half
    hi = np.asarray(region.high) - half
    if np.any(lo > hi):
        return None
    return rng.uniform(lo, hi)


class _Clearance:
    """Objects placed so far, for fast minimum-gap tests (bounding circles, then exact)."""

    def __init__(self, min_gap_m: float):
        self.min_gap_m = min_gap_m
        self.objects: list[ObjectSpec] = []
        self._centres = np.zeros((0, 2))
        self._radii = np.zeros(0)

    def add(self, obj: ObjectSpec) -> None:
        self.objects.append(obj)
        self._centres = np.vstack([self._centres, obj.position[:2]])
        self._radii = np.append(self._radii, obj.footprint_radius())

    def clear_of_all(self, obj: ObjectSpec) -> bool:
        """Whether ``obj`` is at least ``min_gap_m`` from every placed object."""
        if not self.objects:
            return True
        far = np.linalg.norm(self._centres - obj.position[:2], axis=1) - self._radii - obj.footprint_radius()
        for k in np.flatnonzero(far < self.min_gap_m):
            if object_distance(obj, self.objects[k]) < self.min_gap_m:
                return False
        return True


def _place_hidden_pair(
    rng: np.random.Generator,
    back: ObjectSpec,
    front: ObjectSpec,
    region: PlacementRegion,
    camera: CameraSpec,
    min_gap_m: float,
    attempts: int,
) -> tuple[ObjectSpec, ObjectSpec] | None:
    """Place ``front`` anywhere and ``back`` in its shadow; None after ``attempts`` failures."""
    cam_xy = np.asarray(camera.position[:2], dtype=float)
    for _ in range(attempts):
        xy_front = _sample_xy(rng, front, region)
        if xy_front is None:
            return None
        f = _at(front, xy_front)
        d = np.asarray(f.position[:2]) - cam_xy
        d /= np.linalg.norm(d)
        side = np.array([-d[1], d[0]])
        # Start just behind the front object's footprint along d.
        hi_f = extent_along(f, d)[1]
        lo_b = extent_along(_at(back, (0.0, 0.0)), d)[0]
        t0 = (hi_f - float(np.dot(f.position[:2], d))) - lo_b + min_gap_m
        t = rng.uniform(t0, t0 + _SHADOW_DEPTH_M)
        s = rng.uniform(-_SHADOW_SIDE_M, _SHADOW_SIDE_M)
        b = _at(back, np.asarray(f.position[:2]) + t * d + s * side)
        if not region.contains(b) or object_distance(b, f) < min_gap_m:
            continue
        if occludes(f, b, camera):
            return b, f
    return None


def _hideable_pairs(rng: np.random.Generator, objects: Sequence[ObjectSpec]) -> list[tuple[int, int]]:
    """(hidden, occluder) index pairs worth trying, in random order: the occluder is taller."""
    pairs = [
        (a, b)
        for a in range(len(objects))
        for b in range(len(objects))
        if a != b and objects[a].half_height < objects[b].half_height - 1e-9
    ]
    order = rng.permutation(len(pairs))
    return [pairs[int(k)] for k in order]


def _place_others(
    rng: np.random.Generator,
    drawn: Sequence[ObjectSpec],
    indices: Sequence[int],
    placed: Sequence[ObjectSpec],
    region: PlacementRegion,
    min_gap_m: float,
    attempts: int,
) -> tuple[dict[int, ObjectSpec], str]:
    """Place ``drawn[i]`` for i in ``indices`` uniformly in the region, clear of ``placed`` and of
    each other, largest footprints first (they are the hardest to fit).

    Returns:
      index -> placed object, and "" on success or what failed.
    """
    clearance = _Clearance(min_gap_m)
    for obj in placed:
        clearance.add(obj)
    out: dict[int, ObjectSpec] = {}
    for i in sorted(indices, key=lambda i: -_dilated_area_m2(drawn[i], 0.0)):
        for _ in range(attempts):
            xy = _sample_xy(rng, drawn[i], region)
            if xy is None:
                break
            candidate = _at(drawn[i], xy)
            if clearance.clear_of_all(candidate):
                out[i] = candidate
                clearance.add(candidate)
                break
        if i not in out:
            return out, (
                f"could not place a {size_class(drawn[i])} {drawn[i].shape} in {attempts} samples "
                f"after placing {len(out) + len(placed)} of {len(drawn)} objects"
            )
    return out, ""


def hidden_by_rendering(instance: Instance, shelf: ShelfSpec, camera: CameraSpec) -> list[int]:
    """The objects that show no pixel when the scene is rendered (robot at home)."""
    from sims.world import World

    world = World(instance, shelf, camera)
    try:
        return world.truth.hidden_objects()
    finally:
        world.close()


def as_generator(rng_or_seed: np.random.Generator | np.random.SeedSequence | int) -> np.random.Generator:
    """A numpy Generator: the one given, or one seeded by a SeedSequence or an int. TypeError otherwise."""
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    if isinstance(rng_or_seed, (np.random.SeedSequence, int, np.integer)) and not isinstance(rng_or_seed, bool):
        return np.random.default_rng(rng_or_seed)
    raise TypeError(f"expected a numpy Generator, SeedSequence or int seed, got {type(rng_or_seed).__name__}")


def check_instance_arguments(n_objects, **attempt_bounds) -> None:
    """Raise ValueError unless ``n_objects`` is an integer of at least 2 (object 0 hides behind object 1) and each
    attempt bound (name = value) is at least 1."""
    if isinstance(n_objects, bool) or not isinstance(n_objects, (int, np.integer)) or n_objects < 2:
        raise ValueError(f"n_objects must be an integer >= 2 (object 0 hides behind object 1), got {n_objects!r}")
    for label, value in attempt_bounds.items():
        if value < 1:
            raise ValueError(f"{label} must be >= 1, got {value!r}")


def generate_instance(
    rng_or_seed: np.random.Generator | np.random.SeedSequence | int,
    n_objects: int,
    level: int,
    name: str | None = None,
    shelf: ShelfSpec | None = None,
    camera: CameraSpec | None = None,
    *,
    class_fractions: Sequence[float] | None = None,
    yaw_range_rad: float = 0.0,
    min_gap_m: float = MIN_GAP_M,
    region: PlacementRegion | None = None,
    max_object_attempts: int = 500,
    max_pair_attempts: int = 200,
    max_instance_attempts: int = 30,
    extra: dict | None = None,
) -> Instance:
    """Generate one instance whose object 0 starts fully hidden behind object 1.

    Args:
      rng_or_seed: a numpy Generator (advanced in place) or a seed.
      n_objects: number of objects (at least 2).
      level: difficulty 1, 2 or 3; sets the size-class mix (see :data:`LEVEL_FRACTIONS`).
      name: the instance's name (default ``"n-k"``).
      shelf, camera: the scene (defaults: the paper's).
      class_fractions: (small, medium, large) fractions overriding the level's mix.
      yaw_range_rad: boxes' yaw is drawn from [-yaw_range_rad, yaw_range_rad], radians (default 0).
      min_gap_m: minimum clearance between objects, metres.
      region: where footprints may go (default: :meth:`PlacementRegion.for_shelf`).
      max_object_attempts: position samples per object before the instance attempt is abandoned.
      max_pair_attempts: position samples per (hidden, occluder) pair tried.
      max_instance_attempts: fresh draws of the whole instance before giving up.
      extra: additional instance keys (``"hidden_object": 0`` is always set).

    Returns:
      an instance that passes ``check_scene(instance, shelf, min_gap_m)`` and whose object 0
      shows no pixel in :class:`sims.world.World`'s camera image.

    Raises:
      GenerationError: no such instance within the attempt bounds, or the objects provably
        cannot fit in the region.
      ValueError: bad arguments.
    """
    shelf = shelf or ShelfSpec()
    camera = camera or CameraSpec()
    region = region or PlacementRegion.for_shelf(shelf)
    scenario = f"{n_objects}-{level}"
    name = name or scenario
    check_instance_arguments(
        n_objects,
        max_object_attempts=max_object_attempts,
        max_pair_attempts=max_pair_attempts,
        max_instance_attempts=max_instance_attempts,
    )
    if class_fractions is None and level not in LEVEL_FRACTIONS:
        raise ValueError(f"level must be one of {sorted(LEVEL_FRACTIONS)}, got {level!r}")
    if not (math.isfinite(yaw_range_rad) and yaw_range_rad >= 0):
        raise ValueError(f"yaw_range_rad must be a finite number >= 0, got {yaw_range_rad!r}")
    rng = as_generator(rng_or_seed)
    lo_s, hi_s = shelf.low, shelf.high
    if (
        region.low[0] < lo_s[0]
        or region.low[1] < lo_s[1]
        or region.high[0] > hi_s[0]
        or region.high[1] > hi_s[1]
        or region.low[0] >= region.high[0]
        or region.low[1] >= region.high[1]
    ):
        raise ValueError(f"placement region {region} is empty or leaves the shelf interior")
    if max(HEIGHTS_M) + FLOOR_CLEARANCE_M > hi_s[2]:
        raise ValueError(f"the shelf interior ({hi_s[2]:.3f} m high) is lower than the tallest object")

    # Up front: even the smallest objects of the requested classes may provably not fit.
    fractions = LEVEL_FRACTIONS[level] if class_fractions is None else class_fractions
    smallest = [
        ObjectSpec("cylinder", (0.0, 0.0, 0.0), radius=SIZE_CLASSES[c][0] / 2, height=HEIGHTS_M[0])
        for c, k in zip(CLASS_NAMES, class_counts(n_objects, fractions))
        for _ in range(k)
    ]
    shortfall = area_shortfall_m2(smallest, region, min_gap_m)
    if shortfall > 0:
        reason = (
            f"{n_objects} objects of class counts {class_counts(n_objects, fractions)} cannot fit "
            f"{min_gap_m * 100:.1f} cm apart in the {region.area_m2:.4f} m^2 placement region "
            f"(area bound exceeded by {shortfall:.4f} m^2 even at the smallest sizes)"
        )
        raise GenerationError(reason, scenario=scenario, name=name, reason=reason)

    reason = "no attempt made"
    for _ in range(max_instance_attempts):
        drawn = sample_objects(rng, n_objects, level, class_fractions=class_fractions, yaw_range_rad=yaw_range_rad)
        shortfall = area_shortfall_m2(drawn, region, min_gap_m)
        if shortfall > 0:
            reason = f"the drawn objects exceed the region's area bound by {shortfall:.4f} m^2"
            continue
        pairs = _hideable_pairs(rng, drawn)[:_PAIRS_PER_ATTEMPT]
        if not pairs:
            reason = "no object is taller than another, so none can hide behind another"
            continue
        placed_pair = None
        for a, b in pairs:
            placed_pair = _place_hidden_pair(rng, drawn[a], drawn[b], region, camera, min_gap_m, max_pair_attempts)
            if placed_pair is not None:
                break
        if placed_pair is None:
            reason = (
                f"no hiding place found for any of {len(pairs)} (hidden, occluder) pairs "
                f"in {max_pair_attempts} samples each"
            )
            continue
        rest_indices = [i for i in range(n_objects) if i not in (a, b)]
        rest, failure = _place_others(rng, drawn, rest_indices, placed_pair, region, min_gap_m, max_object_attempts)
        if failure:
            reason = failure
            continue
        objects = (*placed_pair, *(rest[i] for i in rest_indices))
        instance = Instance(
            name=name, n_objects=n_objects, level=level, objects=objects, extra={**(extra or {}), "hidden_object": 0}
        )
        check_scene(instance, shelf, min_gap_m=min_gap_m)  # by construction; raises on a bug
        if 0 not in hidden_by_rendering(instance, shelf, camera):
            reason = "object 0 was visible in the rendered image"
            continue
        return instance
    raise GenerationError(
        f"no valid instance in {max_instance_attempts} attempts; last failure: {reason}",
        scenario=scenario,
        name=name,
        reason=reason,
    )


def check_set_arguments(seed, scenarios, per_scenario, parse) -> list:
    """The parsed scenarios (``parse`` of each of ``scenarios``, a string or a sequence of them) of an instance set,
    after checking the set's arguments. Raises ValueError: a negative or non-integer seed, a non-positive or
    non-integer ``per_scenario``, a repeated scenario (or what ``parse`` raises)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(per_scenario, bool) or not isinstance(per_scenario, (int, np.integer)) or per_scenario < 1:
        raise ValueError(f"per_scenario must be a positive integer, got {per_scenario!r}")
    if isinstance(scenarios, str):
        scenarios = [scenarios]
    parsed = [parse(s) for s in scenarios]
    if len(set(parsed)) != len(parsed):
        raise ValueError(f"scenarios repeat: {list(scenarios)}")
    return parsed


def parse_scenario(scenario: str) -> tuple[int, int]:
    """``"n-k"`` -> (n objects, level k). Raises ValueError on anything else."""
    parts = str(scenario).split("-")
    try:
        n, k = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"scenario must look like 'n-k' (e.g. '5-1'), got {scenario!r}") from None
    if n < 2 or k not in LEVEL_FRACTIONS:
        raise ValueError(f"scenario {scenario!r}: need n >= 2 objects and a level in {sorted(LEVEL_FRACTIONS)}")
    return n, k


def generate_instance_set(
    seed: int,
    scenarios: Sequence[str] = SCENARIOS,
    per_scenario: int = 10,
    shelf: ShelfSpec | None = None,
    camera: CameraSpec | None = None,
    **options,
) -> InstanceSet:
    """Generate ``per_scenario`` instances of each scenario, named ``"n-k-i"`` (i from 1).

    Instance ``"n-k-i"`` is drawn from its own random stream, seeded by (seed, n, k, i): the same
    seed gives identical instances whatever other scenarios are requested.

    Args:
      seed: a non-negative integer.
      scenarios: ``"n-k"`` strings (default: the paper's nine).
      per_scenario: instances per scenario.
      shelf, camera: the scene (defaults: the paper's).
      **options: passed on to :func:`generate_instance` (e.g. ``yaw_range_rad``).

    Raises:
      GenerationError: an instance could not be generated within the attempt bounds.
      ValueError: bad arguments.
    """
    parsed = check_set_arguments(seed, scenarios, per_scenario, parse_scenario)
    shelf = shelf or ShelfSpec()
    camera = camera or CameraSpec()
    instances = []
    for n, k in parsed:
        for i in range(1, per_scenario + 1):
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), n, k, i]))
            instances.append(
                generate_instance(
                    rng,
                    n,
                    k,
                    f"{n}-{k}-{i}",
                    shelf,
                    camera,
                    extra={"index": i},
                    **options,
                )
            )
    meta = {
        "source": f"sims.generate: seed {int(seed)}, {per_scenario} per scenario, following section 7.1 "
        "of arXiv 2205.11719",
        "units": "metres, radians",
        "generator": {
            "seed": int(seed),
            "scenarios": [f"{n}-{k}" for n, k in parsed],
            "per_scenario": int(per_scenario),
            "min_gap_m": options.get("min_gap_m", MIN_GAP_M),
            "yaw_range_rad": options.get("yaw_range_rad", 0.0),
        },
    }
    timeouts = {k: float(v) for k, v in DEFAULT_TIMEOUTS_S.items()}
    return InstanceSet(shelf=shelf, camera=camera, timeouts_s=timeouts, instances=tuple(instances), meta=meta)
