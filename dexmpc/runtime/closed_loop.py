"""The closed loop: plant observation -> estimate -> rollouts -> costs -> best plan -> action, at 30 Hz.

It talks to a plant (dexmpc/plants: SimPlant of the planner's own model by default), an estimator
(dexmpc/estimation: the plant's full state by default) and the planner only; stepping and writing
the plant's state is the plant's business, the planner's state the estimator's.

Lock-step mode runs one planner iteration per control period of simulated time (deterministic for
a seed). Real-time mode runs the planner continuously in a thread on the wall clock while the plant
advances in real time and receives the nominal's action at 30 Hz.
"""

from __future__ import annotations

import math
import threading
import time as wallclock
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dexmpc.estimation.base import Estimate, Estimator
from dexmpc.estimation.full_state import FullStateEstimator
from dexmpc.planners.registry import build_planner
from dexmpc.planners.rollout_backend import RolloutBackend
from dexmpc.planners.sampling import MAX_LOOKAHEAD_S, PlanResult, SamplingConfig, SamplingPlanner, check_lookahead
from dexmpc.plants.base import Observation, Plant
from dexmpc.plants.sim import MAX_PLANT_DIVERGENCES, PlantDiverged, SimPlant
from dexmpc.tasks.base import EpisodeLog, Task

__all__ = ["CONTROL_HZ", "MAX_PLANT_DIVERGENCES", "ClosedLoop", "EpisodeResult", "PlantDiverged", "StepCallback"]

CONTROL_HZ = 30.0
LOOKAHEAD_WINDOW = 30  # iterations whose wall time sets when the next plan will be ready ("auto")

StepCallback = Callable[[Plant, float], None]  # called with the plant after each control period
# what may stand between the planner's action and the plant (dexmpc.hardware.watchdog.Watchdog):
# (now, the planner's action, the estimate of this step, when the newest plan was finished) -> the
# command sent
CommandGuard = Callable[[float, np.ndarray, Estimate, float], np.ndarray]


class StepRecorder(Protocol):
    """What the loop feeds a run log (dexmpc.calibration.log.LogRecorder): each step's command with
    its observation and estimate, and every re-pose of the plant."""

    def record(self, time: float, ctrl: np.ndarray, obs: Observation, estimate: Estimate) -> None: ...

    def restart(self) -> None: ...


@dataclass
class EpisodeResult:
    metrics: dict[str, float]
    log: EpisodeLog
    wall_time_s: float
    planner_iterations: int
    plan_times_s: list[float] = field(default_factory=list)
    # per control step: the estimate's observation age, the age of the plan whose action was sent
    # (s) and the planner iterations since the previous step
    steps: dict[str, list[float]] = field(default_factory=dict)


class ClosedLoop:
    """`task` planned with `planner_config` (any planner: ps, mppi, cem) on the task's scene,
    acting on `plant` (default: the task's scene simulated, with its scenario) through
    `estimator` (default: full state)."""

    def __init__(
        self,
        task: Task,
        planner_config: SamplingConfig,
        seed: int = 0,
        nthread: int | None = None,
        plant: Plant | None = None,
        estimator: Estimator | None = None,
        recorder: StepRecorder | None = None,
        guard: CommandGuard | None = None,
        lookahead: float | str | None = None,
    ) -> None:
        self.task = task
        self.scene = task.scene
        self.model = self.scene.model
        self.backend = RolloutBackend(self.model, nthread)
        self.planner = build_planner(planner_config, self.backend, self.scene.ctrl_low, self.scene.ctrl_high, seed=seed)
        self.rng = np.random.default_rng(seed + 1)
        self.plant = plant or SimPlant(self.scene, task.initial_ctrl(), scenario=task)
        self.estimator = estimator or FullStateEstimator(self.scene)
        self.recorder = recorder
        self.guard = guard
        # real time: plan from the estimate predicted ahead by this (s), or "auto": by how long plans
        # have been taking to be ready after their estimate's time (None: from the estimate itself)
        self.lookahead = check_lookahead(lookahead)
        self.log = EpisodeLog()
        self.steps: dict[str, list[float]] = _new_steps()
        self.plan_times: list[float] = []  # wall seconds of each planning (lock-step: per control period)
        # the newest plan's per-step cost terms over its horizon (its best candidate's), for live plots
        self.horizon_terms: dict[str, np.ndarray] = {}
        self._planner_lock = threading.Lock()  # real-time mode: the planner thread shares the planner
        # lock-step: called after each control period's planning with the state planned from and the
        # planner (a plan library's recorder reads the plan it made there)
        self.plan_observer: Callable[[np.ndarray, SamplingPlanner], None] | None = None
        self._seed = seed

    def close(self) -> None:
        self.plant.close()
        self.backend.close()

    @property
    def plant_divergences(self) -> int:
        return self.plant.divergences

    def reports_step_ages(self, realtime: bool) -> bool:
        """Whether the run reports observation and plan ages: not in lock-step on the plant's own
        exact state, where they are zero by construction."""
        exact = isinstance(self.estimator, FullStateEstimator) and self.plant.reports_state
        return realtime or not exact

    def reset(self) -> None:
        self.plant.reset(self.rng)
        self.estimator.reset(self.plant.time)
        self.planner.reset(self.task.initial_ctrl(), self.plant.time)
        self.log = EpisodeLog()
        self.steps = _new_steps()
        self.plan_times = []
        self.horizon_terms = {}

    def replace_planner(self, config: SamplingConfig) -> None:
        """Plan with `config` (any planner) from the next iteration on, keeping the plan in flight
        where the spline's knots and order allow it, else holding the action being sent. Call it
        from the control loop's thread (a step callback): the planner thread picks it up between
        iterations."""
        planner = build_planner(config, self.backend, self.scene.ctrl_low, self.scene.ctrl_high, seed=self._seed)
        now = self.plant.time
        with self._planner_lock:
            old = self.planner
            if _spline_of(config) == _spline_of(old.config):
                planner.nominal = old.nominal
            else:
                planner.reset(old.action(now), now)
            self.planner = planner

    def scenario_action(self, name: str) -> None:
        """Run the plant scenario's action `name` (catching: "throw" a new ball now); the estimate
        and the plan start over when it re-posed the plant. Call it from the control loop's thread."""
        if self.plant.scenario_action(name) == "reset":
            self._restart_plan()

    def _restart_plan(self) -> None:
        """The plant was re-posed: the estimate and the plan start over from the initial commands."""
        self._restart_log()
        self.estimator.reset(self.plant.time)
        with self._planner_lock:
            self.planner.reset(self.task.initial_ctrl(), self.plant.time)

    def _advance(self, t_next: float) -> None:
        """The plant up to `t_next`; a plant restarted on the way restarts the plan too."""
        if self.plant.advance_to(t_next):
            self._restart_plan()

    def _observe(self) -> Observation:
        """This control step's observation; a dropped ball (on the plant's true sensors) is put
        back first, where the task handles drops, and the ball's estimate starts over."""
        obs = self.plant.observe()
        drop = None
        if self.task.handles_drops and obs.sensordata is not None:
            drop = self.task.drop_event(obs.sensordata, obs.time)
        if drop is not None:
            self.log.add_drop(drop)
            self.replace_ball()
            obs = self.plant.observe()
        return obs

    def replace_ball(self) -> None:
        """The ball put back on the palm (as after a drop); the ball's estimate starts over. Call it from
        the control loop's thread (a step callback), never while the plant is stepping."""
        self.plant.replace_ball()
        self._restart_log()
        self.estimator.restart_ball(self.plant.time)

    def _restart_log(self) -> None:
        if self.recorder is not None:
            self.recorder.restart()

    def _after_step(self) -> str:
        verdict = self.plant.scenario_step()
        if verdict == "reset":
            self._restart_plan()
        return verdict

    def _send(
        self,
        now: float,
        plan: Estimate,
        iterations: int,
        obs: Observation,
        estimate: Estimate,
        plan_done: float,
    ) -> None:
        """The nominal's action at `now` (through the guard, if any) to the plant and the
        estimator; the step's ages (and, with a recorder, the step) recorded. `plan`: the estimate
        the newest plan started from; `plan_done`: when it was finished (plant clock)."""
        ctrl = self.planner.action(now)
        if self.guard is not None:
            ctrl = self.guard(now, ctrl, estimate, plan_done)
        self.plant.apply(ctrl)
        self.estimator.apply(ctrl)
        if self.recorder is not None:
            self.recorder.record(now, ctrl, obs, estimate)
        self.steps["observation_age_s"].append(estimate.time - estimate.measured_at)
        self.steps["plan_age_s"].append(now - plan.time)
        self.steps["latency_s"].append(now - plan.measured_at)
        self.steps["iterations"].append(float(iterations))

    def _record(self, obs: Observation, breakdown: dict[str, float] | None) -> None:
        self.log.times.append(obs.time)
        self.log.sensordata.append(obs.sensordata)
        self.log.term_costs.append(breakdown or {})

    def episode_metrics(self, duration: float, *, realtime: bool = False) -> dict[str, float]:
        """The task's metrics of the episode so far (on the plant's true sensors), with
        ``plant_divergences`` when there were any and the step ages' median and 99th percentile
        (ms) and the median planner iterations per step, unless lock-step on exact feedback."""
        # a plant without true sensors (a physical hand) gives no task metrics here
        truth = bool(self.log.sensordata) and all(s is not None for s in self.log.sensordata)
        metrics = self.task.metrics(self.log, duration) if truth else {}
        if self.plant_divergences:
            metrics["plant_divergences"] = self.plant_divergences
        if self.reports_step_ages(realtime):
            metrics.update(step_metrics(self.steps))
        return metrics

    @property
    def lockstep_iterations(self) -> int:
        """Planner iterations lock-step has run so far: `iterations` per logged control step."""
        return len(self.log.times) * self.planner.config.iterations

    def _plan(self, estimate: Estimate) -> dict[str, float]:
        """The lock-step planning of one control period: `iterations` planner iterations from the
        estimate (each refines the nominal the previous one left)."""
        self.task.update_targets(estimate.sensordata, estimate.time)
        sends = self._rollout_sends(estimate.time)
        for _ in range(self.planner.config.iterations):
            result = self.planner.iterate(estimate.state, estimate.time, self.task.objective, sends)
        if self.plan_observer is not None:
            self.plan_observer(estimate.state, self.planner)
        return self._breakdown(result)

    def _breakdown(self, result: PlanResult) -> dict[str, float]:
        """Each cost term of a plan's best candidate over its horizon: kept per step for live
        plots (`horizon_terms`), returned summed (the step's log entry)."""
        self.horizon_terms = self.task.objective.term_costs(result.best_sensordata)
        return {name: float(v.sum()) for name, v in self.horizon_terms.items()}

    def run_lockstep(self, duration: float, on_step: StepCallback | None = None) -> EpisodeResult:
        """`iterations` planner iterations (the planner config's) per 1/30 s of simulated time."""
        self.reset()
        period = 1.0 / CONTROL_HZ
        steps = round(duration * CONTROL_HZ)
        start = wallclock.perf_counter()
        plan_times = self.plan_times
        for k in range(steps):
            obs = self._observe()
            estimate = self.estimator.estimate(obs)
            t0 = wallclock.perf_counter()
            breakdown = self._plan(estimate)
            plan_times.append(wallclock.perf_counter() - t0)
            self._record(obs, breakdown)
            self._send(estimate.time, estimate, self.planner.config.iterations, obs, estimate, estimate.time)
            t_next = (k + 1) * period
            self._advance(t_next)
            if on_step is not None:
                on_step(self.plant, self.plant.time)
            if self._after_step() == "stop":
                duration = self.plant.time  # the task ended the episode early
                break
        wall = wallclock.perf_counter() - start
        metrics = self.episode_metrics(duration)
        return EpisodeResult(metrics, self.log, wall, self.lockstep_iterations, plan_times, self.steps)

    def _predicted(self, estimate: Estimate, use_at: float | None) -> tuple[np.ndarray, float]:
        """The state to plan from and its time: the estimate, or with a lookahead the estimate
        predicted (by the planner, under its nominal) to when this plan will start to be used;
        `use_at`: that time on the plant clock, for the "auto" lookahead (None: not known yet)."""
        if self.lookahead is None:
            return estimate.state.copy(), estimate.time
        ahead = self.lookahead
        if ahead == "auto":
            ahead = 0.0 if use_at is None else min(max(use_at - estimate.time, 0.0), MAX_LOOKAHEAD_S)
        sends = self.send_times(estimate.time, estimate.time + ahead)
        return self.planner.predict(estimate.state, estimate.time, ahead, sends)

    def _rollout_sends(self, start: float) -> np.ndarray | None:
        """The send times a plan from `start` meets over its horizon, for a planner whose rollouts
        hold each send (`hold_sends`); None: they follow the spline at every step."""
        if not self.planner.config.hold_sends:
            return None
        return self.send_times(start, start + self.planner.span)

    def send_times(self, start: float, end: float) -> np.ndarray:
        """The plant times from `start` up to `end` at which the loop sends an action, each held
        until the next: `start` itself (the action in effect there), then each 30-Hz control time
        where the plant reaches it (`Plant.reached`)."""
        period = 1.0 / CONTROL_HZ
        later = (self.plant.reached(k * period) for k in range(math.floor(start / period), math.ceil(end / period) + 1))
        return np.array([start, *sorted(t for t in later if start + 1e-9 < t < end - 1e-9)])

    def run_realtime(
        self, duration: float, on_step: StepCallback | None = None, hold: Callable[[], float] | None = None
    ) -> EpisodeResult:
        """The planner iterates continuously in a thread on the latest estimate; the plant
        follows the wall clock and gets the nominal's action every 1/30 s. `hold` (a pause, the
        GUI's): called after each step, it may block; the wall-clock seconds it returns (how long it
        held the plant) are not caught up afterwards."""
        self.reset()
        lock = self._planner_lock
        stop = threading.Event()
        failure: list[BaseException] = []
        first = self._observe()
        initial = self.estimator.estimate(first)
        # the estimate the newest plan started from, when it was done (plant clock), how many so far;
        # the latest send: its wall time and its control time k / CONTROL_HZ
        shared = {"estimate": initial, "plan": initial, "plan_done": first.time, "iterations": 0, "sent": None}
        plan_times = self.plan_times
        breakdowns: list[dict[str, float]] = [{}]
        period = 1.0 / CONTROL_HZ
        durations: list[float] = []  # wall seconds from each iteration's start to its plan

        def first_use(started: float, last_send: tuple[float, float] | None) -> float | None:
            """When a plan started at wall time `started` will act (plant clock): at the first send
            after it is expected ready, the recent iterations' median wall time later. Per
            iteration: whether a plan makes the next send or the one after depends on where in the
            period it starts."""
            if last_send is None or not durations:
                return None
            ready = started + float(np.median(durations[-LOOKAHEAD_WINDOW:]))
            # where the plant will be when that send is made: a simulation on its step grid
            return self.plant.reached(first_send_after(ready, last_send, period))

        def planner_loop() -> None:
            try:
                while not stop.is_set():
                    with lock:
                        estimate = shared["estimate"]  # immutable: the next estimate replaces it
                        last_send = shared["sent"]
                    t0 = wallclock.perf_counter()
                    self.task.update_targets(estimate.sensordata.copy(), estimate.time)
                    state, plan_from = self._predicted(estimate, first_use(t0, last_send))
                    sends = self._rollout_sends(plan_from)
                    result = self.planner.iterate(state, plan_from, self.task.objective, sends)
                    done = self.plant.time
                    durations.append(wallclock.perf_counter() - t0)
                    with lock:
                        shared["plan"] = estimate
                        shared["plan_done"] = done
                        shared["iterations"] += 1
                    breakdown = self._breakdown(result)
                    plan_times.append(wallclock.perf_counter() - t0)
                    breakdowns[0] = breakdown
            except BaseException as exc:  # reported by the control loop, which stops
                failure.append(exc)
                stop.set()

        thread = threading.Thread(target=planner_loop, daemon=True)
        start = wallclock.perf_counter()
        plant_start = self.plant.time  # a plant on the wall clock (a physical hand) keeps pace itself
        thread.start()
        k = 0
        sent = 0
        obs, estimate = first, shared["estimate"]
        try:
            while self.plant.time < duration and not stop.is_set():
                t_next = (k + 1) * period
                with lock:
                    done = shared["iterations"]
                    self._send(obs.time, shared["plan"], done - sent, obs, estimate, shared["plan_done"])
                    shared["sent"] = (wallclock.perf_counter(), k * period)  # the send's control time
                sent = done
                self._record(obs, breakdowns[0])
                self._advance(t_next)
                if on_step is not None:
                    on_step(self.plant, self.plant.time)
                if self._after_step() == "stop":
                    duration = self.plant.time
                    break
                if hold is not None:
                    start += hold()
                k += 1
                obs = self._observe()
                estimate = self.estimator.estimate(obs)
                with lock:
                    shared["estimate"] = estimate
                # wait for the wall clock to catch up with the plant
                lag = (self.plant.time - plant_start) - (wallclock.perf_counter() - start)
                if lag > 0:
                    wallclock.sleep(lag)
        finally:
            stop.set()
            thread.join()
        if failure:
            raise failure[0]
        wall = wallclock.perf_counter() - start
        metrics = self.episode_metrics(duration, realtime=True)
        return EpisodeResult(metrics, self.log, wall, shared["iterations"], plan_times, self.steps)


def first_send_after(ready: float, last_send: tuple[float, float], period: float) -> float:
    """The control time of the first send after wall time `ready`, the sends `period` apart from
    `last_send` (its wall time, its control time); the plant acts from it where `reached` says."""
    sent_wall, sent_plant = last_send
    return sent_plant + period * max(1, math.ceil((ready - sent_wall) / period))


def _spline_of(config: SamplingConfig) -> tuple[int, int, int]:
    """What a plan's knots mean: their count, the spline's order and the horizon they span."""
    return (config.num_knots, config.order, config.horizon)


def _new_steps() -> dict[str, list[float]]:
    return {"observation_age_s": [], "plan_age_s": [], "latency_s": [], "iterations": []}


def step_metrics(steps: dict[str, list[float]]) -> dict[str, float]:
    """Median and 99th percentile of the observation and plan ages and of the latency from the
    capture of the newest measurement behind a command to the command (ms), median iterations per step."""
    out: dict[str, float] = {}
    pairs = (("observation_age_s", "observation_age_ms"), ("plan_age_s", "plan_age_ms"), ("latency_s", "latency_ms"))
    for key, name in pairs:
        values = np.asarray(steps.get(key, []), dtype=float)
        values = values[np.isfinite(values)]
        if values.size:
            out[f"{name}_median"] = 1000.0 * float(np.median(values))
            out[f"{name}_p99"] = 1000.0 * float(np.percentile(values, 99))
    iterations = steps.get("iterations", [])
    if iterations:
        out["planner_iterations_per_step_median"] = float(np.median(iterations))
    return out
