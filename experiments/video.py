"""The demo's video: the camera's colour frames of the robot at work, recorded while a world executes motions.

:class:`FrameRecorder` hooks into :meth:`sims.world.World.record_frames`: it keeps a frame every
``every_n_steps`` execution steps (a step moves the tcp at most 1 cm), plus one when it is attached and one when
it is detached. It keeps at most ``max_frames``: when full it drops every other frame and doubles its interval, so
the frames stay evenly spaced in steps whatever the length of the run, and at most about ``2 * max_frames``
frames are ever rendered (about 8 ms each at 320 x 320 on this machine's CPU). Frames are kept
zlib-compressed (about 20 kB each instead of 300 kB).

:func:`write_video` encodes the frames as an H.264 mp4 with imageio and imageio-ffmpeg (the ``demo`` extra);
without them (or without an ffmpeg binary) it writes an animated GIF with Pillow instead, and says so.
"""

from __future__ import annotations

import dataclasses
import warnings
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np

#: Frames per second of the video.
DEFAULT_FPS = 30
#: Most frames a recorder keeps (at 30 fps: 40 s of video).
DEFAULT_MAX_FRAMES = 1200
#: Frames of the GIF fallback at most (every k-th frame is kept).
GIF_MAX_FRAMES = 300


class FrameRecorder:
    """Records a world's camera frames during execution; off until :meth:`attach`.

    Args:
      every_n_steps: initial interval, in execution steps, between frames.
      max_frames: most frames kept (>= 2); when full, every other frame is dropped and the interval doubles.
      shadows: render shadows (slower; the benchmark scenes cast none).
    """

    def __init__(self, every_n_steps: int = 4, max_frames: int = DEFAULT_MAX_FRAMES, shadows: bool = False):
        if every_n_steps < 1 or max_frames < 2:
            raise ValueError(f"need every_n_steps >= 1 and max_frames >= 2, got {every_n_steps}, {max_frames}")
        self.every_n_steps = int(every_n_steps)
        self.max_frames = int(max_frames)
        self.shadows = bool(shadows)
        self.rendered = 0  # frames rendered in all, kept or dropped
        self.shape: tuple[int, int, int] | None = None
        self._frames: list[bytes] = []
        self._steps: list[int] = []
        self._world = None

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def steps(self) -> list[int]:
        """The world's execution step of each kept frame."""
        return list(self._steps)

    def attach(self, world) -> None:
        """Start recording ``world`` (a :class:`sims.world.World`): one frame now, then every k steps."""
        self._world = world
        self.add(world.render_rgb(self.shadows), world.audit.steps)
        world.record_frames(self.add, self.every_n_steps, self.shadows)

    def detach(self) -> None:
        """Stop recording, with a last frame of the world as it is now."""
        world, self._world = self._world, None
        if world is not None:
            world.record_frames(None)
            if not self._steps or self._steps[-1] != world.audit.steps:
                self.add(world.render_rgb(self.shadows), world.audit.steps)

    def add(self, rgb: np.ndarray, step: int) -> None:
        """Keep one (H, W, 3) uint8 frame taken at execution step ``step`` (the world's callback)."""
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if self.shape is None:
            self.shape = tuple(rgb.shape)
        elif tuple(rgb.shape) != self.shape:
            raise ValueError(f"frame of shape {rgb.shape}, expected {self.shape}")
        self.rendered += 1
        self._frames.append(zlib.compress(rgb.tobytes(), 1))
        self._steps.append(int(step))
        if len(self._frames) >= self.max_frames:
            self._frames, self._steps = self._frames[::2], self._steps[::2]
            self.every_n_steps *= 2
            if self._world is not None:
                self._world.record_frames(self.add, self.every_n_steps, self.shadows)

    def frames(self, stride: int = 1) -> Iterator[np.ndarray]:
        """The kept frames, every ``stride``-th, decompressed one at a time."""
        for data in self._frames[::stride]:
            yield np.frombuffer(zlib.decompress(data), np.uint8).reshape(self.shape)


@dataclasses.dataclass(frozen=True)
class VideoFile:
    """What :func:`write_video` wrote: ``path``, ``format`` ("mp4" or "gif"), ``frames``, and ``note`` (why
    the fallback was used, "" for mp4)."""

    path: Path
    format: str
    frames: int
    note: str = ""


def _ffmpeg_problem() -> str:
    """ "" when imageio can write mp4 through an ffmpeg binary, else why not."""
    try:
        import imageio  # noqa: F401
        import imageio_ffmpeg
    except ImportError as e:
        return f"{e.name} is not installed (pip install 'jaxrecon[demo]')"
    try:
        imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError as e:
        return f"no ffmpeg binary ({e})"
    return ""


def write_video(
    recorder: FrameRecorder, path: str | Path, fps: int = DEFAULT_FPS, force_gif: bool = False
) -> VideoFile:
    """Encode the recorder's frames as ``path`` (an mp4); without imageio-ffmpeg (or with ``force_gif``) write
    an animated GIF beside it (``path`` with suffix .gif, at most :data:`GIF_MAX_FRAMES` frames) instead.

    Raises:
      ValueError: the recorder holds no frame.
    """
    if not len(recorder):
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():  # JAX warns of any fork; imageio-ffmpeg's are fork-execs of ffmpeg
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        problem = "a GIF was asked for" if force_gif else _ffmpeg_problem()
        if not problem:
            _write_mp4(recorder, path, fps)
            return VideoFile(path, "mp4", len(recorder))
    gif = path.with_suffix(".gif")
    n = _write_gif(recorder, gif, fps)
    return VideoFile(gif, "gif", n, note=f"wrote an animated GIF instead of an mp4: {problem}")


def _write_mp4(recorder: FrameRecorder, path: Path, fps: int) -> None:
    import imageio.v2 as imageio

    writer = imageio.get_writer(
        path, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p", quality=7,
        macro_block_size=16, ffmpeg_log_level="error",
    )  # fmt: skip
    try:
        for frame in recorder.frames():
            writer.append_data(frame)
    finally:
        writer.close()


def _write_gif(recorder: FrameRecorder, path: Path, fps: int) -> int:
    """Every k-th frame (at most :data:`GIF_MAX_FRAMES`) as an animated GIF at the same speed; frames written."""
    from PIL import Image

    stride = max(1, -(-len(recorder) // GIF_MAX_FRAMES))
    images = [Image.fromarray(f) for f in recorder.frames(stride)]
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 * stride / fps), loop=0)
    return len(images)
