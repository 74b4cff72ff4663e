"""The world protocol: what the robot's mind may observe, do and know.

`jaxrecon` talks to a world only through the types in this module. A simulator (``sims``)
implements :class:`Environment`; a real robot could too. Nothing here reads ground truth.

Frames and conventions
----------------------
* World frame = shelf frame: origin at the centre of the front edge of the shelf floor, x into
  the shelf (depth), y to the left, z up. Metres and radians throughout.
* Camera frame (OpenCV convention): x right, y down, z forward along the optical axis.
  ``T_world_cam`` (4, 4) maps camera-frame points to the world frame:
  ``p_world = T_world_cam[:3, :3] @ p_cam + T_world_cam[:3, 3]``.
* Pixels: ``u`` is the column, ``v`` the row, both measured so that integer values sit at pixel
  centres; row 0 is the top of the image. ``u = fx * x / z + cx``, ``v = fy * y / z + cy``.
* Depth images hold camera-z in metres (not the ray length); 0 marks a pixel with no return.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, Protocol, runtime_checkable

import numpy as np

#: Segmentation label of pixels that hit nothing (or lie beyond the far plane).
SEG_BACKGROUND = -1
#: Segmentation label of pixels that show the robot (arm, tool, cup).
SEG_ROBOT = -2
#: Segmentation label of pixels that show the shelf's walls, floor or top.
SEG_SHELF = -3


class ShapeError(ValueError):
    """An array argument has the wrong shape, dtype or values; the message names it."""


@dataclasses.dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera without distortion.

    Attributes:
      width, height: image size in pixels.
      fx, fy: focal lengths in pixels.
      cx, cy: principal point in pixels (integer values at pixel centres).
      near_m, far_m: range of valid depth in metres.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near_m: float
    far_m: float

    @property
    def K(self) -> np.ndarray:
        """The (3, 3) intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    @staticmethod
    def from_fovy(width: int, height: int, fovy_deg: float, near_m: float, far_m: float):
        """Square pixels, the principal point at the image centre, vertical field of view in degrees."""
        f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
        return CameraIntrinsics(
            width=int(width),
            height=int(height),
            fx=float(f),
            fy=float(f),
            cx=(width - 1) / 2.0,
            cy=(height - 1) / 2.0,
            near_m=float(near_m),
            far_m=float(far_m),
        )


@dataclasses.dataclass(frozen=True)
class CameraInfo:
    """The static camera: intrinsics and its pose ``T_world_cam`` (4, 4), OpenCV camera frame."""

    intrinsics: CameraIntrinsics
    T_world_cam: np.ndarray


@dataclasses.dataclass(frozen=True)
class ShelfGeometry:
    """The shelf the robot works in, in the shelf (world) frame.

    Attributes:
      inner_size_m: (depth x, width y, height z) of the interior; the interior spans
        x in [0, depth], y in [-width/2, width/2], z in [0, height].
      wall_thickness_m: thickness of the floor, back, side walls and top.
      boxes: (K, 2, 3) axis-aligned boxes (low, high corners) of the shelf's solid parts.
    """

    inner_size_m: tuple[float, float, float]
    wall_thickness_m: float
    boxes: np.ndarray

    @property
    def interior_low(self) -> np.ndarray:
        return np.array([0.0, -self.inner_size_m[1] / 2, 0.0])

    @property
    def interior_high(self) -> np.ndarray:
        return np.array([self.inner_size_m[0], self.inner_size_m[1] / 2, self.inner_size_m[2]])


@dataclasses.dataclass(frozen=True)
class ScenePriors:
    """What the robot is told about a scene's objects: ASSUMPTIONS it may plan on, not observations.

    Attributes:
      prism_objects: every object is an upright prism or cylinder (the paper's boxes and cylinders), not a general
        shape such as a YCB mesh (``jaxrecon.perception.PerceptionConfig.prism_objects``).
    """

    prism_objects: bool = True


@dataclasses.dataclass(frozen=True)
class RobotInfo:
    """What the robot knows about itself.

    Attributes:
      mjcf: an MJCF document of the robot alone (links, capsules, suction tool, ``tcp`` site),
        its base at ``T_world_base``.
      joint_names: the arm's joints, in the order of configuration vectors.
      q_low, q_high: (dof,) joint limits in radians.
      q_home: (dof,) the home configuration, out of the camera's view of the shelf.
      T_world_base: (4, 4) pose of the robot base in the world frame.
      tool_length_m: distance from the flange to the tcp along the tool axis.
      tcp_axis: the tcp-frame axis along which the cup points (the approach direction).
    """

    mjcf: str
    joint_names: tuple[str, ...]
    q_low: np.ndarray
    q_high: np.ndarray
    q_home: np.ndarray
    T_world_base: np.ndarray
    tool_length_m: float
    tcp_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)

    @property
    def dof(self) -> int:
        return len(self.joint_names)


@dataclasses.dataclass(frozen=True)
class Observation:
    """One frame from the static camera plus the robot's joint state.

    Attributes:
      depth_m: (H, W) float32 camera-z in metres; 0 where there is no return.
      seg: (H, W) int32 labels: object ids 0..n-1, or SEG_ROBOT, SEG_SHELF, SEG_BACKGROUND.
      q: (dof,) joint configuration in radians at the time of the frame.
      held_object: id of the object held by the suction cup, or None.
      camera: intrinsics and extrinsics of the frame.
      rgb: (H, W, 3) uint8, only when asked for.
    """

    depth_m: np.ndarray
    seg: np.ndarray
    q: np.ndarray
    held_object: int | None
    camera: CameraInfo
    rgb: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class SuctionEvent:
    """Switch the suction cup on (``attach``) or off (``detach``) on reaching a waypoint.

    Attributes:
      index: waypoint index in the motion's path at which the event happens.
      kind: ``"attach"`` or ``"detach"``.
      object_id: on attach, the object the planner expects at the cup (checked), or None.
    """

    index: int
    kind: Literal["attach", "detach"]
    object_id: int | None = None


@dataclasses.dataclass(frozen=True)
class Motion:
    """A joint-space path with suction events.

    Attributes:
      path: (T, dof) waypoints in radians; the first should equal the current configuration.
        Between waypoints the world interpolates linearly in joint space.
      events: suction events, ordered by waypoint index.
      label: free text for logs (e.g. ``"extract 3"``).
    """

    path: np.ndarray
    events: tuple[SuctionEvent, ...] = ()
    label: str = ""


@dataclasses.dataclass(frozen=True)
class ExecutionResult:
    """What the robot may learn from executing a motion.

    Attributes:
      completed: True if the whole path was executed.
      steps: number of interpolation steps executed.
      q: (dof,) the configuration where execution stopped.
      held_object: the object held at the end, or None.
      message: why execution stopped early, or "".
    """

    completed: bool
    steps: int
    q: np.ndarray
    held_object: int | None
    message: str = ""


@runtime_checkable
class Environment(Protocol):
    """A shelf world seen by one static RGB-D camera and worked in by one suction arm."""

    @property
    def camera(self) -> CameraInfo: ...

    @property
    def shelf(self) -> ShelfGeometry: ...

    @property
    def robot(self) -> RobotInfo: ...

    @property
    def priors(self) -> ScenePriors:
        """What the robot may assume about the scene's objects (an environment without it: the defaults)."""
        ...

    def observe(self, rgb: bool = False) -> Observation:
        """Render one frame (depth, segmentation, and RGB when asked) and read the joints."""
        ...

    def execute(self, motion: Motion) -> ExecutionResult:
        """Execute a motion; the world checks it step by step."""
        ...
