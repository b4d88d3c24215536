"""Headless offscreen rendering of a MuJoCo simulation to an MP4 file.

Rendering uses EGL (``MUJOCO_GL=egl``). MuJoCo picks its GL backend once, when
``mujoco`` is first imported anywhere in the process, so the CLI calls
:func:`ensure_headless_gl` before importing anything that imports mujoco; this
module also does it at import time, which only helps if it is imported first.

System packages (Debian 12) that provide libEGL with Mesa's software driver
(llvmpipe), needed on machines without a GPU driver; CI installs them with::

    apt-get install -y libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2

Python packages: mujoco, imageio, imageio-ffmpeg, Pillow, numpy.
"""

from __future__ import annotations

import collections
import contextlib
import io
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import imageio.v2 as imageio
import numpy as np
from PIL import Image

# Must run before the first `import mujoco` in the process to take effect.
_MUJOCO_PREIMPORTED_WITHOUT_GL = "mujoco" in sys.modules and "MUJOCO_GL" not in os.environ
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402, RUF100

from dexmpc.runtime.outputs import interrupts_held  # noqa: E402

__all__ = [
    "VIDEO_SUFFIXES",
    "VideoRecorder",
    "encode_jpeg",
    "encode_png",
    "ensure_headless_gl",
    "resolve_camera",
    "sample_frames",
]

# file names the H.264 writer below can produce (ffmpeg picks the container from the extension)
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv")

# Without these, EGL/llvmpipe offscreen rendering is several times slower.
_SHADOW_SIZE = 1024
_OFF_SAMPLES = 0


def ensure_headless_gl() -> str:
    """Default ``MUJOCO_GL`` to ``egl``; call before mujoco is first imported."""
    return os.environ.setdefault("MUJOCO_GL", "egl")


def _free_camera(model: mujoco.MjModel) -> mujoco.MjvCamera:
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, cam)
    cam.lookat[:] = model.stat.center
    cam.distance = max(1.5 * float(model.stat.extent), 0.5)
    cam.elevation = -20.0
    return cam


def resolve_camera(model: mujoco.MjModel, camera: str | int | None) -> int | mujoco.MjvCamera:
    """`camera` (a name, an id, -1 or None: a free camera on the whole model) as the renderer takes
    it; ValueError (one line) if the model has no such camera."""
    if camera is None:
        return _free_camera(model)
    if isinstance(camera, str):
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if cam_id < 0:
            raise ValueError(f"camera {camera!r} not found in model")
        return cam_id
    if not -1 <= camera < model.ncam:
        raise ValueError(f"camera id {camera} out of range [-1, {model.ncam})")
    return _free_camera(model) if camera == -1 else camera


class VideoRecorder:
    """Render frames of a simulation offscreen and write them to an MP4.

    The renderer is created for ``model`` itself: its ``vis.quality.shadowsize``,
    ``vis.quality.offsamples`` and (if too small) ``vis.global_.offwidth`` /
    ``offheight`` are changed in place; these affect only rendering.

    Call :meth:`capture` once per ``1 / fps`` seconds of simulated time. With
    ``path=None`` nothing is written (frames are only kept, see ``keep_frames``).
    If no OpenGL context can be created, the recorder warns once, keeps the reason
    in ``error`` and becomes a no-op (``available`` is False).

    The video is written to a temporary name beside ``path`` and renamed to it by
    :meth:`close`, so a failed or interrupted run leaves no broken file; if writing
    fails, the recorder stops writing, removes the temporary file and keeps the
    reason in ``error`` (one line); the run goes on.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        path: str | Path | None,
        *,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        camera: str | int | None = None,
        keep_frames: int = 0,
    ) -> None:
        self.path: Path | None = Path(path).expanduser() if path is not None else None
        self.error: str | None = None
        self._partial = (
            self.path.with_name(f".{self.path.stem}.{os.getpid()}.partial{self.path.suffix}") if self.path else None
        )
        self.width = width
        self.height = height
        self.fps = fps
        self.frame_count = 0
        self.available = False
        self._camera = resolve_camera(model, camera)
        self._frames: collections.deque[np.ndarray] = collections.deque(maxlen=max(keep_frames, 0))
        self._writer: Any = None
        self._renderer: mujoco.Renderer | None = None

        model.vis.quality.shadowsize = _SHADOW_SIZE
        model.vis.quality.offsamples = _OFF_SAMPLES
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        try:
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as exc:  # noqa: BLE001, RUF100 - any GL failure disables video
            reason = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
            reason += f"; MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}"
            if _MUJOCO_PREIMPORTED_WITHOUT_GL:
                reason += "; mujoco was imported before MUJOCO_GL was set"
            self.error = f"no OpenGL context ({reason})"
            warnings.warn(
                f"video disabled: {self.error}; metrics are unaffected",
                RuntimeWarning,
                stacklevel=2,
            )
            return
        self.available = True

    @property
    def frames(self) -> list[np.ndarray]:
        """The last ``keep_frames`` rendered frames (H x W x 3 uint8), oldest first."""
        return list(self._frames)

    def capture(self, data: mujoco.MjData) -> None:
        """Render ``data`` (already forwarded, e.g. by mj_step) as one frame."""
        if self._renderer is None:
            return
        self._renderer.update_scene(data, camera=self._camera)
        frame = self._renderer.render()
        self.frame_count += 1
        if self._frames.maxlen:
            self._frames.append(frame)
        if self.path is not None:
            self._write(frame)

    def _write(self, frame: np.ndarray) -> None:
        # An interrupt inside the pipe write makes imageio kill ffmpeg, which leaves a file with no
        # index (unplayable) that close() would then rename; so it waits until the frame is written.
        with interrupts_held(deliver_after=True):
            self._write_frame(frame)

    def _write_frame(self, frame: np.ndarray) -> None:
        try:
            if self._writer is None:
                assert self._partial is not None
                self._partial.parent.mkdir(parents=True, exist_ok=True)
                self._writer = imageio.get_writer(
                    self._partial,
                    format="FFMPEG",
                    fps=self.fps,
                    codec="libx264",
                    pixelformat="yuv420p",
                    macro_block_size=2,
                    ffmpeg_log_level="error",
                )
            self._writer.append_data(frame)
        except Exception as exc:  # a video that cannot be written must not end the run
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        self.error = f"cannot write video {self.path}: {' '.join(str(exc).split()) or type(exc).__name__}"[:300]
        self.path = None
        self._discard()

    def _discard(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.close()
            except Exception:  # the file is removed anyway
                pass
        if self._partial is not None:
            with contextlib.suppress(FileNotFoundError, NotADirectoryError):  # its folder may be gone too
                self._partial.unlink()

    def discard(self) -> None:
        """Stop without a video: remove the temporary file, free GL (a cancelled recording)."""
        self.path = None
        self._discard()
        self.close()

    def close(self) -> Path | None:
        """Finish the video (rename it from its temporary name), free GL; return its path (None if
        nothing was written; see ``error``)."""
        written = None
        if self._writer is not None:
            writer, self._writer = self._writer, None
            try:
                writer.close()
                assert self._partial is not None and self.path is not None
                os.replace(self._partial, self.path)
                written = self.path
            except Exception as exc:
                self._fail(exc)
            except BaseException:  # a second Ctrl-C while finishing: no half-written file
                self._discard()
                raise
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        return written

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def sample_frames(frames: Sequence[np.ndarray], count: int) -> list[np.ndarray]:
    """Return ``count`` evenly spaced frames (first and last included)."""
    n = len(frames)
    if count <= 0 or n == 0:
        return []
    if count >= n:
        return list(frames)
    idx = np.linspace(0, n - 1, count).round().astype(int)
    return [frames[i] for i in idx]


def _to_image(frame: np.ndarray) -> Image.Image:
    arr = np.asarray(frame)
    if arr.dtype != np.uint8:
        raise ValueError(f"expected a uint8 frame, got {arr.dtype}")
    return Image.fromarray(arr)


def encode_png(frame: np.ndarray) -> bytes:
    """Encode an H x W x 3 (or 4) uint8 frame as PNG."""
    buf = io.BytesIO()
    _to_image(frame).save(buf, format="PNG")
    return buf.getvalue()


def encode_jpeg(frame: np.ndarray, quality: int = 85) -> bytes:
    """Encode an H x W x 3 uint8 frame as JPEG."""
    buf = io.BytesIO()
    _to_image(frame).convert("RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()
