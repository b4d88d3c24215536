"""Where evaluations run: local worker processes (default) or Ray tasks on a cluster.

Both executors take a picklable, module-level function ``fn(request) -> dict`` and the same calls:
``submit(key, request)``, ``poll(timeout) -> [Outcome]`` (the evaluations that finished, failed,
crashed or timed out since the last poll), ``in_flight``, ``capacity`` and ``shutdown()``. A worker
that crashes or runs past the timeout yields a failed Outcome with the reason; the executor replaces
the worker and goes on.

`run_evaluation` is what a worker runs for a search: one weight combination, each seed in turn,
single-threaded (so N workers use N cores).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import socket
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

import dexmpc
from dexmpc.cost.weights import ConfigError, CostConfig
from dexmpc.runtime.episode import run_task
from dexmpc.text import one_line
from dexmpc.tuning.score import average_metrics, task_score

EvalFn = Callable[[dict], dict]


@dataclass
class Outcome:
    key: int
    ok: bool
    result: dict | None = None
    error: str | None = None  # one line: why it failed
    wall_s: float = 0.0


def describe_exception(exc: BaseException) -> str:
    """``Type: message (at file:line)``, one line, for a failed evaluation's reason."""
    where = ""
    frames = traceback.extract_tb(exc.__traceback__)
    if frames:
        last = frames[-1]
        where = f" (at {Path(last.filename).name}:{last.lineno})"
    message = one_line(exc) or "no message"
    return f"{type(exc).__name__}: {message}{where}"[:500]


# --- the evaluation a worker runs -----------------------------------------------------------


def run_evaluation(request: dict) -> dict:
    """Run one weight combination: ``request`` = {"task", "axis", "duration", "seeds", "cost",
    "task_options"}; returns {"metrics" (averaged over seeds), "per_seed", "score", "wall_s",
    "cpu_s", "simulated_s"}. Raises on any failure (the executor records the reason)."""
    start, cpu_start = time.perf_counter(), time.process_time()
    cost = CostConfig.model_validate(request["cost"])
    per_seed = []
    for seed in range(int(request.get("seeds", 1))):
        result, _log = run_task(
            request["task"],
            axis=request.get("axis"),
            duration=float(request["duration"]),
            seed=seed,
            nthread=1,
            cost=cost,
            task_options=request.get("task_options") or None,
        )
        per_seed.append(result["metrics"])
    metrics = average_metrics(per_seed)
    return {
        "metrics": metrics,
        "per_seed": per_seed,
        "score": task_score(request["task"], metrics),
        "wall_s": time.perf_counter() - start,
        "cpu_s": time.process_time() - cpu_start,  # this process's CPU time: independent of the load
        "simulated_s": float(request["duration"]) * len(per_seed),
    }


# --- local worker processes -----------------------------------------------------------------


def _exit_with_parent(parent_pid: int) -> None:
    while True:  # the search was killed (kill -9): do not keep simulating for nobody
        try:
            os.kill(parent_pid, 0)
        except ProcessLookupError:
            os._exit(3)
        except PermissionError:
            pass
        time.sleep(1.0)


def _worker_main(conn: Connection, fn: EvalFn, parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle
    threading.Thread(target=_exit_with_parent, args=(parent_pid,), daemon=True).start()
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        key, request = message
        try:
            reply = (key, True, fn(request), None)
        except Exception as exc:
            reply = (key, False, None, describe_exception(exc))
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return


def _signal_reason(exitcode: int | None) -> str:
    if exitcode is None:
        return "worker process stopped"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"worker process crashed (killed by {name})"
    return f"worker process crashed (exit code {exitcode})"


class _Worker:
    def __init__(self, ctx: Any, fn: EvalFn) -> None:
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, fn, os.getpid()), daemon=True)
        self.process.start()
        child.close()
        self.key: int | None = None
        self.started = 0.0

    def stop(self, *, force: bool = False) -> None:
        if self.process.is_alive():
            if force:
                self.process.kill()
            else:
                try:
                    self.conn.send(None)
                except OSError:
                    pass
                self.process.join(2.0)
                if self.process.is_alive():
                    self.process.kill()
        self.process.join(5.0)
        self.conn.close()


def _context() -> Any:
    """forkserver where there is one: each worker is forked from a clean server process that has
    imported the simulator once (fast to start, no threads inherited); spawn elsewhere."""
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["dexmpc.tuning.executors", "dexmpc.runtime.episode"])
        return ctx
    return mp.get_context("spawn")


class LocalExecutor:
    """`workers` worker processes, each running one evaluation at a time."""

    def __init__(self, fn: EvalFn, workers: int, timeout: float | None = None) -> None:
        if workers < 1:
            raise ConfigError(f"workers must be >= 1 (got {workers})")
        self.fn = fn
        self.timeout = timeout
        self._ctx = _context()
        self._workers = [_Worker(self._ctx, fn) for _ in range(workers)]
        self.capacity = workers
        self.description = f"{workers} local worker process{'es' if workers > 1 else ''}"

    @property
    def in_flight(self) -> int:
        return sum(w.key is not None for w in self._workers)

    def submit(self, key: int, request: dict) -> None:
        worker = next((w for w in self._workers if w.key is None), None)
        if worker is None:
            raise RuntimeError("no idle worker")
        worker.key, worker.started = key, time.monotonic()
        try:
            worker.conn.send((key, request))
        except (BrokenPipeError, OSError):
            pass  # the worker died: the next poll reports it as crashed

    def _replace(self, worker: _Worker) -> None:
        worker.stop(force=True)
        self._workers[self._workers.index(worker)] = _Worker(self._ctx, self.fn)

    def poll(self, timeout: float) -> list[Outcome]:
        busy = [w for w in self._workers if w.key is not None]
        if not busy:
            time.sleep(min(timeout, 0.05))
            return []
        deadline = None
        if self.timeout:
            deadline = min(w.started for w in busy) + self.timeout
            timeout = max(0.0, min(timeout, deadline - time.monotonic()))
        handles: list[Any] = [w.conn for w in busy] + [w.process.sentinel for w in busy]
        ready = set(wait(handles, timeout))
        out: list[Outcome] = []
        now = time.monotonic()
        for worker in busy:
            key, wall = worker.key, now - worker.started
            assert key is not None
            if worker.conn in ready or worker.conn.poll():
                try:
                    _key, ok, result, error = worker.conn.recv()
                except (EOFError, OSError):  # it died before replying
                    worker.process.join(2.0)
                    out.append(Outcome(key, False, error=_signal_reason(worker.process.exitcode), wall_s=wall))
                    self._replace(worker)
                    continue
                out.append(Outcome(key, ok, result, error, wall))
                worker.key = None
            elif worker.process.sentinel in ready or not worker.process.is_alive():
                worker.process.join(1.0)
                out.append(Outcome(key, False, error=_signal_reason(worker.process.exitcode), wall_s=wall))
                self._replace(worker)
            elif self.timeout and wall >= self.timeout:
                out.append(
                    Outcome(key, False, error=f"timed out after {self.timeout:g} s (worker killed)", wall_s=wall)
                )
                self._replace(worker)
        return out

    def running_keys(self) -> list[int]:
        return [w.key for w in self._workers if w.key is not None]

    def shutdown(self) -> None:
        for worker in self._workers:
            worker.stop(force=worker.key is not None)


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
