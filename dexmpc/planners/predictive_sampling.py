"""Predictive Sampling (Howell et al. 2022), as in MuJoCo MPC and the paper.

Around the re-timed nominal, K - 1 candidates knots + sigma * (half the control range) * N(0, 1)
(mjpc's scaling; optionally part of each knot's noise shared by the actuators, see
`noise_correlation`), the un-noised nominal kept as candidate 0; the lowest-cost candidate becomes
the new nominal. If every candidate diverged, the re-timed nominal stays.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from dexmpc.planners.sampling import SamplingConfig, SamplingPlanner


class PSConfig(SamplingConfig):
    """Predictive Sampling: the shared sampling parameters only (Table I)."""

    name: Literal["ps"] = Field("ps", description="the planner: ps, mppi or cem")

    def describe(self) -> tuple[str, str]:
        return (
            "Predictive Sampling",
            "executes the first action of the candidate with the lowest cost",
        )


PlannerConfig = PSConfig  # the name from before the planners had a common base


class PredictiveSampling(SamplingPlanner):
    config_type = PSConfig

    def sample_knots(self, centre: np.ndarray) -> np.ndarray:
        return self.around(centre, self.noise_scale)

    def update(self, candidates: np.ndarray, costs: np.ndarray) -> np.ndarray:
        best = int(np.argmin(costs))
        return candidates[best] if np.isfinite(costs[best]) else candidates[0]
