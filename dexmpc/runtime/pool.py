"""Worker processes that run a picklable, module-level ``fn(request)`` one request at a time each:
the engine under `dexmpc eval` (episodes) and `dexmpc search` (weight combinations).

Each worker is a `multiprocessing` Process of our own with a pipe to it, so the pool always
knows which request a worker holds: a worker that crashes (or runs past the timeout) fails only
that request, with the reason, and is replaced; the others go on. Workers ignore Ctrl-C (the
parent handles it and calls `shutdown`, which kills the busy ones) and exit by themselves when
the parent dies (kill -9), so a killed search can be resumed without orphans still simulating.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from dexmpc.cost.weights import ConfigError
from dexmpc.text import one_line

WorkFn = Callable[[Any], Any]
DescribeFn = Callable[[BaseException], str]


@dataclass
class Outcome:
    key: int
    ok: bool
    result: Any = None
    error: str | None = None  # one line: why it failed
    wall_s: float = 0.0
    crash: str | None = None  # the worker process died: how ("exit code 7", "killed by SIGKILL")


def describe_exception(exc: BaseException) -> str:
    """``Type: message (at file:line)``, one line, for a failed evaluation's reason."""
    where = ""
    frames = traceback.extract_tb(exc.__traceback__)
    if frames:
        last = frames[-1]
        where = f" (at {Path(last.filename).name}:{last.lineno})"
    message = one_line(exc) or "no message"
    return f"{type(exc).__name__}: {message}{where}"[:500]


def _exit_with_parent(parent_pid: int) -> None:
    while True:  # the parent was killed (kill -9): do not keep simulating for nobody
        try:
            os.kill(parent_pid, 0)
        except ProcessLookupError:
            os._exit(3)
        except PermissionError:
            pass
        time.sleep(1.0)


def _worker_main(conn: Connection, fn: WorkFn, describe: DescribeFn, parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    os.environ.setdefault("MUJOCO_GL", "egl")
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
            reply = (key, False, None, describe(exc))
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return


def exit_reason(exitcode: int | None) -> str:
    """How a worker process ended: ``killed by SIGKILL``, ``exit code 7`` or ``stopped``."""
    if exitcode is None:
        return "stopped"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"killed by {name}"
    return f"exit code {exitcode}"


class _Worker:
    def __init__(self, ctx: Any, fn: WorkFn, describe: DescribeFn) -> None:
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_worker_main, args=(child, fn, describe, os.getpid()), daemon=True)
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
        ctx.set_forkserver_preload(["dexmpc.runtime.pool", "dexmpc.runtime.episode"])
        return ctx
    return mp.get_context("spawn")


class WorkerPool:
    """`workers` worker processes, each running one request at a time.

    ``submit(key, request)`` hands a request to an idle worker; ``poll(timeout)`` returns the
    `Outcome` of each request that finished, failed, crashed its worker or timed out since the last
    poll; ``shutdown()`` stops the workers (killing busy ones). describe: a picklable module-level
    function that turns a request's exception into its one-line reason (run in the worker).
    """

    def __init__(
        self,
        fn: WorkFn,
        workers: int,
        timeout: float | None = None,
        describe: DescribeFn = describe_exception,
    ) -> None:
        if workers < 1:
            raise ConfigError(f"workers must be >= 1 (got {workers})")
        self.fn = fn
        self.describe = describe
        self.timeout = timeout
        self._ctx = _context()
        self._workers = [_Worker(self._ctx, fn, describe) for _ in range(workers)]
        self.capacity = workers
        self.description = f"{workers} local worker process{'es' if workers > 1 else ''}"

    @property
    def in_flight(self) -> int:
        return sum(w.key is not None for w in self._workers)

    def submit(self, key: int, request: Any) -> None:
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
        self._workers[self._workers.index(worker)] = _Worker(self._ctx, self.fn, self.describe)

    def _crashed(self, worker: _Worker, key: int, wall: float) -> Outcome:
        crash = exit_reason(worker.process.exitcode)
        self._replace(worker)
        return Outcome(key, False, error=f"worker process crashed ({crash})", wall_s=wall, crash=crash)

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
                    out.append(self._crashed(worker, key, wall))
                    continue
                out.append(Outcome(key, ok, result, error, wall))
                worker.key = None
            elif worker.process.sentinel in ready or not worker.process.is_alive():
                worker.process.join(1.0)
                out.append(self._crashed(worker, key, wall))
            elif self.timeout and wall >= self.timeout:
                out.append(
                    Outcome(key, False, error=f"timed out after {self.timeout:g} s (worker killed)", wall_s=wall)
                )
                self._replace(worker)
        return out

    def outcomes(self, requests: list[tuple[int, Any]], timeout: float = 1.0) -> Iterator[Outcome]:
        """Submit `requests` ((key, request), in order) as workers come free and yield each one's
        `Outcome` as it finishes, until none is left queued or in flight."""
        queue = list(requests)
        while queue or self.in_flight:
            while queue and self.in_flight < self.capacity:
                self.submit(*queue.pop(0))
            yield from self.poll(timeout)

    def running_keys(self) -> list[int]:
        return [w.key for w in self._workers if w.key is not None]

    def shutdown(self) -> None:
        for worker in self._workers:
            worker.stop(force=worker.key is not None)
