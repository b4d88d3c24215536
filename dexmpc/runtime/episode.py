"""One episode of a task, end to end: scene, weights, closed loop, optional video/viewer, result.

`run_task` returns ``(result, log)``: ``result`` is a JSON-serialisable dict (see `run_task`) and
``log`` the `EpisodeLog` (plant sensors and per-term costs at every control step) for plotting.
If the run is interrupted (Ctrl-C), it raises `EpisodeInterrupted`, which carries the same pair
for the part that ran (``result["interrupted"]`` is True there).
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import tempfile
import threading
import time as wallclock
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from pydantic import BaseModel, ValidationError

from dexmpc.cost.weights import ConfigError, CostConfig, load_cost_config, validation_message
from dexmpc.models.scene import Scene, SceneOptions, build_scene
from dexmpc.planners.predictive_sampling import PlannerConfig
from dexmpc.runtime.closed_loop import CONTROL_HZ, ClosedLoop
from dexmpc.tasks.base import EpisodeLog
from dexmpc.tasks.registry import get_task_class, make_task

DEFAULT_DURATION_S = 120.0  # simulated seconds when neither the caller nor the task says
MAX_DURATION_S = 24 * 3600.0  # simulated seconds; longer is a typo, not an experiment

# on_progress(simulated seconds so far, total simulated seconds)
ProgressCallback = Callable[[float, float], None]


class EpisodeInterrupted(Exception):  # not an error: the user stopped the run
    """The run was stopped (Ctrl-C); `result` and `log` cover the part that ran."""

    def __init__(self, result: dict, log: EpisodeLog) -> None:
        super().__init__("episode interrupted")
        self.result = result
        self.log = log


def to_jsonable(obj: Any) -> Any:
    """Plain JSON types: tuples/arrays -> lists, numpy scalars -> float/int, NaN/inf -> None."""
    if isinstance(obj, BaseModel):
        obj = obj.model_dump()
    elif is_dataclass(obj) and not isinstance(obj, type):
        obj = asdict(obj)
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | np.ndarray):
        return [to_jsonable(v) for v in (obj.tolist() if isinstance(obj, np.ndarray) else obj)]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        value = float(obj)
        return value if math.isfinite(value) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write `text` to `path` (``~`` expanded) through a temporary file in the same folder renamed
    over it, so a reader never sees half a file; ConfigError (one line) if it cannot be written."""
    path = Path(path).expanduser()
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ConfigError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:  # Ctrl-C half-way: no temporary file left behind
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_json(path: str | Path, data: dict) -> Path:
    """Write `data` (made JSON-safe) to `path`, indented and atomically; ConfigError if it cannot be."""
    return write_text_atomic(path, json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n")


def check_output_path(path: str | Path | None, what: str, suffixes: tuple[str, ...] = ()) -> None:
    """Fail before a long run, not after it, when an output cannot be written: its folder missing
    or not writable (a temporary file is tried there), the path a folder, or (with `suffixes`)
    a name without one of those extensions. ConfigError with a one-line message."""
    if path is None:
        return
    target = Path(path).expanduser()
    if suffixes and target.suffix.lower() not in suffixes:
        raise ConfigError(f"cannot write {what} {path}: the name must end in {' or '.join(suffixes)}")
    if target.is_dir():
        raise ConfigError(f"cannot write {what} {path}: it is a folder")
    parent = target.resolve().parent
    if not parent.is_dir():
        raise ConfigError(f"cannot write {what} {path}: folder {parent} does not exist")
    try:
        fd, probe = tempfile.mkstemp(dir=parent, prefix=".dexmpc-write-check-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"cannot write {what} {path}: folder {parent} is not writable ({exc.strerror})") from None
    if target.exists() and not os.access(target, os.W_OK):
        raise ConfigError(f"cannot write {what} {path}: the file is not writable")


@contextmanager
def interrupts_held() -> Iterator[list[int]]:
    """Hold Ctrl-C and SIGTERM while result files are being finished, so a second Ctrl-C cannot
    leave a half-written file; yields the signals that came meanwhile (the caller is stopping
    anyway, or its result is complete). Only the main thread can; elsewhere nothing is held."""
    held: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield held
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig in previous:
        signal.signal(sig, lambda signum, _frame: held.append(signum))
    try:
        yield held
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def scene_config(scene: Scene) -> dict:
    opts = scene.options
    out = {
        "hand": opts.hand,
        "tilt_deg": float(opts.tilt_deg),
        "timestep": float(opts.timestep),
        "ball_radius": float(opts.ball_radius),
    }
    if opts.model_path:
        out["model_path"] = str(Path(opts.model_path).expanduser().resolve())
    return out


def open_viewer(model: mujoco.MjModel, data: mujoco.MjData) -> Any | None:
    """A passive MuJoCo viewer on `data`, or None (with a RuntimeWarning) if none can open.

    GLFW is initialised here first: when it cannot be (no display), the viewer's own thread
    would otherwise end the process.
    """
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        warnings.warn("viewer disabled: no display (DISPLAY is not set); continuing without it", RuntimeWarning, 2)
        return None
    try:
        import glfw

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if not glfw.init():
                raise RuntimeError("GLFW could not be initialised")
        import mujoco.viewer

        return mujoco.viewer.launch_passive(model, data)
    except Exception as exc:  # any failure only disables the viewer
        reason = " ".join(str(exc).split()) or type(exc).__name__
        warnings.warn(f"viewer disabled: {reason}; continuing without it", RuntimeWarning, 2)
        return None


def actuator_indices(model: mujoco.MjModel, actuators: Any) -> tuple[int, ...] | None:
    """Actuators named (or numbered) for the shared noise draw, as indices; "all" or None: None.

    ConfigError (one line, with the valid names) for a name the model lacks or a bad index."""
    if actuators is None or actuators == "all":
        return None
    if isinstance(actuators, str):
        actuators = [part.strip() for part in actuators.split(",") if part.strip()]
    names = [model.actuator(i).name for i in range(model.nu)]
    indices = []
    for item in actuators:
        if isinstance(item, str) and item in names:
            indices.append(names.index(item))
        elif isinstance(item, int) and not isinstance(item, bool) and 0 <= item < model.nu:
            indices.append(item)
        else:
            raise ConfigError(f"unknown actuator {item!r} for the shared noise; choose from all, {', '.join(names)}")
    if not indices:
        raise ConfigError("no actuators named for the shared noise (give names, or all)")
    return tuple(indices)


def planner_settings(base: PlannerConfig, overrides: dict | None, model: mujoco.MjModel) -> PlannerConfig:
    """`base` with the PlannerConfig fields in `overrides` (shared_noise_actuators may name the
    model's actuators); ConfigError (one line) for a bad value."""
    if not overrides:
        return base
    overrides = dict(overrides)
    if "shared_noise_actuators" in overrides:
        overrides["shared_noise_actuators"] = actuator_indices(model, overrides["shared_noise_actuators"])
    try:
        return PlannerConfig(**{**base.model_dump(), **overrides})
    except ValidationError as exc:
        raise ConfigError(f"bad planner setting {validation_message(exc)}") from None


def run_task(
    task_name: str,
    *,
    axis: str | None,
    duration: float | None,
    seed: int,
    model: str = "ours",
    model_path: str | None = None,
    weights_path: str | Path | None = None,
    realtime: bool = False,
    video_path: str | Path | None = None,
    viewer: bool = False,
    nthread: int | None = None,
    on_progress: ProgressCallback | None = None,
    cost: CostConfig | None = None,
    keep_frames: int = 0,
    video_size: tuple[int, int] = (640, 480),
    task_options: dict | None = None,
    record_from_s: float = 0.0,
    video_fps: int = 30,
    planner: dict | None = None,
) -> tuple[dict, EpisodeLog]:
    """Run `task_name` for `duration` simulated seconds; return ``(result, log)``.

    duration: simulated seconds; None: the task's ``max_duration`` (catching: time enough for all
      its throws; the run ends when they are done), or DEFAULT_DURATION_S for tasks without one.
    axis: the task's ``axis`` option (None: the task's default; tasks without an axis reject it).
    weights_path: a weights TOML merged over the task's default cost.
    realtime: planner in a thread on the wall clock instead of one iteration per control step.
    video_path: an MP4 of the "side" camera, one frame per control step (30 fps).
    viewer: also show the plant in a passive MuJoCo viewer, if one can open.
    cost: a validated cost config to use instead of the task default (wins over weights_path).
    keep_frames: keep the last N rendered frames in ``log.frames`` (for a vision model); renders
      even without video_path.
    video_size: (width, height) of rendered frames.
    task_options: extra keyword options for the task (e.g. {"throws": 100}).
    record_from_s: render (video and kept frames) only from this simulated time on; the seconds
      spent rendering are ``result["timing"]["render_s"]``.
    video_fps: frames per second rendered (video and kept frames); a divisor of the 30 Hz control rate.
    planner: PlannerConfig fields that override the task's planner defaults (e.g. {"sigma": 0.2}).
        shared_noise_actuators may name actuators ("index_mcp,index_pip", a list, or "all").

    ``result`` = {"task", "metrics", "config": {"task", "task_options", "planner", "cost", "scene",
    "seed", "duration_s", "mode"}, "timing": {"wall_time_s", "realtime_factor", "median_plan_ms",
    "planner_iterations"}, "video", "interrupted", "simulated_s", "environment": {"dexmpc", "mujoco",
    "numpy", "python"} (environment_info)}, JSON-serialisable; plus "video_error" (one line) when the
    video could not be written.

    Raises TaskError, ConfigError or ModelLoadError (one-line messages) for bad inputs,
    PlantDiverged when the plant's simulation keeps going unstable and EpisodeInterrupted on
    Ctrl-C (or SIGTERM, see the CLI).
    """
    cls = get_task_class(task_name)  # bad names fail before anything is built
    if duration is not None and (not isinstance(duration, int | float) or not math.isfinite(duration) or duration <= 0):
        raise ConfigError(f"duration must be a positive, finite number of seconds (got {duration})")
    if duration is not None and duration > MAX_DURATION_S:
        raise ConfigError(f"duration must be at most {MAX_DURATION_S:g} s (24 h simulated; got {duration:g})")
    if model != "official" and model_path:
        raise ConfigError("a model path is only used with the official model (--model official)")
    from dexmpc.media.video import VIDEO_SUFFIXES  # light: imageio, no renderer yet

    check_output_path(video_path, "video", VIDEO_SUFFIXES)
    video_path = Path(video_path).expanduser() if video_path is not None else None
    if not isinstance(video_fps, int) or video_fps <= 0 or round(CONTROL_HZ) % video_fps:
        raise ConfigError(f"video fps must divide the {CONTROL_HZ:g} Hz control rate (got {video_fps})")
    options = dict(task_options or {})
    if axis is not None:
        options["axis"] = axis
    if cost is None:
        default_cost = cls.defaults_for(**options)[0]
        cost = load_cost_config(weights_path, default_cost) if weights_path else default_cost

    scene = build_scene(SceneOptions(hand=model, model_path=model_path, **cls.scene_overrides))  # type: ignore[arg-type]
    task = make_task(task_name, scene, cost, **options)
    if duration is None:
        duration = float(getattr(task, "max_duration", DEFAULT_DURATION_S))
    planner_config = planner_settings(task.planner_defaults, planner, scene.model)
    config = {
        "task": task_name,
        "task_options": task.describe(),
        "planner": planner_config.model_dump(),
        "cost": task.cost.model_dump(),
        "scene": scene_config(scene),
        "seed": int(seed),
        "duration_s": float(duration),
        "mode": "realtime" if realtime else "lockstep",
    }

    loop = ClosedLoop(task, planner_config, seed=seed, nthread=nthread)
    recorder = None
    handle = None
    if video_path is not None or keep_frames > 0:
        from dexmpc.media.video import VideoRecorder

        width, height = video_size
        recorder = VideoRecorder(
            scene.model,
            video_path,
            camera="side",
            width=width,
            height=height,
            fps=video_fps,
            keep_frames=keep_frames,
        )
        if not recorder.available:
            recorder.close()
            recorder = None
    if viewer:
        handle = open_viewer(scene.model, loop.plant)

    render_s = [0.0]
    render_every = round(CONTROL_HZ) // video_fps
    recorded_steps = [0]

    def on_step(data: mujoco.MjData, _t: float) -> None:
        nonlocal handle
        if recorder is not None and data.time >= record_from_s - 1e-9:
            if recorded_steps[0] % render_every == 0:
                t0 = wallclock.perf_counter()
                recorder.capture(data)
                render_s[0] += wallclock.perf_counter() - t0
            recorded_steps[0] += 1
        if handle is not None:
            if handle.is_running():
                handle.sync()
            else:  # the user closed the window: go on without it
                handle = None
        if on_progress is not None:
            on_progress(min(float(data.time), duration), duration)

    start = wallclock.perf_counter()
    episode = None
    try:
        run = loop.run_realtime if realtime else loop.run_lockstep
        episode = run(duration, on_step=on_step)
    except KeyboardInterrupt:
        pass  # report the part that ran, below
    finally:
        wall = wallclock.perf_counter() - start
        with interrupts_held():
            frames = list(recorder.frames) if recorder is not None else []
            video = recorder.close() if recorder is not None else None
            video_error = recorder.error if recorder is not None else None
            if handle is not None:
                handle.close()
            loop.close()

    if episode is None:
        elapsed = float(loop.plant.time)
        metrics = loop.episode_metrics(elapsed) if loop.log.times else {}
        # a real-time run's count died with the loop
        timing = _timing(elapsed, wall, [], None if realtime else loop.lockstep_iterations)
        result = _result(task_name, metrics, config, timing, video, elapsed, interrupted=True)
        if video_error:
            result["video_error"] = video_error
        loop.log.frames = frames
        raise EpisodeInterrupted(to_jsonable(result), loop.log)
    simulated = float(duration)
    if len(episode.log.times) < round(duration * CONTROL_HZ):  # the task ended the episode early
        simulated = float(loop.plant.time)
    timing = _timing(simulated, episode.wall_time_s, episode.plan_times_s, episode.planner_iterations)
    timing["render_s"] = render_s[0]
    result = _result(task_name, episode.metrics, config, timing, video, simulated, interrupted=False)
    if video_error:  # the run itself is fine: its result is kept, the caller reports this
        result["video_error"] = video_error
    episode.log.frames = frames
    return to_jsonable(result), episode.log


def _timing(simulated: float, wall: float, plan_times: list[float], iterations: int | None) -> dict:
    return {
        "wall_time_s": wall,
        "realtime_factor": simulated / wall if wall > 0 else None,
        "median_plan_ms": 1000.0 * float(np.median(plan_times)) if plan_times else None,
        "planner_iterations": iterations,
    }


def environment_info() -> dict:
    """The versions a run's metrics depend on: lock-step results are reproducible for a seed only
    with the same MuJoCo (and numpy) as measured."""
    import platform

    import dexmpc

    return {
        "dexmpc": dexmpc.__version__,
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def _result(
    task: str,
    metrics: dict,
    config: dict,
    timing: dict,
    video: Path | None,
    simulated: float,
    *,
    interrupted: bool,
) -> dict:
    return {
        "task": task,
        "metrics": metrics,
        "config": config,
        "timing": timing,
        "video": str(video) if video is not None else None,
        "simulated_s": simulated,
        "interrupted": interrupted,
        "environment": environment_info(),
    }
