"""SimPlant: the plant simulated in MuJoCo, stepped at its timestep, with divergence recovery, the
scenario hooks only a simulation runs and, optionally, motion-capture markers on the ball and the
hand's tendon lengths (what a tendon-driven hand's motor encoders give).

By default it simulates the planner's own scene; a twin (dexmpc/plants/twin.py) gives it another
scene (the authors' MJCF, or ours with perturbed physics), whose sensors are read in the
planner's layout by name (SensorMap)."""

from __future__ import annotations

import math
from typing import Protocol

import mujoco
import numpy as np

from dexmpc.hardware.tendons import TendonModel
from dexmpc.models.scene import Scene
from dexmpc.planners.rollout_backend import get_state, set_state
from dexmpc.plants.base import Observation, Plant
from dexmpc.plants.mapping import SensorMap
from dexmpc.sensing.markers import MarkerCapture, MarkerFrame

# an episode whose plant diverges more often than this ends with PlantDiverged
MAX_PLANT_DIVERGENCES = 3
# MuJoCo's warnings that it raises (and auto-resets the simulation on) when the plant blows up
DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQPOS,
)


class PlantDiverged(RuntimeError):
    """The plant's simulation went unstable again and again; the message is one line."""


class Scenario(Protocol):
    """What a simulation does to the plant beyond the controller's commands (a Task provides it).
    It gets the plant's scene: a twin's layout differs from the planner's."""

    def on_reset(self, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> None: ...

    def after_control_step(self, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> str: ...

    def scenario_action(self, name: str, scene: Scene, data: mujoco.MjData, rng: np.random.Generator) -> str: ...


class SimPlant(Plant):
    """`scene`'s hand and ball simulated (the planner's own scene, or a twin's).

    `initial_ctrl` is the hand's initial pose (as controls); `scenario` (e.g. the task) may move
    the ball at a reset and after each control period (catching's throws). `planner_model`: the
    model whose sensor layout observations use (None: the scene's own, which then also reports its
    true state). `markers`: capture the ball's markers at `marker_rate_hz` of plant time.
    `tendons`: report the flexor lengths of the true actuated joint angles through this model, with
    Gaussian noise of `tendon_noise_m` std drawn from `tendon_rng`."""

    def __init__(
        self,
        scene: Scene,
        initial_ctrl: np.ndarray,
        scenario: Scenario | None = None,
        *,
        planner_model: mujoco.MjModel | None = None,
        markers: MarkerCapture | None = None,
        marker_rate_hz: float = 100.0,
        name: str = "sim",
        details: dict | None = None,
        tendons: TendonModel | None = None,
        tendon_noise_m: float = 0.0,
        tendon_rng: np.random.Generator | None = None,
    ) -> None:
        self.scene = scene
        self.model = scene.model
        self.data = mujoco.MjData(self.model)
        self.initial_ctrl = np.asarray(initial_ctrl, dtype=float)
        self.scenario = scenario
        self.rng = np.random.default_rng(0)
        self._divergences = 0
        # a plant of the planner's own model reports its true state; a twin only its sensors
        self.reports_state = planner_model is None or planner_model is self.model
        self.sensor_map = SensorMap(self.model, planner_model or self.model)
        self.markers = markers
        self.marker_period = 1.0 / marker_rate_hz
        self._next_capture = 0.0
        self._frames: list[MarkerFrame] = []
        self._scratch = mujoco.MjData(self.model)  # a twin's sensors are computed here, at the state now
        self.name = name
        self.details = dict(details or {})
        self.tendons = tendons
        self.tendon_noise_m = float(tendon_noise_m)
        self.tendon_rng = tendon_rng or np.random.default_rng(0)

    def describe(self) -> dict:
        out = {"name": self.name, **self.details}
        if self.markers is not None:
            out["markers"] = {"rate_hz": 1.0 / self.marker_period, **self.markers.noise.model_dump()}
        if self.tendons is not None:
            out["tendon_noise_m"] = self.tendon_noise_m
        return out

    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def divergences(self) -> int:
        return self._divergences

    def reset(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self._divergences = 0
        self._pose()
        if self.scenario is not None:
            self.scenario.on_reset(self.scene, self.data, self.rng)
        mujoco.mj_forward(self.model, self.data)
        self._restart_capture()

    def _pose(self, time: float = 0.0) -> None:
        """At rest at `time`, the ball in the palm and the hand in its initial pose."""
        self.scene.reset(self.data, self.rng)
        self.scene.set_hand_pose(self.data, self.initial_ctrl)  # start with the hand already in its pose
        self.data.time = time
        mujoco.mj_forward(self.model, self.data)

    def apply(self, ctrl: np.ndarray) -> None:
        self.data.ctrl[:] = ctrl

    def advance_to(self, t: float) -> bool:
        """Step up to simulated time `t`: always gets there; when the simulation diverges on the way
        the plant restarts at rest at `t` (True), PlantDiverged after MAX_PLANT_DIVERGENCES."""
        while self.data.time < t - 1e-9:
            time_before = self.data.time
            mujoco.mj_step(self.model, self.data)
            if self._diverged(time_before):
                self._recover(t)
                return True
            self._capture()
        return False

    def reached(self, t: float) -> float:
        """The first step time at or after `t` (advance_to steps whole timesteps): with a 10-ms
        step, 30-Hz control times k / 30 s are reached at 0.04, 0.07, 0.10, ... s."""
        now, dt = self.data.time, self.model.opt.timestep
        return now + dt * max(0, math.ceil((t - now - 1e-9) / dt))

    def _capture(self) -> None:
        """A marker frame of the ball when its capture time has come (the plant's rate)."""
        if self.markers is None or self.data.time < self._next_capture - 1e-9:
            return
        pose = self.data.qpos[self.scene.ball_qpos]  # the free joint's world pose now (xpos lags a step)
        self._frames.append(self.markers.capture(self.time, pose[:3], pose[3:]))
        self._next_capture += self.marker_period
        if self._next_capture <= self.data.time:  # a timestep longer than the marker period
            self._next_capture = self.data.time + self.marker_period

    def _diverged(self, time_before: float) -> bool:
        """MuJoCo flagged bad accelerations/velocities/positions (it then resets the simulation,
        time included), time went back, or the state is no longer finite."""
        warning = self.data.warning
        if self.data.time <= time_before or any(warning[w].number for w in DIVERGENCE_WARNINGS):
            return True
        return not (np.isfinite(self.data.qpos).all() and np.isfinite(self.data.qvel).all())

    def _recover(self, t: float) -> None:
        self._divergences += 1
        if self._divergences > MAX_PLANT_DIVERGENCES:
            raise PlantDiverged(
                f"the plant's simulation went unstable {self._divergences} times by t = {t:.2f} s "
                "(MuJoCo: NaN or huge accelerations); the model is not stable at its timestep, "
                "check its gains, masses and timestep"
            )
        for w in DIVERGENCE_WARNINGS:
            self.data.warning[w].number = 0
        self._pose(t)
        self._restart_capture()

    def observe(self) -> Observation:
        now = float(self.data.time)
        arrived = tuple(f for f in self._frames if f.arrival_time <= now + 1e-9)
        if arrived:
            self._frames = self._frames[len(arrived) :]  # frames arrive in capture order
        if self.reports_state:
            # the planner's own model: its exact state; the sensors as the step left them (a step
            # behind the state, as every metric so far was computed)
            sensordata = self.data.sensordata
            return Observation(
                now, get_state(self.model, self.data), self.sensor_map(sensordata), arrived, self._tendons(sensordata)
            )
        # a twin: its sensors at the state now, computed aside so the simulation itself is untouched
        set_state(self.model, self._scratch, get_state(self.model, self.data))
        mujoco.mj_forward(self.model, self._scratch)
        sensordata = self._scratch.sensordata
        return Observation(now, None, self.sensor_map(sensordata), arrived, self._tendons(sensordata))

    def _tendons(self, sensordata: np.ndarray) -> np.ndarray | None:
        """The flexor lengths of the plant's true actuated joint angles, with the encoders' noise."""
        if self.tendons is None:
            return None
        lengths = self.tendons.lengths(self.scene.sensor(sensordata, "hand_qpos"))
        return lengths + self.tendon_rng.normal(0.0, self.tendon_noise_m, lengths.shape)

    def replace_ball(self) -> None:
        self.scene.place_ball(self.data, self.rng)
        mujoco.mj_forward(self.model, self.data)
        self._restart_capture()

    def _restart_capture(self) -> None:
        """The ball was moved by hand: frames of where it was are dropped, a new one taken now."""
        self._frames.clear()
        self._next_capture = self.time
        self._capture()

    def scenario_step(self) -> str:
        if self.scenario is None:
            return "continue"
        return self._scenario_moved(self.scenario.after_control_step(self.scene, self.data, self.rng))

    def scenario_action(self, name: str) -> str:
        if self.scenario is None:
            return super().scenario_action(name)
        return self._scenario_moved(self.scenario.scenario_action(name, self.scene, self.data, self.rng))

    def _scenario_moved(self, verdict: str) -> str:
        """After a scenario hook: a re-posed plant's kinematics and marker frames made current."""
        if verdict == "reset":
            mujoco.mj_forward(self.model, self.data)
            self._restart_capture()
        return verdict
