"""MJCF scenes: the shelf, the paper's camera, the objects of an instance, and the robot.

The MuJoCo world frame is the shelf frame (see :mod:`sims.instances`). Geometry naming:
``shelf_*`` for the shelf's parts, ``obj{i}`` (body and geom) for object i, the robot's
bodies ``link0..link7`` and ``tool`` with geoms ``link*_c*``, ``tool_*``, and the site ``tcp``.
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET
from importlib import resources

import numpy as np

from sims.instances import CameraSpec, Instance, ShelfSpec

ROBOT_ASSET = "panda_suction.xml"
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
#: Home configuration (radians): the arm folded below the camera's view of the shelf opening.
Q_HOME = np.array([0.085, -0.535, 0.675, -2.710, 0.161, 2.827, 0.132])
CAMERA_NAME = "shelf_cam"
OBJECT_COLOURS = (
    (0.85, 0.33, 0.10),
    (0.00, 0.45, 0.74),
    (0.93, 0.69, 0.13),
    (0.49, 0.18, 0.56),
    (0.47, 0.67, 0.19),
    (0.30, 0.75, 0.93),
    (0.64, 0.08, 0.18),
    (0.95, 0.50, 0.65),
    (0.20, 0.60, 0.50),
    (0.60, 0.40, 0.20),
    (0.55, 0.55, 0.85),
)


@dataclasses.dataclass(frozen=True)
class RobotPlacement:
    """Where the robot's base stands in the shelf frame.

    Attributes:
      base_position: (3,) metres.
      base_yaw: radians about +z.
    """

    base_position: tuple[float, float, float] = (-0.65, 0.0, -0.55)
    base_yaw: float = 0.0

    def T_world_base(self) -> np.ndarray:
        c, s = math.cos(self.base_yaw), math.sin(self.base_yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = self.base_position
        return T


WALL_THICKNESS_M = 0.02


def shelf_boxes(shelf: ShelfSpec, thickness: float = WALL_THICKNESS_M) -> dict[str, np.ndarray]:
    """The shelf's solid parts as axis-aligned boxes: name -> (2, 3) low and high corners."""
    d, w, h = shelf.inner_size
    t = thickness
    return {
        "shelf_floor": np.array([[0.0, -w / 2 - t, -t], [d + t, w / 2 + t, 0.0]]),
        "shelf_back": np.array([[d, -w / 2 - t, 0.0], [d + t, w / 2 + t, h]]),
        "shelf_left": np.array([[0.0, w / 2, 0.0], [d, w / 2 + t, h]]),
        "shelf_right": np.array([[0.0, -w / 2 - t, 0.0], [d, -w / 2, h]]),
        "shelf_top": np.array([[0.0, -w / 2 - t, h], [d + t, w / 2 + t, h + t]]),
    }


def camera_axes(camera: CameraSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, forward) unit vectors of the camera in the shelf frame."""
    pos, target = np.array(camera.position, float), np.array(camera.look_at, float)
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("camera looks straight up or down: its image up direction is undefined")
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return right, up, forward


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def robot_mjcf(placement: RobotPlacement | None = None) -> str:
    """The robot's own MJCF document, its base placed in the shelf frame."""
    root = ET.fromstring(resources.files("sims").joinpath(f"assets/{ROBOT_ASSET}").read_text())
    if placement is not None:
        base = root.find("worldbody/body[@name='link0']")
        base.set("pos", _fmt(placement.base_position))
        base.set("quat", _fmt(_yaw_quat(placement.base_yaw)))
    return ET.tostring(root, encoding="unicode")


def _mesh_object(root: ET.Element, body: ET.Element, i: int, shape, rgba: str) -> None:
    """Object ``i``'s geoms for a mesh (:class:`sims.meshes.MeshShape`): ``obj{i}``, its capped convex hull, collides
    and is not drawn (group 3); ``obj{i}_visual``, the model's own mesh, is drawn and never collides. The body's
    inertia is that of the hull, filled with the model's mass."""
    asset = root.find("asset")
    if asset is None:
        asset = ET.Element("asset")
        root.insert(list(root).index(root.find("worldbody")), asset)
    vert = " ".join(f"{v:.6g}" for v in shape.vertices.ravel())
    face = " ".join(str(int(k)) for k in shape.faces.ravel())
    ET.SubElement(asset, "mesh", name=f"obj{i}_visual", vertex=vert, face=face, inertia="shell")
    ET.SubElement(asset, "mesh", name=f"obj{i}_hull", vertex=" ".join(f"{v:.9g}" for v in shape.hull_vertices.ravel()))
    ET.SubElement(
        body, "geom", name=f"obj{i}", type="mesh", mesh=f"obj{i}_hull", group="3", rgba=rgba, contype="1",
        conaffinity="1", mass=f"{shape.mass_kg:.6g}",
    )  # fmt: skip
    ET.SubElement(
        body, "geom", name=f"obj{i}_visual", type="mesh", mesh=f"obj{i}_visual", group="0", rgba=rgba, contype="0",
        conaffinity="0", mass="0",
    )  # fmt: skip


def build_mjcf(
    instance: Instance | None,
    shelf: ShelfSpec | None = None,
    camera: CameraSpec | None = None,
    placement: RobotPlacement | None = None,
    with_robot: bool = True,
) -> str:
    """An MJCF document of the whole world.

    Args:
      instance: the objects to place (None: an empty shelf).
      shelf, camera: from the instance file (defaults: the paper's).
      placement: the robot's base (default: in front of and below the shelf).
      with_robot: include the arm and tool.

    Objects are free bodies (``obj{i}``, with free joints ``obj{i}_free``); nothing is
    simulated dynamically, the world poses bodies kinematically.
    """
    shelf = shelf or ShelfSpec()
    camera = camera or CameraSpec()
    placement = placement or RobotPlacement()
    root = ET.Element("mujoco", model=f"shelf_{instance.name if instance else 'empty'}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", timestep="0.002", gravity="0 0 0")
    ET.SubElement(root, "statistic", extent="1", center="0 0 0.15")
    visual = ET.SubElement(root, "visual")
    ET.SubElement(visual, "global", offwidth=str(max(camera.width, 640)), offheight=str(max(camera.height, 480)))
    ET.SubElement(visual, "map", znear=f"{camera.near:.6g}", zfar=f"{camera.far:.6g}")
    ET.SubElement(visual, "quality", shadowsize="0")
    ET.SubElement(visual, "headlight", ambient="0.35 0.35 0.35", diffuse="0.6 0.6 0.6", specular="0 0 0")

    default = ET.SubElement(root, "default")
    robot_root = None
    if with_robot:
        robot_root = ET.fromstring(robot_mjcf(placement))
        for d in robot_root.findall("default/default"):
            default.append(d)
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(
        world, "light", pos="-0.5 0 1.2", dir="0.5 0 -1", directional="true", castshadow="false", diffuse="0.5 0.5 0.5"
    )

    for name, (lo, hi) in shelf_boxes(shelf).items():
        ET.SubElement(
            world,
            "geom",
            name=name,
            type="box",
            pos=_fmt((lo + hi) / 2),
            size=_fmt((hi - lo) / 2),
            rgba="0.62 0.5 0.38 1",
            contype="1",
            conaffinity="1",
            group="0",
        )

    right, up, _ = camera_axes(camera)
    ET.SubElement(
        world,
        "camera",
        name=CAMERA_NAME,
        pos=_fmt(camera.position),
        xyaxes=_fmt(np.r_[right, up]),
        fovy=f"{camera.fovy_deg:.6g}",
        resolution=f"{camera.width} {camera.height}",
    )

    if instance is not None:
        for i, obj in enumerate(instance.objects):
            body = ET.SubElement(world, "body", name=f"obj{i}", pos=_fmt(obj.position), quat=_fmt(_yaw_quat(obj.yaw)))
            ET.SubElement(body, "freejoint", name=f"obj{i}_free")
            rgba = _fmt((*OBJECT_COLOURS[i % len(OBJECT_COLOURS)], 1.0))
            if obj.shape == "box":
                ET.SubElement(
                    body,
                    "geom",
                    name=f"obj{i}",
                    type="box",
                    size=_fmt(np.array(obj.size) / 2),
                    rgba=rgba,
                    contype="1",
                    conaffinity="1",
                    density="500",
                )
            elif obj.shape == "cylinder":
                ET.SubElement(
                    body,
                    "geom",
                    name=f"obj{i}",
                    type="cylinder",
                    size=_fmt([obj.radius, obj.height / 2]),
                    rgba=rgba,
                    contype="1",
                    conaffinity="1",
                    density="500",
                )
            else:
                _mesh_object(root, body, i, obj.mesh_shape(), rgba)

    if robot_root is not None:
        for body in robot_root.findall("worldbody/body"):
            world.append(body)
        contact = robot_root.find("contact")
        if contact is not None:
            root.append(contact)
    return ET.tostring(root, encoding="unicode")
