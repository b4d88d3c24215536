"""Flip counting on a ball-height trajectory, as the paper defines it.

A flip: the ball leaves the palm (rises above LEAVE_HEIGHT over its resting point), reaches an
apex and returns to the palm (falls below LAND_HEIGHT) without a drop in between. Its height is
the apex above the resting point. Flips per minute counts completed flips.

Resume rule after a drop: the ball is re-initialised in the palm and counting is suspended; the
first complete flip after that only restores the sequence and is not counted; flips after it
count again. A flight interrupted by a drop is never counted.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

LEAVE_HEIGHT = 0.02  # m above the resting point: the ball has left the palm
LAND_HEIGHT = 0.01  # m: the ball is back in the palm


@dataclass
class FlipCount:
    apexes: list[float] = field(default_factory=list)  # counted flips
    restoring_apexes: list[float] = field(default_factory=list)  # flips that restored the sequence
    aborted: int = 0  # flights ended by a drop

    @property
    def count(self) -> int:
        return len(self.apexes)


def count_flips(
    times: Sequence[float] | np.ndarray,
    heights: Sequence[float] | np.ndarray,
    drop_times: Sequence[float] = (),
    leave: float = LEAVE_HEIGHT,
    land: float = LAND_HEIGHT,
) -> FlipCount:
    """Count flips in a height trajectory sampled at `times`; drops at `drop_times` (a drop at t
    applies before the sample at t, whose height is already the re-initialised ball's)."""
    result = FlipCount()
    drops = sorted(drop_times)
    next_drop = 0
    airborne = False
    suspended = False
    apex = 0.0
    for t, h in zip(times, heights, strict=True):
        while next_drop < len(drops) and drops[next_drop] <= t:
            if airborne:
                result.aborted += 1
            airborne = False
            suspended = True
            next_drop += 1
        if not airborne:
            if h > leave:
                airborne, apex = True, h
            continue
        apex = max(apex, h)
        if h < land:
            airborne = False
            if suspended:
                result.restoring_apexes.append(apex)
                suspended = False
            else:
                result.apexes.append(apex)
    return result


def flip_metrics(
    times: np.ndarray, heights: np.ndarray, drop_times: Sequence[float], duration: float
) -> dict[str, float]:
    counted = count_flips(times, heights, drop_times)
    minutes = max(duration, 1e-9) / 60.0
    return {
        "flip_height_m": float(np.mean(counted.apexes)) if counted.apexes else 0.0,
        "flip_height_max_m": float(np.max(counted.apexes)) if counted.apexes else 0.0,
        "flips": float(counted.count),
        "flips_per_minute": counted.count / minutes,
        "drops_per_minute": len(drop_times) / minutes,
        "drops": float(len(drop_times)),
        "duration_s": float(duration),
    }
