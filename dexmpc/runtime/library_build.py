"""`dexmpc library build`: a plan library from lock-step runs of a task at its full planner budget.

Each seed runs one lock-step episode (the task's defaults unless the spec says otherwise, every
planner iteration of every control period); after each period's planning the state planned from
and the nominal knots the planner left are kept. Seeds run in worker processes; the library is
written atomically once all of them are done.
"""

from __future__ import annotations

import time as wallclock
from dataclasses import dataclass, replace
from pathlib import Path

import mujoco
import numpy as np

from dexmpc import __version__
from dexmpc.cost.weights import ConfigError
from dexmpc.planners.library import PlanLibrary, state_key
from dexmpc.planners.sampling import SamplingPlanner
from dexmpc.runtime.episode import closed_loop, prepare
from dexmpc.runtime.pool import WorkerPool
from dexmpc.runtime.spec import RunSpec
from dexmpc.tasks.registry import get_task_class


@dataclass
class Recorded:
    seed: int
    keys: np.ndarray  # (N, nq + nv)
    knots: np.ndarray  # (N, S, nu)
    weights: np.ndarray  # (nq + nv,): the task's weights of each coordinate in the library's nearness
    metrics: dict
    meta: dict


def record_episode(spec: RunSpec) -> Recorded:
    """One lock-step episode of `spec`, with the state and plan of every control period."""
    if spec.realtime:
        raise ConfigError("a plan library is recorded in lock-step (the planner's full budget), not in real time")
    run = prepare(spec)
    if run.planner.library_candidates:
        raise ConfigError("a plan library is recorded without one (library_candidates = 0)")
    loop = closed_loop(run, spec)
    keys: list[np.ndarray] = []
    knots: list[np.ndarray] = []
    model = run.scene.model

    def observe(state: np.ndarray, planner: SamplingPlanner) -> None:
        keys.append(state_key(model, state).copy())
        knots.append(planner.knots.copy())

    loop.plan_observer = observe
    try:
        episode = loop.run_lockstep(run.duration)
    finally:
        loop.close()
    cfg = run.planner
    meta = {
        "task": spec.task,
        "task_options": run.config["task_options"],
        "num_knots": cfg.num_knots,
        "order": cfg.order,
        "span_s": cfg.horizon * model.opt.timestep,
        "nq": model.nq,
        "nv": model.nv,
        "nu": model.nu,
        "planner": cfg.model_dump(),
    }
    weights = key_weights(model, get_task_class(spec.task).library_key)
    return Recorded(spec.seed, np.array(keys), np.array(knots), weights, episode.metrics, meta)


def build_library(spec: RunSpec, seeds: list[int], out: str | Path, workers: int = 1) -> dict:
    """Record `spec` once per seed (lock-step) and write the plan library to `out`; returns a
    summary: entries, seconds, each seed's metrics. ConfigError (one line) for a seed that failed."""
    out = Path(out)
    if not out.parent.is_dir():
        raise ConfigError(f"cannot write the library to {out}: {out.parent} is not a directory")
    start = wallclock.perf_counter()
    results: dict[int, Recorded] = {}
    queue = [(i, replace(spec, seed=seed)) for i, seed in enumerate(seeds)]
    if workers <= 1 or len(queue) == 1:
        for i, one in queue:
            results[i] = record_episode(one)
    else:
        pool = WorkerPool(record_episode, min(workers, len(queue)))
        try:
            for done in pool.outcomes(queue):
                if not done.ok:
                    raise ConfigError(f"seed {seeds[done.key]} failed: {done.error}")
                results[done.key] = done.result
        finally:
            pool.shutdown()
    recorded = [results[i] for i in range(len(seeds))]
    first = recorded[0]
    library = PlanLibrary(
        np.concatenate([r.keys for r in recorded]),
        np.concatenate([r.knots for r in recorded]),
        first.weights,
        {
            **first.meta,
            "seeds": seeds,
            "duration_s": spec.duration,
            "dexmpc": __version__,
            "mujoco": mujoco.__version__,
        },
    )
    library.save(out)
    return {
        "library": str(out),
        "entries": len(library),
        "wall_s": wallclock.perf_counter() - start,
        "episodes": {str(r.seed): r.metrics for r in recorded},
    }


def key_weights(model: mujoco.MjModel, ball: dict[str, float]) -> np.ndarray:
    """Weights of qpos and qvel in a library's nearness: 1 each, the ball's free joint's parts as
    `ball` says (position, orientation, velocity, spin; missing ones 1)."""
    weights = np.ones(model.nq + model.nv)
    joint = model.joint("ball")
    qpos, dof = int(joint.qposadr[0]), model.nq + int(joint.dofadr[0])
    weights[qpos : qpos + 3] = ball.get("ball_position", 1.0)
    weights[qpos + 3 : qpos + 7] = ball.get("ball_orientation", 1.0)
    weights[dof : dof + 3] = ball.get("ball_velocity", 1.0)
    weights[dof + 3 : dof + 6] = ball.get("ball_spin", 1.0)
    return weights
