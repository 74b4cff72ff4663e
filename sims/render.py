"""Rendering the static camera: depth (camera z, metres), segmentation labels, optional RGB.

Labels follow :mod:`jaxrecon.env`: object ids 0..n-1 for geoms named ``obj{i}``,
``SEG_ROBOT`` for the robot's geoms, ``SEG_SHELF`` for ``shelf_*`` geoms, and
``SEG_BACKGROUND`` where nothing is hit.
"""

from __future__ import annotations

import re

import mujoco
import numpy as np

from jaxrecon.env import SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, CameraInfo, CameraIntrinsics

ROBOT_BODY = re.compile(r"^(link\d+|tool)$")
OBJECT_GEOM = re.compile(r"^obj(\d+)$")


def geom_labels(model: mujoco.MjModel) -> np.ndarray:
    """(ngeom,) int32 segmentation label of every geom."""
    labels = np.full(model.ngeom, SEG_BACKGROUND, dtype=np.int32)
    for g in range(model.ngeom):
        name = model.geom(g).name
        body = model.body(model.geom_bodyid[g]).name
        m = OBJECT_GEOM.match(name)
        if m:
            labels[g] = int(m.group(1))
        elif name.startswith("shelf_"):
            labels[g] = SEG_SHELF
        elif ROBOT_BODY.match(body):
            labels[g] = SEG_ROBOT
    return labels


def camera_info(model: mujoco.MjModel, data: mujoco.MjData, camera: str, width: int, height: int) -> CameraInfo:
    """Intrinsics and the OpenCV-convention pose ``T_world_cam`` of a MuJoCo camera.

    ``data`` must have had kinematics computed (``mj_kinematics`` or ``mj_forward``).
    """
    cam = model.camera(camera)
    intr = CameraIntrinsics.from_fovy(
        width, height, float(cam.fovy[0]),
        near_m=float(model.vis.map.znear * model.stat.extent),
        far_m=float(model.vis.map.zfar * model.stat.extent),
    )
    T = np.eye(4)
    # MuJoCo cameras look along -z with y up; OpenCV looks along +z with y down.
    T[:3, :3] = data.cam(camera).xmat.reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = data.cam(camera).xpos
    return CameraInfo(intrinsics=intr, T_world_cam=T)


class CameraRenderer:
    """Renders one named camera of a model.

    Args:
      model: the compiled world.
      camera: camera name.
      width, height: image size in pixels.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int):
        self.model = model
        self.camera = camera
        self.width, self.height = int(width), int(height)
        self._renderer = mujoco.Renderer(model, height=self.height, width=self.width)
        self._labels = geom_labels(model)
        self._far_m = float(model.vis.map.zfar * model.stat.extent)

    def close(self) -> None:
        self._renderer.close()

    def render(self, data: mujoco.MjData, rgb: bool = False):
        """Render the current state.

        Returns:
          depth_m: (H, W) float32 camera z in metres, 0 where nothing is hit within the far plane.
          seg: (H, W) int32 labels.
          rgb: (H, W, 3) uint8 or None.
        """
        r = self._renderer
        r.update_scene(data, camera=self.camera)
        r.enable_depth_rendering()
        depth = r.render().astype(np.float32, copy=True)
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        raw = r.render()
        r.disable_segmentation_rendering()
        ids, types = raw[..., 0], raw[..., 1]
        is_geom = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
        seg = np.where(is_geom, self._labels[np.clip(ids, 0, len(self._labels) - 1)], SEG_BACKGROUND)
        seg = seg.astype(np.int32)
        no_return = (seg == SEG_BACKGROUND) | (depth >= self._far_m * (1 - 1e-4))
        depth[no_return] = 0.0
        seg[no_return] = SEG_BACKGROUND
        image = r.render().copy() if rgb else None
        return depth, seg, image
