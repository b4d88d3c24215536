"""The worker pool's request queue (`WorkerPool.outcomes`), on real worker processes."""

from __future__ import annotations

from dexmpc.runtime.pool import WorkerPool


def square(request: int) -> int:
    return request * request


def test_outcomes_runs_more_requests_than_workers_and_yields_each_once():
    pool = WorkerPool(square, 2)
    try:
        done = list(pool.outcomes([(key, key + 1) for key in range(5)], timeout=0.5))
    finally:
        pool.shutdown()
    assert sorted((o.key, o.ok, o.result) for o in done) == [(k, True, (k + 1) ** 2) for k in range(5)]
    assert pool.in_flight == 0
