"""Task scores for weight search: the one place their formulas live (higher is better).

The paper ranks weight combinations by "a task-specific score, which, for ball rolling, includes
average rotational velocity and ball drops per minute, while for ball flipping, it considers flip
height, flips per minute, and ball drops per minute" (Sec. IV), and reports catching as a success
rate. It gives no formula; these are ours, chosen so one unit of score is easy to read:

    rolling       1 - |w - 1 rad/s| / (1 rad/s) - 0.1 * drops_per_minute
                  w = rotational_velocity_rad_s, the mean ball angular velocity about the task axis
                  (negative when it rolls the wrong way). 1.0 = the target speed and no drops;
                  one drop per minute costs as much as 0.1 rad/s of speed error.
    flipping      1 - |h - 0.15 m| / 0.15 m + 0.01 * flips_per_minute - 0.05 * drops_per_minute
                  h = flip_height_m (0 when there were no flips). The paper's exhaustive-search
                  result (9.6 cm, 48 flips/min, 1 drop/min) scores 1.07; its VLM result
                  (14.0 cm, 91 flips/min, 33 drops/min) scores 0.19, matching the paper's
                  preference for the stable weights.
    flipping_arm  1 - d(h, [0.08 m, 0.12 m]) / 0.10 m + 0.01 * flips_per_minute - 0.05 * drops_per_minute
                  d = the distance from h to the target band (0 inside it); 0.10 m is its centre.
    catching      catch_success_rate (caught / throws, in [0, 1])

With several seeds, a search averages each metric over the seeds first and scores the averages.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from dexmpc.cost.weights import ConfigError

ROLLING_TARGET_RAD_S = 1.0
ROLLING_DROP_PENALTY = 0.1  # score per drop per minute
FLIP_TARGET_M = 0.15
FLIP_ARM_BAND_M = (0.08, 0.12)
FLIP_RATE_GAIN = 0.01  # score per flip per minute
FLIP_DROP_PENALTY = 0.05  # score per drop per minute


def _metric(metrics: Mapping[str, object], key: str, *, missing_zero: bool = False) -> float:
    value = metrics.get(key)
    if value is None and missing_zero:
        return 0.0
    if value is None:
        raise ConfigError(f"metric {key!r} missing (have: {', '.join(sorted(metrics)) or 'none'})")
    try:
        value = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ConfigError(f"metric {key!r} is not a number: {value!r}") from None
    if not math.isfinite(value):
        if missing_zero:
            return 0.0
        raise ConfigError(f"metric {key!r} is not finite: {value}")
    return value


def rolling_score(metrics: Mapping[str, object]) -> float:
    omega = _metric(metrics, "rotational_velocity_rad_s")
    drops = _metric(metrics, "drops_per_minute")
    return 1.0 - abs(omega - ROLLING_TARGET_RAD_S) / ROLLING_TARGET_RAD_S - ROLLING_DROP_PENALTY * drops


def _flip_terms(metrics: Mapping[str, object]) -> tuple[float, float, float]:
    height = _metric(metrics, "flip_height_m", missing_zero=True)  # no flips: no height
    flips = _metric(metrics, "flips_per_minute")
    drops = _metric(metrics, "drops_per_minute")
    return height, flips, drops


def flipping_score(metrics: Mapping[str, object]) -> float:
    height, flips, drops = _flip_terms(metrics)
    height_term = 1.0 - abs(height - FLIP_TARGET_M) / FLIP_TARGET_M
    return height_term + FLIP_RATE_GAIN * flips - FLIP_DROP_PENALTY * drops


def flipping_arm_score(metrics: Mapping[str, object]) -> float:
    height, flips, drops = _flip_terms(metrics)
    low, high = FLIP_ARM_BAND_M
    centre = 0.5 * (low + high)
    distance = max(low - height, 0.0, height - high)
    return 1.0 - distance / centre + FLIP_RATE_GAIN * flips - FLIP_DROP_PENALTY * drops


def catching_score(metrics: Mapping[str, object]) -> float:
    return _metric(metrics, "catch_success_rate")


@dataclass(frozen=True)
class ScoreFormula:
    task: str
    fn: Callable[[Mapping[str, object]], float]
    formula: str  # the formula as text, for reports
    metrics: tuple[str, ...]  # the metrics it reads (reports list them first)


SCORES: dict[str, ScoreFormula] = {
    "rolling": ScoreFormula(
        "rolling",
        rolling_score,
        "1 - |rotational_velocity_rad_s - 1| - 0.1 * drops_per_minute",
        ("rotational_velocity_rad_s", "drops_per_minute"),
    ),
    "flipping": ScoreFormula(
        "flipping",
        flipping_score,
        "1 - |flip_height_m - 0.15| / 0.15 + 0.01 * flips_per_minute - 0.05 * drops_per_minute",
        ("flip_height_m", "flips_per_minute", "drops_per_minute"),
    ),
    "flipping_arm": ScoreFormula(
        "flipping_arm",
        flipping_arm_score,
        "1 - dist(flip_height_m, [0.08, 0.12]) / 0.10 + 0.01 * flips_per_minute - 0.05 * drops_per_minute",
        ("flip_height_m", "flips_per_minute", "drops_per_minute"),
    ),
    "catching": ScoreFormula("catching", catching_score, "catch_success_rate", ("catch_success_rate",)),
}


def score_formula(task: str) -> ScoreFormula:
    try:
        return SCORES[task]
    except KeyError:
        raise ConfigError(f"no search score for task {task!r}; scored tasks: {', '.join(sorted(SCORES))}") from None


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
