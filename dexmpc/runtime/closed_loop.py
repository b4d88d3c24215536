"""The closed loop: plant observation -> rollouts -> costs -> best plan -> action, at 30 Hz.

It talks to a plant (dexmpc/plants: SimPlant by default) and the planner only; stepping and
writing the plant's state is the plant's business.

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
from dexmpc.planners.rollout_backend import RolloutBackend
from dexmpc.plants.base import Observation, Plant
from dexmpc.plants.sim import MAX_PLANT_DIVERGENCES, PlantDiverged, SimPlant
from dexmpc.tasks.base import EpisodeLog, Task

__all__ = ["CONTROL_HZ", "MAX_PLANT_DIVERGENCES", "ClosedLoop", "EpisodeResult", "PlantDiverged", "StepCallback"]

CONTROL_HZ = 30.0

StepCallback = Callable[[Plant, float], None]  # called with the plant after each control period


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
        # the plant: the scene simulated on plant_model (default: the planner's own model)
        self.plant = SimPlant(self.scene, task.initial_ctrl(), self.plant_model, scenario=task)
        self.log = EpisodeLog()
        self._planner_lock = threading.Lock()  # real-time mode: the planner thread shares the planner

    def close(self) -> None:
        self.plant.close()
        self.backend.close()

    @property
    def plant_divergences(self) -> int:
        return self.plant.divergences

    def reset(self) -> None:
        self.plant.reset(self.rng)
        self.planner.reset(self.task.initial_ctrl(), self.plant.time)
        self.log = EpisodeLog()

    def _advance(self, t_next: float) -> None:
        """The plant up to `t_next`; a plant restarted on the way restarts the plan too."""
        if self.plant.advance_to(t_next):
            with self._planner_lock:
                self.planner.reset(self.task.initial_ctrl(), self.plant.time)

    def _handle_drop(self) -> bool:
        if not self.task.handles_drops:
            return False
        obs = self.plant.observe()
        if self.task.is_dropped(obs.sensordata):
            self.log.drop_times.append(obs.time)
            self.plant.replace_ball()
            return True
        return False

    def _after_step(self) -> str:
        verdict = self.plant.scenario_step()
        if verdict == "reset":
            self.planner.reset(self.task.initial_ctrl(), self.plant.time)
        return verdict

    def _record(self, obs: Observation, breakdown: dict[str, float] | None) -> None:
        self.log.times.append(obs.time)
        self.log.sensordata.append(obs.sensordata)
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

    def _plan(self, obs: Observation) -> dict[str, float]:
        """The lock-step planning of one control period: `iterations` planner iterations from the
        plant's observed state (each refines the nominal the previous one left)."""
        self.task.update_targets(obs.sensordata, obs.time)
        for _ in range(self.planner.config.iterations):
            result = self.planner.iterate(obs.state, obs.time, self.task.objective)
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
            obs = self.plant.observe()
            t0 = wallclock.perf_counter()
            breakdown = self._plan(obs)
            plan_times.append(wallclock.perf_counter() - t0)
            self._record(obs, breakdown)
            self.plant.apply(self.planner.action(obs.time))
            t_next = (k + 1) * period
            self._advance(t_next)
            if on_step is not None:
                on_step(self.plant, self.plant.time)
            if self._after_step() == "stop":
                duration = self.plant.time  # the task ended the episode early
                break
        wall = wallclock.perf_counter() - start
        metrics = self.episode_metrics(duration)
        return EpisodeResult(metrics, self.log, wall, self.lockstep_iterations, plan_times)

    def run_realtime(self, duration: float, on_step: StepCallback | None = None) -> EpisodeResult:
        """The planner iterates continuously in a thread; the plant follows the wall clock."""
        self.reset()
        lock = self._planner_lock
        stop = threading.Event()
        shared = {"obs": self.plant.observe()}
        iterations = [0]
        plan_times: list[float] = []
        breakdowns: list[dict[str, float]] = [{}]

        def planner_loop() -> None:
            while not stop.is_set():
                with lock:
                    obs = shared["obs"]  # immutable: the plant's next observation replaces it
                t0 = wallclock.perf_counter()
                self.task.update_targets(obs.sensordata.copy(), obs.time)
                result = self.planner.iterate(obs.state.copy(), obs.time, self.task.objective)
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
                obs = self.plant.observe()
                with lock:
                    self.plant.apply(self.planner.action(obs.time))
                self._record(obs, breakdowns[0])
                self._advance(t_next)
                with lock:
                    shared["obs"] = self.plant.observe()
                if on_step is not None:
                    on_step(self.plant, self.plant.time)
                if self._after_step() == "stop":
                    duration = self.plant.time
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
