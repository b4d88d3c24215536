"""Hold the ball still in the palm: the smallest complete dexmpc task (see docs/extending.md).

Importing this module registers the task as "hold_still"; then `run_task(RunSpec("hold_still", ...))`,
`dexmpc eval`, `dexmpc search` and `dexmpc adapt` can use it like a shipped task.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from dexmpc.tasks.base import EpisodeLog, Task, metric_value
from dexmpc.tasks.registry import register_task

STILL_SPEED = 0.01  # m/s: slower than this, relative to the palm, the ball counts as still
DROP_PENALTY = 0.1  # score per drop per minute


@register_task
class HoldStillTask(Task):
    name = "hold_still"
    defaults_file = Path(__file__).with_name("hold_still.toml")  # weights and planner: data
    metric_names = ("still_fraction", "mean_speed_m_s", "drops_per_minute", "drops", "duration_s")
    score_formula = f"still_fraction - {DROP_PENALTY:g} * drops_per_minute"
    score_metrics = ("still_fraction", "drops_per_minute")
    description = "Hold the ball still in the palm without dropping it"

    def metrics(self, log: EpisodeLog, duration: float) -> dict[str, float]:
        data = log.array()
        speed = np.linalg.norm(self.scene.sensor(data, "ball_linvel"), axis=-1) if len(data) else np.zeros(1)
        minutes = max(duration, 1e-9) / 60.0
        return {
            "still_fraction": float(np.mean(speed < STILL_SPEED)),
            "mean_speed_m_s": float(np.mean(speed)),
            "drops_per_minute": len(log.drop_times) / minutes,
            "drops": float(len(log.drop_times)),
            "duration_s": float(duration),
        }

    @classmethod
    def score(cls, metrics: Mapping[str, object]) -> float:
        still = metric_value(metrics, "still_fraction")
        return still - DROP_PENALTY * metric_value(metrics, "drops_per_minute")
