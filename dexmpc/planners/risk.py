"""Risk measures: one cost per candidate from its costs on R model variants.

costs (K, R) -> (K,). A rollout that diverged costs +inf, so a candidate that blows up on any
variant is out under every measure; a variant on which every candidate diverged says nothing about
the candidates and is left out of all of them.

- mean: the expected cost over the variants.
- worst: the largest.
- cvar: the mean of the worst ceil(alpha * R) (conditional value at risk at level alpha; 1 is the mean).
- exponential: MuJoCo MPC's risk-sensitive cost, the mean of (e^(kappa J) - 1) / kappa over the
  variants, reported through its certainty equivalent (1 / kappa) log mean e^(kappa J), computed
  stably: the same ranking (it is a monotone function of it), in the units of J, so MPPI's
  temperature still applies. kappa (`risk_aversion`) is in 1 / cost units.
"""

from __future__ import annotations

import math

import numpy as np

RISK_MEASURES = ("mean", "worst", "cvar", "exponential")


def aggregate(costs: np.ndarray, measure: str, alpha: float = 0.25, risk_aversion: float = 1.0) -> np.ndarray:
    """The candidates' costs (K,) from their costs on the variants (K, R) under `measure`."""
    costs = np.asarray(costs, dtype=float)
    informative = np.isfinite(costs).any(axis=0)
    if not informative.any():
        return np.full(costs.shape[0], np.inf)
    costs = costs[:, informative]
    if measure == "mean":
        return costs.mean(axis=1)
    if measure == "worst":
        return costs.max(axis=1)
    if measure == "cvar":
        tail = max(1, math.ceil(alpha * costs.shape[1] - 1e-9))
        return np.sort(costs, axis=1)[:, -tail:].mean(axis=1)
    if measure == "exponential":
        with np.errstate(invalid="ignore"):
            scaled = risk_aversion * costs
            top = scaled.max(axis=1, keepdims=True)
            out = (top[:, 0] + np.log(np.mean(np.exp(scaled - top), axis=1))) / risk_aversion
        out[~np.isfinite(costs).all(axis=1)] = np.inf
        return out
    raise ValueError(f"unknown risk measure {measure!r}; choose from {', '.join(RISK_MEASURES)}")
