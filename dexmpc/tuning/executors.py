"""Where evaluations run: local worker processes (default; `dexmpc.runtime.pool`) or Ray tasks on
a cluster.

Both executors take a picklable, module-level function ``fn(request) -> dict`` and the same calls:
``submit(key, request)``, ``poll(timeout) -> [Outcome]`` (the evaluations that finished, failed,
crashed or timed out since the last poll), ``in_flight``, ``capacity`` and ``shutdown()``. A worker
that crashes or runs past the timeout yields a failed Outcome with the reason; the executor replaces
the worker and goes on.

`run_evaluation` is what a worker runs for a search: one weight combination, each seed in turn,
single-threaded (so N workers use N cores).
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import dexmpc
from dexmpc.cost.weights import ConfigError, CostConfig
from dexmpc.runtime.episode import run_task
from dexmpc.runtime.pool import Outcome, WorkerPool, describe_exception
from dexmpc.runtime.spec import RunSpec, environment_options
from dexmpc.text import one_line
from dexmpc.tuning.score import average_metrics, task_score

EvalFn = Callable[[dict], dict]


def run_evaluation(request: dict) -> dict:
    """Run one weight combination: ``request`` = {"task", "axis", "duration", "seeds", "cost",
    "task_options", and optionally "planner" (RunSpec's planner settings), "first_seed" (the seeds
    run are first_seed .. first_seed + seeds - 1) and "environment" (the plant, feedback and
    planning model, an `environment_record`; always lock-step)}; returns {"metrics"
    (averaged over seeds), "per_seed", "score", "wall_s", "cpu_s", "simulated_s", "planner" (the
    planner config the runs had), "plant" (their plant and sensing), "seeds" (the seeds run)}.
    Raises on any failure (the executor records the reason)."""
    start, cpu_start = time.perf_counter(), time.process_time()
    cost = CostConfig.model_validate(request["cost"])
    per_seed = []
    planner: dict = {}
    plant: dict = {}
    seeds: list[int] = []
    first = int(request.get("first_seed", 0))
    environment = environment_options(request.get("environment") or {})
    for seed in range(first, first + int(request.get("seeds", 1))):
        spec = RunSpec(
            request["task"],
            axis=request.get("axis"),
            duration=float(request["duration"]),
            seed=seed,
            nthread=1,
            cost=cost,
            task_options=request.get("task_options") or {},
            planner=request.get("planner") or {},
            **environment,
        )
        result, _log = run_task(spec)
        per_seed.append(result["metrics"])
        seeds.append(result["config"]["seed"])
        planner = result["config"]["planner"]  # the same for every seed
        plant = result["config"]["plant"]
    metrics = average_metrics(per_seed)
    return {
        "metrics": metrics,
        "per_seed": per_seed,
        "score": task_score(request["task"], metrics),
        "wall_s": time.perf_counter() - start,
        "cpu_s": time.process_time() - cpu_start,  # this process's CPU time: independent of the load
        "simulated_s": float(request["duration"]) * len(per_seed),
        "planner": planner,
        "plant": plant,  # the plant and sensing the runs had (the run JSON's config.plant)
        "seeds": seeds,
    }


LocalExecutor = WorkerPool  # `workers` local worker processes, each running one evaluation at a time


# --- Ray ------------------------------------------------------------------------------------


def _ray():
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray needs Ray: pip install 'dexmpc[search]' (or 'ray[default]')") from None
    return ray


RAY_CONNECT_TIMEOUT_S = 3.0


def check_ray_reachable(address: str, timeout: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """ConfigError (one line) when a ``host:port`` / ``ray://host:port`` address takes no TCP
    connection within `timeout` seconds: ray.init would otherwise retry for minutes. "auto" and
    "local" are left to Ray."""
    if address in ("auto", "local"):
        return
    hostport = address.removeprefix("ray://")
    host, sep, port = hostport.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"Ray address must be 'auto', 'local', HOST:PORT or ray://HOST:PORT (got {address!r})")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        if isinstance(exc, TimeoutError) or not exc.strerror:
            reason = f"no answer within {timeout:g} s"
        hint = "is `ray start --head` running there?"
        raise ConfigError(f"cannot reach the Ray cluster at {address}: {reason} ({hint})") from None


class RayExecutor:
    """Each evaluation is a Ray task (1 CPU, no retries) on the cluster at `address`.

    address: a Ray address (``ray://host:10001``, ``host:6379``) or ``auto`` (the cluster this machine
    belongs to); ``local`` starts a private runtime on this machine. If Ray is already initialised in
    this process, that runtime is used. dexmpc is shipped to the cluster as a py_module.
    """

    def __init__(self, fn: EvalFn, address: str, timeout: float | None = None, capacity: int | None = None) -> None:
        check_ray_reachable(address)
        ray = _ray()
        self._ray = ray
        self._owns_runtime = False
        if not ray.is_initialized():
            runtime_env = {"py_modules": [str(Path(dexmpc.__file__).parent)], "env_vars": {"MUJOCO_GL": "egl"}}
            try:
                ray.init(
                    address=None if address == "local" else address,
                    runtime_env=runtime_env,
                    log_to_driver=False,
                    include_dashboard=False,
                    configure_logging=False,
                )
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise ConfigError(f"cannot connect to the Ray cluster at {address!r}: {one_line(exc)}") from None
            self._owns_runtime = True
        self.timeout = timeout
        self._remote = ray.remote(num_cpus=1, max_retries=0)(fn)
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.capacity = capacity or max(1, cpus)
        self._refs: dict[Any, tuple[int, float]] = {}
        self.description = f"Ray cluster ({cpus} CPUs, {self.capacity} evaluations at a time)"

    @property
    def in_flight(self) -> int:
        return len(self._refs)

    def submit(self, key: int, request: dict) -> None:
        self._refs[self._remote.remote(request)] = (key, time.monotonic())

    def poll(self, timeout: float) -> list[Outcome]:
        ray = self._ray
        if not self._refs:
            time.sleep(min(timeout, 0.05))
            return []
        if self.timeout:
            deadline = min(s for _k, s in self._refs.values()) + self.timeout
            timeout = max(0.0, min(timeout, deadline - time.monotonic()))
        ready, _ = ray.wait(list(self._refs), num_returns=1, timeout=timeout)
        if ready:
            ready, _ = ray.wait(list(self._refs), num_returns=len(self._refs), timeout=0)
        out: list[Outcome] = []
        now = time.monotonic()
        for ref in ready:
            key, started = self._refs.pop(ref)
            try:
                out.append(Outcome(key, True, ray.get(ref), wall_s=now - started))
            except ray.exceptions.RayTaskError as exc:
                cause = exc.cause if getattr(exc, "cause", None) is not None else exc
                out.append(Outcome(key, False, error=describe_exception(cause), wall_s=now - started))
            except ray.exceptions.RayError as exc:
                reason = f"Ray worker failed: {type(exc).__name__}: {one_line(exc)}"[:500]
                out.append(Outcome(key, False, error=reason, wall_s=now - started))
        if self.timeout:
            for ref, (key, started) in list(self._refs.items()):
                if now - started >= self.timeout:
                    ray.cancel(ref, force=True)
                    del self._refs[ref]
                    out.append(
                        Outcome(
                            key,
                            False,
                            error=f"timed out after {self.timeout:g} s (task cancelled)",
                            wall_s=now - started,
                        )
                    )
        return out

    def running_keys(self) -> list[int]:
        return [k for k, _s in self._refs.values()]

    def shutdown(self) -> None:
        for ref in list(self._refs):
            try:
                self._ray.cancel(ref, force=True)
            except Exception:  # best effort: the cluster may be gone
                pass
        self._refs.clear()
        if self._owns_runtime:
            self._ray.shutdown()
