"""Random benchmark instances of YCB models (the paper's YCB scenes, arXiv 2205.11719, after its prior work).

A scene holds 5, 8 or 11 distinct models of a catalogue of household objects (scenarios ``"ycb-5"``, ``"ycb-8"``,
``"ycb-11"``, level 0; instances ``"ycb-5-1"``, ...), each standing on the floor 1 mm up (``position z = height / 2 +
0.001``), its footprint (its collision hull's top-down projection) inside the placement region of
:class:`sims.generate.PlacementRegion`, at least :data:`sims.generate.MIN_GAP_M` (1.5 cm) from every other one.

The rules (:class:`YcbRules`; lengths in metres):

- candidates: :data:`CANDIDATES`, household objects whose shape suits a suction gripper (cans, boxes, bottles,
  fruit and balls, a mug, cups); a model is kept when it is at least ``min_height_m`` = 7 cm tall, at most
  ``max_height_m`` = 21 cm tall (the belief's object grid is 24 cm tall and starts 1.2 cm under the floor), and its
  footprint is at most ``max_depth_m`` = 16 cm deep along x (the planner assumes a held object is at most 16 cm
  deep) and ``max_width_m`` = 21.5 cm wide along y at every yaw it may be given;
- yaw: a model with a handle (``sims.meshes.HANDLE_YAW``) turns its handle to the back, ``handle_yaw + yaw`` within
  +-15 degrees of 0 (pointing +x, into the shelf); a model that fits the depth and width limits at every yaw gets a
  uniform yaw; one that fits only near yaw 0 gets a yaw uniform within the largest such interval about 0 or about
  pi (the cracker box, which lies on its side 21.3 cm long along y: within +-3.7 degrees);
- no model appears twice in a scene; the models are a uniform draw without replacement;
- object 0 is at most ``max_hidden_height_m`` = 14 cm tall, its centre lies in the back half of the shelf (x beyond
  half the shelf's depth), and object 1 hides it from the camera: a render of the two alone (robot at home) shows
  no pixel of object 0, a render of object 0 alone shows some, and a render of the whole scene shows none.

The models the rules drop from the default candidates (their heights):

- too short (under 7 cm): 007_tuna_fish_can (3.4 cm), 024_bowl (5.5 cm), 056_tennis_ball (6.6 cm),
  077_rubiks_cube (5.8 cm), 065-a_cups (6.2 cm), 065-b_cups (6.4 cm), 065-c_cups (6.7 cm), 065-d_cups (6.9 cm);
- too tall for the 24 cm object grid (over 21 cm): 019_pitcher_base (24.2 cm), 021_bleach_cleanser (25.1 cm),
  022_windex_bottle (27.0 cm).

The catalogue after the rules (19 models): 002_master_chef_can, 003_cracker_box, 004_sugar_box,
005_tomato_soup_can, 006_mustard_bottle, 010_potted_meat_can, 013_apple, 017_orange, 025_mug, 036_wood_block,
053_mini_soccer_ball, 054_softball, 055_baseball, 065-e_cups to 065-j_cups. The master chef can (14.02 cm) is too tall
to be object 0.

Placing object 0 behind object 1 first tests the two collision hulls' image outlines (object 0's outline at least
:data:`HIDDEN_MARGIN_PX` inside object 1's), a cheap filter that is no proof for a non-convex front object (a mug's
handle, a bottle's neck), and then renders the pair with :class:`sims.world.World`. Generation is deterministic given
a seed (on one machine's renderer) and bounded: every sampling loop has a maximum number of attempts, and
:class:`sims.generate.GenerationError` names the scenario and the reason when they run out.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import numpy as np

from sims.generate import (
    FLOOR_CLEARANCE_M,
    MIN_GAP_M,
    POSITION_DECIMALS,
    GenerationError,
    PlacementRegion,
    as_generator,
    check_instance_arguments,
    check_set_arguments,
    hidden_by_rendering,
)
from sims.instances import CameraSpec, Instance, InstanceSet, ObjectSpec, ShelfSpec, check_scene, object_distance
from sims.meshes import YCB_PREFIX, MeshShape, load_mesh
from sims.occluders import image_outline, inside_with_margin

#: The default candidate models (``sims.meshes`` names), before the rules.
CANDIDATES: tuple[str, ...] = (
    "002_master_chef_can",
    "003_cracker_box",
    "004_sugar_box",
    "005_tomato_soup_can",
    "006_mustard_bottle",
    "007_tuna_fish_can",
    "010_potted_meat_can",
    "013_apple",
    "017_orange",
    "019_pitcher_base",
    "021_bleach_cleanser",
    "022_windex_bottle",
    "024_bowl",
    "025_mug",
    "036_wood_block",
    "053_mini_soccer_ball",
    "054_softball",
    "055_baseball",
    "056_tennis_ball",
    "077_rubiks_cube",
    *(f"065-{c}_cups" for c in "abcdefghij"),
)
#: The YCB scenarios ``"ycb-n"`` (n objects, level 0).
YCB_SCENARIOS: tuple[str, ...] = ("ycb-5", "ycb-8", "ycb-11")
#: Trial timeouts, seconds: the paper's hardest-level ones for 5, 8 and 11 objects (it gives none for YCB scenes).
YCB_TIMEOUTS_S: dict[str, float] = {"ycb-5": 250.0, "ycb-8": 450.0, "ycb-11": 700.0}
#: Object 0's hull outline lies this far inside object 1's in the analytic filter, pixels.
HIDDEN_MARGIN_PX = 1.0
#: Yaws are rounded to this many decimals (radians).
YAW_DECIMALS = 6
#: Step of the yaw grids on which the depth and width limits are checked, radians (0.1 degree).
_YAW_STEP_RAD = math.radians(0.1)
#: (hidden, occluder) model pairs tried per instance attempt, and renders of candidate pairs per model pair.
_PAIRS_PER_ATTEMPT = 6
_RENDERS_PER_PAIR = 3
#: Object 1's centre lies at most this much farther from object 0's (along the viewing direction) than the least
#: distance that keeps the gap, and at most this far to the side, metres.
_SHADOW_DEPTH_M = 0.08
_SHADOW_SIDE_M = 0.04
#: Yaw samples per object placement before the sample is abandoned.
_YAW_SAMPLES = 16


@dataclasses.dataclass(frozen=True)
class YcbRules:
    """Which models a scene may hold and how object 0 is chosen (metres, radians).

    Attributes:
      min_height_m: models shorter than this are dropped (the paper's 7 cm).
      max_height_m: taller models are dropped (the belief's 24 cm object grid starts 1.2 cm under the floor).
      max_depth_m: the footprint's extent along x at the object's yaw, at most (a held object is at most 16 cm deep).
      max_width_m: the footprint's extent along y at the object's yaw, at most.
      max_hidden_height_m: object 0 is at most this tall.
      handle_tolerance_rad: a handle points within this of +x.
    """

    min_height_m: float = 0.07
    max_height_m: float = 0.21
    max_depth_m: float = 0.16
    max_width_m: float = 0.215
    max_hidden_height_m: float = 0.14
    handle_tolerance_rad: float = math.radians(15.0)


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """One catalogue model and the yaws it may take.

    Attributes:
      shape: its :class:`sims.meshes.MeshShape`.
      yaw_centres: the yaw is one of these plus a uniform offset in [-yaw_half_range, yaw_half_range], radians.
      yaw_half_range: see ``yaw_centres``; pi for a uniform yaw.
    """

    shape: MeshShape
    yaw_centres: tuple[float, ...]
    yaw_half_range: float

    @property
    def name(self) -> str:
        return self.shape.name

    @property
    def height(self) -> float:
        return self.shape.height

    def spec(self, xy: Sequence[float], yaw: float) -> ObjectSpec:
        """The model standing 1 mm above the floor at ``xy`` (2,) metres (rounded), yaw radians."""
        x, y = (round(float(v), POSITION_DECIMALS) + 0.0 for v in xy)
        z = round(self.height / 2 + FLOOR_CLEARANCE_M, 6)
        return ObjectSpec("mesh", (x, y, z), float(yaw), mesh=self.shape.ref)


def wrap_angle(a: float) -> float:
    """The angle in [-pi, pi), radians."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def rotated_footprint(shape: MeshShape, yaw: float) -> np.ndarray:
    """(k, 2) the model's footprint turned by ``yaw`` about its centre, metres."""
    c, s = math.cos(yaw), math.sin(yaw)
    return shape.footprint() @ np.array([[c, s], [-s, c]])


def footprint_extents(shape: MeshShape, yaws: np.ndarray) -> np.ndarray:
    """(m, 2) the footprint's extents along x (depth) and y (width) at each of the yaws (m,) radians, metres."""
    fp = shape.footprint()
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    x = fp[None, :, 0] * c - fp[None, :, 1] * s
    y = fp[None, :, 0] * s + fp[None, :, 1] * c
    return np.stack([x.max(1) - x.min(1), y.max(1) - y.min(1)], axis=1)


def limit_violation(shape: MeshShape, yaw: float, rules: YcbRules = YcbRules()) -> str:
    """What of the depth and width limits the model breaks at ``yaw`` (radians), or "" when it fits."""
    depth, width = footprint_extents(shape, np.array([yaw]))[0]
    if depth > rules.max_depth_m + 1e-9:
        return f"{depth * 100:.1f} cm deep along x > {rules.max_depth_m * 100:.1f} cm"
    if width > rules.max_width_m + 1e-9:
        return f"{width * 100:.1f} cm wide along y > {rules.max_width_m * 100:.1f} cm"
    return ""


def _fits(shape: MeshShape, yaws: np.ndarray, rules: YcbRules) -> np.ndarray:
    """(m,) bool: the model fits the depth and width limits at each yaw (m,) radians."""
    ext = footprint_extents(shape, yaws)
    return (ext[:, 0] <= rules.max_depth_m + 1e-9) & (ext[:, 1] <= rules.max_width_m + 1e-9)


def _yaw_rule(shape: MeshShape, rules: YcbRules) -> tuple[tuple[float, ...], float, str]:
    """(yaw centres, half range, "") of a model, or (..., why it fits at no yaw it may take)."""
    if shape.handle_yaw is not None:
        centre, half = wrap_angle(-shape.handle_yaw), rules.handle_tolerance_rad
        yaws = np.linspace(centre - half, centre + half, int(2 * half / _YAW_STEP_RAD) + 2)
        bad = np.flatnonzero(~_fits(shape, yaws, rules))
        if len(bad):
            return (centre,), half, f"with its handle to the back it is {limit_violation(shape, yaws[bad[0]], rules)}"
        return (centre,), half, ""
    if why := limit_violation(shape, 0.0, rules):
        return (0.0,), 0.0, f"at yaw 0 it is {why}"
    # The footprint's extents are pi-periodic: grow [-delta, delta] about 0 while both limits hold.
    a = np.arange(1, int(round(math.pi / 2 / _YAW_STEP_RAD)) + 1) * _YAW_STEP_RAD
    ok = _fits(shape, a, rules) & _fits(shape, -a, rules)
    if ok.all():
        return (0.0,), math.pi, ""
    return (0.0, math.pi), float(np.argmin(ok)) * _YAW_STEP_RAD, ""


def catalogue(candidates: Sequence[str] = CANDIDATES, rules: YcbRules = YcbRules()) -> tuple[tuple, tuple]:
    """The candidates the rules keep and the ones they drop.

    Args:
      candidates: model names (``sims.meshes.ycb_names()``), without the ``"ycb:"`` prefix.
      rules: the limits.

    Returns:
      (models, dropped): the kept :class:`Model` s in the candidates' order, and ``(name, reason)`` pairs.

    Raises:
      sims.meshes.MeshError: an unknown model name.
    """
    return _catalogue(tuple(candidates), rules)


@functools.lru_cache(maxsize=8)
def _catalogue(candidates: tuple[str, ...], rules: YcbRules) -> tuple[tuple, tuple]:
    models, dropped = [], []
    for name in candidates:
        shape = load_mesh(YCB_PREFIX + name)
        h = shape.height
        if h < rules.min_height_m:
            dropped.append((name, f"too short: {h * 100:.1f} cm < {rules.min_height_m * 100:.1f} cm"))
            continue
        if h > rules.max_height_m:
            dropped.append(
                (name, f"too tall for the object grid: {h * 100:.1f} cm > {rules.max_height_m * 100:.1f} cm")
            )
            continue
        centres, half, why = _yaw_rule(shape, rules)
        if why:
            dropped.append((name, f"does not fit the robot: {why}"))
            continue
        models.append(Model(shape, centres, half))
    return tuple(models), tuple(dropped)


def sample_yaw(rng: np.random.Generator, model: Model, rules: YcbRules = YcbRules()) -> float | None:
    """A yaw by the model's rule at which it fits the limits (rounded to YAW_DECIMALS), radians; None if
    :data:`_YAW_SAMPLES` draws all break a limit (the catalogue's grid check makes that all but impossible)."""
    for _ in range(_YAW_SAMPLES):
        centre = model.yaw_centres[int(rng.integers(len(model.yaw_centres)))]
        yaw = round(wrap_angle(centre + rng.uniform(-model.yaw_half_range, model.yaw_half_range)), YAW_DECIMALS)
        if not limit_violation(model.shape, yaw, rules):
            return yaw + 0.0
    return None


def _sample_xy(rng, fp: np.ndarray, region: PlacementRegion, x_min: float = -math.inf) -> np.ndarray | None:
    """(2,) a uniform centre keeping the turned footprint ``fp`` (k, 2) inside the region, and the centre's x above
    ``x_min``; None when it cannot fit."""
    lo = np.maximum(np.asarray(region.low) - fp.min(0), [x_min, -math.inf])
    hi = np.asarray(region.high) - fp.max(0)
    if np.any(lo >= hi):
        return None
    return rng.uniform(lo, hi)


def _clear(obj: ObjectSpec, placed: Sequence[ObjectSpec], min_gap_m: float) -> bool:
    """Whether ``obj`` is at least ``min_gap_m`` from every placed object (bounding circles first, then exact)."""
    r = obj.footprint_radius()
    for other in placed:
        far = math.dist(obj.position[:2], other.position[:2]) - r - other.footprint_radius()
        if far < min_gap_m and object_distance(obj, other) < min_gap_m:
            return False
    return True


def hull_hides(front: ObjectSpec, back: ObjectSpec, camera: CameraSpec, margin_px: float = HIDDEN_MARGIN_PX) -> bool:
    """Whether ``back``'s hull outline lies at least ``margin_px`` pixels inside ``front``'s in the image: the
    analytic filter before a render (sufficient for a convex front object up to its hull's 1.7 mm tolerance)."""
    pixel = 2 * math.tan(math.radians(camera.fovy_deg) / 2) / camera.height
    outline_back = image_outline(back, camera, outer=True)
    return inside_with_margin(outline_back, image_outline(front, camera, outer=True), margin_px * pixel)


def _render_hidden(objects: Sequence[ObjectSpec], shelf: ShelfSpec, camera: CameraSpec) -> bool:
    """Whether object 0 of ``objects`` shows no pixel when they alone are rendered (robot at home)."""
    instance = Instance(name="render", n_objects=len(objects), level=0, objects=tuple(objects))
    return 0 in hidden_by_rendering(instance, shelf, camera)


def _place_hidden_pair(rng, back: Model, front: Model, ctx: dict, counts: dict) -> tuple | None:
    """Object 0 (``back``) in the back half and object 1 (``front``) between it and the camera, hiding it in a
    render of the two; None after ``max_pair_attempts`` samples or :data:`_RENDERS_PER_PAIR` renders."""
    region, camera, rules, gap = ctx["region"], ctx["camera"], ctx["rules"], ctx["min_gap_m"]
    cam_xy = np.asarray(camera.position[:2], dtype=float)
    renders = 0
    for _ in range(ctx["max_pair_attempts"]):
        yaw_b, yaw_f = sample_yaw(rng, back, rules), sample_yaw(rng, front, rules)
        if yaw_b is None or yaw_f is None:
            continue
        fp_b, fp_f = rotated_footprint(back.shape, yaw_b), rotated_footprint(front.shape, yaw_f)
        xy_b = _sample_xy(rng, fp_b, region, x_min=ctx["shelf"].inner_size[0] / 2 + 1e-5)
        if xy_b is None:
            return None
        d = xy_b - cam_xy
        d /= np.linalg.norm(d)
        side = np.array([-d[1], d[0]])
        t0 = float(np.max(fp_f @ d) - np.min(fp_b @ d)) + gap
        xy_f = xy_b - rng.uniform(t0, t0 + _SHADOW_DEPTH_M) * d + rng.uniform(-_SHADOW_SIDE_M, _SHADOW_SIDE_M) * side
        b, f = back.spec(xy_b, yaw_b), front.spec(xy_f, yaw_f)
        if b.position[0] <= ctx["shelf"].inner_size[0] / 2 or not (region.contains(b) and region.contains(f)):
            continue
        if object_distance(b, f) < gap or not hull_hides(f, b, camera):
            continue
        renders += 1
        counts["renders"] += 1
        if _render_hidden((b, f), ctx["shelf"], camera):
            return b, f
        if renders >= _RENDERS_PER_PAIR:
            return None
    return None


def _steiner_area_m2(shape: MeshShape, pad_m: float) -> float:
    """Area of the footprint grown by ``pad_m``, m^2 (a convex polygon's area + perimeter * pad + pi pad^2)."""
    p = shape.footprint()
    q = np.roll(p, -1, axis=0)
    area = 0.5 * float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]))
    return area + float(np.sum(np.linalg.norm(q - p, axis=1))) * pad_m + math.pi * pad_m**2


def _area_shortfall_m2(models: Sequence[Model], region: PlacementRegion, min_gap_m: float) -> float:
    """How much the footprints grown by half the gap exceed the grown region, m^2 (positive: cannot all fit)."""
    pad = min_gap_m / 2
    dx, dy = region.high[0] - region.low[0], region.high[1] - region.low[1]
    available = dx * dy + 2 * pad * (dx + dy) + math.pi * pad**2
    return sum(_steiner_area_m2(m.shape, pad) for m in models) - available


def _hideable_pairs(models: Sequence[Model], rules: YcbRules) -> list[tuple[int, int]]:
    """(hidden, occluder) index pairs: the hidden one at most ``max_hidden_height_m`` tall, the other taller."""
    return [
        (a, b)
        for a in range(len(models))
        for b in range(len(models))
        if a != b and models[a].height <= rules.max_hidden_height_m and models[b].height > models[a].height
    ]


def ycb_timeout_s(n_objects: int) -> float:
    """The trial timeout of a ``"ycb-n"`` scenario, seconds: :data:`YCB_TIMEOUTS_S`, else that of the nearest of 5,
    8 and 11 objects at or above n (11's beyond)."""
    for n in (5, 8, 11):
        if n_objects <= n:
            return YCB_TIMEOUTS_S[f"ycb-{n}"]
    return YCB_TIMEOUTS_S["ycb-11"]


def generate_ycb_instance(
    rng_or_seed: np.random.Generator | np.random.SeedSequence | int,
    n_objects: int,
    name: str | None = None,
    shelf: ShelfSpec | None = None,
    camera: CameraSpec | None = None,
    *,
    candidates: Sequence[str] = CANDIDATES,
    rules: YcbRules = YcbRules(),
    min_gap_m: float = MIN_GAP_M,
    region: PlacementRegion | None = None,
    max_object_attempts: int = 500,
    max_pair_attempts: int = 300,
    max_instance_attempts: int = 40,
    extra: dict | None = None,
    stats: dict | None = None,
) -> Instance:
    """Generate one YCB scene of ``n_objects`` distinct models whose object 0 starts hidden behind object 1.

    Args:
      rng_or_seed: a numpy Generator (advanced in place) or a seed.
      n_objects: number of objects (at least 2).
      name: the instance's name (default ``"ycb-n"``).
      shelf, camera: the scene (defaults: the paper's).
      candidates: model names before the rules (default :data:`CANDIDATES`).
      rules: the limits (:class:`YcbRules`).
      min_gap_m: minimum clearance between objects, metres.
      region: where footprints may go (default: :meth:`PlacementRegion.for_shelf`).
      max_object_attempts: position samples per object before the instance attempt is abandoned.
      max_pair_attempts: position samples per (hidden, occluder) model pair.
      max_instance_attempts: fresh draws of the scene's models before giving up.
      extra: additional instance keys (``"hidden_object": 0`` is always set).
      stats: a dict that receives ``attempts`` (model draws used), ``renders`` (pair renders) and ``failures`` (why
        each earlier attempt failed), if given.

    Returns:
      an instance of scenario ``"ycb-n"``, level 0, that passes ``check_scene(instance, shelf, min_gap_m)``.

    Raises:
      GenerationError: too few models, no possible object 0, the footprints provably cannot fit, or no scene within
        the attempt bounds.
      ValueError: bad arguments.
    """
    shelf = shelf or ShelfSpec()
    camera = camera or CameraSpec()
    region = region or PlacementRegion.for_shelf(shelf)
    scenario = f"ycb-{n_objects}"
    name = name or scenario
    check_instance_arguments(
        n_objects,
        max_object_attempts=max_object_attempts,
        max_pair_attempts=max_pair_attempts,
        max_instance_attempts=max_instance_attempts,
    )
    rng = as_generator(rng_or_seed)
    models, _ = catalogue(tuple(candidates), rules)

    def fail(reason: str, message: str | None = None) -> GenerationError:
        return GenerationError(message or reason, scenario=scenario, name=name, reason=reason)

    if len(models) < n_objects:
        raise fail(
            f"the catalogue holds {len(models)} models after the rules and no model may appear twice, "
            f"so it cannot fill {n_objects} objects"
        )
    if not _hideable_pairs(models, rules):
        raise fail(f"no model at most {rules.max_hidden_height_m * 100:.0f} cm tall has a taller one to hide behind")
    smallest = sorted(models, key=lambda m: _steiner_area_m2(m.shape, 0.0))[:n_objects]
    if (shortfall := _area_shortfall_m2(smallest, region, min_gap_m)) > 0:
        raise fail(
            f"even the {n_objects} smallest footprints cannot fit {min_gap_m * 100:.1f} cm apart in the "
            f"{region.area_m2:.4f} m^2 placement region (area bound exceeded by {shortfall:.4f} m^2)"
        )

    ctx = {"region": region, "camera": camera, "shelf": shelf, "rules": rules, "min_gap_m": min_gap_m}
    ctx["max_pair_attempts"] = max_pair_attempts
    counts: dict = {"attempts": 0, "renders": 0, "failures": []}
    reason = "no attempt made"
    for attempt in range(max_instance_attempts):
        if attempt:
            counts["failures"].append(reason)
        counts["attempts"] += 1
        drawn = [models[int(k)] for k in rng.choice(len(models), size=n_objects, replace=False)]
        if (shortfall := _area_shortfall_m2(drawn, region, min_gap_m)) > 0:
            reason = f"the drawn models exceed the region's area bound by {shortfall:.4f} m^2"
            continue
        pairs = _hideable_pairs(drawn, rules)
        pairs = [pairs[int(k)] for k in rng.permutation(len(pairs))[:_PAIRS_PER_ATTEMPT]]
        if not pairs:
            reason = f"no drawn model at most {rules.max_hidden_height_m * 100:.0f} cm tall has a taller one"
            continue
        pair = None
        for a, b in pairs:
            if (pair := _place_hidden_pair(rng, drawn[a], drawn[b], ctx, counts)) is not None:
                break
        if pair is None:
            reason = f"no hiding place found for any of {len(pairs)} (hidden, occluder) model pairs"
            continue
        placed = list(pair)
        rest = sorted(
            (i for i in range(n_objects) if i not in (a, b)), key=lambda i: -_steiner_area_m2(drawn[i].shape, 0)
        )
        for i in rest:
            for _ in range(max_object_attempts):
                yaw = sample_yaw(rng, drawn[i], rules)
                xy = None if yaw is None else _sample_xy(rng, rotated_footprint(drawn[i].shape, yaw), region)
                if xy is not None and _clear(candidate := drawn[i].spec(xy, yaw), placed, min_gap_m):
                    placed.append(candidate)
                    break
            else:
                reason = (
                    f"could not place {drawn[i].name} in {max_object_attempts} samples "
                    f"after placing {len(placed)} of {n_objects} objects"
                )
                break
        if len(placed) < n_objects:
            continue
        instance = Instance(
            name=name,
            n_objects=n_objects,
            level=0,
            objects=tuple(placed),
            extra={**(extra or {}), "hidden_object": 0},
            scenario_name=scenario,
        )
        check_scene(instance, shelf, min_gap_m=min_gap_m)  # by construction; raises on a bug
        if not (0 in hidden_by_rendering(instance, shelf, camera) and not _render_hidden(placed[:1], shelf, camera)):
            reason = "object 0 was visible in the whole scene's render, or hidden with object 1 absent"
            continue
        if stats is not None:
            stats.update(counts)
        return instance
    raise fail(reason, f"no valid instance in {max_instance_attempts} attempts; last failure: {reason}")


def parse_ycb_scenario(scenario: str) -> int:
    """``"ycb-n"`` -> n objects. Raises ValueError on anything else."""
    head, _, n = str(scenario).partition("-")
    if head != "ycb" or not n.isdigit() or int(n) < 2:
        raise ValueError(f"a YCB scenario looks like 'ycb-n' with n >= 2 objects (e.g. 'ycb-5'), got {scenario!r}")
    return int(n)


def generate_ycb_instance_set(
    seed: int,
    scenarios: Sequence[str] = YCB_SCENARIOS,
    per_scenario: int = 10,
    shelf: ShelfSpec | None = None,
    camera: CameraSpec | None = None,
    stats: dict | None = None,
    **options,
) -> InstanceSet:
    """Generate ``per_scenario`` instances of each ``"ycb-n"`` scenario, named ``"ycb-n-i"`` (i from 1).

    Instance ``"ycb-n-i"`` is drawn from its own random stream, seeded by (seed, n, 0, i): the same seed gives the
    same instance whatever other scenarios are requested.

    Args:
      seed: a non-negative integer.
      scenarios: ``"ycb-n"`` strings (default :data:`YCB_SCENARIOS`).
      per_scenario: instances per scenario.
      shelf, camera: the scene (defaults: the paper's).
      stats: a dict that receives, per instance name, the ``stats`` of :func:`generate_ycb_instance`.
      **options: passed on to :func:`generate_ycb_instance` (e.g. ``rules``, ``candidates``).

    Raises:
      GenerationError: an instance could not be generated within the attempt bounds.
      ValueError: bad arguments.
    """
    counts = check_set_arguments(seed, scenarios, per_scenario, parse_ycb_scenario)
    shelf = shelf or ShelfSpec()
    camera = camera or CameraSpec()
    instances = []
    for n in counts:
        for i in range(1, per_scenario + 1):
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), n, 0, i]))
            one: dict = {}
            instances.append(
                generate_ycb_instance(rng, n, f"ycb-{n}-{i}", shelf, camera, extra={"index": i}, stats=one, **options)
            )
            if stats is not None:
                stats[f"ycb-{n}-{i}"] = one
    rules = options.get("rules", YcbRules())
    models, dropped = catalogue(tuple(options.get("candidates", CANDIDATES)), rules)
    meta = {
        "source": f"sims.generate_ycb: seed {int(seed)}, {per_scenario} per scenario, YCB scenes after "
        "arXiv 2205.11719 and its prior work",
        "units": "metres, radians",
        "generator": {
            "seed": int(seed),
            "scenarios": [f"ycb-{n}" for n in counts],
            "per_scenario": int(per_scenario),
            "min_gap_m": options.get("min_gap_m", MIN_GAP_M),
            "rules": dataclasses.asdict(rules),
            "catalogue": [m.name for m in models],
            "dropped": {name: why for name, why in dropped},
        },
    }
    timeouts = {f"ycb-{n}": ycb_timeout_s(n) for n in counts}
    return InstanceSet(shelf=shelf, camera=camera, timeouts_s=timeouts, instances=tuple(instances), meta=meta)
