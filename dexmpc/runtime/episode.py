"""One episode of a task, end to end: scene, weights, closed loop, optional video/viewer, result.

`run_task(spec)` runs a `RunSpec` (dexmpc.runtime.spec) in steps: `prepare` (cost, scene, task,
planner config and the config the JSON records), `_Media` (video, kept frames, viewer), the closed
loop, then the result. It returns ``(result, log)``: ``result`` is a JSON-serialisable dict (see `run_task`) and
``log`` the `EpisodeLog` (plant sensors and per-term costs at every control step) for plotting.
If the run is interrupted (Ctrl-C), it raises `EpisodeInterrupted`, which carries the same pair
for the part that ran (``result["interrupted"]`` is True there).
"""

from __future__ import annotations

import os
import platform
import sys
import time as wallclock
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from pydantic import ValidationError

import dexmpc
from dexmpc.cost.weights import ConfigError, load_cost_config, read_toml, validation_message
from dexmpc.estimation import build_estimator
from dexmpc.estimation.offset import OffsetUnmeasurable, measure_ball_offset
from dexmpc.models.scene import Scene, SceneOptions, build_scene
from dexmpc.planners.library import LibraryError
from dexmpc.planners.registry import planner_config
from dexmpc.planners.sampling import SamplingConfig, check_lookahead, planner_library
from dexmpc.plants.sim import SimPlant
from dexmpc.plants.twin import build_plant, perturb_model
from dexmpc.runtime.closed_loop import CONTROL_HZ, ClosedLoop, StepRecorder
from dexmpc.runtime.outputs import interrupts_held, to_jsonable
from dexmpc.runtime.spec import DEFAULT_DURATION_S, RunSpec
from dexmpc.tasks.base import EpisodeLog
from dexmpc.tasks.registry import get_task_class, make_task

# on_progress(simulated seconds so far, total simulated seconds)
ProgressCallback = Callable[[float, float], None]
OFFSET_SEED = 1000  # the ball-offset gauge's seeds: seed + this, apart from the run's own


class EpisodeInterrupted(Exception):  # not an error: the user stopped the run
    """The run was stopped (Ctrl-C); `result` and `log` cover the part that ran."""

    def __init__(self, result: dict, log: EpisodeLog) -> None:
        super().__init__("episode interrupted")
        self.result = result
        self.log = log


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


def planner_settings(base: SamplingConfig, overrides: dict | None, model: mujoco.MjModel) -> SamplingConfig:
    """`base` with the planner settings in `overrides`: `name` (ps, mppi, cem; another planner
    than base's keeps only base's shared sampling settings) and that planner's parameters
    (shared_noise_actuators may name the model's actuators); ConfigError (one line) for an unknown
    planner, a parameter of another planner or a bad value."""
    if not overrides:
        return base
    overrides = dict(overrides)
    if "shared_noise_actuators" in overrides:
        overrides["shared_noise_actuators"] = actuator_indices(model, overrides["shared_noise_actuators"])
    try:
        return planner_config(overrides, base)
    except ValidationError as exc:
        raise ConfigError(f"bad planner setting {validation_message(exc)}") from None
    except ValueError as exc:  # PlannerError
        raise ConfigError(str(exc)) from None


def file_planner(path: str | Path | None, base: SamplingConfig, model: mujoco.MjModel) -> SamplingConfig:
    """`base` with the [planner] table of the weights file at `path` (if any: `name` and that
    planner's parameters); ConfigError (one line, naming the file) for a bad one."""
    if path is None:
        return base
    table = read_toml(path, "weights").get("planner", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: planner must be a table ([planner])")
    try:
        return planner_settings(base, table, model)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


@dataclass
class _Prepared:
    """A run's scene, task, planner, plant and estimator, built from its RunSpec, and the config
    its JSON records."""

    scene: Scene
    task: Any
    planner: SamplingConfig
    duration: float
    config: dict
    plant: SimPlant
    estimator: Any
    lookahead: float | str | None = None  # real time: the spec's, else the task's default (None: off)


def closed_loop(run: _Prepared, spec: RunSpec, recorder: StepRecorder | None = None) -> ClosedLoop:
    """The closed loop of a prepared run: its task, planner, plant and estimator, the spec's seed,
    threads and lookahead."""
    return ClosedLoop(
        run.task,
        run.planner,
        seed=spec.seed,
        nthread=spec.nthread,
        plant=run.plant,
        estimator=run.estimator,
        recorder=recorder,
        lookahead=run.lookahead,
    )


def run_lookahead(spec: RunSpec) -> float | str | None:
    """The lookahead a run plans with: the spec's, else in real time the task's default
    (`Task.realtime_lookahead`); 0 and None are off (None). ConfigError, one line, for a bad one."""
    value = spec.lookahead
    if value is None and spec.realtime:
        value = get_task_class(spec.task).realtime_lookahead
    try:
        value = check_lookahead(value)
    except ValueError as exc:
        raise ConfigError(f"{spec.task}: {exc}") from None
    return None if value == 0 else value


def prepare(spec: RunSpec) -> _Prepared:
    """Cost, scene, task and planner config for `spec` (TaskError, ConfigError or ModelLoadError,
    one line, for bad options, weights or models)."""
    cls = get_task_class(spec.task)
    lookahead = run_lookahead(spec)
    options = spec.options
    cost = spec.cost
    if cost is None:
        default_cost = cls.defaults_for(**options)[0]
        cost = load_cost_config(spec.weights_path, default_cost) if spec.weights_path else default_cost
    calibration = spec.hand_params
    scene = build_scene(
        SceneOptions(
            hand=spec.model,  # type: ignore[arg-type]
            model_path=spec.model_path,
            hand_params=calibration.hand if calibration is not None else None,
            **cls.scene_overrides,
        )
    )
    if calibration is not None and calibration.physics:
        perturb_model(scene, calibration.physics)
    task = make_task(spec.task, scene, cost, **options)
    duration = spec.duration
    if duration is None:
        duration = float(getattr(task, "max_duration", DEFAULT_DURATION_S))
    planner_config = planner_settings(
        file_planner(spec.weights_path, task.planner_defaults, scene.model), spec.planner, scene.model
    )
    if planner_config.library_candidates:  # a missing or misfit library fails here, before anything runs
        try:
            planner_library(planner_config, scene.model)
        except LibraryError as exc:
            raise ConfigError(str(exc)) from None
    plant = build_plant(spec.plant, scene, task.initial_ctrl(), task, seed=spec.seed)
    ball_offset = spec.ball_offset
    if ball_offset == "measure":  # on a plant of its own, so the run's plant starts untouched
        gauge = build_plant(spec.plant, scene, task.initial_ctrl(), None, seed=spec.seed + OFFSET_SEED)
        try:
            ball_offset = measure_ball_offset(gauge, scene, spec.tracker, seed=spec.seed + OFFSET_SEED)
        except OffsetUnmeasurable as exc:
            raise ConfigError(str(exc)) from None
        finally:
            gauge.close()
    estimator = build_estimator(
        spec.feedback,
        scene,
        task.initial_ctrl(),
        joint_feedback=spec.joint_feedback,
        tracker=spec.tracker,
        seed=spec.seed,
        ball_offset=None if ball_offset is None else np.asarray(ball_offset),
    )
    config = {
        "task": spec.task,
        "task_options": task.describe(),
        "planner": planner_config.model_dump(),
        "cost": task.cost.model_dump(),
        "scene": scene_config(scene),
        "seed": int(spec.seed),
        "duration_s": float(duration),
        "mode": "realtime" if spec.realtime else "lockstep",
        **({"lookahead": lookahead} if lookahead is not None else {}),
        "plant": {**plant.describe(), "feedback": estimator.describe()},
    }
    if spec.ball_offset is not None:
        config["plant"]["feedback"]["ball_offset_from"] = "measured" if spec.ball_offset == "measure" else "given"
    if calibration is not None:
        config["hand_params"] = {"hand": calibration.hand, "physics": calibration.physics}
    return _Prepared(scene, task, planner_config, float(duration), config, plant, estimator, lookahead)


class _Media:
    """The run's optional video recorder (and kept frames) and viewer, fed once per control step."""

    def __init__(self, spec: RunSpec, model: mujoco.MjModel, plant: mujoco.MjData) -> None:
        self.record_from_s = spec.record_from_s
        self.render_every = round(CONTROL_HZ) // spec.video_fps
        self.render_s = 0.0
        self._recorded_steps = 0
        self.recorder = None
        if spec.renders:
            from dexmpc.media.video import VideoRecorder  # deferred: imageio and a GL context

            width, height = spec.video_size
            self.recorder = VideoRecorder(
                model,
                spec.video_path,
                camera="side",
                width=width,
                height=height,
                fps=spec.video_fps,
                keep_frames=spec.keep_frames,
            )
            if not self.recorder.available:
                self.recorder.close()
                self.recorder = None
        self.viewer = open_viewer(model, plant) if spec.viewer else None
        self.frames: list = []
        self.video: Path | None = None
        self.error: str | None = None

    def step(self, data: mujoco.MjData) -> None:
        if self.recorder is not None and data.time >= self.record_from_s - 1e-9:
            if self._recorded_steps % self.render_every == 0:
                t0 = wallclock.perf_counter()
                self.recorder.capture(data)
                self.render_s += wallclock.perf_counter() - t0
            self._recorded_steps += 1
        if self.viewer is not None:
            if self.viewer.is_running():
                self.viewer.sync()
            else:  # the user closed the window: go on without it
                self.viewer = None

    def close(self) -> None:
        """Finish the video (kept frames, file or error) and close the viewer."""
        if self.recorder is not None:
            self.frames = list(self.recorder.frames)
            self.video = self.recorder.close()
            self.error = self.recorder.error
        if self.viewer is not None:
            self.viewer.close()


def run_task(spec: RunSpec, *, on_progress: ProgressCallback | None = None) -> tuple[dict, EpisodeLog]:
    """Run `spec` (see `RunSpec`); return ``(result, log)``. on_progress(simulated s, total s).

    ``result`` = {"task", "metrics", "config": {"task", "task_options", "planner", "cost", "scene",
    "seed", "duration_s", "mode", "plant"}, "timing": {"wall_time_s", "realtime_factor", "median_plan_ms",
    "planner_iterations", "render_s"}, "video", "interrupted", "simulated_s", "environment": {"dexmpc",
    "mujoco", "numpy", "python"} (environment_info)}, JSON-serialisable; plus "video_error" (one line)
    when the video could not be written, "steps" (per control step: observation_age_ms,
    plan_age_ms, latency_ms, iterations) unless the run is lock-step on the plant's own exact state,
    "events" (the task's scored events, e.g. catching's throws: Task.events) when it has any, and
    "drops" (one Task.drop_event per drop: time, why, over which edge, where, how fast) when there
    were any.

    Raises TaskError, ConfigError or ModelLoadError (one-line messages) for bad inputs,
    PlantDiverged when the plant's simulation keeps going unstable and EpisodeInterrupted on
    Ctrl-C (or SIGTERM, see the CLI).
    """
    run = prepare(spec)
    recorder = None
    if spec.log_path is not None:
        from dexmpc.calibration.log import LogRecorder  # deferred: calibration imports the runtime

        recorder = LogRecorder(run.scene, spec.feedback, log_header(run))
    loop = closed_loop(run, spec, recorder)
    media = _Media(spec, run.plant.model, run.plant.data)  # what is seen is the plant
    duration = run.duration

    def on_step(plant: SimPlant, now: float) -> None:
        media.step(plant.data)
        if on_progress is not None:
            on_progress(min(now, duration), duration)

    start = wallclock.perf_counter()
    episode = None
    try:
        run_loop = loop.run_realtime if spec.realtime else loop.run_lockstep
        episode = run_loop(duration, on_step=on_step)
    except KeyboardInterrupt:
        pass  # report the part that ran, below
    finally:
        wall = wallclock.perf_counter() - start
        with interrupts_held():
            media.close()
            loop.close()
            if recorder is not None:  # the part that ran, also when interrupted
                recorder.save(spec.log_path)

    if episode is None:
        elapsed = loop.plant.time
        metrics = loop.episode_metrics(elapsed) if loop.log.times else {}
        # a real-time run's count died with the loop
        timing = _timing(elapsed, wall, [], None if spec.realtime else loop.lockstep_iterations)
        result = _result(spec.task, metrics, run.config, timing, media, elapsed, interrupted=True,
                         events=run.task.events(), drops=loop.log.drops)
        loop.log.frames = media.frames
        raise EpisodeInterrupted(to_jsonable(result), loop.log)
    simulated = float(duration)
    if len(episode.log.times) < round(duration * CONTROL_HZ):  # the task ended the episode early
        simulated = loop.plant.time
    timing = _timing(simulated, episode.wall_time_s, episode.plan_times_s, episode.planner_iterations)
    timing["render_s"] = media.render_s
    result = _result(spec.task, episode.metrics, run.config, timing, media, simulated, interrupted=False,
                     events=run.task.events(), drops=episode.log.drops)
    if loop.reports_step_ages(spec.realtime):
        result["steps"] = step_series(episode.steps)
    episode.log.frames = media.frames
    return to_jsonable(result), episode.log


def log_header(run: _Prepared) -> dict:
    """What a run log says of its run: the task, the scene options (our model's parameters
    included), the plant and the feedback."""
    opts = run.scene.options
    scene = {**run.config["scene"], "ball_mass": float(opts.ball_mass), "arm": bool(opts.arm)}
    header = {
        "task": run.config["task"],
        "task_options": run.config["task_options"],
        "seed": run.config["seed"],
        "scene": scene,
        "plant": run.config["plant"],
        "mode": run.config["mode"],
    }
    if "hand_params" in run.config:
        header["hand_params"] = run.config["hand_params"]
    return header


def step_series(steps: dict[str, list[float]]) -> dict[str, list[float]]:
    """The per-control-step series of the run JSON: ages in ms (0.01 ms resolution), iterations."""
    out = {}
    for key, values in steps.items():
        if key.endswith("_s"):
            out[key[:-2] + "_ms"] = [round(1000.0 * v, 2) if np.isfinite(v) else None for v in values]
        else:
            out[key] = [int(v) for v in values]
    return out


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
    media: _Media,
    simulated: float,
    *,
    interrupted: bool,
    events: list[dict] | None = None,
    drops: list[dict] | None = None,
) -> dict:
    result = {
        "task": task,
        "metrics": metrics,
        "config": config,
        "timing": timing,
        "video": str(media.video) if media.video is not None else None,
        "simulated_s": simulated,
        "interrupted": interrupted,
        "environment": environment_info(),
    }
    if media.error:  # the run itself is fine: its result is kept, the caller reports this
        result["video_error"] = media.error
    if events:
        result["events"] = events
    if drops:
        result["drops"] = drops
    return result
