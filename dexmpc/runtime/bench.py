"""Planner benchmark on the rolling scene: iteration cost vs. raw rollouts, and the 30 Hz limit on K.

All timings start from a realistic state: the rolling task's closed loop runs `warmup_s` seconds
first (ball in the palm, hand near the hold pose, targets updated) and every measurement then
plans from that plant state. One `RolloutBackend` (one thread pool) serves every measurement, so
planner iterations and raw rollouts run on the same threads. Planner and rollout calls alternate,
so a machine whose load changes during the run affects both alike, and each raw call rolls out
again the very batch (state, controls, models) the planner iteration before it rolled out, so the
ratio is the planner's own work and not a difference in what was simulated.
"""

from __future__ import annotations

import os
import platform
import statistics
import time as wallclock
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
from pydantic import ValidationError

from dexmpc.cost.weights import ConfigError, validation_message
from dexmpc.models.scene import SceneOptions, build_scene
from dexmpc.planners.registry import build_planner, planner_config
from dexmpc.planners.rollout_backend import RolloutBackend
from dexmpc.runtime.closed_loop import CONTROL_HZ, ClosedLoop
from dexmpc.runtime.episode import run_task
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.registry import REFERENCE_TASK, make_task

K_MAX = 4096  # the planner configs' upper bound on num_samples
BUDGET_S = 1.0 / CONTROL_HZ

Progress = Callable[[str], None]


def processor_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(nthread: int) -> dict:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count() or 1
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": processor_name(),
        "cpu_count": os.cpu_count(),
        "usable_cpus": usable,
        "mujoco": mujoco.__version__,
        "nthread": nthread,
        "load_average": load,
    }


@dataclass
class _Measurement:
    k: int
    iterations: int
    plan_s: float
    rollout_s: float


class _RecordingBackend(RolloutBackend):
    """Keeps the arguments of its last rollout batch, so the raw rollouts the planner is compared
    with are the very ones it ran: how long a rollout takes depends on its controls (contacts), and
    the nominal a planner iterates to is its own (PS's best candidate, MPPI's and CEM's means)."""

    last_batch: tuple = ()

    def run(
        self, initial_state: np.ndarray, controls: np.ndarray, models: list[mujoco.MjModel] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        self.last_batch = (initial_state, controls, models)
        return super().run(initial_state, controls, models)


class PlannerBench:
    """Times a planner's iterate (`planner`: ps, mppi or cem, with the rolling task's shared
    settings and its own defaults) and RolloutBackend.run from one warmed-up rolling state."""

    def __init__(
        self,
        horizon: int = 25,
        nthread: int | None = None,
        warmup_s: float = 2.0,
        seed: int = 0,
        planner: str = "ps",
        robust: dict | None = None,
    ) -> None:
        self.scene = build_scene(SceneOptions(hand="ours"))
        name, options = REFERENCE_TASK
        self.task = make_task(name, self.scene, None, **options)
        settings = {"name": planner, "horizon": horizon, **(robust or {})}
        self.base_config = planner_config(settings, self.task.planner_defaults)
        warm = ClosedLoop(self.task, self.task.planner_defaults, seed=seed, nthread=nthread)
        try:
            if warmup_s > 0:
                warm.run_lockstep(warmup_s)
            else:
                warm.reset()
                self.task.update_targets(warm.plant.observe().sensordata, warm.plant.time)
            observed = warm.plant.observe()
            self.state = observed.state
            self.now = observed.time
            self.ctrl = warm.plant.data.ctrl.copy()
        finally:
            warm.close()
        self.backend = _RecordingBackend(self.scene.model, nthread)
        self.seed = seed

    @property
    def nthread(self) -> int:
        return self.backend.nthread

    def close(self) -> None:
        self.backend.close()

    def measure(self, k: int, iterations: int, max_seconds: float = 8.0) -> _Measurement:
        """Median planner iteration and raw rollout time for K candidates (after one warm-up call
        each); stops early after `max_seconds` if at least 3 iterations ran."""
        update: dict = {"num_samples": k}
        if getattr(self.base_config, "num_elites", 0) > k:  # cem at a K below its elite count: all are elites
            update["num_elites"] = k
        config = planner_config(update, self.base_config)
        planner = build_planner(config, self.backend, self.scene.ctrl_low, self.scene.ctrl_high, seed=self.seed)
        planner.reset(self.ctrl, self.now)
        objective = self.task.objective

        def raw() -> None:  # the rollouts the planner's last iteration ran, without the planner around them
            self.backend.run(*self.backend.last_batch)

        planner.iterate(self.state, self.now, objective)  # allocates the (K, T) buffers
        raw()
        plan, roll = [], []
        start = wallclock.perf_counter()
        for i in range(max(1, iterations)):
            t0 = wallclock.perf_counter()
            planner.iterate(self.state, self.now, objective)
            t1 = wallclock.perf_counter()
            raw()
            t2 = wallclock.perf_counter()
            plan.append(t1 - t0)
            roll.append(t2 - t1)
            if i >= 2 and wallclock.perf_counter() - start > max_seconds:
                break
        return _Measurement(k, len(plan), statistics.median(plan), statistics.median(roll))

    def find_max_k(self, iterations: int = 5, budget_s: float = BUDGET_S, time_limit_s: float = 25.0) -> dict:
        """Largest K whose median planner iteration fits `budget_s`: doubling from K=1 to the first
        K that does not fit, then bisection to a resolution of 1 (or as far as `time_limit_s` allows)."""
        start = wallclock.perf_counter()
        points: dict[int, float] = {}

        def fits(k: int) -> bool:
            if k not in points:
                points[k] = self.measure(k, iterations, max_seconds=2.0).plan_s
            return points[k] <= budget_s

        lo, hi = 0, None  # lo fits (0: nothing measured fits yet), hi does not
        k = 1
        while k <= K_MAX:
            if fits(k):
                lo = k
                k *= 2
            else:
                hi = k
                break
        capped = hi is None  # K_MAX (a power of 2) fits
        while hi is not None and hi - lo > 1 and wallclock.perf_counter() - start < time_limit_s:
            mid = (lo + hi) // 2
            if fits(mid):
                lo = mid
            else:
                hi = mid
        return {
            "max_k": lo,
            "resolution": 1 if hi is None else hi - lo,
            "capped_at_k_max": capped,
            "budget_ms": 1000 * budget_s,
            "iterations_per_point": iterations,
            "points": [{"k": k, "median_plan_ms": 1000 * v} for k, v in sorted(points.items())],
            "search_wall_time_s": wallclock.perf_counter() - start,
        }


def bench_planner(
    ks: list[int] | tuple[int, ...] = (10, 32, 64),
    horizon: int = 25,
    iterations: int = 60,
    nthread: int | None = None,
    rtf_duration: float = 10.0,
    warmup_s: float = 2.0,
    search_iterations: int = 5,
    planner: str = "ps",
    robust: dict | None = None,
    on_progress: Progress | None = None,
) -> dict:
    """The whole benchmark as a JSON-serialisable dict (see module docstring). `robust`: the
    randomized-rollout settings (variants, vary, risk ...): each candidate then costs R rollouts,
    and the raw rollouts it is compared with are the same K x R."""
    say = on_progress or (lambda _msg: None)
    robust = dict(robust or {})
    try:  # validates them before anything runs
        planner_config({"name": planner, "horizon": horizon, **robust})
    except ValidationError as exc:
        raise ConfigError(f"bad planner setting {validation_message(exc)}") from None
    start = wallclock.perf_counter()
    say(f"warming up: {warmup_s:g} s of the rolling closed loop")
    bench = PlannerBench(horizon=horizon, nthread=nthread, warmup_s=warmup_s, planner=planner, robust=robust)
    variants = bench.base_config.variants
    info = machine_info(bench.nthread)
    rows = []
    try:
        for k in ks:
            say(f"K={k}: {iterations} planner iterations and rollouts")
            m = bench.measure(k, iterations)
            rows.append(
                {
                    "k": k,
                    "variants": variants,
                    "rollouts": k * variants,
                    "horizon": horizon,
                    "iterations": m.iterations,
                    "median_plan_ms": 1000 * m.plan_s,
                    "median_rollout_ms": 1000 * m.rollout_s,
                    "overhead_ratio": m.plan_s / m.rollout_s if m.rollout_s > 0 else None,
                    "fits_30hz": m.plan_s <= BUDGET_S,
                }
            )
        say("searching the largest K that fits 1/30 s")
        search = bench.find_max_k(iterations=search_iterations)
    finally:
        bench.close()

    lockstep = None
    if rtf_duration > 0:
        say(f"lock-step {REFERENCE_TASK[0]} task for {rtf_duration:g} s")
        result, _ = run_task(
            RunSpec(
                REFERENCE_TASK[0],
                task_options=REFERENCE_TASK[1],
                duration=rtf_duration,
                seed=0,
                nthread=nthread,
                planner={"name": planner, **robust},
            )
        )
        lockstep = {"duration_s": rtf_duration, **result["timing"], "metrics": result["metrics"]}
    info["load_average_end"] = machine_info(bench.nthread)["load_average"]
    return {
        "machine": info,
        "settings": {
            "task": REFERENCE_TASK[0],
            "model": "ours",
            **REFERENCE_TASK[1],
            "ks": list(ks),
            "horizon": horizon,
            "iterations": iterations,
            "warmup_s": warmup_s,
            "planner": bench.base_config.model_dump(),
        },
        "planner": rows,
        "max_k_at_30hz": search["max_k"],
        "max_k_search": search,
        "lockstep": lockstep,
        "bench_wall_time_s": wallclock.perf_counter() - start,
    }
