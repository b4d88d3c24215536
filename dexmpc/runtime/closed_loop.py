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

StepCallback = Callable[[mujoco.MjData, float], None]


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

    def close(self) -> None:
        self.backend.close()

    def reset(self) -> None:
        self.scene.reset(self.plant, self.rng)
        ctrl = self.task.initial_ctrl()
        self.scene.set_hand_pose(self.plant, ctrl)  # start with the hand already in its pose
        mujoco.mj_forward(self.plant_model, self.plant)
        self.task.on_reset(self.plant, self.rng)
        mujoco.mj_forward(self.plant_model, self.plant)
        self.planner.reset(ctrl, self.plant.time)
        self.log = EpisodeLog()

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
            while self.plant.time < t_next - 1e-9:
                mujoco.mj_step(self.plant_model, self.plant)
            if on_step is not None:
                on_step(self.plant, self.plant.time)
            if self._after_step() == "stop":
                duration = float(self.plant.time)  # the task ended the episode early
                break
        wall = wallclock.perf_counter() - start
        metrics = self.task.metrics(self.log, duration)
        return EpisodeResult(metrics, self.log, wall, self.lockstep_iterations, plan_times)

    def run_realtime(self, duration: float, on_step: StepCallback | None = None) -> EpisodeResult:
        """The planner iterates continuously in a thread; the plant follows the wall clock."""
        self.reset()
        lock = threading.Lock()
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
                while self.plant.time < t_next - 1e-9:
                    mujoco.mj_step(self.plant_model, self.plant)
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
        metrics = self.task.metrics(self.log, duration)
        return EpisodeResult(metrics, self.log, wall, iterations[0], plan_times)
