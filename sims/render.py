"""Rendering the static camera: depth (camera z, metres), segmentation labels, optional RGB.

Labels follow :mod:`jaxrecon.env`: object ids 0..n-1 for geoms named ``obj{i}`` (or ``obj{i}_visual``, a mesh's
drawn geom; geoms of group 3, such as a mesh's collision hull, are not drawn),
``SEG_ROBOT`` for the robot's geoms, ``SEG_SHELF`` for ``shelf_*`` geoms, and
``SEG_BACKGROUND`` where nothing is hit.
"""

from __future__ import annotations

import re

import mujoco
import numpy as np

from jaxrecon.env import SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF, CameraInfo, CameraIntrinsics

ROBOT_BODY = re.compile(r"^(link\d+|tool)$")
OBJECT_GEOM = re.compile(r"^obj(\d+)(?:_visual)?$")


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
        width,
        height,
        float(cam.fovy[0]),
        near_m=float(model.vis.map.znear * model.stat.extent),
        far_m=float(model.vis.map.zfar * model.stat.extent),
    )
    T = np.eye(4)
    # MuJoCo cameras look along -z with y up; OpenCV looks along +z with y down.
    T[:3, :3] = data.cam(camera).xmat.reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = data.cam(camera).xpos
    return CameraInfo(intrinsics=intr, T_world_cam=T)


class CameraRenderer:
    """Renders one named camera of a model, depth and segmentation from a single GL pass.

    The pass draws every geom in its segmentation colour (flat, no lighting) and reads the
    colour buffer (geom ids) and the depth buffer together; RGB takes a second, lit pass and
    is drawn only when asked for.

    Args:
      model: the compiled world; its offscreen framebuffer must hold width x height.
      camera: camera name.
      width, height: image size in pixels.
    """

    def __init__(self, model: mujoco.MjModel, camera: str, width: int, height: int):
        self.model = model
        self.width, self.height = int(width), int(height)
        if self.width > model.vis.global_.offwidth or self.height > model.vis.global_.offheight:
            raise ValueError(
                f"image {self.width}x{self.height} exceeds the model's offscreen framebuffer "
                f"{model.vis.global_.offwidth}x{model.vis.global_.offheight}"
            )
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"camera {camera!r} is not in the model")
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = cam_id
        try:
            self._gl = mujoco.GLContext(self.width, self.height)
            self._gl.make_current()
            self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        except (mujoco.FatalError, RuntimeError, AttributeError) as e:
            raise RuntimeError(
                f"cannot create an OpenGL context for rendering ({e}); on a machine without a display "
                "set MUJOCO_GL=egl (or osmesa) before mujoco is imported"
            ) from e
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=max(1000, 4 * model.ngeom))
        self._option = mujoco.MjvOption()
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._labels = geom_labels(model)
        self._near_m = float(model.vis.map.znear * model.stat.extent)
        self._far_m = float(model.vis.map.zfar * model.stat.extent)
        self._rgb = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._zbuf = np.empty((self.height, self.width), dtype=np.float32)

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._context = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass

    def _segment_labels(self) -> np.ndarray:
        """(ngeom_scene + 1,) label of each segmentation colour id of the current scene."""
        table = np.full(self._scene.ngeom + 1, SEG_BACKGROUND, dtype=np.int32)
        geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
        for g in self._scene.geoms[: self._scene.ngeom]:
            if g.segid >= 0 and g.objtype == geom_type and 0 <= g.objid < len(self._labels):
                table[g.segid + 1] = self._labels[g.objid]
        return table

    def _update_scene(self, data: mujoco.MjData) -> mujoco.MjvScene:
        """The scene of the current state, the GL context made current (raises after :meth:`close`)."""
        if self._context is None:
            raise RuntimeError("render called after close")
        self._gl.make_current()
        scene = self._scene
        mujoco.mjv_updateScene(self.model, data, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, scene)
        return scene

    def render(self, data: mujoco.MjData, rgb: bool = False):
        """Render the current state (kinematics must be up to date).

        Returns:
          depth_m: (H, W) float32 camera z in metres, 0 where nothing is hit within the far plane.
          seg: (H, W) int32 labels.
          rgb: (H, W, 3) uint8 or None.
        """
        scene = self._update_scene(data)
        flags = scene.flags.copy()
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        try:
            mujoco.mjr_render(self._rect, scene, self._context)
            mujoco.mjr_readPixels(self._rgb, self._zbuf, self._rect, self._context)
        finally:
            np.copyto(scene.flags, flags)
        ids = (
            self._rgb[..., 0].astype(np.int32)
            | (self._rgb[..., 1].astype(np.int32) << 8)
            | (self._rgb[..., 2].astype(np.int32) << 16)
        )
        table = self._segment_labels()
        seg = np.flipud(table[np.clip(ids, 0, len(table) - 1)])
        # Reversed z in [0, 1] (1 at the near plane, 0 at the far plane) to camera z in metres.
        n, f = self._near_m, self._far_m
        z = np.flipud(self._zbuf).astype(np.float64)
        depth = (n * f / (z * (f - n) + n)).astype(np.float32)
        no_return = (seg == SEG_BACKGROUND) | (depth >= f * (1 - 1e-4))
        depth[no_return] = 0.0
        seg = np.where(no_return, SEG_BACKGROUND, seg).astype(np.int32)
        image = None
        if rgb:
            mujoco.mjr_render(self._rect, scene, self._context)
            mujoco.mjr_readPixels(self._rgb, None, self._rect, self._context)
            image = np.flipud(self._rgb).copy()
        return np.ascontiguousarray(depth), np.ascontiguousarray(seg), image

    def render_rgb(self, data: mujoco.MjData, shadows: bool = False) -> np.ndarray:
        """(H, W, 3) uint8 lit colour image of the current state only (no depth or segmentation pass), for
        videos; ``shadows`` off by default (cheaper)."""
        scene = self._update_scene(data)
        flags = scene.flags.copy()
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = bool(shadows)
        try:
            mujoco.mjr_render(self._rect, scene, self._context)
            mujoco.mjr_readPixels(self._rgb, None, self._rect, self._context)
        finally:
            np.copyto(scene.flags, flags)
        return np.flipud(self._rgb).copy()
