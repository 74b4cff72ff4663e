"""The world: ground truth for the shelf benchmark (MuJoCo shelf, objects, robot, camera).

It renders observations, executes motions kinematically and audits every step against
ground truth. It implements :class:`jaxrecon.env.Environment`.
"""

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    # Headless machine: render offscreen with EGL (must be chosen before mujoco is imported).
    os.environ["MUJOCO_GL"] = "egl"

from sims.instances import (  # noqa: E402
    CameraSpec,
    Instance,
    InstanceError,
    InstanceSet,
    ObjectSpec,
    ShelfSpec,
    load_instances,
    save_instances,
)

__all__ = [
    "CameraSpec",
    "Instance",
    "InstanceError",
    "InstanceSet",
    "ObjectSpec",
    "ShelfSpec",
    "load_instances",
    "save_instances",
]
