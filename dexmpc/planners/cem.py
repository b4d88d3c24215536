"""The cross-entropy method: a Gaussian per knot and actuator, refitted to the elite candidates.

Candidates: the mean (the nominal, re-timed) kept as candidate 0 and K - 1 samples mean + std *
N(0, 1) (the shared part of the noise as in Predictive Sampling), clamped. The `num_elites`
lowest-cost finite candidates give the new mean and standard deviation; the std never falls
below `std_min` (x half the control range), and `smoothing` keeps that share of the previous
mean and std. The std starts at sigma x half the control range at every reset, and is re-timed
with the mean (by its spline, at most linear: it stays positive).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator

from dexmpc.planners import spline
from dexmpc.planners.sampling import SamplingConfig, SamplingPlanner


class CEMConfig(SamplingConfig):
    """CEM: the sampling parameters (sigma: the starting std), the elites, the std floor, smoothing."""

    name: Literal["cem"] = Field("cem", description="the planner: ps, mppi or cem")
    num_elites: int = Field(
        3, ge=1, le=4096, validate_default=True, description="cem: elite candidates the mean and std are fitted to"
    )
    std_min: float = Field(0.02, ge=0.0, le=10.0, description="cem: floor on the std, x half the control range")
    smoothing: float = Field(
        0.0, ge=0.0, lt=1.0, description="cem: share of the previous mean and std kept at each update"
    )

    def describe(self) -> tuple[str, str]:
        return (
            "the cross-entropy method (CEM)",
            f"takes the {self.num_elites} candidates with the lowest costs, executes the first action of their mean "
            "and samples the next candidates around that mean with their spread",
        )

    @field_validator("num_elites")
    @classmethod
    def _elites_within_k(cls, value: int, info: ValidationInfo) -> int:
        k = info.data.get("num_samples")  # validated before: the shared fields come first
        if k is not None and value > k:
            raise ValueError(f"the elite count must be at most K, num_samples = {k} (got {value})")
        return value


class CEM(SamplingPlanner):
    config_type = CEMConfig
    config: CEMConfig

    def reset_params(self) -> None:
        self.std_floor = self.config.std_min * self.half_range
        start = np.maximum(self.noise_scale, self.std_floor)
        self.std = np.tile(start, (self.config.num_knots, 1))  # (S, nu)

    def retime_params(self, old_times: np.ndarray, new_times: np.ndarray) -> None:
        self.std = spline.evaluate(old_times, self.std[None], new_times, min(self.config.order, 1))[0]

    def sample_knots(self, centre: np.ndarray) -> np.ndarray:
        return self.around(centre, self.std)

    def update(self, candidates: np.ndarray, costs: np.ndarray) -> np.ndarray:
        finite = np.flatnonzero(np.isfinite(costs))
        if finite.size == 0:
            return candidates[0]
        elites = candidates[finite[np.argsort(costs[finite], kind="stable")][: self.config.num_elites]]
        keep = self.config.smoothing
        mean = keep * candidates[0] + (1.0 - keep) * elites.mean(axis=0)
        std = keep * self.std + (1.0 - keep) * elites.std(axis=0)
        self.std = np.maximum(std, self.std_floor)
        return mean
