"""The world: ground truth for the shelf benchmark (MuJoCo shelf, objects, robot, camera).

It renders observations, executes motions kinematically and audits every step against
ground truth. It implements :class:`jaxrecon.env.Environment`.
"""

from sims.instances import (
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
