"""MPPI (model-predictive path integral control): the new nominal is the cost-weighted mean.

Candidates are drawn as Predictive Sampling draws them (the re-timed nominal kept as candidate 0,
K - 1 samples with noise sigma * half the control range). Each gets the weight
exp(-(J - min J) / lambda), normalised; diverged ones (J = +inf) weigh nothing. The new nominal is
the weighted mean of the candidates' knots. lambda is fixed (`temperature`) or, by default,
adapted at each iteration so that the weights' effective sample size 1 / sum(w^2) is
`ess_fraction` of the finite candidates: the raw costs of our tasks span orders of magnitude
between tasks and over an episode, so no one fixed lambda fits them all.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from dexmpc.planners.sampling import SamplingConfig, SamplingPlanner

GRID = 128  # log-spaced temperatures the effective-sample-size search tries at once
SPAN_NATS = 12.0  # the search brackets [smallest gap, largest gap] widened by e^12 each way
_UNIT = np.linspace(0.0, 1.0, GRID)


class MPPIConfig(SamplingConfig):
    """MPPI: the sampling parameters and the temperature lambda."""

    name: Literal["mppi"] = Field("mppi", description="the planner: ps, mppi or cem")
    temperature: float | None = Field(
        None, gt=0.0, le=1e12, description="mppi: temperature lambda, fixed (default: adapted to --ess-fraction)"
    )
    ess_fraction: float = Field(
        0.25, gt=0.0, le=1.0, description="mppi: the effective sample size lambda is adapted to, a share of K"
    )

    def describe(self) -> tuple[str, str]:
        if self.temperature is None:
            carrying = self.ess_fraction * self.num_samples
            share = f"lambda set anew each time so that about {carrying:.3g} candidates carry the weight"
        else:
            share = f"lambda = {self.temperature:g}"
        return (
            "MPPI",
            f"weighs every candidate by exp(-(its cost - the lowest cost) / lambda), with {share}, and executes the "
            "first action of the weighted mean of the candidates, which becomes the plan the next candidates are "
            "sampled around",
        )


def _finite_gaps(costs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the finite candidates' mask, their costs minus the lowest of them)."""
    finite = np.isfinite(costs)
    good = costs[finite]
    return finite, (good - good.min() if good.size else good)


def _weights(finite: np.ndarray, gaps: np.ndarray, temperature: float) -> np.ndarray:
    if not gaps.size:
        return np.full(finite.shape, 1.0 / finite.size)
    if gaps.size == finite.size:  # none diverged: the exponentials are the weights' array itself
        weights = np.exp(-gaps / temperature)
    else:
        weights = np.zeros(finite.shape)
        weights[finite] = np.exp(-gaps / temperature)
    return weights / weights.sum()


def _temperature(gaps: np.ndarray, ess: float) -> float:
    """The lambda for the finite candidates' `gaps` (see `temperature_for`)."""
    if gaps.size == 0:
        return 1.0
    largest = gaps.max()
    if largest == 0.0:  # all equal: every lambda gives the same (uniform) weights
        return 1.0
    target = min(ess, float(gaps.size))
    lo, hi = np.log(gaps[gaps > 0.0].min()) - SPAN_NATS, np.log(largest) + SPAN_NATS
    logs = lo + (hi - lo) * _UNIT
    w = np.exp(-gaps[None, :] / np.exp(logs)[:, None])  # (GRID, n), unnormalised
    ess_at = np.square(w.sum(axis=1)) / np.square(w).sum(axis=1)
    i = int(np.searchsorted(ess_at, target))
    if i == 0 or i == GRID:
        return float(np.exp(logs[min(i, GRID - 1)]))
    share = (target - ess_at[i - 1]) / (ess_at[i] - ess_at[i - 1])
    return float(np.exp(logs[i - 1] + share * (logs[i] - logs[i - 1])))


def mppi_weights(costs: np.ndarray, temperature: float) -> np.ndarray:
    """Normalised weights exp(-(J - min J) / lambda), 0 for non-finite J; uniform if all are non-finite."""
    return _weights(*_finite_gaps(np.asarray(costs, dtype=float)), temperature)


def effective_sample_size(weights: np.ndarray) -> float:
    """1 / sum(w^2) of normalised weights: 1 when one candidate has all the weight, K when uniform."""
    return float(1.0 / np.sum(np.square(weights)))


def temperature_for(costs: np.ndarray, ess: float) -> float:
    """The lambda whose weights have an effective sample size of `ess` (capped at the finite
    candidates): the ESS on a log-spaced grid of lambdas at once (it rises with lambda), then
    linear interpolation of log lambda between the two grid points around `ess`."""
    return _temperature(_finite_gaps(np.asarray(costs, dtype=float))[1], ess)


class MPPI(SamplingPlanner):
    config_type = MPPIConfig
    config: MPPIConfig

    def reset_params(self) -> None:
        self.temperature = self.config.temperature  # the last lambda used (None before the first update)

    def sample_knots(self, centre: np.ndarray) -> np.ndarray:
        return self.around(centre, self.noise_scale)

    def _weights_of(self, finite: np.ndarray, gaps: np.ndarray) -> np.ndarray:
        """This iteration's weights from `_finite_gaps` of its costs (and lambda, kept in `temperature`)."""
        lam = self.config.temperature
        if lam is None:
            lam = _temperature(gaps, self.config.ess_fraction * gaps.size)
        self.temperature = lam
        return _weights(finite, gaps, lam)

    def update(self, candidates: np.ndarray, costs: np.ndarray) -> np.ndarray:
        finite, gaps = _finite_gaps(costs)
        if not gaps.size:
            return candidates[0]
        # tensordot(weights, candidates, axes=1)'s own product, without its bookkeeping
        k = candidates.shape[0]
        weights = self._weights_of(finite, gaps)
        return np.dot(weights.reshape(1, k), candidates.reshape(k, -1)).reshape(candidates.shape[1:])
