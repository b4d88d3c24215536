"""The closed loop: plant state -> rollouts -> costs -> best plan -> action, at 30 Hz.

Lock-step mode runs one planner iteration per control period of simulated time (deterministic for
a seed). Real-time mode runs the planner continuously in a thread on the wall clock while the plant
advances in real time and receives the nominal's action at 30 Hz.
"""

from __future__ import annotations

import threading
import time as wallclock
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from dexmpc.planners.predictive_sampling import PlannerConfig, PredictiveSampling
from dexmpc.planners.rollout_backend import RolloutBackend, get_state
from dexmpc.tasks.base import EpisodeLog, Task

CONTROL_HZ = 30.0
# an episode whose plant diverges more often than this ends with PlantDiverged
MAX_PLANT_DIVERGENCES = 3
# MuJoCo's warnings that it raises (and auto-resets the simulation on) when the plant blows up
DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQPOS,
)

StepCallback = Callable[[mujoco.MjData, float], None]


class PlantDiverged(RuntimeError):
    """The plant's simulation went unstable again and again; the message is one line."""


@dataclass
class EpisodeResult:
    metrics: dict[str, float]
    log: EpisodeLog
    wall_time_s: float
    planner_iterations: int
    plan_times_s: list[float] = field(default_factory=list)


class ClosedLoop:
    def __init__(
        self,
        task: Task,
        planner_config: PlannerConfig,
        seed: int = 0,
        nthread: int | None = None,
        plant_model: mujoco.MjModel | None = None,
    ) -> None:
        self.task = task
        self.scene = task.scene
        self.model = self.scene.model
        self.plant_model = plant_model or self.model
        self.backend = RolloutBackend(self.model, nthread)
        self.planner = PredictiveSampling(
            planner_config, self.backend, self.scene.ctrl_low, self.scene.ctrl_high, seed=seed
        )
        self.rng = np.random.default_rng(seed + 1)
        self.plant = mujoco.MjData(self.plant_model)
        self.log = EpisodeLog()
        self.plant_divergences = 0
        self._planner_lock = threading.Lock()  # real-time mode: the planner thread shares the planner

    def close(self) -> None:
        self.backend.close()

    def reset(self) -> None:
        ctrl = self._pose_plant()
        self.task.on_reset(self.plant, self.rng)
        mujoco.mj_forward(self.plant_model, self.plant)
        self.planner.reset(ctrl, self.plant.time)
        self.log = EpisodeLog()
        self.plant_divergences = 0

    def _pose_plant(self, time: float = 0.0) -> np.ndarray:
        """The plant at rest at `time`, the ball in the palm and the hand in its initial pose
        (returned as controls)."""
        self.scene.reset(self.plant, self.rng)
        ctrl = self.task.initial_ctrl()
        self.scene.set_hand_pose(self.plant, ctrl)  # start with the hand already in its pose
        self.plant.time = time
        mujoco.mj_forward(self.plant_model, self.plant)
        return ctrl

    def _diverged(self, time_before: float) -> bool:
        """MuJoCo flagged bad accelerations/velocities/positions (it then resets the simulation,
        time included), time went back, or the state is no longer finite."""
        warning = self.plant.warning
        if self.plant.time <= time_before or any(warning[w].number for w in DIVERGENCE_WARNINGS):
            return True
        return not (np.isfinite(self.plant.qpos).all() and np.isfinite(self.plant.qvel).all())

    def _recover(self, t_next: float) -> None:
        """Count a divergence and restart the plant at rest at `t_next` (the planner too);
        PlantDiverged once it has happened more than MAX_PLANT_DIVERGENCES times."""
        self.plant_divergences += 1
        if self.plant_divergences > MAX_PLANT_DIVERGENCES:
            raise PlantDiverged(
                f"the plant's simulation went unstable {self.plant_divergences} times by t = {t_next:.2f} s "
                "(MuJoCo: NaN or huge accelerations); the model is not stable at its timestep, "
                "check its gains, masses and timestep"
            )
        for w in DIVERGENCE_WARNINGS:
            self.plant.warning[w].number = 0
        ctrl = self._pose_plant(t_next)
        with self._planner_lock:
            self.planner.reset(ctrl, self.plant.time)

    def _step_plant(self, t_next: float) -> None:
        """Step the plant up to simulated time `t_next`: always gets there, even when the
        simulation diverges on the way (see `_recover`)."""
        while self.plant.time < t_next - 1e-9:
            time_before = self.plant.time
            mujoco.mj_step(self.plant_model, self.plant)
            if self._diverged(time_before):
                self._recover(t_next)
                return

    def _handle_drop(self) -> bool:
        if self.task.handles_drops and self.task.is_dropped(self.plant.sensordata):
            self.log.drop_times.append(float(self.plant.time))
            self.scene.place_ball(self.plant, self.rng)
            mujoco.mj_forward(self.plant_model, self.plant)
            return True
        return False

    def _after_step(self) -> str:
        verdict = self.task.after_control_step(self.plant, self.rng)
        if verdict == "reset":
            mujoco.mj_forward(self.plant_model, self.plant)
            self.planner.reset(self.task.initial_ctrl(), self.plant.time)
        return verdict

    def _record(self, breakdown: dict[str, float] | None) -> None:
        self.log.times.append(float(self.plant.time))
        self.log.sensordata.append(self.plant.sensordata.copy())
        self.log.term_costs.append(breakdown or {})

    def episode_metrics(self, duration: float) -> dict[str, float]:
        """The task's metrics of the episode so far, with ``plant_divergences`` when there were any."""
        metrics = self.task.metrics(self.log, duration)
        if self.plant_divergences:
            metrics["plant_divergences"] = self.plant_divergences
        return metrics

    @property
    def lockstep_iterations(self) -> int:
        """Planner iterations lock-step has run so far: `iterations` per logged control step."""
        return len(self.log.times) * self.planner.config.iterations

    def _plan(self) -> dict[str, float]:
        """The lock-step planning of one control period: `iterations` planner iterations from the
        plant's current state (each refines the nominal the previous one left)."""
        self.task.update_targets(self.plant.sensordata, self.plant.time)
        state = get_state(self.plant_model, self.plant)
        for _ in range(self.planner.config.iterations):
            result = self.planner.iterate(state, self.plant.time, self.task.objective)
        terms = self.task.objective.term_costs(result.best_sensordata)
        return {name: float(v.sum()) for name, v in terms.items()}

    def run_lockstep(self, duration: float, on_step: StepCallback | None = None) -> EpisodeResult:
        """`iterations` planner iterations (PlannerConfig) per 1/30 s of simulated time."""
        self.reset()
        period = 1.0 / CONTROL_HZ
        steps = round(duration * CONTROL_HZ)
        start = wallclock.perf_counter()
        plan_times = []
        for k in range(steps):
            self._handle_drop()
            t0 = wallclock.perf_counter()
            breakdown = self._plan()
            plan_times.append(wallclock.perf_counter() - t0)
            self._record(breakdown)
            self.plant.ctrl[:] = self.planner.action(self.plant.time)
            t_next = (k + 1) * period
            self._step_plant(t_next)
            if on_step is not None:
                on_step(self.plant, self.plant.time)
            if self._after_step() == "stop":
                duration = float(self.plant.time)  # the task ended the episode early
                break
        wall = wallclock.perf_counter() - start
        metrics = self.episode_metrics(duration)
        return EpisodeResult(metrics, self.log, wall, self.lockstep_iterations, plan_times)

    def run_realtime(self, duration: float, on_step: StepCallback | None = None) -> EpisodeResult:
        """The planner iterates continuously in a thread; the plant follows the wall clock."""
        self.reset()
        lock = self._planner_lock
        stop = threading.Event()
        shared = {
            "state": get_state(self.plant_model, self.plant),
            "time": 0.0,
            "sensors": self.plant.sensordata.copy(),
        }
        iterations = [0]
        plan_times: list[float] = []
        breakdowns: list[dict[str, float]] = [{}]

        def planner_loop() -> None:
            while not stop.is_set():
                with lock:
                    state, now, sensors = shared["state"].copy(), shared["time"], shared["sensors"].copy()
                t0 = wallclock.perf_counter()
                self.task.update_targets(sensors, now)
                result = self.planner.iterate(state, now, self.task.objective)
                terms = self.task.objective.term_costs(result.best_sensordata)
                plan_times.append(wallclock.perf_counter() - t0)
                breakdowns[0] = {name: float(v.sum()) for name, v in terms.items()}
                iterations[0] += 1

        thread = threading.Thread(target=planner_loop, daemon=True)
        period = 1.0 / CONTROL_HZ
        start = wallclock.perf_counter()
        thread.start()
        k = 0
        try:
            while self.plant.time < duration:
                t_next = (k + 1) * period
                self._handle_drop()
                with lock:
                    self.plant.ctrl[:] = self.planner.action(self.plant.time)
                self._record(breakdowns[0])
                self._step_plant(t_next)
                with lock:
                    shared["state"] = get_state(self.plant_model, self.plant)
                    shared["time"] = self.plant.time
                    shared["sensors"] = self.plant.sensordata.copy()
                if on_step is not None:
                    on_step(self.plant, self.plant.time)
                if self._after_step() == "stop":
                    duration = float(self.plant.time)
                    break
                k += 1
                # wait for the wall clock to catch up with the plant
                lag = start + self.plant.time - wallclock.perf_counter()
                if lag > 0:
                    wallclock.sleep(lag)
        finally:
            stop.set()
            thread.join()
        wall = wallclock.perf_counter() - start
        metrics = self.episode_metrics(duration)
        return EpisodeResult(metrics, self.log, wall, iterations[0], plan_times)
