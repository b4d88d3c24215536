"""Tests for dexmpc.media.video: real EGL rendering, MP4 output, no-GL fallback."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
from PIL import Image

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported

import mujoco  # noqa: E402, RUF100

from dexmpc.media.video import (  # noqa: E402, RUF100
    VideoRecorder,
    encode_jpeg,
    encode_png,
    sample_frames,
)

REPO = Path(__file__).resolve().parents[1]

XML = """
<mujoco>
  <option timestep="0.002"/>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.1" rgba="0.3 0.5 0.3 1"/>
    <camera name="side" pos="0 -2.5 0.6" xyaxes="1 0 0 0 0.2 1"/>
    <body name="ball" pos="0 0 1.2">
      <freejoint/>
      <geom type="sphere" size="0.15" rgba="0.9 0.1 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
"""

W, H, N = 160, 120, 30


def _model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(XML)


def _record(model: mujoco.MjModel, rec: VideoRecorder, n: int) -> None:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    steps = round(1.0 / (30 * model.opt.timestep))
    for _ in range(n):
        rec.capture(data)
        mujoco.mj_step(model, data, nstep=steps)


def _read_mp4(path: Path) -> list[np.ndarray]:
    with imageio.get_reader(path, format="FFMPEG") as reader:
        return [np.asarray(f) for f in reader]


@pytest.mark.parametrize("camera", ["side", None])
def test_records_mp4_that_decodes(tmp_path: Path, camera: str | None) -> None:
    model = _model()
    out = tmp_path / "run" / "video.mp4"
    with VideoRecorder(model, out, width=W, height=H, camera=camera, keep_frames=5) as rec:
        assert rec.available, "EGL rendering unavailable (install libegl1 libegl-mesa0 ...)"
        _record(model, rec, N)
    assert rec.close() is None  # already closed by the context manager
    assert out.exists()
    assert out.stat().st_size > 0

    decoded = _read_mp4(out)
    assert len(decoded) == N
    assert decoded[0].shape == (H, W, 3)

    kept = rec.frames
    assert len(kept) == 5
    assert all(f.shape == (H, W, 3) and f.dtype == np.uint8 for f in kept)
    # Real content: the picture is not flat, and it changes as the ball falls.
    assert decoded[0].std() > 10
    diff = np.abs(decoded[0].astype(int) - decoded[-1].astype(int)).mean()
    assert diff > 1.0


def test_close_returns_path_and_no_file_without_path(tmp_path: Path) -> None:
    model = _model()
    rec = VideoRecorder(model, tmp_path / "a.mp4", width=W, height=H, camera="side")
    _record(model, rec, 3)
    assert rec.close() == tmp_path / "a.mp4"

    rec = VideoRecorder(model, None, width=W, height=H, keep_frames=2)
    _record(model, rec, 4)
    assert rec.close() is None
    assert len(rec.frames) == 2
    assert rec.frame_count == 4


def test_unknown_camera_raises() -> None:
    with pytest.raises(ValueError, match="nope"):
        VideoRecorder(_model(), None, camera="nope")


_NO_GL_SCRIPT = """
import json, sys, warnings
import mujoco
from dexmpc.media.video import VideoRecorder
model = mujoco.MjModel.from_xml_string(sys.argv[1])
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    rec = VideoRecorder(model, sys.argv[2], width=160, height=120, keep_frames=3)
    data = mujoco.MjData(model)
    for _ in range(3):
        rec.capture(data)
        mujoco.mj_step(model, data)
    result = rec.close()
print(json.dumps({
    "available": rec.available,
    "result": result,
    "frames": len(rec.frames),
    "warnings": [str(w.message) for w in caught],
}))
"""


def test_no_gl_context_warns_and_disables(tmp_path: Path) -> None:
    # A real failure: EGL is loaded, but libglvnd finds no vendor driver, so
    # eglGetDisplay/eglInitialize fail inside mujoco.Renderer().
    env = dict(os.environ)
    env.update(
        MUJOCO_GL="egl",
        __EGL_VENDOR_LIBRARY_FILENAMES=str(tmp_path / "no_such_vendor.json"),
        PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")])),
    )
    out = tmp_path / "never.mp4"
    proc = subprocess.run(
        [sys.executable, "-c", _NO_GL_SCRIPT, XML, str(out)],
        check=False,
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["available"] is False
    assert res["result"] is None
    assert res["frames"] == 0
    msgs = [m for m in res["warnings"] if m.startswith("video disabled: no OpenGL context (")]
    assert len(msgs) == 1, res["warnings"]
    assert msgs[0].endswith("metrics are unaffected")
    assert not out.exists()


def test_sample_frames() -> None:
    frames = [np.full((2, 2, 3), i, np.uint8) for i in range(10)]
    picked = sample_frames(frames, 4)
    assert [int(f[0, 0, 0]) for f in picked] == [0, 3, 6, 9]
    assert len(sample_frames(frames, 20)) == 10
    assert sample_frames(frames, 0) == []
    assert sample_frames([], 3) == []


def test_encode_png_and_jpeg() -> None:
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, size=(H, W, 3), dtype=np.uint8)

    png = encode_png(frame)
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    img = Image.open(io.BytesIO(png))
    assert img.format == "PNG"
    assert img.size == (W, H)
    assert np.array_equal(np.asarray(img), frame)

    jpg = encode_jpeg(frame, quality=70)
    assert jpg.startswith(b"\xff\xd8")
    img = Image.open(io.BytesIO(jpg))
    assert img.format == "JPEG"
    assert img.size == (W, H)


def _child_pids() -> list[int]:
    pid = os.getpid()
    return [int(c) for t in Path(f"/proc/{pid}/task").iterdir() for c in (t / "children").read_text().split()]


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc to find the ffmpeg process")
def test_an_interrupt_during_a_frame_write_leaves_a_video_with_every_frame(tmp_path: Path) -> None:
    """Ctrl-C while a frame is going down the pipe to ffmpeg waits until the frame is written, so
    the recording closes as a playable video (imageio kills ffmpeg on an interrupt inside its write,
    which leaves an MP4 with no index). ffmpeg is paused so that the interrupt lands in the write."""
    import signal
    import threading

    model = _model()
    out = tmp_path / "v.mp4"
    rec = VideoRecorder(model, out, width=640, height=480, camera="side")  # a frame overfills the pipe
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    before = set(_child_pids())
    rec.capture(data)
    (ffmpeg,) = set(_child_pids()) - before

    def interrupt_then_resume() -> None:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)
        os.kill(ffmpeg, signal.SIGCONT)

    # Ctrl-C's own handler, as in a terminal: a job started in the background (`cmd &` from a
    # script) inherits SIGINT ignored, and Python then installs none
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    os.kill(ffmpeg, signal.SIGSTOP)
    threading.Timer(0.3, interrupt_then_resume).start()
    try:
        with pytest.raises(KeyboardInterrupt):
            rec.capture(data)  # blocks in the write until ffmpeg resumes
    finally:
        signal.signal(signal.SIGINT, previous)
    assert rec.close() == out
    assert len(_read_mp4(out)) == rec.frame_count == 2
