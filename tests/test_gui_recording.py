"""Tests for dexmpc.gui.recording: the GUI's "record the next N seconds", real rendering and encoding
on the rolling scene."""

from __future__ import annotations

import os
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is first imported

from pathlib import Path

import imageio.v2 as imageio
import mujoco
import numpy as np
import pytest
from conftest import ball_in_motion

from dexmpc.cost.weights import ConfigError
from dexmpc.gui.recording import Recording

W, H, FPS = 160, 120, 30
TIMEOUT_S = 120  # a bounded wait for the background thread, not a timing assertion


def _record(scene, rec: Recording, *, moving: bool = True) -> None:
    """Feed `rec` one state per 30 Hz control step of a simulated motion until it is full."""
    model = scene.model
    data = ball_in_motion(scene)
    if not moving:
        data.qvel[:] = 0.0
    steps = round(1.0 / (FPS * model.opt.timestep))
    while not rec.full:
        rec.add(data.time, data.qpos)
        if moving:
            mujoco.mj_step(model, data, nstep=steps)
        else:
            data.time += steps * model.opt.timestep


def _write(rec: Recording) -> None:
    thread = rec.write_async()
    thread.join(TIMEOUT_S)
    assert not thread.is_alive(), rec.status


def _read_mp4(path: Path) -> list[np.ndarray]:
    with imageio.get_reader(path, format="FFMPEG") as reader:
        return [np.asarray(f) for f in reader]


def _recording(scene, tmp_path: Path, seconds: float = 1.0, name: str = "clip.mp4") -> Recording:
    return Recording(scene.model, seconds, tmp_path / name, fps=FPS, width=W, height=H)


@pytest.fixture(scope="module")
def moving_clip(scene, tmp_path_factory: pytest.TempPathFactory, offscreen_rendering: None) -> Recording:
    """A 1-s recording of the ball moving in the hand, written (shared: rendering is slow here)."""
    rec = _recording(scene, tmp_path_factory.mktemp("moving"))
    _record(scene, rec)
    _write(rec)
    return rec


def test_one_second_decodes_to_30_frames(moving_clip: Recording) -> None:
    frames = _read_mp4(moving_clip.path)
    assert (len(frames), frames[0].shape) == (30, (H, W, 3))


def test_frames_follow_the_ball(moving_clip: Recording, scene, tmp_path: Path) -> None:
    """First and last frame differ when the ball moves, far more than when nothing moves (codec noise)."""
    still = _recording(scene, tmp_path, seconds=0.1)
    _record(scene, still, moving=False)
    _write(still)
    changes = []
    for rec in (moving_clip, still):
        frames = _read_mp4(rec.path)
        changes.append(np.abs(frames[-1].astype(float) - frames[0]).mean())
    assert changes[0] > 10 * changes[1] + 0.5, changes


def test_status_says_saved_with_the_path(moving_clip: Recording) -> None:
    assert (moving_clip.status, moving_clip.error) == (f"saved {moving_clip.path}", None)


def test_status_while_recording(scene, tmp_path: Path) -> None:
    rec = _recording(scene, tmp_path, seconds=10)
    qpos = scene.model.qpos0
    for step in range(96):  # 3.2 s at 30 Hz
        rec.add(step / FPS, qpos)
    assert rec.status == "recording 3.2/10 s"


def test_paused_time_adds_no_frames(scene, tmp_path: Path) -> None:
    rec = _recording(scene, tmp_path)
    for _ in range(20):
        rec.add(0.5, scene.model.qpos0)
    assert rec.frame_count == 1


def test_a_jump_in_time_does_not_fill_the_gap(scene, tmp_path: Path) -> None:
    """15 steps, a pause of 10 s, 15 steps: 30 frames, full only with the last step."""
    rec = _recording(scene, tmp_path)
    times = [k / FPS for k in range(15)] + [10.0 + k / FPS for k in range(15)]
    counts = []
    for t in times:
        rec.add(t, scene.model.qpos0)
        counts.append(rec.frame_count)
    assert counts == list(range(1, 31))


def test_frames_are_spaced_by_time_not_by_calls(scene, tmp_path: Path) -> None:
    """A second of calls at 30 Hz for a 2-s, 10 fps recording: every third call keeps a frame."""
    rec = Recording(scene.model, 2.0, tmp_path / "clip.mp4", fps=10, width=W, height=H)
    for step in range(30):
        rec.add(step / 30.0, scene.model.qpos0)
    assert rec.frame_count == 10


def test_write_before_any_frame_is_one_line(scene, tmp_path: Path) -> None:
    rec = _recording(scene, tmp_path)
    with pytest.raises(ConfigError, match=r"^nothing recorded yet: [^\n]*$"):
        rec.write_async()


def test_a_folder_replaced_by_a_file_fails_with_a_reason_and_no_video(
    scene, tmp_path: Path, offscreen_rendering: None
) -> None:
    folder = tmp_path / "out"
    folder.mkdir()
    rec = Recording(scene.model, 0.1, folder / "clip.mp4", width=W, height=H)
    _record(scene, rec)
    folder.rmdir()
    folder.write_text("not a folder")  # the writer cannot make the folder again
    _write(rec)
    assert rec.status.startswith(f"failed: cannot write video {folder / 'clip.mp4'}: "), rec.status
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_cancel_leaves_no_file(scene, tmp_path: Path, offscreen_rendering: None) -> None:
    rec = _recording(scene, tmp_path, seconds=0.5)
    _record(scene, rec)
    rec.cancel()
    _write(rec)
    assert (rec.status, sorted(p.name for p in tmp_path.iterdir())) == ("cancelled", [])


@pytest.mark.parametrize(
    ("seconds", "name", "message"),
    [
        (0, "clip.mp4", "recording seconds must be in (0, 120]"),
        (-1.0, "clip.mp4", "recording seconds must be in (0, 120]"),
        (120.5, "clip.mp4", "recording seconds must be in (0, 120]"),
        (float("nan"), "clip.mp4", "recording seconds must be a number"),
        ("ten", "clip.mp4", "recording seconds must be a number"),
        (1.0, "clip.avi", "the name must end in .mp4"),
        (1.0, "missing/clip.mp4", "does not exist"),
    ],
)
def test_bad_input_is_one_line(scene, tmp_path: Path, seconds: object, name: str, message: str) -> None:
    with pytest.raises(ConfigError) as caught:
        Recording(scene.model, seconds, tmp_path / name)  # type: ignore[arg-type]
    text = str(caught.value)
    assert message in text and "\n" not in text, text


def test_a_folder_that_cannot_be_written_is_one_line(scene) -> None:
    with pytest.raises(ConfigError, match=r"^cannot write recording /sys/clip\.mp4: [^\n]*is not writable"):
        Recording(scene.model, 1.0, "/sys/clip.mp4")  # /sys refuses new files, even to root


def test_an_unknown_camera_is_one_line(scene, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^recording camera: camera 'top' not found in model$"):
        Recording(scene.model, 1.0, tmp_path / "clip.mp4", camera="top")


_NO_GL_SCRIPT = """
import sys
from dexmpc.gui.recording import Recording
from dexmpc.models.scene import build_scene
model = build_scene().model
rec = Recording(model, 0.1, sys.argv[1], width=32, height=32)
for step in range(3):
    rec.add(step / 30, model.qpos0)
rec.write_async().join(60)
print(rec.status)
"""


def test_without_opengl_the_status_says_why(tmp_path: Path, repo_root: Path) -> None:
    """A real failure (libglvnd finds no EGL driver): the status names it, no file is written."""
    env = dict(os.environ, MUJOCO_GL="egl", __EGL_VENDOR_LIBRARY_FILENAMES=str(tmp_path / "no_such_vendor.json"))
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(repo_root), env.get("PYTHONPATH")]))
    out = tmp_path / "never.mp4"
    proc = subprocess.run(
        [sys.executable, "-W", "ignore", "-c", _NO_GL_SCRIPT, str(out)],
        check=False, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    status = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else proc.stderr
    assert (status.startswith("failed: no OpenGL context ("), out.exists()) == (True, False), status
