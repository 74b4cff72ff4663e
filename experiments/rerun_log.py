"""A rerun recording of a demo run (``jaxrecon demo --rerun FILE``; needs the ``rerun`` extra, rerun-sdk).

Imported only when asked for. Entities (the world frame is the shelf frame, z up, metres):

* ``world/shelf``: the shelf's boxes; ``world/truth``: the true objects' boxes at the start and at the end;
* ``world/camera``: the camera's pose and pinhole; ``world/camera/image/depth`` and ``.../seg``: the depth and
  segmentation images of every observation after the robot moved (the depth is back-projected in 3-D);
* ``world/voxels/occluded``: the workspace voxels never observed free, after every action;
* ``world/objects/<i>``: object ``i``'s model (its plausible volume, as the planner sees it) as a voxel mesh,
  after every action;
* ``world/tcp`` and ``world/tcp_path/<k>``: the tcp along motion ``k``; ``robot/q``: the seven joint angles
  (radians) at every waypoint; ``log``: the action lines.

Timelines: ``step`` (the world's execution steps, each at most 1 cm of tcp travel) and ``time`` (seconds since
the trial's clock started).
"""

from __future__ import annotations

import time

import numpy as np

from experiments.pictures import PALETTE
from jaxrecon.env import SEG_BACKGROUND, SEG_ROBOT, SEG_SHELF
from jaxrecon.perception import volumes

INSTALL_HINT = "pip install 'jaxrecon[rerun]'"
#: Segmentation labels -> rerun class ids (non-negative): background 0, objects i + 1.
ROBOT_CLASS, SHELF_CLASS = 250, 251


class RerunMissing(RuntimeError):
    """The rerun SDK is not installed (the message says how to install it)."""


def require_rerun():
    """The ``rerun`` module, or :class:`RerunMissing` naming ``pip install 'jaxrecon[rerun]'``."""
    try:
        import rerun
    except ImportError as e:
        raise RerunMissing(f"--rerun needs the rerun SDK, which is not installed ({e}): {INSTALL_HINT}") from None
    return rerun


def seg_classes(seg: np.ndarray) -> np.ndarray:
    """(H, W) uint16 rerun class ids of segmentation labels (objects ``i + 1``, background 0)."""
    out = np.zeros(seg.shape, np.uint16)
    objects = seg >= 0
    out[objects] = seg[objects] + 1
    out[seg == SEG_ROBOT] = ROBOT_CLASS
    out[seg == SEG_SHELF] = SHELF_CLASS
    out[seg == SEG_BACKGROUND] = 0
    return out


def voxel_mesh(mask: np.ndarray, origin_m, voxel_m: float, T_world_grid=None) -> tuple[np.ndarray, ...]:
    """The boundary faces of the voxels of ``mask`` (X, Y, Z) on a grid with low corner ``origin_m``, as a mesh:
    (V, 3) vertices (world frame by ``T_world_grid``, default identity), (F, 3) triangles, (V, 3) normals."""
    mask = np.asarray(mask, bool)
    padded = np.pad(mask, 1)
    T = np.eye(4) if T_world_grid is None else np.asarray(T_world_grid, np.float64)
    verts, normals = [], []
    for axis in range(3):
        u, w = [a for a in range(3) if a != axis]
        for sign in (-1, 1):
            neighbour = np.roll(padded, -sign, axis)[1:-1, 1:-1, 1:-1]
            idx = np.argwhere(mask & ~neighbour)
            if not len(idx):
                continue
            centre = np.asarray(origin_m) + (idx + 0.5) * voxel_m
            centre[:, axis] += 0.5 * sign * voxel_m
            du, dw = np.zeros(3), np.zeros(3)
            handed = 1 if axis != 1 else -1  # e_u x e_w = handed * e_axis
            du[u], dw[w] = 0.5 * voxel_m, 0.5 * voxel_m * sign * handed  # counter-clockwise seen from outside
            quad = np.stack([centre - du - dw, centre + du - dw, centre + du + dw, centre - du + dw], axis=1)
            verts.append(quad.reshape(-1, 3))
            n = np.zeros(3)
            n[axis] = sign
            normals.append(np.tile(n, (len(idx) * 4, 1)))
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3))
    v, n = np.concatenate(verts), np.concatenate(normals)
    base = np.arange(0, len(v), 4)[:, None]
    tris = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    return v @ T[:3, :3].T + T[:3, 3], tris, n @ T[:3, :3].T


def _rgba(slot: int, alpha: int = 255) -> list[int]:
    return [int(c) for c in PALETTE[slot % len(PALETTE)]] + [alpha]


class RerunLogger:
    """Writes a rerun recording to ``path`` while a demo runs; call :meth:`close` at the end.

    Use: :meth:`start` with the world (before the trial's clock starts), :meth:`clock_started`, then
    :meth:`observation` and :meth:`motion` as the world is used (:class:`experiments.demo.TapEnv`),
    :meth:`belief` and :meth:`text` after every action, and :meth:`finish` with the world at the end.
    """

    def __init__(self, path, application_id: str = "jaxrecon-demo"):
        self.rr = require_rerun()
        self.path = str(path)
        self.rec = self.rr.RecordingStream(application_id)
        self.rec.save(self.path)
        self._world = None
        self._t0 = time.perf_counter()
        self._motion = 0
        self._centres = None

    def _time(self) -> None:
        steps = 0 if self._world is None else int(self._world.audit.steps)
        self.rec.set_time("step", sequence=steps)
        self.rec.set_time("time", duration=time.perf_counter() - self._t0)

    def start(self, world) -> None:
        """Static scene: the shelf, the camera, the class colours; the true objects at the start."""
        rr, rec = self.rr, self.rec
        self._world = world
        boxes = np.asarray(world.shelf.boxes, np.float64)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/shelf", rr.Boxes3D(mins=boxes[:, 0], sizes=boxes[:, 1] - boxes[:, 0],
                                          colors=[[150, 120, 90, 255]], fill_mode="solid"), static=True)  # fmt: skip
        cam = world.camera
        T = np.asarray(cam.T_world_cam, np.float64)
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), static=True)
        K = np.asarray(cam.intrinsics.K, np.float64)
        rec.log("world/camera/image", rr.Pinhole(image_from_camera=K, width=cam.intrinsics.width,
                                                 height=cam.intrinsics.height, camera_xyz=rr.ViewCoordinates.RDF),
                static=True)  # fmt: skip
        infos = [rr.AnnotationInfo(id=0, label="background", color=[0, 0, 0])]
        infos += [rr.AnnotationInfo(id=i + 1, label=f"object {i}", color=_rgba(i)[:3]) for i in range(len(PALETTE))]
        infos += [rr.AnnotationInfo(id=ROBOT_CLASS, label="robot", color=[235, 235, 235]),
                  rr.AnnotationInfo(id=SHELF_CLASS, label="shelf", color=[120, 96, 72])]  # fmt: skip
        rec.log("world/camera/image/seg", rr.AnnotationContext(infos), static=True)
        self._truth(world)

    def clock_started(self) -> None:
        """The trial's clock starts now (``time`` 0)."""
        self._t0 = time.perf_counter()

    def _truth(self, world) -> None:
        objs = world.truth.objects()
        centres, sizes, colours = [], [], []
        for i, o in enumerate(objs):
            if o.shape == "box":
                size = o.size
            elif o.shape == "cylinder":
                size = (2 * o.radius, 2 * o.radius, o.height)
            else:
                continue
            centres.append(o.position), sizes.append(size), colours.append(_rgba(i))
        self._time()
        yaws = [self.rr.RotationAxisAngle(axis=[0, 0, 1], radians=float(o.yaw)) for o in objs if o.shape != "mesh"]
        self.rec.log("world/truth", self.rr.Boxes3D(centers=centres, sizes=sizes, colors=colours,
                                                    rotation_axis_angles=yaws))  # fmt: skip

    def observation(self, obs) -> None:
        """Depth and segmentation of one observation."""
        self._time()
        self.rec.log("world/camera/image/depth", self.rr.DepthImage(obs.depth_m, meter=1.0))
        self.rec.log("world/camera/image/seg", self.rr.SegmentationImage(seg_classes(obs.seg)))

    def motion(self, path: np.ndarray, steps: tuple[int, int]) -> None:
        """One executed motion: the joint angles at its waypoints and the tcp path, spread over ``steps`` (the
        world's step count before and after it)."""
        rr, rec, world = self.rr, self.rec, self._world
        path = np.asarray(path, np.float64)
        tcp = np.array([world.tcp_pose(q)[:3, 3] for q in path])
        seq = np.linspace(steps[0], steps[1], len(path)).round().astype(np.int64)
        rec.send_columns("robot/q", indexes=[rr.TimeColumn("step", sequence=seq)],
                         columns=rr.Scalars.columns(scalars=path))  # fmt: skip
        rec.send_columns("world/tcp", indexes=[rr.TimeColumn("step", sequence=seq)],
                         columns=rr.Points3D.columns(positions=tcp))  # fmt: skip
        self._time()
        rec.log(f"world/tcp_path/{self._motion}", rr.LineStrips3D([tcp], colors=[[255, 60, 60, 255]], radii=0.002))
        self._motion += 1

    def belief(self, belief) -> None:
        """The belief now: never-observed-free workspace voxels and every object model as a voxel mesh."""
        rr, rec = self.rr, self.rec
        ws = belief.config.workspace
        if self._centres is None:
            self._centres = ws.centres_np()
        self._time()
        occluded = self._centres[np.asarray(belief.net_occluded, bool)]
        rec.log("world/voxels/occluded", rr.Points3D(occluded, radii=0.3 * ws.voxel_m, colors=[[90, 90, 110, 255]]))
        masks = volumes.plausible_volumes(belief)
        grid = belief.models.grid
        for s in np.flatnonzero(np.asarray(belief.models.label) >= 0):
            s = int(s)
            v, f, n = voxel_mesh(masks[s], grid.origin_m, grid.voxel_m, belief.models.T_world_grid[s])
            if len(f):
                rec.log(f"world/objects/{s}", rr.Mesh3D(vertex_positions=v, triangle_indices=f, vertex_normals=n,
                                                       albedo_factor=_rgba(s, 200)))  # fmt: skip

    def text(self, line: str) -> None:
        self._time()
        self.rec.log("log", self.rr.TextLog(line))

    def finish(self, world) -> None:
        """The true objects at the end."""
        self._truth(world)

    def close(self) -> None:
        """Flush and close the file."""
        self.rec.flush()
        self.rec.disconnect()
