"""The GUI's "record the next N seconds": plant states kept at each control step, an MP4 made later.

The control loop calls :meth:`Recording.add` at every step; that only copies ``qpos`` into a
preallocated buffer (rendering there would slow the loop). Once :attr:`Recording.full`,
:meth:`Recording.write_async` replays the states on the recording's own model copy and MjData
(mj_forward per frame), renders them offscreen and encodes them with the run's video writer
(`dexmpc.media.video.VideoRecorder`, same "side" camera, written to a temporary name and renamed)
in a background thread at the lowest CPU priority, one frame at a time, so the planner beside it
keeps its cores. ``status`` is one line for the page.
"""

from __future__ import annotations

import contextlib
import copy
import math
import os
import sys
import threading
from pathlib import Path

import mujoco
import numpy as np

from dexmpc.cost.weights import ConfigError
from dexmpc.runtime.closed_loop import CONTROL_HZ
from dexmpc.runtime.outputs import check_output_path

__all__ = ["MAX_RECORDING_S", "RECORDING_SUFFIXES", "Recording"]

MAX_RECORDING_S = 120.0  # a longer one is better made with `dexmpc run --video`
RECORDING_SUFFIXES = (".mp4",)
MAX_SIZE = 4096  # pixels, either side
# A call this much before a frame is due still takes it: control steps come with float (or wall
# clock) jitter around the frame times, and calls at twice the frame rate must not all count.
DUE_TOLERANCE = 0.25  # of a frame period


class Recording:
    """The next `seconds` of plant states at `fps` frames per second of the times given to
    :meth:`add`, then an MP4 at `path` (see the module's docstring).

    Frames are spaced 1/fps apart in the `time` passed to add, not by the number of calls: a
    pause (the same time again) adds nothing, and a jump in time (a step later than a quarter
    period past a frame's time, or back, as after a reset) takes one frame there and starts the
    spacing anew instead of filling the gap. Bad arguments raise ConfigError (one line) before any frame.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        seconds: float,
        path: str | Path,
        fps: int = 30,
        width: int = 640,
        height: int = 480,
        camera: str | int | None = "side",
    ) -> None:
        if isinstance(seconds, bool) or not isinstance(seconds, int | float) or not math.isfinite(seconds):
            raise ConfigError(f"recording seconds must be a number in (0, {MAX_RECORDING_S:g}] (got {seconds!r})")
        if not 0.0 < seconds <= MAX_RECORDING_S:
            raise ConfigError(f"recording seconds must be in (0, {MAX_RECORDING_S:g}] (got {seconds:g})")
        if isinstance(fps, bool) or not isinstance(fps, int) or not 1 <= fps <= CONTROL_HZ:
            raise ConfigError(f"recording fps must be a whole number from 1 to {CONTROL_HZ:g}, the control rate "
                              f"(got {fps!r})")  # fmt: skip
        for name, size in (("width", width), ("height", height)):
            if isinstance(size, bool) or not isinstance(size, int) or not 2 <= size <= MAX_SIZE:
                raise ConfigError(f"recording {name} must be a whole number of pixels from 2 to {MAX_SIZE} "
                                  f"(got {size!r})")  # fmt: skip
        check_output_path(path, "recording", RECORDING_SUFFIXES)
        from dexmpc.media.video import resolve_camera  # deferred: imageio

        try:
            resolve_camera(model, camera)
        except ValueError as exc:
            raise ConfigError(f"recording camera: {exc}") from None

        self.seconds = float(seconds)
        self.path = Path(path).expanduser()
        self.fps, self.width, self.height, self.camera = fps, width, height, camera
        # own copy: the renderer changes the model's visual options, and the GUI's model may change
        self._model = copy.deepcopy(model)
        self.frame_total = max(1, round(self.seconds * fps))
        self._qpos = np.empty((self.frame_total, model.nq))
        self._times = np.empty(self.frame_total)
        self._period = 1.0 / fps
        self._next_due = -math.inf
        self._last_time = -math.inf
        self.frame_count = 0  # frames kept so far
        self.encoded = 0  # frames rendered and encoded so far
        self.error: str | None = None  # one line when the MP4 could not be made
        self.result_path: Path | None = None  # the MP4, once written
        self.cancelled = False
        self._cancel = threading.Event()
        self._thread: threading.Thread | None = None

    # --- the control loop's side: cheap --------------------------------------------------------

    def add(self, time: float, qpos: np.ndarray) -> None:
        """Keep the state at `time` if a frame is due (a copy of `qpos`); nothing once full."""
        if self.frame_count >= self.frame_total or self._thread is not None:
            return
        tolerance = DUE_TOLERANCE * self._period
        went_back, self._last_time = time < self._last_time, time
        if went_back or time > self._next_due + tolerance:
            due = time  # the first call, late, a jump or a reset: the spacing starts again here
        elif time >= self._next_due - tolerance:
            due = self._next_due  # on time: keep the grid, no drift from jitter
        else:
            return
        self._qpos[self.frame_count] = qpos
        self._times[self.frame_count] = time
        self.frame_count += 1
        self._next_due = due + self._period

    @property
    def full(self) -> bool:
        """All `seconds` of frames are in."""
        return self.frame_count >= self.frame_total

    @property
    def recorded_s(self) -> float:
        return self.frame_count / self.fps

    # --- the MP4 ----------------------------------------------------------------------------

    def write_async(self) -> threading.Thread:
        """Start rendering and encoding the frames kept so far (all of them once `full`; earlier,
        if the user stops the recording) in a background thread, and return it; a second call
        returns the same thread. ConfigError if no frame is in yet."""
        if self._thread is None:
            if self.frame_count == 0:
                raise ConfigError("nothing recorded yet: the simulation has not run since the recording began")
            self._thread = threading.Thread(target=self._write, name="dexmpc-gui-recording", daemon=True)
            self._thread.start()
        return self._thread

    def cancel(self) -> None:
        """Stop encoding (or never start it) and leave no file; the GUI calls it when it closes."""
        self._cancel.set()

    @property
    def done(self) -> bool:
        """Saved, failed or cancelled: nothing more will happen."""
        return self.result_path is not None or self.error is not None or self.cancelled

    @property
    def status(self) -> str:
        """One line for the page: recording, encoding, saved, failed or cancelled."""
        if self.result_path is not None:
            return f"saved {self.result_path}"
        if self.error is not None:
            return f"failed: {self.error}"
        if self.cancelled:
            return "cancelled"
        if self._thread is not None:
            return f"encoding {self.encoded}/{self.frame_count} frames"
        return f"recording {self.recorded_s:.1f}/{self.seconds:g} s"

    def _write(self) -> None:
        _lower_this_threads_priority()  # before the encoder's process starts: it inherits it
        from dexmpc.media.video import VideoRecorder  # deferred: imageio and a GL context

        recorder = None
        try:
            # the GL context is made (and only used) in this thread
            recorder = VideoRecorder(
                self._model, self.path, width=self.width, height=self.height, fps=self.fps, camera=self.camera
            )
            if not recorder.available:
                self.error = recorder.error or "offscreen rendering unavailable"
                return
            data = mujoco.MjData(self._model)
            for i in range(self.frame_count):
                if self._cancel.is_set():
                    self.cancelled = True
                    return
                data.qpos[:] = self._qpos[i]
                data.time = self._times[i]
                mujoco.mj_forward(self._model, data)
                recorder.capture(data)
                if recorder.error is not None:
                    break
                self.encoded = i + 1
            written = recorder.close()
            if written is None:
                self.error = recorder.error or "no video was written"
            else:
                self.result_path = written
        except Exception as exc:  # the GUI shows the reason; the loop goes on
            self.error = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
        finally:
            if recorder is not None and self.result_path is None:
                with contextlib.suppress(Exception):  # the reason is kept already
                    recorder.discard()  # no half-written file; GL freed in the thread that made it

def _lower_this_threads_priority() -> None:
    """Nice 19 for the calling thread only (Linux sets priorities per thread); elsewhere a no-op."""
    if sys.platform.startswith("linux"):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        except OSError:  # not permitted here: encode at the normal priority
            pass
