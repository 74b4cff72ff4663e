"""Benchmark instances: loading, validation and writing of ``shelf-instances/1`` files.

An instance file holds the shelf, the camera, the per-scenario timeouts and a list of
instances, each a list of upright boxes, cylinders and meshes in the shelf frame (metres, radians):
``{"shape": "box", "size": [x, y, z]}``, ``{"shape": "cylinder", "radius": r, "height": h}`` or
``{"shape": "mesh", "mesh": "ycb:NAME"}``, each with ``position`` (the bounding-box centre) and ``yaw`` (about +z).
An instance's scenario (the key of its timeout) is ``"n-k"`` from its ``n_objects`` and ``level``, unless it names
one in its optional ``"scenario"`` field (such as ``"ycb-5"``).
Bad input raises :class:`InstanceError`, which names the instance, the object index and the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

FORMAT = "shelf-instances/1"
SHAPES = ("box", "cylinder", "mesh")
#: Geometric tolerance of the validation checks, metres.
TOLERANCE_M = 1e-6


class InstanceError(ValueError):
    """A malformed or impossible instance.

    Attributes:
      instance: the instance's name (or index when it has no name), or None for file-level errors.
      object_index: the object's index in the instance, or None.
      field: the offending key (e.g. ``"size"``, ``"position"``), or None.
    """

    def __init__(self, message: str, *, instance=None, object_index=None, field=None):
        where = []
        if instance is not None:
            where.append(f"instance {instance!r}")
        if object_index is not None:
            where.append(f"object {object_index}")
        if field is not None:
            where.append(f"field {field!r}")
        prefix = (", ".join(where) + ": ") if where else ""
        super().__init__(prefix + message)
        self.instance = instance
        self.object_index = object_index
        self.field = field


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One upright object.

    Attributes:
      shape: ``"box"``, ``"cylinder"`` or ``"mesh"``.
      position: (3,) bounding-box centre in the shelf frame, metres.
      yaw: rotation about +z, radians.
      size: (3,) full box extents along its own x, y, z (boxes), metres.
      radius, height: cylinder radius and height, metres.
      mesh: mesh reference such as ``"ycb:003_cracker_box"`` (meshes only).
    """

    shape: str
    position: tuple[float, float, float]
    yaw: float = 0.0
    size: tuple[float, float, float] | None = None
    radius: float | None = None
    height: float | None = None
    mesh: str | None = None

    @property
    def half_height(self) -> float:
        if self.shape == "box":
            return self.size[2] / 2
        if self.shape == "cylinder":
            return self.height / 2
        return self.mesh_shape().height / 2

    def mesh_shape(self):
        """The :class:`sims.meshes.MeshShape` of a mesh object (MeshError for an unknown reference)."""
        if self.shape != "mesh":
            raise ValueError(f"a {self.shape!r} has no mesh")
        from sims.meshes import load_mesh

        return load_mesh(self.mesh)

    def footprint_radius(self) -> float:
        """Radius of the smallest circle about the centre that holds the footprint, metres."""
        if self.shape == "box":
            return 0.5 * math.hypot(self.size[0], self.size[1])
        if self.shape == "mesh":
            return float(np.max(np.linalg.norm(self.mesh_shape().footprint(), axis=1)))
        return self.radius

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"shape": self.shape}
        if self.shape == "box":
            d["size"] = [float(v) for v in self.size]
        elif self.shape == "cylinder":
            d["radius"] = float(self.radius)
            d["height"] = float(self.height)
        else:
            d["mesh"] = self.mesh
        d["position"] = [float(v) for v in self.position]
        d["yaw"] = float(self.yaw)
        return d


#: What a named scenario may look like: a letter or digit, then letters, digits, ``.``, ``_`` or ``-`` (no commas or
#: spaces, which separate ``--select`` lists).
SCENARIO_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


@dataclasses.dataclass(frozen=True)
class Instance:
    """One scene: a name, a scenario (``n_objects``, ``level``, or a named one) and its objects.

    Attributes:
      scenario_name: the instance file's ``"scenario"`` (e.g. ``"ycb-5"``), or None for ``"n-k"``.
    """

    name: str
    n_objects: int
    level: int
    objects: tuple[ObjectSpec, ...]
    extra: dict = dataclasses.field(default_factory=dict, compare=False)
    scenario_name: str | None = None

    @property
    def scenario(self) -> str:
        """The named scenario if there is one, else ``"n-k"``: n objects at difficulty level k."""
        return self.scenario_name or f"{self.n_objects}-{self.level}"

    def to_json(self) -> dict[str, Any]:
        d = {"name": self.name, "n_objects": self.n_objects, "level": self.level}
        if self.scenario_name is not None:
            d["scenario"] = self.scenario_name
        d.update(self.extra)
        d["objects"] = [o.to_json() for o in self.objects]
        return d


@dataclasses.dataclass(frozen=True)
class ShelfSpec:
    """Interior size (depth x, width y, height z) in metres."""

    inner_size: tuple[float, float, float] = (0.30, 0.80, 0.30)

    @property
    def low(self) -> np.ndarray:
        return np.array([0.0, -self.inner_size[1] / 2, 0.0])

    @property
    def high(self) -> np.ndarray:
        return np.array([self.inner_size[0], self.inner_size[1] / 2, self.inner_size[2]])


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """The static camera: position and look-at point in the shelf frame, image size, fov."""

    position: tuple[float, float, float] = (-0.76, 0.0, 0.30)
    look_at: tuple[float, float, float] = (0.29, 0.0, -0.30)
    width: int = 320
    height: int = 320
    fovy_deg: float = 90.0
    near: float = 0.01
    far: float = 1.2


DEFAULT_TIMEOUTS_S = {"5": 250, "8-1": 350, "8-2": 400, "8-3": 450, "11-1": 500, "11-2": 600, "11-3": 700}


@dataclasses.dataclass(frozen=True)
class InstanceSet:
    """A loaded instance file."""

    shelf: ShelfSpec
    camera: CameraSpec
    timeouts_s: dict[str, float]
    instances: tuple[Instance, ...]
    meta: dict = dataclasses.field(default_factory=dict, compare=False)

    def __len__(self) -> int:
        return len(self.instances)

    def __iter__(self):
        return iter(self.instances)

    def names(self) -> list[str]:
        return [i.name for i in self.instances]

    def get(self, name: str) -> Instance:
        for ins in self.instances:
            if ins.name == name:
                return ins
        raise KeyError(f"no instance named {name!r} (have {len(self.instances)}: {self.names()[:5]}...)")

    def timeout_for(self, instance: Instance) -> float:
        """The trial timeout of an instance's scenario, seconds (its scenario, ``"n-k"`` or named, first, then
        ``"n"``)."""
        for key in (instance.scenario, str(instance.n_objects)):
            if key in self.timeouts_s:
                return float(self.timeouts_s[key])
        raise KeyError(f"no timeout for scenario {instance.scenario!r}")

    def to_json(self) -> dict[str, Any]:
        d = {"format": FORMAT}
        d.update(self.meta)
        d["shelf"] = {"inner_size": list(self.shelf.inner_size)}
        d["camera"] = dataclasses.asdict(self.camera)
        d["camera"]["position"] = list(self.camera.position)
        d["camera"]["look_at"] = list(self.camera.look_at)
        d["timeouts_s"] = dict(self.timeouts_s)
        d["instances"] = [i.to_json() for i in self.instances]
        return d


# ----------------------------------------------------------------------------- parsing helpers


def _finite_number(value, *, where: dict, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InstanceError(f"expected a number, got {value!r}", **where)
    v = float(value)
    if not math.isfinite(v):
        raise InstanceError(f"expected a finite number, got {value!r}", **where)
    if positive and v <= 0:
        raise InstanceError(f"expected a positive number, got {value!r}", **where)
    return v


def _vector(value, n: int, *, where: dict, positive: bool = False) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise InstanceError(f"expected a list of {n} numbers, got {value!r}", **where)
    return tuple(_finite_number(v, where=where, positive=positive) for v in value)


def _require(d: dict, key: str, *, where: dict):
    if not isinstance(d, dict):
        raise InstanceError(f"expected an object, got {type(d).__name__}", **where)
    if key not in d:
        raise InstanceError("missing key", **{**where, "field": key})
    return d[key]


def parse_object(d: Any, *, instance: str, index: int) -> ObjectSpec:
    """Parse and check one object's fields (not its placement in the scene)."""
    at = {"instance": instance, "object_index": index}
    if not isinstance(d, dict):
        raise InstanceError(f"expected an object, got {type(d).__name__}", **at)
    shape = _require(d, "shape", where=at)
    if shape not in SHAPES:
        raise InstanceError(f"unknown shape {shape!r} (known: {', '.join(SHAPES)})", **at, field="shape")
    position = _vector(_require(d, "position", where=at), 3, where={**at, "field": "position"})
    yaw = _finite_number(d.get("yaw", 0.0), where={**at, "field": "yaw"})
    if shape == "box":
        size = _vector(_require(d, "size", where=at), 3, where={**at, "field": "size"}, positive=True)
        return ObjectSpec(shape, position, yaw, size=size)
    if shape == "cylinder":
        radius = _finite_number(_require(d, "radius", where=at), where={**at, "field": "radius"}, positive=True)
        height = _finite_number(_require(d, "height", where=at), where={**at, "field": "height"}, positive=True)
        return ObjectSpec(shape, position, yaw, radius=radius, height=height)
    mesh = _require(d, "mesh", where=at)
    if not isinstance(mesh, str) or not mesh:
        raise InstanceError(f"expected a mesh reference such as 'ycb:NAME', got {mesh!r}", **at, field="mesh")
    from sims.meshes import MeshError, load_mesh

    try:
        load_mesh(mesh)
    except MeshError as e:
        raise InstanceError(str(e), **at, field="mesh") from None
    return ObjectSpec(shape, position, yaw, mesh=mesh)


# ----------------------------------------------------------------------------- geometry checks


def footprint_polygon(obj: ObjectSpec) -> np.ndarray | None:
    """The footprint in the shelf frame as a counter-clockwise convex polygon (k, 2): a box's 4 corners, a mesh's
    collision hull projected; None for cylinders."""
    if obj.shape == "box":
        hx, hy = obj.size[0] / 2, obj.size[1] / 2
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    elif obj.shape == "mesh":
        local = obj.mesh_shape().footprint()
    else:
        return None
    c, s = math.cos(obj.yaw), math.sin(obj.yaw)
    R = np.array([[c, -s], [s, c]])
    return local @ R.T + np.array(obj.position[:2])


def _point_polygon_distance(P: np.ndarray, c: np.ndarray) -> float:
    """Signed distance from point ``c`` (2,) to the convex CCW polygon ``P`` (k, 2): negative inside."""
    e = np.roll(P, -1, axis=0) - P
    t = np.clip(np.einsum("ij,ij->i", c - P, e) / np.einsum("ij,ij->i", e, e), 0.0, 1.0)
    d = float(np.min(np.linalg.norm(c - (P + t[:, None] * e), axis=1)))
    inside = np.all(e[:, 0] * (c[1] - P[:, 1]) - e[:, 1] * (c[0] - P[:, 0]) >= 0)
    return -d if inside else d


def footprint_distance(a: ObjectSpec, b: ObjectSpec) -> float:
    """Distance between two footprints in the floor plane, metres; negative means overlap depth.

    Exact for box-box (separating axes give the overlap depth), box-cylinder and
    cylinder-cylinder; positive distances between two boxes are exact as well. Meshes are their collision hulls'
    projections (polygons).
    """
    pa, pb = np.array(a.position[:2]), np.array(b.position[:2])
    if a.shape == "cylinder" and b.shape == "cylinder":
        return float(np.linalg.norm(pa - pb) - a.radius - b.radius)
    if a.shape == "cylinder":
        a, b = b, a
    if b.shape == "cylinder" and a.shape == "mesh":
        return _point_polygon_distance(footprint_polygon(a), pb) - b.radius
    if b.shape == "cylinder":
        # box a, circle b: distance from circle centre to the rectangle, minus the radius.
        c, s = math.cos(a.yaw), math.sin(a.yaw)
        d = np.array(b.position[:2]) - np.array(a.position[:2])
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        half = np.array(a.size[:2]) / 2
        q = np.abs(local) - half
        outside = np.linalg.norm(np.maximum(q, 0.0))
        inside = min(max(q[0], q[1]), 0.0)
        return float(outside + inside - b.radius)
    return _polygon_distance(footprint_polygon(a), footprint_polygon(b))


def _polygon_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """Signed distance between two convex polygons (N, 2): separation, or minus overlap depth."""
    # Overlap test and depth by separating axes: the edge normals of both polygons.
    edges = np.concatenate([np.roll(P, -1, axis=0) - P, np.roll(Q, -1, axis=0) - Q])
    lengths = np.linalg.norm(edges, axis=1)
    keep = lengths > 0
    normals = np.stack([edges[keep, 1], -edges[keep, 0]], axis=1) / lengths[keep, None]
    pp, qq = P @ normals.T, Q @ normals.T
    overlap = np.minimum(pp.max(0), qq.max(0)) - np.maximum(pp.min(0), qq.min(0))
    if np.all(overlap > 0):
        return -float(overlap.min())
    # Separated: the smallest vertex-to-segment distance, both ways.
    best = math.inf
    for A, B in ((P, Q), (Q, P)):
        s0, e = B, np.roll(B, -1, axis=0) - B
        ee = np.maximum(np.einsum("ij,ij->i", e, e), 1e-300)
        rel = A[:, None, :] - s0[None, :, :]
        t = np.clip(np.einsum("abk,bk->ab", rel, e) / ee[None, :], 0.0, 1.0)
        best = min(best, float(np.min(np.linalg.norm(rel - t[..., None] * e[None, :, :], axis=2))))
    return best


def object_distance(a: ObjectSpec, b: ObjectSpec) -> float:
    """Signed clearance between two upright objects, metres (negative: they intersect).

    Upright objects intersect exactly when both their vertical extents and their footprints
    overlap; when the vertical extents overlap the clearance is the footprint distance.
    """
    za, zb = a.position[2], b.position[2]
    gap_z = abs(za - zb) - a.half_height - b.half_height
    d_xy = footprint_distance(a, b)
    if gap_z > 0:
        return float(math.hypot(gap_z, max(d_xy, 0.0)))
    return d_xy


def object_bounds(obj: ObjectSpec) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (low (3,), high (3,)) of an object in the shelf frame."""
    p = np.array(obj.position)
    if obj.shape in ("box", "mesh"):
        corners = footprint_polygon(obj)
        lo_xy, hi_xy = corners.min(0), corners.max(0)
    else:
        lo_xy, hi_xy = p[:2] - obj.radius, p[:2] + obj.radius
    h = obj.half_height
    return np.array([*lo_xy, p[2] - h]), np.array([*hi_xy, p[2] + h])


def check_scene(instance: Instance, shelf: ShelfSpec, min_gap_m: float = 0.0) -> None:
    """Raise InstanceError if an object leaves the shelf interior, goes through the floor, or
    two objects are closer than ``min_gap_m`` (0: only intersections are errors)."""
    lo_s, hi_s = shelf.low, shelf.high
    for i, o in enumerate(instance.objects):
        lo, hi = object_bounds(o)
        if lo[2] < lo_s[2] - TOLERANCE_M:
            raise InstanceError(
                f"goes through the floor: bottom at z = {lo[2]:.4f} m < 0",
                instance=instance.name,
                object_index=i,
                field="position",
            )
        axes = "xyz"
        for k in range(3):
            if lo[k] < lo_s[k] - TOLERANCE_M or hi[k] > hi_s[k] + TOLERANCE_M:
                raise InstanceError(
                    f"lies outside the shelf interior along {axes[k]}: spans "
                    f"[{lo[k]:.4f}, {hi[k]:.4f}] m, interior [{lo_s[k]:.4f}, {hi_s[k]:.4f}] m",
                    instance=instance.name,
                    object_index=i,
                    field="position",
                )
    for i in range(len(instance.objects)):
        for j in range(i + 1, len(instance.objects)):
            d = object_distance(instance.objects[i], instance.objects[j])
            if d < -TOLERANCE_M:
                raise InstanceError(
                    f"intersects object {j} (overlap {-d * 1000:.1f} mm)",
                    instance=instance.name,
                    object_index=i,
                    field="position",
                )
            if min_gap_m > 0 and d < min_gap_m - TOLERANCE_M:
                raise InstanceError(
                    f"is {d * 1000:.1f} mm from object {j}, less than {min_gap_m * 1000:.1f} mm",
                    instance=instance.name,
                    object_index=i,
                    field="position",
                )


def parse_instance(d: Any, *, index: int, shelf: ShelfSpec) -> Instance:
    """Parse one instance and check its scene."""
    name = d.get("name", f"#{index}") if isinstance(d, dict) else f"#{index}"
    at = {"instance": name}
    if not isinstance(d, dict):
        raise InstanceError(f"expected an object, got {type(d).__name__}", **at)
    if not isinstance(name, str) or not name:
        raise InstanceError(f"expected a non-empty string, got {name!r}", instance=f"#{index}", field="name")
    objects_raw = _require(d, "objects", where=at)
    if not isinstance(objects_raw, list) or not objects_raw:
        raise InstanceError("expected a non-empty list of objects", **at, field="objects")
    objects = tuple(parse_object(o, instance=name, index=k) for k, o in enumerate(objects_raw))
    n = d.get("n_objects", len(objects))
    if isinstance(n, bool) or not isinstance(n, int) or n != len(objects):
        raise InstanceError(f"says {n!r} objects but lists {len(objects)}", **at, field="n_objects")
    level = d.get("level", 0)
    if isinstance(level, bool) or not isinstance(level, int):
        raise InstanceError(f"expected an integer level, got {level!r}", **at, field="level")
    scenario = d.get("scenario")
    if scenario is not None and not (isinstance(scenario, str) and SCENARIO_PATTERN.fullmatch(scenario)):
        raise InstanceError(
            f"expected a scenario name of letters, digits, '.', '_' or '-' (such as 'ycb-5'), got {scenario!r}",
            **at,
            field="scenario",
        )
    extra = {k: v for k, v in d.items() if k not in ("name", "n_objects", "level", "scenario", "objects")}
    instance = Instance(name=name, n_objects=n, level=level, objects=objects, extra=extra, scenario_name=scenario)
    check_scene(instance, shelf)
    return instance


def parse_instances(doc: Any, source: str = "<document>") -> InstanceSet:
    """Validate a decoded ``shelf-instances/1`` document."""
    if not isinstance(doc, dict):
        raise InstanceError(f"{source}: expected a JSON object at the top level")
    fmt = doc.get("format", FORMAT)
    if fmt != FORMAT:
        raise InstanceError(f"{source}: unsupported format {fmt!r} (expected {FORMAT!r})", field="format")
    for key in ("shelf", "camera", "instances"):
        if key not in doc:
            raise InstanceError(f"{source}: missing key", field=key)
    shelf_d = doc["shelf"]
    inner = _vector(
        _require(shelf_d, "inner_size", where={"field": "shelf"}), 3, where={"field": "shelf.inner_size"}, positive=True
    )
    shelf = ShelfSpec(inner_size=inner)
    cam_d = doc["camera"]
    defaults = CameraSpec()
    try:
        camera = CameraSpec(
            position=_vector(
                _require(cam_d, "position", where={"field": "camera"}), 3, where={"field": "camera.position"}
            ),
            look_at=_vector(
                _require(cam_d, "look_at", where={"field": "camera"}), 3, where={"field": "camera.look_at"}
            ),
            width=int(cam_d.get("width", defaults.width)),
            height=int(cam_d.get("height", defaults.height)),
            fovy_deg=_finite_number(
                cam_d.get("fovy_deg", defaults.fovy_deg), where={"field": "camera.fovy_deg"}, positive=True
            ),
            near=_finite_number(cam_d.get("near", defaults.near), where={"field": "camera.near"}, positive=True),
            far=_finite_number(cam_d.get("far", defaults.far), where={"field": "camera.far"}, positive=True),
        )
    except (TypeError, ValueError) as e:
        if isinstance(e, InstanceError):
            raise
        raise InstanceError(f"{source}: bad camera: {e}", field="camera") from e
    if camera.width <= 0 or camera.height <= 0:
        raise InstanceError(f"{source}: image size must be positive", field="camera.width")
    timeouts = doc.get("timeouts_s", DEFAULT_TIMEOUTS_S)
    if not isinstance(timeouts, dict):
        raise InstanceError(f"{source}: expected an object of scenario -> seconds", field="timeouts_s")
    timeouts = {
        str(k): _finite_number(v, where={"field": f"timeouts_s.{k}"}, positive=True) for k, v in timeouts.items()
    }
    raw = doc["instances"]
    if not isinstance(raw, list):
        raise InstanceError(f"{source}: expected a list", field="instances")
    instances = tuple(parse_instance(d, index=k, shelf=shelf) for k, d in enumerate(raw))
    names = [i.name for i in instances]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise InstanceError(f"{source}: duplicate instance names {sorted(dup)}", field="name")
    meta = {k: v for k, v in doc.items() if k not in ("format", "shelf", "camera", "timeouts_s", "instances")}
    return InstanceSet(shelf=shelf, camera=camera, timeouts_s=timeouts, instances=instances, meta=meta)


def load_instances(path: str | Path) -> InstanceSet:
    """Load and validate an instance file. Raises InstanceError (a ValueError) on bad input."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise InstanceError(f"cannot read {path}: {e.strerror}") from e
    except UnicodeDecodeError as e:
        raise InstanceError(
            f"{path}: not valid JSON (not UTF-8 text: byte {e.start} is {e.object[e.start]:#04x})"
        ) from e
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise InstanceError(f"{path}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from e
    return parse_instances(doc, source=str(path))


def save_instances(instances: InstanceSet, path: str | Path) -> None:
    """Write an instance file atomically (a temporary file renamed into place)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(instances.to_json(), indent=1) + "\n", encoding="utf-8")
    tmp.replace(path)


def with_instances(base: InstanceSet, instances: Iterable[Instance]) -> InstanceSet:
    """A copy of ``base`` (shelf, camera, timeouts) holding other instances."""
    return dataclasses.replace(base, instances=tuple(instances))


def select(instances: InstanceSet, names: Sequence[str]) -> InstanceSet:
    """The named instances, or whole scenarios (``"5-1"``, ``"ycb-5"``), in the given order."""
    chosen = []
    for key in names:
        hits = [i for i in instances if i.name == key or i.scenario == key]
        if not hits:
            raise KeyError(f"no instance or scenario named {key!r}")
        chosen.extend(h for h in hits if h not in chosen)
    return with_instances(instances, chosen)
