"""Task scores for weight search (higher is better): each task declares its own (`Task.score`,
`score_formula`, `score_metrics`, in dexmpc/tasks/); this module looks them up and averages metrics.

The paper ranks weight combinations by "a task-specific score, which, for ball rolling, includes
average rotational velocity and ball drops per minute, while for ball flipping, it considers flip
height, flips per minute, and ball drops per minute" (Sec. IV), and reports catching as a success
rate. It gives no formula; the tasks' are ours, chosen so one unit of score is easy to read.

With several seeds, a search averages each metric over the seeds first and scores the averages.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from dexmpc.cost.weights import ConfigError
from dexmpc.tasks.base import TaskError
from dexmpc.tasks.registry import get_task_class, registered_tasks


@dataclass(frozen=True)
class ScoreFormula:
    task: str
    fn: Callable[[Mapping[str, object]], float]
    formula: str  # the formula as text, for reports
    metrics: tuple[str, ...]  # the metrics it reads (reports list them first)


def scored_tasks() -> list[str]:
    return sorted(name for name in registered_tasks() if get_task_class(name).score_formula is not None)


def score_formula(task: str) -> ScoreFormula:
    """The task's declared score; ConfigError (one line) for a task without one."""
    try:
        cls = get_task_class(task)
    except TaskError:
        cls = None
    if cls is None or cls.score_formula is None:
        raise ConfigError(f"no search score for task {task!r}; scored tasks: {', '.join(scored_tasks())}")
    return ScoreFormula(task, cls.score, cls.score_formula, cls.score_metrics)


def task_score(task: str, metrics: Mapping[str, object]) -> float:
    """The score (higher is better) of one evaluation's metrics; ConfigError if one is missing."""
    return float(score_formula(task).fn(metrics))


def average_metrics(per_seed: list[Mapping[str, object]]) -> dict[str, float | None]:
    """Each metric's mean over the seeds where it is a finite number (None where no seed has one)."""
    keys: list[str] = []
    for metrics in per_seed:
        keys.extend(k for k in metrics if k not in keys)
    out: dict[str, float | None] = {}
    for key in keys:
        values = [
            float(v)
            for v in (metrics.get(key) for metrics in per_seed)
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        ]
        out[key] = sum(values) / len(values) if values else None
    return out
