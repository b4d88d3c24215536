"""SimPlant: the plant simulated in MuJoCo (by default the planner's own model), stepped at its
timestep, with divergence recovery and the scenario hooks only a simulation runs."""

from __future__ import annotations

from typing import Protocol

import mujoco
import numpy as np

from dexmpc.models.scene import Scene
from dexmpc.planners.rollout_backend import get_state
from dexmpc.plants.base import Observation, Plant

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
    """What a simulation does to the plant beyond the controller's commands (a Task provides it)."""

    def on_reset(self, data: mujoco.MjData, rng: np.random.Generator) -> None: ...

    def after_control_step(self, data: mujoco.MjData, rng: np.random.Generator) -> str: ...


class SimPlant(Plant):
    """The scene's hand and ball simulated on `model` (default: the scene's, the planner's own).

    `initial_ctrl` is the hand's initial pose (as controls); `scenario` (e.g. the task) may move
    the ball at a reset and after each control period (catching's throws)."""

    def __init__(
        self,
        scene: Scene,
        initial_ctrl: np.ndarray,
        model: mujoco.MjModel | None = None,
        scenario: Scenario | None = None,
    ) -> None:
        self.scene = scene
        self.model = model or scene.model
        self.data = mujoco.MjData(self.model)
        self.initial_ctrl = np.asarray(initial_ctrl, dtype=float)
        self.scenario = scenario
        self.rng = np.random.default_rng(0)
        self._divergences = 0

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
            self.scenario.on_reset(self.data, self.rng)
        mujoco.mj_forward(self.model, self.data)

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
        return False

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

    def observe(self) -> Observation:
        return Observation(
            time=float(self.data.time),
            state=get_state(self.model, self.data),
            sensordata=self.data.sensordata.copy(),
        )

    def replace_ball(self) -> None:
        self.scene.place_ball(self.data, self.rng)
        mujoco.mj_forward(self.model, self.data)

    def scenario_step(self) -> str:
        if self.scenario is None:
            return "continue"
        verdict = self.scenario.after_control_step(self.data, self.rng)
        if verdict == "reset":
            mujoco.mj_forward(self.model, self.data)
        return verdict
